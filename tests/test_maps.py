"""Map loading (map_server YAML + image), transforms, inflation and the centerline format."""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from skills.maps import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    MapError,
    OccupancyMap,
    load_centerline,
    load_map,
    save_centerline,
    save_map,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def write_map(tmp_path, pixels, **meta):
    cv2.imwrite(str(tmp_path / "m.png"), pixels)
    fields = {"image": "m.png", "resolution": 0.1, "origin": [1.0, 2.0, 0.0], **meta}
    text = "\n".join(f"{k}: {v}" for k, v in fields.items())
    (tmp_path / "m.yaml").write_text(text + "\n")
    return tmp_path / "m.yaml"


def test_trinary_thresholds_and_row_order(tmp_path):
    img = np.full((4, 6), 254, dtype=np.uint8)
    img[0, 0] = 0  # top-left image pixel: occupied, and it is the *last* grid row
    img[3, 5] = 205  # bottom-right: unknown, grid row 0
    m = load_map(write_map(tmp_path, img))
    assert m.shape == (4, 6)
    assert m.grid[3, 0] == OCCUPIED and m.grid[0, 5] == UNKNOWN and m.grid[1, 1] == FREE
    neg = load_map(write_map(tmp_path, 255 - img, negate=1))
    assert neg.grid[3, 0] == OCCUPIED
    assert not m.free[0, 5] and m.occupied[0, 5]  # unknown blocks


def test_world_cell_round_trip_with_yaw():
    m = OccupancyMap.from_grid(np.zeros((50, 80), dtype=bool), 0.05, (25.9, 48.5, 3.14))
    rows, cols = np.array([0, 10, 49]), np.array([0, 33, 79])
    x, y = m.cell_to_world(rows, cols)
    r2, c2 = m.world_to_cell(x, y)
    assert np.array_equal(r2, rows) and np.array_equal(c2, cols)
    # cell (0, 0)'s centre is half a cell from the origin along the rotated axes
    x0, y0 = m.cell_to_world(0, 0)
    assert math.hypot(x0 - 25.9, y0 - 48.5) == pytest.approx(0.025 * math.sqrt(2))
    assert x0 < 25.9  # yaw ~ pi: the grid's x axis points to -x
    xmin, ymin, xmax, ymax = m.bounds_world()
    assert xmax == pytest.approx(25.9, abs=1e-2) and xmin == pytest.approx(25.9 - 4.0, abs=1e-2)


def test_inflation_is_euclidean():
    occ = np.zeros((41, 41), dtype=bool)
    occ[20, 20] = True
    m = OccupancyMap.from_grid(occ, 0.1)
    free = m.inflated_free(0.5)
    blocked = ~free
    # a disc of radius 5 cells, not a square: the diagonal at distance 4*sqrt(2) = 5.66 is free
    assert blocked[20, 25] and not blocked[20, 26]
    assert not blocked[24, 24] and blocked[23, 23]
    assert np.array_equal(m.inflated_free(0.0), m.free)


def test_map_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: m.png\nresolution: 0.1\n")
    with pytest.raises(MapError, match=r"bad\.yaml: missing 'origin'"):
        load_map(bad)
    bad.write_text("image: nothere.png\nresolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(MapError, match="cannot read map image"):
        load_map(bad)
    bad.write_text("image: m.png\nresolution: 0.1\norigin: [0, 0]\n")
    with pytest.raises(MapError, match="origin must be"):
        load_map(bad)
    bad.write_text(": [\n")
    with pytest.raises(MapError, match="cannot read map YAML"):
        load_map(bad)
    with pytest.raises(MapError, match="resolution"):
        OccupancyMap(np.zeros((2, 2), np.int8), -1.0)


def test_save_and_reload(tmp_path):
    occ = np.zeros((10, 12), dtype=bool)
    occ[2:4, 5] = True
    m = OccupancyMap.from_grid(occ, 0.05, (1.0, -2.0, 0.5))
    path = save_map(m, tmp_path / "saved.yaml")
    back = load_map(path)
    assert np.array_equal(back.grid, m.grid) and back.origin == pytest.approx(m.origin)


def test_centerline_round_trip_and_errors(tmp_path):
    pts = np.array([[0.0, 0.0], [1.5, 2.0], [3.0, -1.0]])
    back = load_centerline(save_centerline(pts, tmp_path / "c.traj"))
    np.testing.assert_allclose(back, pts)
    (tmp_path / "bad.traj").write_text('{"points": [{"x": 1}]}')
    with pytest.raises(MapError, match=r"bad\.traj"):
        load_centerline(tmp_path / "bad.traj")
    (tmp_path / "one.traj").write_text('{"points": [{"x": 1, "y": 2}]}')
    with pytest.raises(MapError, match="at least 2"):
        load_centerline(tmp_path / "one.traj")


@pytest.mark.slow
def test_course_basement_map():
    yaml_path = DATA / "stata_basement" / "stata_basement.yaml"
    if not yaml_path.exists():
        pytest.skip("course data not present")
    m = load_map(yaml_path)
    assert m.shape == (1300, 1730) and m.resolution == pytest.approx(0.0504)
    lane = load_centerline(DATA / "stata_basement" / "full-lane.traj")
    assert all(m.is_free_world(x, y) for x, y in lane)
