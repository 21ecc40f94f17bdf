"""Ray casting against analytic distances in a box world."""

import math

import numpy as np
import pytest

from skills.maps import OccupancyMap
from skills.raycast import RayCaster

RES = 0.1


def box_map(origin=(0.0, 0.0, 0.0)):
    """A 10 m x 8 m room: walls one cell thick, interior free from 0.1 m to 9.9 m / 7.9 m local."""
    occ = np.zeros((80, 100), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return OccupancyMap.from_grid(occ, RES, origin)


def analytic_box(x, y, theta, lo=(0.1, 0.1), hi=(9.9, 7.9)):
    """Distance from (x, y) inside the box [lo, hi] to its boundary along theta."""
    c, s = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 1e-12, (hi[0] - x) / c, np.where(c < -1e-12, (lo[0] - x) / c, np.inf))
        ty = np.where(s > 1e-12, (hi[1] - y) / s, np.where(s < -1e-12, (lo[1] - y) / s, np.inf))
    return np.minimum(tx, ty)


def test_box_world_matches_analytic_distance_within_a_cell():
    rc = RayCaster(box_map(), max_range=30.0)
    rng = np.random.default_rng(1)
    x = rng.uniform(0.2, 9.8, 500)
    y = rng.uniform(0.2, 7.8, 500)
    th = rng.uniform(-math.pi, math.pi, 500)
    got = rc.cast(x, y, th)
    want = analytic_box(x, y, th)
    assert got.dtype == np.float32 and got.shape == (500,)
    # Walls are exactly on cell boundaries, so the DDA walk is exact up to float rounding.
    assert np.max(np.abs(got - want)) < 1e-3
    # axis-aligned and diagonal rays
    got = rc.cast(5.0, 4.0, np.array([0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4]))
    np.testing.assert_allclose(got, [4.9, 3.9, 4.9, 3.9, 3.9 * math.sqrt(2)], atol=1e-4)


def test_rotated_and_shifted_origin():
    origin = (25.9, 48.5, 3.14)
    occ_map = box_map(origin)
    rc = RayCaster(occ_map, max_range=30.0)
    rng = np.random.default_rng(2)
    lx, ly = rng.uniform(0.5, 9.5, 200), rng.uniform(0.5, 7.5, 200)
    lth = rng.uniform(-math.pi, math.pi, 200)
    c, s = math.cos(origin[2]), math.sin(origin[2])
    x = origin[0] + c * lx - s * ly
    y = origin[1] + s * lx + c * ly
    got = rc.cast(x, y, lth + origin[2])
    assert np.max(np.abs(got - analytic_box(lx, ly, lth))) <= RES


@pytest.mark.parametrize("origin", [(0.0, 0.0, 0.0), (25.9, 48.5, 3.14)])
def test_rays_fixed_to_a_body_equal_cast_bit_for_bit(origin):
    """cast_rigid is cast with the body's pose applied as the simulator's array code applied it."""
    occ_map = box_map(origin)
    rc = RayCaster(occ_map, max_range=6.0)  # some rays end at max range
    rng = np.random.default_rng(3)
    offsets = rng.uniform(-0.4, 0.4, (300, 2))
    angles = rng.uniform(-math.pi, math.pi, 300)
    c0, s0 = math.cos(origin[2]), math.sin(origin[2])
    for _ in range(20):
        lx, ly, lyaw = rng.uniform(1.0, 9.0), rng.uniform(1.0, 7.0), rng.uniform(-math.pi, math.pi)
        x, y, yaw = origin[0] + c0 * lx - s0 * ly, origin[1] + s0 * lx + c0 * ly, lyaw + origin[2]
        c, s = math.cos(yaw), math.sin(yaw)
        ox = x + c * offsets[:, 0] - s * offsets[:, 1]
        oy = y + s * offsets[:, 0] + c * offsets[:, 1]
        want = rc.cast(ox, oy, yaw + angles)
        got = rc.cast_rigid(x, y, yaw, offsets, angles)
        assert got.dtype == np.float32 and got.tobytes() == want.tobytes()
    assert np.any(want == 6.0) and np.any(want < 6.0)
    with pytest.raises(ValueError, match=r"offsets must be \(N, 2\)"):
        rc.cast_rigid(x, y, yaw, offsets[:-1], angles)


def test_max_range_broadcast_and_edge_cases():
    rc = RayCaster(box_map(), max_range=2.0)
    beams = np.linspace(-math.pi, math.pi, 7)
    xs = np.array([[5.0], [1.0]])
    got = rc.cast(xs, 4.0, beams)  # (2, 1) x () x (7,) -> (2, 7)
    assert got.shape == (2, 7)
    assert got[0].max() == pytest.approx(2.0)  # the room centre is > 2 m from every wall
    assert got[1, 0] == pytest.approx(0.9, abs=1e-4)  # facing the west wall (theta = -pi)
    # a ray starting inside a wall has range 0; a ray leaving the grid sees nothing
    assert rc.cast(0.05, 4.0, 0.0) == 0.0
    open_map = OccupancyMap.from_grid(np.zeros((10, 10), dtype=bool), RES)
    assert RayCaster(open_map, 5.0).cast(0.5, 0.5, 0.3) == pytest.approx(5.0)


def test_unknown_cells_block_and_custom_blocked():
    occ_map = box_map()
    grid = occ_map.grid.copy()
    grid[:, 60] = -1  # an unknown column at x = 6.0..6.1
    unknown_map = OccupancyMap(grid, RES)
    assert RayCaster(unknown_map, 30.0).cast(5.0, 4.0, 0.0) == pytest.approx(1.0, abs=1e-4)
    # a custom blocked mask (e.g. an inflated grid) replaces the map's
    blocked = np.zeros(occ_map.shape, dtype=bool)
    blocked[:, 70] = True
    assert RayCaster(occ_map, 30.0, blocked=blocked).cast(5.0, 4.0, 0.0) == pytest.approx(2.0, abs=1e-4)
    with pytest.raises(ValueError, match="shape"):
        RayCaster(occ_map, 30.0, blocked=np.zeros((3, 3), dtype=bool))
    with pytest.raises(ValueError, match="max_range"):
        RayCaster(occ_map, -1.0)


def test_thin_diagonal_wall_is_not_skipped():
    """A one-cell staircase wall: sphere-tracing jumps must never step over it."""
    occ = np.zeros((200, 200), dtype=bool)
    for i in range(200):
        occ[i, 199 - i] = True
    occ_map = OccupancyMap.from_grid(occ, RES)
    rc = RayCaster(occ_map, 50.0)
    rng = np.random.default_rng(3)
    th = rng.uniform(0.05, math.pi / 2 - 0.05, 300)
    got = rc.cast(1.0, 1.0, th)
    # the anti-diagonal x + y = 20 m bounds the staircase within one cell
    want = (20.0 - 2.0) / (np.cos(th) + np.sin(th))
    assert np.all(np.abs(got - want) <= 2 * RES)
