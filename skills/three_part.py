"""The original team's three-part route for city driving: plan to the lane, follow it, plan off it.

Part A is a grid plan from the car to where it joins the lane, part B follows the lane (the
centerline, shifted right of the travel direction) between the projections of start and goal, and
part C is a grid plan from where it leaves the lane to the goal. Following the lane for the long
middle keeps the car on its side of the road; the planner only handles the short free-form ends.

The travel direction is the one in which the goal's projection lies ahead of the start's, so the
car always drives the centerline the right way round for its side; driving it backwards means
reversing it first, which also puts the lane on the other side of the centerline. The entry point
is the start's projection, or further along, so it is never behind the car.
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


@dataclass(frozen=True)
class ThreePartPath:
    part_a: np.ndarray  # start -> lane entry
    part_b: np.ndarray  # along the lane
    part_c: np.ndarray  # lane exit -> goal
    reversed: bool  # the centerline is driven against its point order
    entry_arc: float  # arc length of the entry on the centerline (in its own order)
    exit_arc: float

    def combined(self) -> np.ndarray:
        """All three parts as one polyline (shared joints not repeated)."""
        parts = [self.part_a, self.part_b[1:], self.part_c[1:]]
        return np.vstack([p for p in parts if len(p)])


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


def three_part_path(centerline: np.ndarray, start, goal, plan: PlanFn, offset: float = 0.0,
                    start_heading: float | None = None, min_lane_length: float = 0.0) -> ThreePartPath:
    """Route from ``start`` to ``goal`` (map frame points) via the lane.

    ``plan(a, b)`` returns an (N, 2) path from a to b, e.g. ``Planner.plan``. ``offset`` is how
    far right of the travel direction the lane lies (0.3175 m in the original team's city run).
    With ``start_heading`` the entry is moved ahead of the car: to the first point, in the travel
    direction, that is not behind the car (ahead of the line through the car across its heading).
    """
    line = clean_polyline(centerline)
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    s_near = nearest_point(line, start)
    g_near = nearest_point(line, goal)
    s_entry, s_exit = s_near.arc_length, g_near.arc_length
    backwards = s_exit < s_entry
    if start_heading is not None:
        s_entry = _first_not_behind(line, s_entry, s_exit, start, start_heading)
    if abs(s_exit - s_entry) < min_lane_length:
        s_exit = s_entry  # too short to bother following the lane
    lane = slice_by_arc(line, s_entry, s_exit)
    if offset and np.hypot(*(lane[-1] - lane[0])) > 0:
        lane = offset_polyline(lane, offset)
    entry = tuple(lane[0])
    exit_ = tuple(lane[-1])
    part_a = np.asarray(plan(tuple(start), entry), dtype=float)
    part_c = np.asarray(plan(exit_, tuple(goal)), dtype=float)
    return ThreePartPath(part_a, lane, part_c, bool(backwards), float(s_entry), float(s_exit))
