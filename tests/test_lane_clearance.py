"""skills.lane_clearance: the lane moves towards the centerline where a wall is too near, never onto it."""

from __future__ import annotations

import numpy as np
import pytest

from skills.lane_clearance import clearance_lookup, give_way_to_walls
from skills.maps import OccupancyMap
from skills.trajectory import nearest_point, offset_polyline

RES = 0.05
LANE = 0.3175
WANT = 0.32
MIN_OFFSET = 0.2


def _corridor(pillar_gap: float | None) -> OccupancyMap:
    """A 10 m corridor along y = 0 (walls at y = +-1.5), with a pillar from x = 4 to 5 on the lane's
    (right, y < 0) side whose face is ``pillar_gap`` m from the centerline."""
    ys = (np.arange(int(4 / RES)) + 0.5) * RES - 2.0
    xs = (np.arange(int(12 / RES)) + 0.5) * RES - 1.0
    X, Y = np.meshgrid(xs, ys)
    occupied = np.abs(Y) > 1.5
    if pillar_gap is not None:
        occupied |= (X > 4.0) & (X < 5.0) & (pillar_gap < -Y)
    return OccupancyMap.from_grid(occupied, RES, (-1.0, -2.0, 0.0))


CENTER = np.array([[0.0, 0.0], [10.0, 0.0]])


def test_a_lane_that_clears_the_walls_is_left_as_it_is():
    lane = offset_polyline(CENTER, LANE)
    out = give_way_to_walls(lane, CENTER, clearance_lookup(_corridor(None)), WANT, MIN_OFFSET)
    assert np.array_equal(out, lane)


def test_a_pillar_pushes_the_lane_towards_the_centerline_but_never_past_min_offset():
    occ = _corridor(0.46)  # the basement's pillar: 0.46 m from the centerline, 0.14 m from the lane
    clearance = clearance_lookup(occ)
    lane = offset_polyline(CENTER, LANE)
    assert clearance(np.array([[4.5, -LANE]]))[0] < 0.16
    out = give_way_to_walls(lane, CENTER, clearance, WANT, MIN_OFFSET)
    assert np.allclose(out[0], lane[0]) and np.allclose(out[-1], lane[-1])
    t = np.linspace(0, 1, 50)[:, None]
    dense = np.vstack([a + t * (b - a) for a, b in zip(out[:-1], out[1:], strict=True)])
    offset = -dense[:, 1]  # right of the centerline, which runs along +x
    assert offset.min() >= MIN_OFFSET - 1e-6 and offset.max() <= LANE + 1e-6
    # past the pillar the room (0.46 m less the cell) is split evenly between wall and centerline
    at = (dense[:, 0] > 4.0) & (dense[:, 0] < 5.0)
    assert np.all(np.abs(offset[at] - 0.22) < 0.03)
    assert clearance(dense[at]).min() >= 0.19
    # the shift fades in and out at most 0.15 m per metre, and is gone 1 m clear of the pillar
    slope = np.abs(np.diff(offset)) / np.maximum(np.diff(dense[:, 0]), 1e-9)
    assert slope.max() <= 0.15 + 1e-3
    far = (dense[:, 0] < 3.0) | (dense[:, 0] > 6.2)
    assert np.allclose(offset[far], LANE, atol=1e-6)


def test_where_no_offset_has_the_clearance_the_lane_stops_at_min_offset_from_the_centerline():
    occ = _corridor(0.25)  # no room for the car beside the centerline at all
    out = give_way_to_walls(offset_polyline(CENTER, LANE), CENTER, clearance_lookup(occ), WANT, MIN_OFFSET)
    offsets = [nearest_point(CENTER, p).distance for p in out]
    assert min(offsets) == pytest.approx(MIN_OFFSET, abs=1e-6)
    assert all(p[1] < 0 for p in out)  # still right of the centerline
