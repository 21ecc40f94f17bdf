"""The original team's three-part route for city driving: plan to the lane, follow it, plan off it.

Part A is a grid plan from the car to where it joins the lane, part B follows the lane (the
centerline, shifted right of the travel direction) between the projections of start and goal, and
part C is a grid plan from where it leaves the lane to the goal. Following the lane for the long
middle keeps the car on its side of the road; the planner only handles the short free-form ends.

On an open centerline the travel direction is the one in which the goal's projection lies ahead of
the start's, so the car always drives the centerline the right way round for its side; driving it
backwards means reversing it first, which also puts the lane on the other side of the centerline.

A closed centerline (a loop: its last point on or next to its first) has no "ahead" by arc length,
since a goal just past the seam would look far behind. It is driven the way it is drawn, which is
the way its right-hand lane runs, and arc lengths are taken modulo the loop: the lane runs on
across the seam, and a goal behind the car on the loop is reached by going round.

The entry point is the start's projection, or further along, so it is never behind the car. When
no lane is left between entry and exit (same projection, or shorter than ``min_lane_length``), the
joint is still a lane point, offset like the rest of the lane, so the route never touches the
centerline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from skills.trajectory import (
    arc_lengths,
    clean_polyline,
    nearest_point,
    offset_polyline,
    slice_by_arc,
)

PlanFn = Callable[[tuple[float, float], tuple[float, float]], np.ndarray]

LOOP_TOLERANCE = 0.05  # m between the last and first point for a centerline to count as closed
_ZERO = 1e-6  # m of lane below which part B is a single joint (offset_polyline needs a real segment)


@dataclass(frozen=True)
class ThreePartPath:
    part_a: np.ndarray  # start -> lane entry
    part_b: np.ndarray  # along the lane (two equal points when there is no lane to follow)
    part_c: np.ndarray  # lane exit -> goal
    reversed: bool  # the centerline is driven against its point order (never on a loop)
    entry_arc: float  # arc length of the entry on the centerline (in its own order, in [0, length))
    exit_arc: float
    closed: bool = False  # the centerline was treated as a loop
    lane_length: float = 0.0  # m of centerline followed (part B before offsetting)

    def combined(self) -> np.ndarray:
        """All three parts as one polyline (shared joints not repeated)."""
        parts = [self.part_a, self.part_b[1:], self.part_c[1:]]
        return np.vstack([p for p in parts if len(p)])


def is_closed(line: np.ndarray, tolerance: float = LOOP_TOLERANCE) -> bool:
    """Whether a cleaned centerline is a loop: at least three distinct corners, last point within
    ``tolerance`` of the first."""
    return len(line) >= 4 and float(np.hypot(*(line[-1] - line[0]))) <= tolerance


def _first_not_behind(line: np.ndarray, s0: float, s1: float, car: np.ndarray, heading: float) -> float:
    """The first arc length from s0 towards s1 whose lane point is not behind the car, i.e. where
    (point - car) . heading >= 0. That product is linear along each segment, so the crossing is
    solved exactly; s1 when the whole stretch is behind."""
    h = np.array([np.cos(heading), np.sin(heading)])
    cum = arc_lengths(line)
    step = 1.0 if s1 >= s0 else -1.0
    knots = [s0] + [float(c) for c in (cum[::int(step)]) if (c - s0) * step > 0 and (s1 - c) * step > 0] + [s1]
    pts = np.column_stack([np.interp(knots, cum, line[:, 0]), np.interp(knots, cum, line[:, 1])])
    f = (pts - car) @ h
    if f[0] >= 0:
        return s0
    for k in range(1, len(knots)):
        if f[k] >= 0:
            return knots[k - 1] + (knots[k] - knots[k - 1]) * (-f[k - 1]) / (f[k] - f[k - 1])
    return s1


def _lane_point(line: np.ndarray, s: float, backwards: bool, offset: float) -> np.ndarray:
    """The lane at arc ``s`` as a single point: the centerline point shifted right of the travel
    direction on the segment driven from there on (the one arriving there at the line's far end)."""
    here = slice_by_arc(line, s, s)[0]
    if offset == 0:
        return here
    total = float(arc_lengths(line)[-1])
    step = min(1e-3, total / 2)
    d = -step if backwards else step
    a, b = s, s + d
    if not 0.0 <= b <= total:
        a, b = s - d, s
    stretch = slice_by_arc(line, a, b)  # in the travel direction: slice_by_arc reverses for b < a
    piece = stretch[:2] if a == s else stretch[-2:]  # on the segment the point belongs to
    return here + (offset_polyline(piece, offset)[0] - piece[0])


def three_part_path(centerline: np.ndarray, start, goal, plan: PlanFn, offset: float = 0.0,
                    start_heading: float | None = None, min_lane_length: float = 0.0,
                    closed: bool | None = None, exit_arc: float | None = None,
                    run_out: float = 0.0) -> ThreePartPath:
    """Route from ``start`` to ``goal`` (map frame points) via the lane.

    ``plan(a, b)`` returns an (N, 2) path from a to b, e.g. ``Planner.plan``. ``offset`` is how
    far right of the travel direction the lane lies (0.3175 m in the original team's city run).
    With ``start_heading`` the entry is moved ahead of the car: to the first point, in the travel
    direction, that is not behind the car (ahead of the line through the car across its heading).
    ``closed`` says whether the centerline is a loop; by default it is one when its last point is
    within ``LOOP_TOLERANCE`` of its first. A loop is driven in its point order only: a goal
    behind the car on it is reached by going round, but one that projects where the car does is
    not a lap (part B is then a single lane point).

    ``exit_arc`` (open centerlines only) leaves the lane there instead of at the goal's projection,
    e.g. at an end of the centerline the car faces, to reach a goal behind it without turning
    across the centerline. A lane that leaves at an end of the centerline runs on straight for
    ``run_out`` m, so the plan off it starts clear of the line's end.
    """
    line = clean_polyline(centerline)
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    loop = is_closed(line) if closed is None else bool(closed)
    if loop:
        if len(line) < 3:
            raise ValueError(f"a closed centerline needs at least 3 distinct points, got {len(line)}")
        line = clean_polyline(np.vstack([line[:-1], line[:1]]) if is_closed(line) else np.vstack([line, line[:1]]))
    total = float(arc_lengths(line)[-1])
    s_entry = nearest_point(line, start).arc_length
    s_exit = nearest_point(line, goal).arc_length
    if exit_arc is not None and not loop:
        s_exit = min(max(float(exit_arc), 0.0), total)
    if loop:
        # unroll the loop once, so that the lane from the entry on is one stretch of arc length
        s_entry %= total
        s_exit = s_entry + (s_exit - s_entry) % total
        line = np.vstack([line, line[1:]])
        backwards = False
    else:
        backwards = s_exit < s_entry
    if start_heading is not None:
        s_entry = _first_not_behind(line, s_entry, s_exit, start, start_heading)
    if abs(s_exit - s_entry) < max(min_lane_length, _ZERO):
        s_exit = s_entry  # too short to bother following the lane
    if s_exit == s_entry:
        joint = _lane_point(line, s_entry, backwards, offset)
        lane = np.vstack([joint, joint])
    else:
        lane = slice_by_arc(line, s_entry, s_exit)
        if offset:
            lane = offset_polyline(lane, offset)
        if run_out > 0 and not loop and s_exit in (0.0, total):
            way = lane[-1] - lane[-2]
            lane = np.vstack([lane, lane[-1] + run_out * way / np.hypot(*way)])
    part_a = np.asarray(plan(tuple(start), tuple(lane[0])), dtype=float)
    part_c = np.asarray(plan(tuple(lane[-1]), tuple(goal)), dtype=float)
    length = float(abs(s_exit - s_entry))
    if loop:  # report arc lengths on the loop itself, not on its unrolled copy
        s_entry, s_exit = s_entry % total, s_exit % total
    return ThreePartPath(part_a, lane, part_c, bool(backwards), float(s_entry), float(s_exit), loop, length)
