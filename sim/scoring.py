"""Scoring a run the way the course does, from the car's true state at every physics step.

Rules (docs/sim.md explains them for users):

* lane breach: on a track world, any part of the body over any lane line; in a city world, any part
  of the body over the centerline. One breach per excursion: the car must be clear for
  ``REARM_S`` before another counts, so riding a line is one breach, not hundreds.
* collision: the body touches a blocking map cell (counted the same way).
* red-light violation: the front bumper crosses a light's line (through the light, across the road,
  within ``GATE`` metres of it) while driving towards its face and the light is red (not amber:
  a car too close to stop when the light turns amber crosses legally, as on the road).
* stop-sign violation: the front bumper crosses a sign's line without a full stop (speed at most
  ``STOP_SPEED``) while base_link was 0.5-1.0 m before that line, measured along the sign's facing
  direction, since the car last approached it.
* pedestrian collision: the body within a pedestrian's radius.
* legs: leg i is done when base_link comes within ``goal_tolerance`` (0.5 m) of goal i, in order
  (a leg that begins within the tolerance of its goal, such as a lone return to start, needs the
  car to leave by another REARM_M first).
  The last goal is the start, so completing every leg is the return to start. On a track world a
  lap is a forward crossing of the start line after driving at least half a lap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from sim.car import CarParams, CarState
from sim.world import World

REARM_S = 0.5
REARM_M = 0.5  # how far beyond the tolerance a car starting on a goal must go before it counts
GATE = 2.5
STOP_SPEED = 0.05
STOP_WINDOW = (0.5, 1.0)
PIECE = 0.5  # lane lines are cut into pieces this long...
CELL = 1.0  # ...and bucketed on a grid this fine, so a step tests only the few near the car

INFRACTION_KINDS = ("lane_breaches", "collisions", "red_light_violations", "stop_sign_violations",
                    "pedestrian_collisions")


@dataclass(frozen=True)
class Infraction:
    kind: str
    t: float
    x: float
    y: float


def _split(seg: np.ndarray, max_len: float) -> np.ndarray:
    """The same segments cut into pieces no longer than ``max_len``."""
    out = []
    for x0, y0, x1, y1 in seg:
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / max_len))
        f = np.linspace(0.0, 1.0, n + 1)
        xs, ys = x0 + (x1 - x0) * f, y0 + (y1 - y0) * f
        out.append(np.column_stack([xs[:-1], ys[:-1], xs[1:], ys[1:]]))
    return np.vstack(out)


def segments_of(lines: list[np.ndarray]) -> np.ndarray:
    """(M, 4) segments x0, y0, x1, y1 of a set of polylines."""
    return np.vstack([np.hstack([ln[:-1], ln[1:]]) for ln in lines])


def segments_hit_box(seg: np.ndarray, x: float, y: float, yaw: float, x0: float, x1: float, half_w: float) -> bool:
    """Does any segment touch the rectangle [x0, x1] x [-half_w, half_w] of the body frame at
    (x, y, yaw)? Liang-Barsky clipping of each segment (compiled: it runs at every physics step)."""
    if len(seg) == 0:
        return False
    return _segments_hit_box(np.ascontiguousarray(seg, dtype=np.float64), x, y, yaw, x0, x1, half_w)


@njit(cache=True)
def _segments_hit_box(seg, x, y, yaw, x0, x1, half_w):
    c, s = math.cos(yaw), math.sin(yaw)
    for k in range(seg.shape[0]):
        ax, ay = seg[k, 0] - x, seg[k, 1] - y
        bx, by = seg[k, 2] - x, seg[k, 3] - y
        p0x, p0y = c * ax + s * ay, -s * ax + c * ay
        dx, dy = (c * bx + s * by) - p0x, (-s * bx + c * by) - p0y
        t0, t1 = 0.0, 1.0
        ok = True
        for p, q in ((-dx, p0x - x0), (dx, x1 - p0x), (-dy, p0y + half_w), (dy, half_w - p0y)):
            if abs(p) < 1e-12:
                if q < 0:
                    ok = False
                    break
            elif p < 0:
                t0 = max(t0, q / p)
            else:
                t1 = min(t1, q / p)
        if ok and t0 <= t1:
            return True
    return False


@dataclass
class _Edge:
    """Counts rising edges of a condition, re-armed only after it has been false for REARM_S."""

    active: bool = False
    clear_since: float = -math.inf

    def update(self, t: float, now: bool) -> bool:
        fired = False
        if now and not self.active and t - self.clear_since >= REARM_S:
            fired = True
        if now:
            self.active = True
            self.clear_since = math.inf
        else:
            if self.active or self.clear_since == math.inf:
                self.clear_since = t
            self.active = False
        return fired


@dataclass
class _Gate:
    x: float
    y: float
    yaw: float
    prev_front: float = math.inf  # the front bumper's distance before the line at the last step; inf: no step
    # yet (a scorer that starts with the car past a line, as a soak's next mission can, saw no crossing)
    stopped_ok: bool = False

    def __post_init__(self) -> None:
        # along and lateral run for every gate at every physics step: the facing's cos and sin
        # once (the same values math gives each time).
        self._c, self._s = math.cos(self.yaw), math.sin(self.yaw)

    def along(self, px: float, py: float) -> float:
        return self._c * (px - self.x) + self._s * (py - self.y)

    def lateral(self, px: float, py: float) -> float:
        return -self._s * (px - self.x) + self._c * (py - self.y)


@dataclass
class Scorer:
    world: World
    goals: list[tuple[float, float]]
    laps: int = 0
    car: CarParams = field(default_factory=CarParams)
    goal_tolerance: float = 0.5
    infractions: list[Infraction] = field(default_factory=list)
    path: list[tuple[float, float, float]] = field(default_factory=list)  # (t, x, y) every PATH_DT

    def __post_init__(self) -> None:
        lines = self.world.lane_lines if self.world.kind == "track" else [self.world.lane]
        self._segments = _split(segments_of(lines), PIECE)
        # Pieces bucketed by the cell of their midpoint: the body only meets pieces whose midpoint
        # is within its circumradius + PIECE / 2 < CELL of its centre, i.e. in the 3x3 cells around.
        mids = 0.5 * (self._segments[:, :2] + self._segments[:, 2:])
        buckets: dict[tuple[int, int], list[int]] = {}
        for k, (mx, my) in enumerate(mids):
            buckets.setdefault((math.floor(mx / CELL), math.floor(my / CELL)), []).append(k)
        self._buckets = {key: np.array(v) for key, v in buckets.items()}
        self._near: dict[tuple[int, int], np.ndarray | None] = {}
        self._edges = {k: _Edge() for k in ("lane_breaches", "collisions", "pedestrian_collisions")}
        self._lights = [_Gate(lt.x, lt.y, lt.yaw) for lt in self.world.traffic_lights]
        self._signs = [_Gate(sg.x, sg.y, sg.yaw) for sg in self.world.stop_signs]
        self.leg = 0
        self.leg_times: list[float] = []
        self._leg_start = 0.0
        self._armed: bool | None = None
        self.lap_times: list[float] = []
        self._lap_start = 0.0
        self._lap_dist = 0.0
        self._lap_prev = None
        lane_len = np.linalg.norm(np.diff(self.world.lane, axis=0), axis=1).sum()
        self._half_lap = 0.5 * lane_len
        self._last = None
        self._next_path_t = 0.0

    @property
    def legs_total(self) -> int:
        return self.laps if self.world.kind == "track" and self.laps else len(self.goals)

    @property
    def legs_completed(self) -> int:
        return len(self.lap_times) if self.world.kind == "track" and self.laps else self.leg

    @property
    def done(self) -> bool:
        return self.legs_total > 0 and self.legs_completed >= self.legs_total

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(INFRACTION_KINDS, 0)
        for inf in self.infractions:
            out[inf.kind] += 1
        return out

    def _add(self, kind: str, t: float, x: float, y: float) -> None:
        self.infractions.append(Infraction(kind, round(t, 4), float(x), float(y)))

    def update(self, t: float, s: CarState, colliding: bool, pedestrians: list[tuple[float, float, float]] = (),
               lights_red: list[bool] = ()) -> None:
        p = self.car
        if t >= self._next_path_t:
            self.path.append((t, s.x, s.y))
            self._next_path_t = t + 0.1
        cos_yaw, sin_yaw = math.cos(s.yaw), math.sin(s.yaw)
        front = p.front
        # Lane lines near the car only (the body fits in a 0.6 m circle around its middle).
        mx, my = s.x + 0.5 * (front - p.rear_overhang) * cos_yaw, s.y + 0.5 * (front - p.rear_overhang) * sin_yaw
        cx, cy = math.floor(mx / CELL), math.floor(my / CELL)
        near = self._near.get((cx, cy), False)
        if near is False:  # the segments of the 3 x 3 buckets around a cell, gathered once per cell
            idx = [self._buckets[k] for k in ((cx + i, cy + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
                   if k in self._buckets]
            near = np.ascontiguousarray(self._segments[np.concatenate(idx)], dtype=np.float64) if idx else None
            self._near[(cx, cy)] = near
        breach = near is not None and _segments_hit_box(near, s.x, s.y, s.yaw, -p.rear_overhang, front, p.width / 2)
        edges = self._edges
        if edges["lane_breaches"].update(t, breach):
            self._add("lane_breaches", t, s.x, s.y)
        if edges["collisions"].update(t, colliding):
            self._add("collisions", t, s.x, s.y)
        hit_ped = False
        for cx, cy, r in pedestrians:
            if self._circle_hits_body(s, cx, cy, r):
                hit_ped = True
                break
        if edges["pedestrian_collisions"].update(t, hit_ped):
            self._add("pedestrian_collisions", t, s.x, s.y)

        fx, fy = s.x + front * cos_yaw, s.y + front * sin_yaw
        for gate, red in zip(self._lights, lights_red, strict=False):
            d = gate.along(fx, fy)
            if 0 < gate.prev_front < math.inf and d <= 0 and red and math.cos(s.yaw - gate.yaw) < 0 and \
                    abs(gate.lateral(fx, fy)) < GATE:
                self._add("red_light_violations", t, fx, fy)
            gate.prev_front = d
        for gate in self._signs:
            d = gate.along(fx, fy)
            d_base = gate.along(s.x, s.y)
            towards = math.cos(s.yaw - gate.yaw) < 0
            lateral_ok = abs(gate.lateral(s.x, s.y)) < GATE
            if d_base > 5.0 or not lateral_ok:
                gate.stopped_ok = False
            if (towards and lateral_ok and abs(s.speed) <= STOP_SPEED
                    and STOP_WINDOW[0] <= d_base <= STOP_WINDOW[1]):
                gate.stopped_ok = True
            if 0 < gate.prev_front < math.inf and d <= 0 and towards and lateral_ok:
                if not gate.stopped_ok:
                    self._add("stop_sign_violations", t, fx, fy)
                gate.stopped_ok = False
            gate.prev_front = d

        if self.world.kind == "track" and self.laps:
            self._update_laps(t, s)
        elif self.leg < len(self.goals):
            gx, gy = self.goals[self.leg]
            d = math.hypot(s.x - gx, s.y - gy)
            if self._armed is None:  # a leg that begins at its own goal needs the car to leave first
                self._armed = d > self.goal_tolerance
            elif not self._armed and d > self.goal_tolerance + REARM_M:
                self._armed = True
            if self._armed and d <= self.goal_tolerance:
                self.leg_times.append(round(t - self._leg_start, 3))
                self._leg_start = t
                self.leg += 1
                self._armed = None

    def _circle_hits_body(self, s: CarState, cx: float, cy: float, r: float) -> bool:
        c, sn = math.cos(s.yaw), math.sin(s.yaw)
        dx, dy = cx - s.x, cy - s.y
        bx, by = c * dx + sn * dy, -sn * dx + c * dy
        qx = min(max(bx, -self.car.rear_overhang), self.car.front)
        qy = min(max(by, -self.car.width / 2), self.car.width / 2)
        return math.hypot(bx - qx, by - qy) <= r

    def _update_laps(self, t: float, s: CarState) -> None:
        sx, sy, syaw = self.world.start
        along = math.cos(syaw) * (s.x - sx) + math.sin(syaw) * (s.y - sy)
        lateral = -math.sin(syaw) * (s.x - sx) + math.cos(syaw) * (s.y - sy)
        if self._lap_prev is not None:
            self._lap_dist += math.hypot(s.x - self._lap_prev[0], s.y - self._lap_prev[1])
            prev_along = self._lap_prev[2]
            if prev_along < 0 <= along and abs(lateral) < 4.0 and self._lap_dist >= self._half_lap:
                self.lap_times.append(round(t - self._lap_start, 3))
                self._lap_start = t
                self._lap_dist = 0.0
        self._lap_prev = (s.x, s.y, along)

    @property
    def returned_to_start(self) -> bool:
        if self.world.kind == "track" and self.laps:
            return self.done
        if not self.goals or not self.done:
            return False
        sx, sy, _ = self.world.start
        gx, gy = self.goals[-1]
        return math.hypot(gx - sx, gy - sy) <= self.goal_tolerance

    def report(self, sim_time: float, wall_time: float, seed: int) -> dict:
        laps = self.lap_times if self.world.kind == "track" and self.laps else self.leg_times
        return {
            "completed": self.done,
            "legs_completed": self.legs_completed,
            "legs_total": self.legs_total,
            "returned_to_start": self.returned_to_start,
            "lap_times_s": list(laps),
            "infractions": self.counts(),
            "sim_time_s": round(sim_time, 3),
            "wall_time_s": round(wall_time, 3),
            "realtime_factor": round(sim_time / wall_time, 2) if wall_time > 0 else None,
            "seed": seed,
        }
