"""Pure pursuit: steer a bicycle-model car towards a point one lookahead distance along a path.

The goal point is where the lookahead circle around the car first crosses the path *ahead of the
car's nearest point*, so a path that loops back near the car is never short-cut. A lookahead that
grows with speed keeps fast driving stable; the 0.9 m default is what the original team used.

The controller runs every tick on a short stretch of path, so the crossing search is one numba loop
rather than a dozen numpy calls; it does numpy's operations in numpy's order, so the command is bit
for bit what the array formulation gave (tests/test_pure_pursuit.py keeps it to check that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from skills.trajectory import (
    _clean_kernel,
    _degenerate_kernel,
    _nearest_kernel,
    _slice_kernel,
    _steps,
    clean_polyline,
    nearest_point,
    orient_for_heading,
)


@dataclass(frozen=True)
class PursuitCommand:
    steering: float  # radians, left positive, clipped to the limit
    target: np.ndarray  # the lookahead point (map frame)
    cross_track_error: float  # metres, positive when the car is left of the path
    goal_reached: bool
    segment: int  # index of the path segment nearest to the car


@njit(cache=True, nogil=True)
def _crossing(a0: float, a1: float, b0: float, b1: float, c0: float, c1: float, r: float,
              t_min: float) -> float:
    """The further parameter t in [max(0, t_min), 1] where segment a->b crosses the circle (c, r),
    else NaN. The quadratic |a + t (b - a) - c|^2 = r^2 is solved with the operations, in the order,
    of the array formulation this replaced (tests/test_pure_pursuit.py keeps it as the reference)."""
    d0, d1 = b0 - a0, b1 - a1
    f0, f1 = a0 - c0, a1 - c1
    qa = d0 * d0 + d1 * d1
    qb = 2 * (f0 * d0 + f1 * d1)
    qc = (f0 * f0 + f1 * f1) - r * r
    disc = qb * qb - 4 * qa * qc
    best = math.nan
    if disc < 0:
        return best
    root = math.sqrt(disc)  # NaN stays NaN, as numpy's sqrt(maximum(disc, 0)) keeps it
    den = 2 * qa
    if den == 0.0:  # a zero-length segment: numpy's t is inf or NaN, never a crossing
        return best
    for t in ((-qb - root) / den, (-qb + root) / den):
        if t < 0 or t > 1 or not math.isfinite(t) or t < t_min:
            continue
        best = t if math.isnan(best) or t > best else best
    return best


@njit(cache=True, nogil=True)
def _lookahead_target(pts: np.ndarray, i: int, t_min: float, x: float, y: float, r: float) -> tuple[float, float]:
    """Where the circle (x, y, r) first leaves the path ahead of segment i at t_min; the path's end
    when it does not cross it."""
    for k in range(i, pts.shape[0] - 1):
        t = _crossing(pts[k, 0], pts[k, 1], pts[k + 1, 0], pts[k + 1, 1], x, y, r, t_min if k == i else -1.0)
        if not math.isnan(t):
            return pts[k, 0] + t * (pts[k + 1, 0] - pts[k, 0]), pts[k, 1] + t * (pts[k + 1, 1] - pts[k, 1])
    n = pts.shape[0] - 1
    return pts[n, 0], pts[n, 1]


class PurePursuit:
    """Pure pursuit controller for an Ackermann car."""

    def __init__(self, wheelbase: float = 0.325, lookahead: float = 0.9, speed_gain: float = 0.0,
                 max_lookahead: float = 3.0, max_steering: float = 0.34, goal_tolerance: float = 0.3,
                 bidirectional: bool = False):
        if wheelbase <= 0 or lookahead <= 0 or max_steering <= 0 or goal_tolerance < 0:
            raise ValueError("wheelbase, lookahead and max_steering must be positive, goal_tolerance >= 0")
        self.wheelbase = wheelbase
        self.lookahead = lookahead
        self.speed_gain = speed_gain
        self.max_lookahead = max(max_lookahead, lookahead)
        self.max_steering = max_steering
        self.goal_tolerance = goal_tolerance
        self.bidirectional = bidirectional

    def lookahead_for(self, speed: float) -> float:
        return min(self.lookahead + self.speed_gain * abs(speed), self.max_lookahead)

    def step(self, path: np.ndarray, x: float, y: float, yaw: float, speed: float = 0.0,
             cleaned: bool = False) -> PursuitCommand:
        """Steering for the car at (x, y, yaw) following ``path`` ((N, 2), in driving order).

        With ``bidirectional`` the path is driven in whichever direction the car faces (a lane
        can be followed both ways round). ``cleaned``: ``path`` is already what
        skills.trajectory.clean_polyline returns (cleaning it again changes nothing), for a caller
        that keeps it per route.
        """
        pts = path if cleaned else clean_polyline(path)
        if self.bidirectional:
            pts, _ = orient_for_heading(pts, (x, y), yaw)
        x, y = float(x), float(y)  # scalar float64 arithmetic below: the same roundings as on arrays
        near = nearest_point(pts, (x, y))
        i = near.segment
        cross = (pts[i + 1, 0] - pts[i, 0]) * (y - near.point[1]) - (pts[i + 1, 1] - pts[i, 1]) * (x - near.point[0])
        cte = math.copysign(near.distance, cross) if near.distance > 0 else 0.0
        goal_dist = float(np.hypot(pts[-1, 0] - x, pts[-1, 1] - y))  # libm's hypot (math.hypot rounds differently)
        # near the end *and* on the last segment: a path passing close to its own end is not done
        goal_reached = goal_dist <= self.goal_tolerance and i == len(pts) - 2
        radius = self.lookahead_for(speed)
        # first crossing ahead of the nearest point (on segment i only beyond its projection), the
        # leaving one; none: inside the circle near the end, or too far off: head for the end
        tx, ty = _lookahead_target(pts, i, near.t, x, y, float(radius))
        return PursuitCommand(self._steer(tx - x, ty - y, yaw), np.array([tx, ty]), cte, bool(goal_reached), i)

    def steering(self, path: np.ndarray, x: float, y: float, yaw: float, speed: float = 0.0) -> float:
        """``step(path, x, y, yaw, speed, cleaned=True).steering`` alone: the same kernels and
        arithmetic, without the command's cross-track error, goal test and arrays, for a caller
        that needs only the steering every tick (ObstacleAhead's corridor, over the whole route).
        ``path`` is already cleaned (skills.trajectory.clean_polyline)."""
        if (self.bidirectional or type(path) is not np.ndarray or path.dtype != np.float64 or path.ndim != 2
                or path.shape[1] != 2 or path.shape[0] < 2):
            return self.step(path, x, y, yaw, speed, cleaned=True).steering
        x, y = float(x), float(y)
        i, t = _nearest_kernel(path, x, y)[:2]
        tx, ty = _lookahead_target(path, i, t, x, y, float(self.lookahead_for(speed)))
        return self._steer(tx - x, ty - y, yaw)

    def _steer(self, dx: float, dy: float, yaw: float) -> float:
        """The steering (rad, clipped) towards the target ``(dx, dy)`` from the car, map frame."""
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # target in the car frame
        ld2 = lx * lx + ly * ly
        curvature = 2.0 * ly / ld2 if ld2 > 1e-12 else 0.0
        steering = math.atan(self.wheelbase * curvature)
        return max(-self.max_steering, min(self.max_steering, steering))


@njit(cache=True, nogil=True)
def _follow_kernel(path: np.ndarray, cum: np.ndarray, progress: float, x: float, y: float, window_ahead: float,
                   radius: float, corner_behind: float, corner_reach: float):
    """behaviors.navigation.FollowPath's geometry of one tick in one call (see :func:`follow_step`)."""
    none = np.empty((0, 2))
    top = cum[cum.shape[0] - 1]
    # the car's arc position, searched from 1 m behind to 3 m beyond the last one
    a = progress - 1.0
    lo = a if a > 0.0 else 0.0  # Python's max(0.0, a): 0.0 unless a is greater
    b = progress + 3.0
    hi = b if b < top else top  # Python's min(top, b): top unless b is less
    w = _slice_kernel(path, cum, lo, hi)
    s = progress
    if not _degenerate_kernel(w, 1e-9):
        cw, finite = _clean_kernel(w, 1e-9)
        if not finite or cw.shape[0] < 2:
            return False, s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, none
        s = lo + _nearest_kernel(cw, x, y)[5]
    n = path.shape[0]
    remaining = top - s
    to_end = math.hypot(path[n - 1, 0] - x, path[n - 1, 1] - y)  # libm's, as numpy's hypot
    # pure pursuit on the stretch from 0.5 m behind to the lookahead plus 2 m ahead
    a = s - 0.5
    lo = a if a > 0.0 else 0.0
    b = s + window_ahead + 2.0
    hi = b if b < top else top
    w = _slice_kernel(path, cum, lo, hi)
    if _degenerate_kernel(w, 1e-9):
        return False, s, remaining, to_end, 0.0, 0.0, 0.0, 0.0, none
    pts, finite = _clean_kernel(w, 1e-9)
    if not finite or pts.shape[0] < 2:
        return False, s, remaining, to_end, 0.0, 0.0, 0.0, 0.0, none
    i, t, qx, qy, d, _ = _nearest_kernel(pts, x, y)
    cross = (pts[i + 1, 0] - pts[i, 0]) * (y - qy) - (pts[i + 1, 1] - pts[i, 1]) * (x - qx)
    tx, ty = _lookahead_target(pts, i, t, x, y, radius)
    # the steps of the path near the car, whose headings' range is the corner ahead
    a = s - corner_behind
    lo = a if a > 0.0 else 0.0
    b = s + corner_reach
    hi = b if b < top else top
    return True, s, remaining, to_end, d, cross, tx, ty, _steps(_slice_kernel(path, cum, lo, hi), 1e-6)


def follow_step(path: np.ndarray, cum: np.ndarray, progress: float, x: float, y: float, window_ahead: float,
                radius: float, corner_behind: float, corner_reach: float):
    """One tick of FollowPath's route geometry, the operations of its numpy-era steps in their
    order (the same kernels), in one call instead of a dozen wrapped ones:

    * ``s``: ``progress`` moved to the car's nearest point on ``path`` from 1 m behind it to 3 m
      beyond (``slice_by_arc``, unless that slice is degenerate ``nearest_point`` of its
      ``clean_polyline``), ``remaining`` = ``cum[-1] - s`` and ``to_end``, the car's distance to
      the path's end;
    * pure pursuit (:meth:`PurePursuit.step`) on the cleaned slice from ``s - 0.5`` to
      ``s + window_ahead + 2``: the nearest point's distance ``d`` and the cross product ``cross``
      whose sign is the cross-track error's, and the lookahead target ``(tx, ty)`` at ``radius``;
    * ``steps``: the (dx, dy) steps over 1e-6 m of the slice from ``s - corner_behind`` to
      ``s + corner_reach`` (skills.trajectory.heading_range takes their headings' range).

    Returns ``(ok, s, remaining, to_end, d, cross, tx, ty, steps)``; ``ok`` False when a slice was
    degenerate or not finite, where the step-by-step functions take another branch or raise:
    then the caller runs those. ``path`` an (N >= 2, 2) float64 array, ``cum`` its arc lengths."""
    return _follow_kernel(path, cum, float(progress), float(x), float(y), float(window_ahead), float(radius),
                          float(corner_behind), float(corner_reach))
