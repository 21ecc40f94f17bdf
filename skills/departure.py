"""Leaving a goal whose route starts behind the car: back out on an arc that swings the nose
towards the route, then drive it forwards.

A car that has stopped facing a dead end (a wall, the end of a corridor) with its next goal
behind it cannot turn on the spot, and a full-lock forward turn runs it into the wall; the old
answer was to drive at the wall until the safety stop held it and let recovery back it up, one
three-point turn at a time. Here the car first checks the route can be driven forwards from
where it stands (:func:`drivable`: a kinematic roll-out of pure pursuit along the route, the
swept body clear of every wall by the map's distance transform). When it cannot, the reverse is
planned: among reverse arcs of the car's curvatures (up to
``max_reverse`` m long), the shortest whose swept body keeps ``margin`` from every wall and
from whose end the route is drivable. The original team's bidirectional pure pursuit then drives
that arc backwards (skills.pure_pursuit on the mirrored car: heading + pi, steering negated).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from skills.pure_pursuit import PurePursuit
from skills.trajectory import arc_lengths, nearest_point, slice_by_arc

ClearanceFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Body:
    """The car's footprint about its rear axle (the pose point), metres."""

    wheelbase: float = 0.325
    max_steering: float = 0.34
    front: float = 0.4125  # rear axle to front bumper
    rear: float = 0.0875  # rear axle to the back
    half_width: float = 0.15

    @property
    def max_curvature(self) -> float:
        return math.tan(self.max_steering) / self.wheelbase

    def outline(self, spacing: float = 0.05) -> np.ndarray:
        """Points on the body's edge in the car frame (x forward, y left), ``spacing`` apart."""
        xs = np.linspace(-self.rear, self.front, max(2, math.ceil((self.front + self.rear) / spacing) + 1))
        ys = np.linspace(-self.half_width, self.half_width, max(2, math.ceil(2 * self.half_width / spacing) + 1))
        return np.vstack([np.column_stack([xs, np.full_like(xs, self.half_width)]),
                          np.column_stack([xs, np.full_like(xs, -self.half_width)]),
                          np.column_stack([np.full_like(ys, self.front), ys]),
                          np.column_stack([np.full_like(ys, -self.rear), ys])])


@dataclass(frozen=True)
class Departure:
    """The reverse arc: ``poses`` (N, 3) x, y, yaw from the car's pose to where it stops reversing."""

    poses: np.ndarray
    curvature: float  # 1/m, left positive, of the arc the rear axle drives (backwards)

    @property
    def path(self) -> np.ndarray:
        return self.poses[:, :2]

    @property
    def length(self) -> float:
        return float(arc_lengths(self.path)[-1])

    @property
    def end(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.poses[-1])


def reverse_arc(pose, curvature: float, length: float, step: float = 0.05) -> np.ndarray:
    """(N, 3) poses of the rear axle reversing ``length`` m on an arc of ``curvature`` from ``pose``."""
    x, y, yaw = (float(v) for v in pose)
    s = -np.linspace(0.0, length, max(2, math.ceil(length / step) + 1))  # signed: backwards
    heading = yaw + curvature * s
    if abs(curvature) < 1e-9:
        xs, ys = x + s * math.cos(yaw), y + s * math.sin(yaw)
    else:
        xs = x + (np.sin(heading) - math.sin(yaw)) / curvature
        ys = y - (np.cos(heading) - math.cos(yaw)) / curvature
    return np.column_stack([xs, ys, heading])


def swept_clearance(poses: np.ndarray, body: Body, clearance: ClearanceFn) -> float:
    """The least wall clearance of the body's outline over the poses (m)."""
    pts = body.outline()
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    wx = poses[:, 0:1] + c * pts[None, :, 0] - s * pts[None, :, 1]
    wy = poses[:, 1:2] + s * pts[None, :, 0] + c * pts[None, :, 1]
    return float(clearance(np.column_stack([wx.ravel(), wy.ravel()])).min())


def rollout(route: np.ndarray, pose, body: Body, distance: float = 3.0, lookahead: float = 0.6,
            step: float = 0.05) -> np.ndarray:
    """(N, 3) poses of the rear axle driving ``route`` forwards with pure pursuit from ``pose`` for
    ``distance`` m (or to the route's end), the steering taking effect at once."""
    pursuit = PurePursuit(body.wheelbase, lookahead, 0.0, lookahead, body.max_steering, 0.05)
    cum = arc_lengths(route)
    route = slice_by_arc(route, 0.0, min(float(cum[-1]), distance + 3.0), cum)  # what the roll-out can reach
    x, y, yaw = (float(v) for v in pose)
    out = [(x, y, yaw)]
    end = route[-1]
    for _ in range(int(distance / step)):
        if math.hypot(end[0] - x, end[1] - y) <= step:
            break
        k = math.tan(pursuit.step(route, x, y, yaw).steering) / body.wheelbase
        x, y, yaw = x + step * math.cos(yaw + 0.5 * k * step), y + step * math.sin(yaw + 0.5 * k * step), yaw + k * step
        out.append((x, y, yaw))
    return np.array(out)


def drivable(route: np.ndarray, pose, clearance: ClearanceFn, body: Body = Body(), margin: float = 0.03,
             distance: float = 3.0, on_route: float | None = None) -> bool:
    """Whether the car at ``pose`` can drive the start of ``route`` forwards: the roll-out's swept
    body keeps ``margin`` from the walls (and, with ``on_route``, ends within that of the route).

    Without ``on_route`` this is the question of a dead end only: a car in the open that
    overshoots a sharp corner or turns a full circle onto a route behind it still drives it."""
    poses = rollout(route, pose, body, distance)
    if swept_clearance(poses, body, clearance) < margin:
        return False
    return on_route is None or nearest_point(route, poses[-1, :2]).distance <= on_route


def plan_departure(pose, route: np.ndarray, clearance: ClearanceFn, body: Body = Body(),
                   max_reverse: float = 2.5, margin: float = 0.05, curvatures: int = 7,
                   step: float = 0.2) -> Departure | None:
    """The shortest reverse arc from whose end ``route`` is :func:`drivable` (onto it: the roll-out
    ends within 0.3 m of the route), or None.

    Arcs of ``curvatures`` evenly spaced curvatures up to 90 % of the car's tightest, in ``step``
    m lengths up to ``max_reverse``, whose swept body keeps ``margin`` from the walls. Of the
    shortest, the one that turns least.
    """
    k_max = 0.9 * body.max_curvature
    ks = sorted(np.linspace(-k_max, k_max, curvatures), key=abs)
    clear = {float(k): True for k in ks}
    for length in np.arange(step, max_reverse + 1e-9, step):
        for k in ks:
            if not clear[float(k)]:
                continue  # a longer arc of a curvature that already met a wall meets it too
            poses = reverse_arc(pose, float(k), float(length))
            if swept_clearance(poses, body, clearance) < margin:
                clear[float(k)] = False
                continue
            if drivable(route, poses[-1], clearance, body, on_route=0.3):
                return Departure(poses, float(k))
    return None
