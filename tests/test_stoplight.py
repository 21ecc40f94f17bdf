"""The traffic light detector on the course photos and the simulator's camera, the hysteresis,
the map gate and the traffic map file."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from sim.scenes import TRACK_FLOOR_BGR, SceneMaker
from skills.colour import Box
from skills.maps import MapError
from skills.stoplight import (
    GREEN,
    NONE,
    RED,
    LightState,
    MappedLight,
    braking_distance,
    find_red_light,
    horizontal_fov,
    light_ahead,
    load_traffic_map,
    parse_traffic_map,
    read_light,
)
from tests.conftest import SHARED_DATA

DATA = SHARED_DATA
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is not here")

#: The lit lamp in lights/light_on_car_frame.png, read off the image by eye (x0, y0, x1, y1).
LAMP = Box(306, 126, 330, 148)


@needs_data
def test_the_lit_lamp_is_found_on_the_course_photo():
    img = cv2.imread(str(DATA / "lights" / "light_on_car_frame.png"))
    box = find_red_light(img)
    assert box is not None
    assert box.iou(LAMP) >= 0.6, box
    cx, cy = box.centre
    assert LAMP.x0 <= cx <= LAMP.x1 and LAMP.y0 <= cy <= LAMP.y1
    assert read_light(img).state == RED


@needs_data
def test_no_light_on_any_track_frame_nor_on_the_stop_sign():
    frames = sorted((DATA / "track_frames" / "lane_3").glob("*.png"))
    assert len(frames) == 68
    seen = {f.name: read_light(cv2.imread(str(f))) for f in frames}
    assert {k: v for k, v in seen.items() if v.state != NONE} == {}
    assert read_light(cv2.imread(str(DATA / "signs" / "stop_sign_course.jpg"))).state == NONE


@pytest.mark.parametrize("floor", [None, TRACK_FLOOR_BGR], ids=["grey", "red"])
def test_simulated_lights_1_to_8_m_in_the_right_state_amber_too_and_none_without(tmp_path, floor):
    maker = SceneMaker(tmp_path, floor_bgr=floor, seed=2)
    rng = np.random.default_rng(7)
    n = 30
    right = 0
    for i in range(n):
        kind = ("light_red", "light_amber", "light_green")[i % 3]
        right += read_light(maker.scene(rng, kind, rng.uniform(1.0, 8.0)).image).state == kind[6:]
    assert right >= 0.9 * n
    distractors = [(), ("stop_sign",), ("pedestrian",), ("light_red_back",)]
    false = [read_light(maker.scene(rng, None, 3.0, distractors[i % 4]).image) for i in range(n)]
    assert [r for r in false if r.state != NONE] == []


@pytest.mark.parametrize("image", [
    np.zeros((0, 0, 3), np.uint8), np.zeros((376, 672), np.uint8), np.zeros((376, 672, 4), np.uint8),
    np.zeros((10, 10, 3), np.uint8), np.zeros((376, 672, 3), np.float32), [[1, 2, 3]],
], ids=["empty", "mono", "bgra", "tiny", "float", "list"])
def test_a_frame_that_is_not_a_bgr_image_is_a_clear_value_error(image):
    with pytest.raises(ValueError, match="read_light"):
        read_light(image)


def test_grey_and_black_frames_show_no_light():
    for value in (0, 128, 255):
        assert read_light(np.full((376, 672, 3), value, np.uint8)).state == NONE
    assert find_red_light(np.full((20, 30, 3), 200, np.uint8)) is None


def test_light_state_needs_n_consistent_frames():
    s = LightState(frames=3)
    assert [s.update(x) for x in [RED, RED, NONE, RED, RED, RED, NONE, RED, NONE, NONE, NONE]] == \
        [NONE, NONE, NONE, NONE, NONE, RED, RED, RED, RED, RED, NONE]
    s.reset(GREEN)
    assert s.state == GREEN and s.update(RED) == GREEN
    assert LightState(frames=1).update(RED) == RED
    with pytest.raises(ValueError, match="unknown state"):
        s.update("blue")
    with pytest.raises(ValueError, match="frames"):
        LightState(frames=0)


def test_braking_distance_is_the_original_teams():
    assert braking_distance(0.0) == 1.0
    assert braking_distance(2.0) == pytest.approx(2 * 0.05 + 4 / (2 * 1.4 * 9.8) + 1)
    assert braking_distance(-2.0) == braking_distance(2.0)


def test_the_map_gate_takes_the_nearest_light_ahead_in_range_and_view():
    fov = horizontal_fov(269.0, 672)
    assert math.degrees(fov) == pytest.approx(102.6, abs=0.5)
    pose = (0.0, 0.0, math.pi / 2)  # facing +y
    near, far = MappedLight(0.3, 1.0), MappedLight(0.0, 2.5)
    got = light_ahead(pose, 2.0, [far, near], fov)  # reach 1.25 m at 2 m/s
    assert got is not None and got[0] == near and got[1] == pytest.approx(math.hypot(0.3, 1.0))
    assert light_ahead(pose, 0.0, [near], fov) is None  # 1 m reach when stopped
    assert light_ahead(pose, 4.0, [far], fov) is None  # 1.78 m at 4 m/s
    assert light_ahead(pose, 8.0, [far, near], fov)[0] == near
    assert light_ahead(pose, 8.0, [far], fov)[0] == far
    assert light_ahead(pose, 4.0, [MappedLight(0.0, -1.0)], fov) is None  # behind
    assert light_ahead(pose, 4.0, [MappedLight(1.5, 0.5)], fov) is None  # 72 deg off the axis
    assert light_ahead(pose, 4.0, [MappedLight(1.5, 0.5)], fov, reach=3.0) is None
    facing_us, facing_away = MappedLight(0.0, 1.5, -math.pi / 2), MappedLight(0.0, 1.5, math.pi / 2)
    assert light_ahead(pose, 4.0, [facing_us], fov)[0] == facing_us
    assert light_ahead(pose, 4.0, [facing_away], fov) is None


@needs_data
def test_the_original_teams_traffic_map_loads():
    lights = load_traffic_map(DATA / "stata_basement" / "stop_lights.json")
    assert lights == [MappedLight(-10.8, 16.7), MappedLight(-31.2, 33.8), MappedLight(-55.1, 24.1)]


@pytest.mark.parametrize("doc, message", [
    ([], "traffic_lights"),
    ({"lights": []}, "traffic_lights"),
    ({"traffic_lights": {}}, "must be a list"),
    ({"traffic_lights": [{"x": 1}]}, r"traffic_lights\[0\] needs"),
    ({"traffic_lights": [{"x": 1, "y": "2"}]}, r"traffic_lights\[0\]\.y must be a finite number"),
    ({"traffic_lights": [{"x": 1, "y": 2}, {"x": float("nan"), "y": 2}]}, r"\[1\]\.x"),
    ({"traffic_lights": [{"x": 1, "y": 2, "yaw": True}]}, r"\[0\]\.yaw"),
], ids=["list", "no-key", "not-list", "no-y", "string", "nan", "bool"])
def test_a_bad_traffic_map_names_the_source_and_entry(doc, message):
    with pytest.raises(MapError, match=message) as e:
        parse_traffic_map(doc, "lights.json")
    assert str(e.value).startswith("lights.json")


def test_traffic_map_file_errors_name_the_file(tmp_path):
    with pytest.raises(MapError, match="cannot read"):
        load_traffic_map(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"traffic_lights": [')
    with pytest.raises(MapError, match=r"bad.json:1:\d+: not JSON"):
        load_traffic_map(bad)
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"traffic_lights": [{"x": 1, "y": 2, "yaw": 0.5}]}))
    assert load_traffic_map(good) == [MappedLight(1.0, 2.0, 0.5)]


def test_the_blob_kernels_are_opencvs_erode_dilate_and_numpys_indexing():
    from skills.stoplight import _blob_pixels, _hot_sums, _lamp_pixels, _pale_edge

    rng = np.random.default_rng(7)
    cross = np.ones((3, 3), np.uint8)
    for _ in range(60):
        h, w = int(rng.integers(1, 14)), int(rng.integers(1, 14))
        blob = (rng.random((h, w)) < rng.uniform(0.2, 0.95)).astype(np.uint8)  # ragged, touching the border
        win = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        inner = cv2.erode(blob, cross)
        edge = cv2.dilate(blob, cross) > inner
        inside = blob > 0
        got_edge, v_in, s_in, v_inner, v_rim = _blob_pixels(blob, win)
        assert np.array_equal(got_edge > 0, edge)
        assert np.array_equal(v_in, win[..., 2][inside]) and np.array_equal(s_in, win[..., 1][inside])
        assert np.array_equal(v_inner, win[..., 2][inner > 0])
        assert np.array_equal(v_rim, win[..., 2][inside & (inner == 0)])
        v_at, s_at = rng.uniform(0, 255), rng.uniform(0, 255)
        pale = (win[..., 2] >= v_at) & (win[..., 1] <= s_at)
        assert _pale_edge(got_edge, win, v_at, s_at) == (np.count_nonzero(pale & edge), np.count_nonzero(edge))
        value, mask = win[..., 2], (rng.random((h + 4, w + 4)) < 0.5).astype(np.uint8) * 3
        y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
        y1, x1 = int(rng.integers(y0 + 1, h + 1)), int(rng.integers(x0 + 1, w + 1))
        Y0, X0, Y1, X1 = max(y0 - 2, 0), max(x0 - 1, 0), min(y1 + 1, h), min(x1 + 2, w)
        n_lamp, coloured, around_max, n_dark = _lamp_pixels(mask, -2, -1, value, x0, y0, x1, y1, X0, Y0, X1, Y1, 200, 120)
        m_box, v_box = mask[y0 + 2:y1 + 2, x0 + 1:x1 + 1] > 0, value[y0:y1, x0:x1]
        around = value[Y0:Y1, X0:X1].copy()
        around[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = 0
        assert n_lamp == np.count_nonzero(m_box | (v_box >= 200))
        assert np.array_equal(coloured, v_box[m_box])
        assert around_max == around.max()
        assert n_dark == np.count_nonzero(value[Y0:Y1, X0:X1] < 120) - np.count_nonzero(v_box < 120)
        v = value[y0:y1, x0:x1]
        ys, xs = np.nonzero(v >= max(int(v.max()) - 10, 1))
        if xs.size:
            n, sx, sy = _hot_sums(v)
            assert (n, sx / n, sy / n) == (xs.size, float(xs.mean()), float(ys.mean()))
