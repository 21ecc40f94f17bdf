"""The stop-sign detector: the course photo, the simulator's camera and its ground distance, and
the YOLO ONNX backend run through onnxruntime on a built graph with a known output."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from sim.camera import Billboard, CameraParams
from sim.scenes import SceneMaker
from skills.colour import Box
from skills.homography import Homography
from skills.stopsign import (
    COCO_STOP_SIGN,
    ORIGINAL_BASE_FACTOR,
    ModelError,
    YoloOnnx,
    decode_yolo,
    detect_stop_signs,
    letterbox,
    nms,
    sign_ground_point,
)
from tests.conftest import SHARED_DATA

DATA = SHARED_DATA
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is not here")
#: The octagon in signs/stop_sign_course.jpg, read off the image by eye.
OCTAGON = Box(75, 30, 218, 185)


@needs_data
def test_the_course_stop_sign_is_found_on_its_octagon():
    dets = detect_stop_signs(cv2.imread(str(DATA / "signs" / "stop_sign_course.jpg")))
    assert dets and dets[0].backend == "classical"
    assert dets[0].box.iou(OCTAGON) >= 0.8, dets[0].box


@needs_data
def test_no_stop_sign_on_the_lit_lamp_nor_on_any_track_frame():
    assert detect_stop_signs(cv2.imread(str(DATA / "lights" / "light_on_car_frame.png"))) == []
    frames = sorted((DATA / "track_frames" / "lane_3").glob("*.png"))
    assert len(frames) == 68
    seen = {f.name: detect_stop_signs(cv2.imread(str(f))) for f in frames}
    assert {k: v for k, v in seen.items() if v} == {}


def test_simulated_signs_half_to_6_m_found_and_placed(tmp_path):
    maker = SceneMaker(tmp_path, seed=3)
    h = Homography.course()
    rng = np.random.default_rng(11)
    n, found, close = 30, 0, 0
    for _ in range(n):
        s = maker.scene(rng, "stop_sign", rng.uniform(0.5, 6.0))
        dets = detect_stop_signs(s.image)
        found += bool(dets)
        if dets:
            d, g = math.hypot(*s.ground), sign_ground_point(dets[0].box, h)
            close += g is not None and abs(math.hypot(*g) - d) <= max(0.1 * d, 0.1)
    assert found >= 0.9 * n and close >= 0.9 * n
    distractors = [(), ("light_red",), ("light_green",), ("pedestrian",), ("stop_sign_back",)]
    false = [detect_stop_signs(maker.scene(rng, None, 3.0, distractors[i % 5]).image) for i in range(n)]
    assert [d for d in false if d] == []


def test_ground_point_of_a_clean_sign_and_the_original_factor(tmp_path):
    maker = SceneMaker(tmp_path, CameraParams(noise_std=0.0, gain_std=0.0, bias_std=0.0))
    h = Homography.course()
    for d, lateral in ((0.6, 0.0), (1.0, 0.3), (3.0, -0.5), (5.0, 0.4)):
        img = maker.camera.render(3.0, 6.5, 0.0, [Billboard("stop_sign", 3.0 + d, 6.5 + lateral, math.pi)])
        box = detect_stop_signs(img)[0].box
        x, y = sign_ground_point(box, h)
        assert math.hypot(x, y) == pytest.approx(math.hypot(d, lateral), rel=0.1, abs=0.1)  # the tolerance
        assert y == pytest.approx(lateral, abs=0.1 + 0.05 * d)
        original = sign_ground_point(box, h, ORIGINAL_BASE_FACTOR, edge_px=0.0)
        assert original[0] < x  # a lower base pixel is nearer
    assert sign_ground_point(Box(300, 0, 320, 20), h, base_factor=0.0) is None  # above the horizon


@pytest.mark.parametrize("image", [
    np.zeros((0, 5, 3), np.uint8), np.zeros((376, 672), np.uint8), np.zeros((12, 400, 3), np.uint8),
    np.zeros((376, 672, 3), np.uint16), None,
], ids=["empty", "mono", "short", "uint16", "none"])
def test_a_frame_that_is_not_a_bgr_image_is_a_clear_value_error(image):
    with pytest.raises(ValueError, match="detect_stop_signs"):
        detect_stop_signs(image)


def test_grey_frames_show_no_sign():
    for value in (0, 128, 255):
        assert detect_stop_signs(np.full((376, 672, 3), value, np.uint8)) == []


# --- the YOLO backend --------------------------------------------------------------------------
def _yolo_model(path: Path, output: np.ndarray, input_shape=(1, 3, 320, 320)) -> Path:
    """An ONNX graph whose output is ``output`` (plus 0 x the input's mean, so it reads the input)."""
    const = helper.make_node("Constant", [], ["raw"], value=helper.make_tensor(
        "raw_value", TensorProto.FLOAT, output.shape, output.astype(np.float32).ravel().tolist()))
    nodes = [
        const,
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=helper.make_tensor("z", TensorProto.FLOAT, [], [0.0])),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["raw", "nothing"], ["output0"]),
    ]
    graph = helper.make_graph(nodes, "yolo_stub",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, list(input_shape))],
                              [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(output.shape))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _v5_rows(target: Box, scale: float, pad: tuple[int, int]) -> np.ndarray:
    """YOLOv5 rows (cx, cy, w, h, obj, 80 classes) in letterboxed pixels: the target twice (the
    second a little off, to be suppressed), a person, and a faint stop sign elsewhere."""
    def row(box, obj, cls, score):
        x0, y0 = box.x0 * scale + pad[0], box.y0 * scale + pad[1]
        x1, y1 = box.x1 * scale + pad[0], box.y1 * scale + pad[1]
        r = np.zeros(85, np.float32)
        r[:5] = [(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, obj]
        r[5 + cls] = score
        return r
    return np.stack([
        row(target, 0.9, COCO_STOP_SIGN, 0.9),
        row(Box(target.x0 + 4, target.y0 + 2, target.x1 + 4, target.y1 + 2), 0.8, COCO_STOP_SIGN, 0.9),
        row(Box(400, 80, 460, 300), 0.95, 0, 0.95),  # a person
        row(Box(500, 50, 560, 110), 0.3, COCO_STOP_SIGN, 0.5),  # 0.15: below the threshold
    ])


def test_letterbox_keeps_the_aspect_and_centres():
    img = np.full((376, 672, 3), 50, np.uint8)
    out, scale, (left, top) = letterbox(img, (320, 320))
    assert out.shape == (320, 320, 3) and scale == pytest.approx(320 / 672)
    assert left == 0 and top == 70
    assert (out[:top] == 114).all() and (out[top + 179:] == 114).all() and (out[top:top + 179] == 50).all()


@pytest.mark.parametrize("layout", ["v5", "v8"])
def test_yolo_backend_through_onnxruntime(tmp_path, layout):
    img = np.full((376, 672, 3), 90, np.uint8)
    target = Box(200, 100, 300, 200)
    _, scale, pad = letterbox(img, (320, 320))
    rows = _v5_rows(target, scale, pad)
    if layout == "v5":
        raw = rows[None]
    else:  # YOLOv8: no objectness, (1, 4 + 80, N); fold objectness into the class score
        v8 = np.concatenate([rows[:, :4], rows[:, 5:] * rows[:, 4:5]], axis=1)
        raw = v8.T[None]
    model = YoloOnnx(_yolo_model(tmp_path / "m.onnx", raw))
    dets = detect_stop_signs(img, model=model)
    assert len(dets) == 1
    d = dets[0]
    assert d.backend == "yolo" and d.score == pytest.approx(0.81, abs=1e-5)
    for got, want in zip((d.box.x0, d.box.y0, d.box.x1, d.box.y1), (200, 100, 300, 200), strict=True):
        assert abs(got - want) <= 1.5


def test_decode_and_nms_agree_with_opencv():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 300, (200, 2))
    wh = rng.uniform(10, 80, (200, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1)
    scores = rng.uniform(0, 1, 200)
    ours = nms(boxes, scores, 0.45)
    theirs = cv2.dnn.NMSBoxes(np.concatenate([xy, wh], axis=1).tolist(), scores.tolist(), 0.0, 0.45)
    assert sorted(ours.tolist()) == sorted(np.asarray(theirs).ravel().tolist())
    with pytest.raises(ValueError, match="YOLOv5"):
        decode_yolo(np.zeros((1, 10, 7), np.float32))


def test_model_errors_say_which_and_why(tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        YoloOnnx(tmp_path / "absent.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ModelError, match="junk.onnx: not a loadable ONNX model"):
        YoloOnnx(junk)
    with pytest.raises(ModelError, match=r"must be \(1, 3, H, W\)"):
        YoloOnnx(_yolo_model(tmp_path / "grey.onnx", np.zeros((1, 10, 85)), input_shape=(1, 1, 320, 320)))
    with pytest.raises(ModelError, match="not a YOLO head"):
        YoloOnnx(_yolo_model(tmp_path / "head.onnx", np.zeros((1, 10, 7))))
