import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from skills.homography import Homography
from skills.lane import DEFAULT_PARAMS, LaneEstimate, detect_lane

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "track_frames"
RED = (60, 55, 140)  # BGR of the track surface
H = Homography.course()


def _frames():
    labels = DATA / "labels.json"
    if not labels.exists():
        pytest.skip(f"{labels} absent")
    out = []
    for entry in json.loads(labels.read_text())["frames"]:
        img = cv2.imread(str(DATA / entry["file"]))
        assert img is not None, entry["file"]
        out.append((entry, img))
    return out


def _error(line, label) -> float:
    """Largest horizontal distance between the extended line and the label at its two rows."""
    if line is None:
        return float("inf")
    (u1, v1), (u2, v2) = line
    return max(abs(u1 + (u2 - u1) * (lv - v1) / (v2 - v1) - lu) for lu, lv in label)


def _ground_line(img, y, x0=0.1, x1=6.0, width=0.05, colour=(235, 235, 235), heading=0.0):
    """Paint a stripe lying on the ground (car frame) into the image through the homography."""
    xs = np.linspace(x0, x1, 60)
    ys = y + np.tan(heading) * xs
    n = np.array([-np.sin(heading), np.cos(heading)]) * width / 2
    a = np.column_stack([xs, ys]) + n
    b = np.column_stack([xs, ys]) - n
    poly = np.concatenate([H.to_image(a), H.to_image(b)[::-1]])
    cv2.fillPoly(img, [np.round(poly).astype(np.int32)], colour, lineType=cv2.LINE_AA)


def _synthetic_track(lines_y=(1.55, 0.5, -0.55, -1.6)):
    img = np.zeros((376, 672, 3), np.uint8)
    img[:] = RED
    img[:140] = (200, 200, 200)  # bright wall: must be ignored
    for y in lines_y:
        _ground_line(img, y)
    return img


def test_real_frames_left_boundary_accuracy_and_no_false_lines():
    frames = _frames()
    hits = labelled = false = null = 0
    right_hits = right_labelled = 0
    for entry, img in frames:
        est = detect_lane(img)
        if entry["left"] is None:
            null += 1
            false += est.left is not None
        else:
            labelled += 1
            hits += _error(est.left, entry["left"]) <= 15
        if entry["right"] is not None:
            right_labelled += 1
            right_hits += _error(est.right, entry["right"]) <= 15
    assert hits / labelled >= 0.90, f"left within 15 px on {hits}/{labelled}"
    assert false <= 0.10 * null, f"false left line on {false}/{null} null-labelled frames"
    assert right_hits / right_labelled >= 0.85, f"right within 15 px on {right_hits}/{right_labelled}"


