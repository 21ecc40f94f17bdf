import json
import math
from pathlib import Path

import numpy as np
import pytest

from skills.homography import (
    COURSE_GROUND_IN,
    COURSE_IMAGE_PX,
    INCH,
    Homography,
    fit_pinhole,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_course_pairs_map_exactly():
    h = Homography.course()
    np.testing.assert_allclose(h.to_ground(COURSE_IMAGE_PX), COURSE_GROUND_IN * INCH, atol=1e-5)
    np.testing.assert_allclose(h.to_image(COURSE_GROUND_IN * INCH), COURSE_IMAGE_PX, atol=1e-3)


def test_round_trip_over_the_ground_part_of_the_image():
    h = Homography.course()
    uu, vv = np.meshgrid(np.arange(0, 672, 37), np.arange(190, 376, 11))
    uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
    ground = h.to_ground(uv)
    assert np.all(np.isfinite(ground))
    assert np.all(ground[:, 0] > 0), "everything below the horizon is in front of the car"
    np.testing.assert_allclose(h.to_image(ground), uv, atol=1e-6)


def test_geometry_is_sane_for_a_forward_camera():
    h = Homography.course()
    # Lower rows are nearer; the image centre column is roughly straight ahead.
    near, far = h.to_ground([[336, 370], [336, 200]])
    assert 0.05 < near[0] < far[0] < 3.0
    assert abs(near[1]) < 0.2
    # Left columns are to the left (positive y).
    left, right = h.to_ground([[0, 300], [671, 300]])
    assert left[1] > 0 > right[1]
    # Above the horizon there is no ground point.
    hv = h.horizon_v(336)
    assert 140 < hv < 175
    assert np.all(np.isnan(h.to_ground([[336, hv - 5]])) | (h.to_ground([[336, hv - 5]])[:, 0] < 0))


def test_matches_shared_camera_file():
    path = DATA / "track_frames" / "camera.json"
    if not path.exists():
        pytest.skip(f"{path} absent")
    cam = json.loads(path.read_text())["homography_pairs"]
    np.testing.assert_array_equal(np.array(cam["image_px"]), COURSE_IMAGE_PX)
    np.testing.assert_array_equal(np.array(cam["ground_inches_x_forward_y_left"]), COURSE_GROUND_IN)


def test_more_than_four_pairs_least_squares():
    h = Homography.course()
    uv = np.array([[100, 300], [500, 300], [300, 200], [600, 360], [50, 250], [336, 250]], float)
    g = h.to_ground(uv)
    h2 = Homography.from_pairs(uv, g)
    np.testing.assert_allclose(h2.to_ground(COURSE_IMAGE_PX), COURSE_GROUND_IN * INCH, atol=1e-4)


@pytest.mark.parametrize(
    "img,gnd,msg",
    [
        ([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]], "at least 4"),
        ([[0, 0], [1, 0], [0, 1], [1, 1]], [[0, 0], [1, 0], [0, 1]], "has 4 points"),
        ([0, 1, 2], [0, 1, 2], "(N, 2)"),
        ([[0, 0], [1, 1], [2, 2], [3, 3]], [[0, 0], [1, 1], [2, 2], [3, 3]], "degenerate|singular"),
    ],
)
def test_bad_pairs_raise_clear_errors(img, gnd, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        Homography.from_pairs(img, gnd)


def test_fitted_pinhole_is_plausible_and_close():
    cam = fit_pinhole()
    assert 240 < cam.f < 300
    assert 0.15 < cam.height < 0.25
    assert 3 < math.degrees(cam.pitch) < 9
    assert cam.rms_px < 10
    ground = np.column_stack([COURSE_GROUND_IN * INCH, np.zeros(4)])
    err = np.linalg.norm(cam.project(ground) - COURSE_IMAGE_PX, axis=1)
    assert err.max() < 15


def test_pinhole_with_free_camera_position_fits_within_a_pixel():
    cam = fit_pinhole(free_position=True)
    ground = np.column_stack([COURSE_GROUND_IN * INCH, np.zeros(4)])
    err = np.linalg.norm(cam.project(ground) - COURSE_IMAGE_PX, axis=1)
    assert err.max() < 1.5
    assert 270 < cam.f < 320 and 0.15 < cam.height < 0.25 and -0.3 < cam.x < 0.1
    # Inside the pairs' quadrilateral it roughly agrees with the homography (< 8 px); outside (rows
    # 170-222 only) the two part ways: neither model is trustworthy at the image bottom.
    h = Homography.course()
    inside = np.array([[364.0, 190.0], [450.0, 200.0], [300.0, 210.0]])
    below = np.array([[336.0, 360.0]])
    for uv, lo, hi in ((inside, 0.0, 8.0), (below, 20.0, np.inf)):
        g = h.to_ground(uv)
        gap = np.abs(cam.project(np.column_stack([g, np.zeros(len(g))])) - uv).max()
        assert lo <= gap < hi
