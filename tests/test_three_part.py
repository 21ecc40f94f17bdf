"""The three-part route: plan to the lane, follow it the right way round, plan to the goal."""

import math

import numpy as np
import pytest

from skills.maps import OccupancyMap
from skills.planning import Planner
from skills.three_part import three_part_path

CENTER = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])  # a U, driven x+ then y+


def straight(a, b):
    return np.array([a, b], dtype=float)


def test_forward_route_uses_the_lane_between_projections():
    route = three_part_path(CENTER, (2.0, -1.0), (4.0, 11.0), straight)
    assert not route.reversed
    np.testing.assert_allclose(route.part_b, [[2, 0], [10, 0], [10, 10], [4, 10]])
    np.testing.assert_allclose(route.part_a, [[2, -1], [2, 0]])
    np.testing.assert_allclose(route.part_c, [[4, 10], [4, 11]])
    combined = route.combined()
    assert len(combined) == 6 and np.allclose(combined[0], (2, -1)) and np.allclose(combined[-1], (4, 11))


def test_reverse_direction_flips_the_lane_side():
    route = three_part_path(CENTER, (4.0, 11.0), (2.0, -1.0), straight, offset=0.5)
    assert route.reversed
    # driving the U backwards, the lane is right of *that* direction: the inside of the U
    lane = route.part_b
    np.testing.assert_allclose(lane[0], [4, 9.5])  # top leg driven +x: right is -y
    np.testing.assert_allclose(lane[1], [9.5, 9.5])  # a right turn: trimmed
    np.testing.assert_allclose(lane[-1], [2, 0.5])  # bottom leg driven -x: right is +y
    fwd = three_part_path(CENTER, (2.0, -1.0), (4.0, 11.0), straight, offset=0.5)
    np.testing.assert_allclose(fwd.part_b[0], [2, -0.5])
    np.testing.assert_allclose(fwd.part_b[1], [10.5, -0.5])  # a left turn: extended, outside


def test_start_behind_the_centerline_start():
    route = three_part_path(CENTER, (-3.0, 0.5), (5.0, 0.2), straight)
    assert not route.reversed
    np.testing.assert_allclose(route.part_b, [[0, 0], [5, 0]])
    np.testing.assert_allclose(route.part_a, [[-3, 0.5], [0, 0]])


def test_goal_on_the_same_segment_both_ways():
    route = three_part_path(CENTER, (2.0, 0.3), (7.0, -0.3), straight)
    np.testing.assert_allclose(route.part_b, [[2, 0], [7, 0]])
    back = three_part_path(CENTER, (7.0, -0.3), (2.0, 0.3), straight)
    assert back.reversed
    np.testing.assert_allclose(back.part_b, [[7, 0], [2, 0]])
    same = three_part_path(CENTER, (3.0, 0.5), (3.0, -0.5), straight)  # same projection
    np.testing.assert_allclose(same.part_b, [[3, 0], [3, 0]])


def test_entry_is_never_behind_the_car():
    # the car is at x = 4 heading +x; the projection (4, 0) is beside it, so fine
    route = three_part_path(CENTER, (4.0, -1.0), (10.5, 8.0), straight, start_heading=0.0)
    assert route.entry_arc == pytest.approx(4.0)
    # heading slightly away from the lane: its foot (5, 0) is behind the car, so the joint moves
    # forward to where the lane crosses the line through the car across its heading
    heading = -0.2
    route = three_part_path(CENTER, (5.0, -2.0), (4.0, 11.0), straight, start_heading=heading)
    entry = route.part_b[0]
    assert np.dot(entry - (5.0, -2.0), (math.cos(heading), math.sin(heading))) == pytest.approx(0, abs=1e-9)
    assert entry[1] == pytest.approx(0) and entry[0] == pytest.approx(5.0 + 2 * math.tan(0.2))
    # reversed travel: the slide goes the other way along the centerline
    back = three_part_path(CENTER, (5.0, 12.0), (1.0, -1.0), straight, start_heading=0.0)
    assert back.reversed and back.part_b[0] == pytest.approx([5.0, 10.0])
    back = three_part_path(CENTER, (5.0, 12.0), (1.0, -1.0), straight, start_heading=0.3)
    assert back.part_b[0][0] > 5.0 and back.part_b[0][1] == pytest.approx(10.0)


def test_with_the_grid_planner_on_a_map():
    occ = np.zeros((120, 120), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[20:100, 20:100] = True  # a block the U-shaped lane runs round
    occ_map = OccupancyMap.from_grid(occ, 0.1, (-1.0, -1.0, 0.0))
    planner = Planner(occ_map, 0.2)
    lane = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    route = three_part_path(lane, (1.0, -0.5), (2.0, 10.4), planner.plan, offset=0.0)
    for part in (route.part_a, route.part_c):
        assert all(occ_map.is_free_world(*p) for p in part)
    assert np.allclose(route.combined()[-1], (2.0, 10.4))