def test_real_frames_survive_exposure_and_noise():
    frames = _frames()
    rng = np.random.default_rng(3)
    hits = labelled = 0
    for k, (entry, img) in enumerate(frames):
        if entry["left"] is None:
            continue
        gain = 0.8 if k % 2 else 1.15
        noisy = np.clip(img * gain + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
        labelled += 1
        hits += _error(detect_lane(noisy).left, entry["left"]) <= 15
    assert hits / labelled >= 0.85, f"{hits}/{labelled}"


def test_numbers_are_not_boundaries_on_real_frames():
    # Frames 26-39 have a painted "4" in the car's lane; its strokes point at the VP.
    frames = {Path(e["file"]).stem: (e, img) for e, img in _frames()}
    for name in ("image29", "image31", "image36", "image39"):
        entry, img = frames[name]
        est = detect_lane(img)
        assert _error(est.left, entry["left"]) <= 15, name
        assert _error(est.right, entry["right"]) <= 15, name


def test_synthetic_lane_found_with_ground_offsets():
    est = detect_lane(_synthetic_track())
    assert est.left is not None and est.right is not None
    assert est.left_ground is not None and est.right_ground is not None
    assert est.left_ground[0] == pytest.approx(0.5, abs=0.06)
    assert est.right_ground[0] == pytest.approx(-0.55, abs=0.06)
    assert abs(est.left_ground[1]) < 0.1 and abs(est.right_ground[1]) < 0.1
    assert est.confidence > 0.5
    # Near end first.
    assert est.left[0][1] > est.left[1][1]


def test_synthetic_crossing_line_and_number_are_ignored():
    img = _synthetic_track()
    # A straight line crossing the lanes at 40 deg, as in the curves.
    _ground_line(img, -1.2, x0=0.1, x1=4.0, heading=np.radians(40))
    # A painted block (number stroke) 25 cm wide inside the lane, along the lane.
    _ground_line(img, 0.0, x0=0.5, x1=1.1, width=0.25)
    # A blue line inside the lane.
    _ground_line(img, 0.2, colour=(170, 110, 70))
    est = detect_lane(img)
    assert est.left_ground is not None and est.right_ground is not None
    assert est.left_ground[0] == pytest.approx(0.5, abs=0.08)
    assert est.right_ground[0] == pytest.approx(-0.55, abs=0.08)


def test_car_next_to_its_right_line_keeps_the_lane():
    # Car 0.45 m right of the lane centre: the right line is close, the left 0.97 m away.
    est = detect_lane(_synthetic_track(lines_y=(2.02, 0.97, -0.08, -1.13)))
    assert est.left_ground[0] == pytest.approx(0.97, abs=0.1)
    assert est.right_ground[0] == pytest.approx(-0.08, abs=0.06)


def test_empty_track_reports_nothing():
    img = np.zeros((376, 672, 3), np.uint8)
    img[:] = RED
    est = detect_lane(img)
    assert est == LaneEstimate(None, None, 0.0, None)


@pytest.mark.parametrize(
    "img,msg",
    [
        (np.zeros((376, 672), np.uint8), "HxWx3"),
        (np.zeros((376, 672, 3), np.float32), "uint8"),
        (np.zeros((100, 672, 3), np.uint8), "roi_top"),
        ("not an image", "HxWx3"),
    ],
)
def test_bad_images_raise_clear_errors(img, msg):
    with pytest.raises(ValueError, match=msg):
        detect_lane(img)


def test_debug_stages():
    est = detect_lane(_synthetic_track(), debug=True)
    assert set(est.debug) >= {"mask", "centres", "segments", "lines", "result", "stages"}
    for key in ("mask", "centres", "segments", "lines", "result"):
        assert est.debug[key].shape == (376, 672, 3)
    assert est.debug["stages"].shape == (376 * 3, 672 * 2, 3)
    assert est.debug["mask"].any() and est.debug["centres"].any()
    assert detect_lane(_synthetic_track()).debug is None


def test_params_are_shared_not_rebuilt():
    assert detect_lane(_synthetic_track(), DEFAULT_PARAMS).left is not None


def _truth_at(world, x, y, yaw, ahead=0.6):
    """Nearest painted line left and right of the car, as ground y at ``ahead`` m (car frame)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ys = []
    for line in world.lane_lines:
        d = line - [x, y]
        cx, cy = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        for i in range(len(line) - 1):
            if (cx[i] - ahead) * (cx[i + 1] - ahead) <= 0 and cx[i] != cx[i + 1]:
                t = (ahead - cx[i]) / (cx[i + 1] - cx[i])
                yy = cy[i] + t * (cy[i + 1] - cy[i])
                if abs(yy) < 4:
                    ys.append(yy)
    ys = np.array(ys)
    return ys[ys > 0].min(), ys[ys < 0].max()


def test_simulated_track_camera():
    """The simulator renders the floor through the same homography: the lane must be found there
    too, with ground offsets matching the world's painted lines (straights and curves)."""
    sim_world = pytest.importorskip("sim.world")
    sim_camera = pytest.importorskip("sim.camera")
    world = sim_world.load_world(sim_world.resolve_world("track"))
    cam = sim_camera.Camera(world, seed=1)
    rng = np.random.default_rng(2)
    lane = world.lane
    checked = 0
    for k in range(0, len(lane) - 1, max(1, len(lane) // 12)):
        (ax, ay), (bx, by) = lane[k], lane[k + 1]
        yaw = np.arctan2(by - ay, bx - ax) + rng.normal(0, 0.08)
        off = rng.normal(0, 0.12)
        x, y = ax - np.sin(yaw) * off, ay + np.cos(yaw) * off
        true_left, true_right = _truth_at(world, x, y, yaw)
        est = detect_lane(cam.render(x, y, yaw, rng=rng))  # with camera noise
        assert est.left_ground is not None and abs(est.left_ground[0] - true_left) < 0.08, (k, est, true_left)
        assert est.right_ground is not None and abs(est.right_ground[0] - true_right) < 0.08, (k, est, true_right)
        checked += 1
    assert checked >= 10
