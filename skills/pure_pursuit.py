"""Pure pursuit: steer a bicycle-model car towards a point one lookahead distance along a path.

The goal point is where the lookahead circle around the car first crosses the path *ahead of the
car's nearest point*, so a path that loops back near the car is never short-cut. A lookahead that
grows with speed keeps fast driving stable; the 0.9 m default is what the original team used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skills.trajectory import clean_polyline, nearest_point, orient_for_heading


@dataclass(frozen=True)
class PursuitCommand:
    steering: float  # radians, left positive, clipped to the limit
    target: np.ndarray  # the lookahead point (map frame)
    cross_track_error: float  # metres, positive when the car is left of the path
    goal_reached: bool
    segment: int  # index of the path segment nearest to the car


def _circle_hits(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Parameters t in [0, 1] where the segments a->b cross the circle (c, r); nan when none.

    Returns an (N, 2) array: the entering and leaving crossing of each segment.
    """
    d = b - a
    f = a - c
    qa = np.einsum("ij,ij->i", d, d)
    qb = 2 * np.einsum("ij,ij->i", f, d)
    qc = np.einsum("ij,ij->i", f, f) - r * r
    disc = qb * qb - 4 * qa * qc
    root = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.column_stack([(-qb - root) / (2 * qa), (-qb + root) / (2 * qa)])
    t[(disc < 0)[:, None].repeat(2, axis=1) | (t < 0) | (t > 1) | ~np.isfinite(t)] = np.nan
    return t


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

    def step(self, path: np.ndarray, x: float, y: float, yaw: float, speed: float = 0.0) -> PursuitCommand:
        """Steering for the car at (x, y, yaw) following ``path`` ((N, 2), in driving order).

        With ``bidirectional`` the path is driven in whichever direction the car faces (a lane
        can be followed both ways round).
        """
        pts = clean_polyline(path)
        if self.bidirectional:
            pts, _ = orient_for_heading(pts, (x, y), yaw)
        car = np.array([x, y], dtype=float)
        near = nearest_point(pts, car)
        i = near.segment
        seg = pts[i + 1] - pts[i]
        cross = seg[0] * (y - near.point[1]) - seg[1] * (x - near.point[0])
        cte = math.copysign(near.distance, cross) if near.distance > 0 else 0.0
        goal_dist = float(np.hypot(*(pts[-1] - car)))
        # near the end *and* on the last segment: a path passing close to its own end is not done
        goal_reached = goal_dist <= self.goal_tolerance and i == len(pts) - 2
        radius = self.lookahead_for(speed)
        # first crossing ahead of the nearest point: on segment i only beyond its projection
        hits = _circle_hits(pts[i:-1], pts[i + 1:], car, radius)
        hits[0][hits[0] < near.t] = np.nan
        ahead = np.where(np.isfinite(hits).any(axis=1))[0]
        if len(ahead):
            k = ahead[0]
            t = np.nanmax(hits[k])  # the leaving crossing is the one further along
            target = pts[i + k] + t * (pts[i + k + 1] - pts[i + k])
        else:
            target = pts[-1]  # inside the circle near the end, or too far off: head for the end
        dx, dy = target - car
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # target in the car frame
        ld2 = lx * lx + ly * ly
        curvature = 2.0 * ly / ld2 if ld2 > 1e-12 else 0.0
        steering = math.atan(self.wheelbase * curvature)
        steering = max(-self.max_steering, min(self.max_steering, steering))
        return PursuitCommand(steering, target, cte, bool(goal_reached), i)
