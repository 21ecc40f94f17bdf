"""Follow a lane line at a set distance: a short-term line tracker and a PD steering law.

The original team followed the left line of their lane at a fixed distance; so do we, in the
ground frame (metres, car frame x forward / y left) rather than in pixels, so the gains mean the
same at every speed and camera.

Tracker. The line is kept as (d, psi): its perpendicular offset to the car's left and its heading
relative to the car. Between frames it is moved with the car's own motion (forward distance and
yaw from the last command, or odometry when given), then blended with the new measurement by a
2-state Kalman update. A measurement far from the prediction (the neighbour lane's line is a lane
width away) is rejected; several rejections in a row mean the track is wrong and it restarts on
the measurement. When the left line is not seen but the right one is, the right line plus a lane
width stands in.

Dropouts. Without a usable measurement the prediction is held for ``hold_s`` at full speed (the
camera misses a frame or two in glare and at crossings); beyond that the car slows, and after
``stop_after_s`` it stops until the line is seen again.

Steering. In distance travelled, the lateral dynamics of a kinematic car are
``e'' = (1/L) * delta``; with ``delta = kp * e + kh * psi + kd * de/ds`` the closed loop is a
second-order system whose natural frequency and damping do not depend on speed. The defaults are
critically damped (no overshoot across the lane) with a 1.5 m spatial time constant. The
derivative is taken on the *measurement* (the filtered offset), not on the error, so a change of
the set distance does not kick the steering; it is low-pass filtered. Output is limited in angle
and rate like the servo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FollowParams:
    """Gains and limits; lengths in metres, angles in radians, times in seconds."""

    target_offset_m: float = 0.5  # keep the left line this far to the car's left
    lookahead_m: float = 0.6  # where the lateral offset is measured and controlled
    wheelbase_m: float = 0.325
    #: Spatial gains (per metre travelled), from e'' = delta / L with the line measured at the
    #: lookahead: the closed loop has k1 = kp / g and k2 = (kp * lookahead + kh + kd) / g with
    #: g = 1 + kd * lookahead / L; k1 = L w^2, k2 = 2 zeta L w for w = 1/1.5 m^-1 and zeta = 1.2
    #: (a little over critical, for camera latency and the rate limit), with kd = 0.1.
    kp: float = 0.1711
    kh: float = 0.4133
    kd: float = 0.10
    derivative_tau_s: float = 0.05
    max_steering: float = 0.34
    max_steering_rate: float = 3.0  # rad/s, about the course servo's slew
    speed: float = 4.0  # set speed, m/s
    min_speed: float = 0.5  # floor of the speed the control law divides by (de/ds = de/dt / v)
    #: Slow down by this factor of the set speed per radian of steering, so curves are taken slower.
    curve_slowdown: float = 0.0
    #: Ticks between camera frames are still "tracking"; a longer gap is a dropout ("holding").
    frame_gap_s: float = 0.08
    hold_s: float = 0.3
    stop_after_s: float = 1.0
    lane_width_m: float = 1.05
    #: Tracker noise: measurement std (m, rad) at confidence 1, process std per metre travelled.
    meas_std: tuple[float, float] = (0.04, 0.05)
    process_std: tuple[float, float] = (0.03, 0.04)
    gate_m: float = 0.35  # reject a measurement this far (m) from the prediction ...
    max_rejects: int = 5  # ... unless this many came in a row: then restart on it


@dataclass(frozen=True)
class FollowCommand:
    speed: float
    steering: float
    state: str  # "tracking", "holding", "slowing", "stopped", "waiting" (never seen a line)
    offset_error: float | None  # lateral error at the lookahead (m), positive: line too far left
    heading: float | None  # tracked line heading (rad)


@dataclass(frozen=True)
class LineObservation:
    """One frame's boundaries on the ground, as skills.lane.LaneEstimate gives them.

    Each is (lateral y in m at ``x_m`` ahead, heading in rad) or None.
    """

    left: tuple[float, float] | None
    right: tuple[float, float] | None
    x_m: float = 0.6
    confidence: float = 1.0

    @classmethod
    def from_estimate(cls, est, x_m: float = 0.6) -> LineObservation:
        """From a :class:`skills.lane.LaneEstimate` (its ground fields are at ``check_x_m``)."""
        return cls(est.left_ground, est.right_ground, x_m, float(est.confidence))


class LaneFollower:
    """Tracks the left lane line and steers to keep it at ``target_offset_m``."""

    def __init__(self, params: FollowParams | None = None) -> None:
        self.p = params or FollowParams()
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None  # [d, psi]
        self._cov = np.eye(2)
        self._t: float | None = None
        self._last_seen: float | None = None
        self._steer = 0.0
        self._speed = 0.0
        self._rejects = 0
        self._prev_y: float | None = None
        self._dy = 0.0
        self.rejected = 0  # measurements dropped by the gate or as malformed (diagnostics)

    # --- tracker ------------------------------------------------------------------------------

    @staticmethod
    def _to_state(y: float, psi: float, x_m: float) -> np.ndarray:
        # Line through (x_m, y) with heading psi; perpendicular offset of the car from it.
        c0 = y - x_m * math.tan(psi)
        return np.array([c0 * math.cos(psi), psi])

    def _lateral_at(self, x_m: float) -> float:
        d, psi = self._x
        return d / math.cos(psi) + x_m * math.tan(psi)

    def _predict(self, dt: float, v: float, yaw_rate: float) -> None:
        if self._x is None or dt <= 0:
            return
        s = v * dt
        d, psi = self._x
        self._x = np.array([d + s * math.sin(psi), psi - yaw_rate * dt])
        q = np.diag(np.square(self.p.process_std)) * max(abs(s), 0.02)
        f = np.array([[1.0, s * math.cos(psi)], [0.0, 1.0]])
        self._cov = f @ self._cov @ f.T + q

    def _measurement(self, obs: LineObservation | None) -> np.ndarray | None:
        if obs is None:
            return None
        for line, shift in ((obs.left, 0.0), (obs.right, self.p.lane_width_m)):
            if line is None:
                continue
            y, psi = float(line[0]), float(line[1])
            if not (math.isfinite(y) and math.isfinite(psi) and abs(psi) < 1.4):
                self.rejected += 1
                continue
            # The left line is a lane width (perpendicular) beyond the right one.
            return self._to_state(y + shift / max(math.cos(psi), 0.2), psi, obs.x_m)
        return None

    def _correct(self, z: np.ndarray, confidence: float) -> bool:
        if self._x is None:
            self._x = z
            self._cov = np.diag(np.square(self.p.meas_std))
            return True
        innovation = z - self._x
        if abs(innovation[0]) > self.p.gate_m:
            self._rejects += 1
            self.rejected += 1
            if self._rejects < self.p.max_rejects:
                return False
            self._x = z  # the track was wrong (or the car changed lanes): restart on the line
            self._cov = np.diag(np.square(self.p.meas_std))
            self._prev_y = None
            self._rejects = 0
            return True
        self._rejects = 0
        r = np.diag(np.square(self.p.meas_std)) / max(confidence, 0.05)
        k = self._cov @ np.linalg.inv(self._cov + r)
        self._x = self._x + k @ innovation
        self._cov = (np.eye(2) - k) @ self._cov
        return True

    # --- control ------------------------------------------------------------------------------

    def update(
        self,
        t: float,
        observation: LineObservation | None,
        speed: float | None = None,
        yaw_rate: float | None = None,
    ) -> FollowCommand:
        """One control step at time ``t`` (s) with this frame's lines (None: no frame or no line).

        ``speed`` and ``yaw_rate`` are the car's measured motion (odometry); without them the
        last command is taken as what the car did.
        """
        p = self.p
        if not math.isfinite(t):
            raise ValueError(f"LaneFollower.update: time must be finite, got {t}")
        if self._t is not None and t < self._t:
            raise ValueError(f"LaneFollower.update: time went backwards ({t} < {self._t}); call reset()")
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        v = self._speed if speed is None else float(speed)
        w = v * math.tan(self._steer) / p.wheelbase_m if yaw_rate is None else float(yaw_rate)
        self._predict(dt, v, w)

        z = self._measurement(observation)
        if z is not None and self._correct(z, observation.confidence):
            self._last_seen = t

        if self._x is None or self._last_seen is None:
            return self._command(0.0, self._rate_limit(0.0, dt), "waiting", None, None)

        age = t - self._last_seen
        y = self._lateral_at(p.lookahead_m)
        if self._prev_y is None or dt <= 0:
            self._dy = 0.0
        else:
            raw = (y - self._prev_y) / dt
            a = dt / (p.derivative_tau_s + dt)
            self._dy += a * (raw - self._dy)
        self._prev_y = y
        err = y - p.target_offset_m
        psi = float(self._x[1])
        v_ref = max(abs(v), p.min_speed)
        steer = p.kp * err + p.kh * psi + p.kd * self._dy / v_ref
        steer = float(np.clip(steer, -p.max_steering, p.max_steering))
        steer = self._rate_limit(steer, dt)

        speed_cmd = p.speed * max(0.0, 1.0 - p.curve_slowdown * abs(steer))
        if age <= p.hold_s:
            state = "tracking" if age <= p.frame_gap_s else "holding"
        elif age <= p.stop_after_s:
            state = "slowing"
            speed_cmd *= 1.0 - (age - p.hold_s) / (p.stop_after_s - p.hold_s)
        else:
            state, speed_cmd = "stopped", 0.0
        return self._command(speed_cmd, steer, state, err, psi)

    def _rate_limit(self, steer: float, dt: float) -> float:
        step = self.p.max_steering_rate * dt
        return float(np.clip(steer, self._steer - step, self._steer + step))

    def _command(self, speed, steer, state, err, psi) -> FollowCommand:
        self._speed, self._steer = speed, steer
        return FollowCommand(speed, steer, state, err, psi)
