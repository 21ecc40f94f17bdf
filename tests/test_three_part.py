"""The three-part route: plan to the lane, follow it the right way round, plan to the goal."""

import math
from pathlib import Path

import numpy as np
import pytest

from skills.maps import OccupancyMap
from skills.planning import Planner
from skills.three_part import three_part_path
from skills.trajectory import nearest_point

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


# --- closed centerlines ------------------------------------------------------------------------------
LANE = 0.3175
LOOP = np.array([[1.0, 1.0], [9.0, 1.0], [9.0, 7.0], [1.0, 7.0], [1.0, 1.0]])  # 28 m, CCW, seam at a corner
MID_SEAM = np.array([[5.0, 1.0], [9.0, 1.0], [9.0, 7.0], [1.0, 7.0], [1.0, 1.0], [5.0, 1.0]])  # seam mid-side
ROOT = Path(__file__).resolve().parents[1]


def _right_of(line: np.ndarray, p) -> float:
    """Signed distance of p to the right of the polyline (negative when left)."""
    n = nearest_point(line, p)
    seg = line[n.segment + 1] - line[n.segment]
    cross = seg[0] * (p[1] - n.point[1]) - seg[1] * (p[0] - n.point[0])
    return -n.distance if cross > 0 else n.distance


def _loop_progress(line: np.ndarray, pts: np.ndarray, s0: float) -> np.ndarray:
    """Arc length of each point's projection, counted forwards round the loop from s0."""
    total = float(np.hypot(*np.diff(line, axis=0).T).sum())
    return np.array([(nearest_point(line, p).arc_length - s0) % total for p in pts])


def _forward_only(line, route, tol=1e-9):
    prog = _loop_progress(line, route.part_b, route.entry_arc)
    prog[-1] = prog[-1] or route.lane_length  # an exit on the entry's own point closes the loop
    return bool(np.all(np.diff(prog) >= -tol)), prog


@pytest.mark.parametrize("line", [LOOP, MID_SEAM], ids=["seam_at_corner", "seam_mid_side"])
def test_a_loop_is_driven_forwards_across_its_seam(line):
    # going down the left side (x = 1): the goal on the bottom side lies past LOOP's seam at (1, 1)
    start, goal = (1.0 - LANE, 3.0), (3.0, 1.0 - LANE)
    route = three_part_path(line, start, goal, straight, offset=LANE, start_heading=-math.pi / 2)
    assert route.closed and not route.reversed
    assert route.lane_length == pytest.approx(4.0)  # 2 m down, 2 m along; not 24 m the other way
    ok, prog = _forward_only(line, route)
    assert ok, prog
    np.testing.assert_allclose(route.part_b, [[1 - LANE, 3], [1 - LANE, 1 - LANE], [3, 1 - LANE]])
    assert all(LANE - 1e-9 <= _right_of(line, p) <= LANE * math.sqrt(2) + 1e-9 for p in route.part_b)  # mitres
    # the other way round the loop is just as forward: from the bottom to the left side is 22 m
    back = three_part_path(line, goal, start, straight, offset=LANE, start_heading=0.0)
    assert not back.reversed and back.lane_length == pytest.approx(24.0)
    assert _forward_only(line, back)[0]


def test_a_loop_goal_behind_on_the_same_segment_goes_round():
    start, goal = (5.0, 1.0 - LANE), (3.0, 1.0 - LANE)  # both on the bottom side, the goal 2 m behind
    route = three_part_path(LOOP, start, goal, straight, offset=LANE, start_heading=0.0)
    assert route.closed and not route.reversed
    assert route.lane_length == pytest.approx(26.0)
    assert route.entry_arc == pytest.approx(4.0) and route.exit_arc == pytest.approx(2.0)
    ok, prog = _forward_only(LOOP, route)
    assert ok and prog[-1] == pytest.approx(26.0)
    # the lane is the outside of the CCW loop all the way round, through the seam corner
    np.testing.assert_allclose(route.part_b, [[5, 1 - LANE], [9 + LANE, 1 - LANE], [9 + LANE, 7 + LANE],
                                              [1 - LANE, 7 + LANE], [1 - LANE, 1 - LANE], [3, 1 - LANE]])
    # an open polyline with the same points is not driven round: there the goal is behind, so reversed
    open_line = three_part_path(LOOP, start, goal, straight, offset=LANE, closed=False)
    assert open_line.reversed and open_line.lane_length == pytest.approx(2.0)


def test_the_entry_slides_across_the_seam_when_the_foot_is_behind_the_car():
    # MID_SEAM starts at (5, 1); the car is 2 cm before it, turned 0.2 rad away from the lane
    car, heading = (4.98, 1.0 - LANE), -0.2
    route = three_part_path(MID_SEAM, car, (8.0, 1.0 - LANE), straight, offset=LANE, start_heading=heading)
    x_entry = 4.98 + LANE * math.tan(0.2)  # where the centerline crosses the line across the heading
    assert route.entry_arc == pytest.approx(x_entry - 5.0)
    assert route.part_b[0] == pytest.approx([x_entry, 1.0 - LANE])
    assert route.lane_length == pytest.approx(8.0 - x_entry)


