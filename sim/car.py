"""The car: a kinematic bicycle with actuator limits, actuation latency and a rectangular body.

The reference point (``base_link``) is the rear axle, as on the course car, so the bicycle model
is exact for constant speed and steering (the car drives a circle of radius L / tan(delta)). Each
step integrates that arc in closed form with the step's mean speed and steering, so the path does
not depend on the step size when the commands are constant.

The same frame is the camera homography's ground frame and the one scoring measures stop distances
in, so what the car's software computes from its sensors matches what the scorer checks.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numba import njit

from skills.maps import FREE, OccupancyMap


@dataclass(frozen=True)
class CarParams:
    wheelbase: float = 0.325
    max_steer: float = 0.34  # rad
    max_speed: float = 4.0  # m/s, forward; reverse is capped at half of it
    max_accel: float = 3.0  # m/s^2 when speeding up
    max_decel: float = 6.0  # m/s^2 when slowing down (the VESC brakes harder than it accelerates)
    max_steer_rate: float = 4.0  # rad/s of the steering servo
    latency_s: float = 0.04  # command to wheels: bridge, mux, VESC
    length: float = 0.50  # body rectangle
    width: float = 0.30
    rear_overhang: float = 0.0875  # body behind the rear axle
    odom_speed_noise: float = 0.02  # relative std of the wheel speed
    odom_yaw_rate_noise: float = 0.02  # rad/s std of the odometry's yaw rate
    # Imperfections of a real car (off by default; sim.imperfections has a realistic set). The
    # servo gives steer_gain x the commanded angle plus steer_trim (rad, positive left); the wheels
    # turn at speed_gain x the commanded speed (a sagging battery), still capped at max_speed.
    # The odometry measures what the wheels do.
    steer_trim: float = 0.0
    steer_gain: float = 1.0
    speed_gain: float = 1.0

    @property
    def front(self) -> float:
        """Distance from base_link to the front bumper."""
        return self.length - self.rear_overhang


@dataclass
class CarState:
    x: float
    y: float
    yaw: float
    speed: float = 0.0
    steer: float = 0.0

    def copy(self) -> CarState:
        return CarState(self.x, self.y, self.yaw, self.speed, self.steer)


def _clip(v: float, lo: float, hi: float) -> float:
    """np.clip for one float, without its ~5 us of array overhead (same value, NaN included)."""
    return min(max(v, lo), hi)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Car:
    """Commands go in with :meth:`command`; :meth:`step` moves the car and reports a collision."""

    def __init__(self, params: CarParams, x: float, y: float, yaw: float, occ_map: OccupancyMap | None = None):
        self.p = params
        self.state = CarState(x, y, yaw)
        self.map = occ_map
        self._pending: deque[tuple[float, float, float]] = deque()
        self._target = (0.0, 0.0)  # speed, steering now acting on the wheels
        self.colliding = False
        # Points on the body's outline, spaced finer than a map cell, in the body frame.
        step = 0.02 if occ_map is None else min(0.02, occ_map.resolution * 0.5)
        xs = np.arange(-params.rear_overhang, params.front + 1e-9, step)
        ys = np.arange(-params.width / 2, params.width / 2 + 1e-9, step)
        outline = [np.column_stack([xs, np.full_like(xs, -params.width / 2)]),
                   np.column_stack([xs, np.full_like(xs, params.width / 2)]),
                   np.column_stack([np.full_like(ys, -params.rear_overhang), ys]),
                   np.column_stack([np.full_like(ys, params.front), ys])]
        self._outline = np.vstack(outline)

    def command(self, t: float, speed: float, steer: float) -> None:
        """A drive command received at time t; it reaches the wheels ``latency_s`` later."""
        speed = _clip(float(speed) * self.p.speed_gain, -self.p.max_speed / 2, self.p.max_speed)
        steer = _clip(float(steer) * self.p.steer_gain + self.p.steer_trim, -self.p.max_steer, self.p.max_steer)
        if not (math.isfinite(speed) and math.isfinite(steer)):
            return
        self._pending.append((t + self.p.latency_s, speed, steer))

    def step(self, t: float, dt: float) -> bool:
        """Advance from t to t + dt; returns True when the body hits the map (the car then stops
        where it was, as it would against a wall)."""
        while self._pending and self._pending[0][0] <= t + 1e-9:
            _, *target = self._pending.popleft()
            self._target = (target[0], target[1])
        s = self.state
        v_cmd, d_cmd = self._target
        dv = v_cmd - s.speed
        limit = self.p.max_accel if (s.speed * dv > 0 or s.speed == 0) else self.p.max_decel
        v_new = s.speed + _clip(dv, -limit * dt, limit * dt)
        d_new = s.steer + _clip(d_cmd - s.steer, -self.p.max_steer_rate * dt, self.p.max_steer_rate * dt)
        x, y, yaw = arc(s.x, s.y, s.yaw, 0.5 * (s.speed + v_new) * dt, 0.5 * (s.steer + d_new), self.p.wheelbase)
        hit = self.map is not None and self.hits_map(x, y, yaw)
        if hit:
            self.state = CarState(s.x, s.y, s.yaw, 0.0, d_new)
        else:
            self.state = CarState(x, y, yaw, v_new, d_new)
        self.colliding = hit
        return hit

    def yaw_rate(self) -> float:
        s = self.state
        return s.speed * math.tan(s.steer) / self.p.wheelbase

    # --- body ----------------------------------------------------------------------------------
    def corners(self, state: CarState | None = None) -> np.ndarray:
        """(4, 2) body corners in the map frame: rear-right, front-right, front-left, rear-left."""
        s = state or self.state
        body = np.array([[-self.p.rear_overhang, -self.p.width / 2], [self.p.front, -self.p.width / 2],
                         [self.p.front, self.p.width / 2], [-self.p.rear_overhang, self.p.width / 2]])
        return to_world(body, s.x, s.y, s.yaw)

    def hits_map(self, x: float, y: float, yaw: float) -> bool:
        # Compiled: it runs every 5 ms step on ~100 outline points (30 us in numpy, 1 us here),
        # with the same arithmetic, in the same order, as to_world and OccupancyMap.world_to_cell.
        m = self.map
        c0, s0 = math.cos(m.origin[2]), math.sin(m.origin[2])  # as OccupancyMap computes them
        return _outline_hits(self._outline, x, y, yaw, float(m.origin[0]), float(m.origin[1]), c0, s0,
                             float(m.resolution), m.grid, FREE)


@njit(cache=True)
def _outline_hits(body, x, y, yaw, ox, oy, c0, s0, res, grid, free):
    c, s = math.cos(yaw), math.sin(yaw)
    rows, cols = grid.shape
    for k in range(body.shape[0]):
        px = x + c * body[k, 0] - s * body[k, 1]
        py = y + s * body[k, 0] + c * body[k, 1]
        dx, dy = px - ox, py - oy
        col = math.floor((c0 * dx + s0 * dy) / res)
        row = math.floor((-s0 * dx + c0 * dy) / res)
        if row < 0 or row >= rows or col < 0 or col >= cols or grid[int(row), int(col)] != free:
            return True
    return False


def arc(x: float, y: float, yaw: float, ds: float, steer: float, wheelbase: float) -> tuple[float, float, float]:
    """Rear-axle pose after driving ``ds`` metres at constant steering (closed form)."""
    k = math.tan(steer) / wheelbase
    dyaw = ds * k
    if abs(dyaw) < 1e-9:
        return x + ds * math.cos(yaw), y + ds * math.sin(yaw), yaw
    r = 1.0 / k
    return (x + r * (math.sin(yaw + dyaw) - math.sin(yaw)),
            y + r * (math.cos(yaw) - math.cos(yaw + dyaw)),
            _wrap(yaw + dyaw))


def to_world(body: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([x + c * body[:, 0] - s * body[:, 1], y + s * body[:, 0] + c * body[:, 1]])


class WheelOdometry:
    """Dead reckoning from noisy wheel speed and yaw rate, in an ``odom`` frame that starts at
    (0, 0, 0) when the car boots, as the VESC driver's odometry does: it drifts, by design."""

    def __init__(self, params: CarParams, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.x = self.y = self.yaw = 0.0
        self.speed = self.yaw_rate = 0.0

    def update(self, true_speed: float, true_yaw_rate: float, dt: float) -> None:
        self.speed = true_speed * (1.0 + self.p.odom_speed_noise * self.rng.standard_normal())
        self.yaw_rate = true_yaw_rate + self.p.odom_yaw_rate_noise * self.rng.standard_normal()
        mid = self.yaw + 0.5 * self.yaw_rate * dt
        self.x += self.speed * dt * math.cos(mid)
        self.y += self.speed * dt * math.sin(mid)
        self.yaw = _wrap(self.yaw + self.yaw_rate * dt)