def test_a_nearly_closed_centerline_counts_as_a_loop_and_closed_can_be_forced():
    nearly = LOOP.copy()
    nearly[-1] = (1.0, 1.02)  # 2 cm short of the first point
    route = three_part_path(nearly, (1.0 - LANE, 3.0), (3.0, 1.0 - LANE), straight, offset=LANE)
    assert route.closed and route.lane_length == pytest.approx(4.0)
    np.testing.assert_allclose(route.part_b[1], [1 - LANE, 1 - LANE])  # the seam is a clean corner
    # a U whose ends are far apart is open unless told otherwise; forced closed, it gets the gap
    assert not three_part_path(CENTER, (2.0, -1.0), (4.0, 11.0), straight).closed
    forced = three_part_path(CENTER, (1.0, 10.5), (1.0, -0.5), straight, closed=True)
    assert forced.closed and not forced.reversed and forced.lane_length == pytest.approx(12.0)
    np.testing.assert_allclose(forced.part_b, [[1, 10], [0, 10], [0, 0], [1, 0]])
    with pytest.raises(ValueError, match="closed centerline needs at least 3 distinct points, got 2"):
        three_part_path([[0.0, 0.0], [1.0, 0.0]], (0, 0), (1, 0), straight, closed=True)


def test_the_city_loop_last_leg_back_to_the_start_is_short():
    from skills.maps import load_centerline

    lane = load_centerline(ROOT / "maps" / "city" / "lane.json")
    # from the third goal, going down the left side of the city loop, back to the start pose
    route = three_part_path(lane, (-LANE, 6.0), (4.0, -LANE), straight, offset=LANE, start_heading=-math.pi / 2)
    assert route.closed and not route.reversed
    assert route.lane_length == pytest.approx(10.0)  # 6 m down, 4 m along: not round the 126 m loop
    assert _forward_only(lane, route)[0]
    assert all(LANE - 1e-9 <= _right_of(lane, p) <= LANE * math.sqrt(2) + 1e-9 for p in route.part_b)


# --- no lane to follow --------------------------------------------------------------------------------
def test_a_zero_length_lane_part_keeps_the_offset():
    # the same projection: the joint is the lane point beside it, right of the travel direction
    same = three_part_path(CENTER, (3.0, 0.5), (3.0, -0.5), straight, offset=LANE)
    np.testing.assert_allclose(same.part_b, [[3, -LANE], [3, -LANE]])
    assert same.lane_length == 0.0
    np.testing.assert_allclose(same.part_a, [[3, 0.5], [3, -LANE]])
    np.testing.assert_allclose(same.part_c, [[3, -LANE], [3, -0.5]])
    # too short to follow (min_lane_length): the route still joins the lane beside the start
    short = three_part_path(LOOP, (2.0, 1.0 - LANE), (4.0, 1.0 - LANE), straight, offset=LANE, min_lane_length=5.0)
    np.testing.assert_allclose(short.part_b, [[2, 1 - LANE], [2, 1 - LANE]])
    assert all(_right_of(LOOP, p) == pytest.approx(LANE) for p in short.combined())
    # reversed travel: right of -x is +y
    back = three_part_path(CENTER, (7.0, 0.1), (6.0, 0.1), straight, offset=LANE, min_lane_length=5.0)
    assert back.reversed
    np.testing.assert_allclose(back.part_b[0], [7, LANE])
    # at the far end of an open line the segment arriving there decides the side
    end = three_part_path(CENTER, (-0.5, 10.5), (-0.2, 10.2), straight, offset=LANE)
    np.testing.assert_allclose(end.part_b[0], [0, 10 + LANE])  # the top leg is driven -x
    start_end = three_part_path(CENTER, (-0.5, 0.5), (-0.2, -0.2), straight, offset=LANE)
    np.testing.assert_allclose(start_end.part_b[0], [0, -LANE])  # the first leg is driven +x
    # on a loop, a goal beside the car is not a lap
    beside = three_part_path(LOOP, (5.0, 0.9), (5.0, 0.6), straight, offset=LANE, start_heading=0.0)
    assert beside.closed and beside.lane_length == 0.0
    np.testing.assert_allclose(beside.part_b[0], [5, 1 - LANE])
    # a loop's seam: the segment leaving it
    seam = three_part_path(LOOP, (0.5, 0.5), (0.6, 0.6), straight, offset=LANE)
    np.testing.assert_allclose(seam.part_b[0], [1, 1 - LANE])
