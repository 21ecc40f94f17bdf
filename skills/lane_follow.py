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

Latency. A frame describes the line where the car was when it was *captured* (its stamp), tens
of ms before the tick that receives it, and the command computed now reaches the wheels an
actuation latency later. Left alone, the loop runs on old news and acts late: both add phase lag.
With the capture stamp given, the measurement is moved from its stamp to now along the car's own
motion (the speed and yaw rate of the ticks in between, as the prediction step uses them), and the
command is computed for the state expected when it acts: moved on by ``actuation_latency_s`` at
the measured speed, with the yaw rate the commands already on their way will give (the measured
yaw rate plus the change those commands make, so a steering trim the car has is kept).

Steering. In distance travelled, the lateral dynamics of a kinematic car are
``e'' = (1/L) * delta``; with ``delta = kp * e + kh * psi + kd * de/ds`` the closed loop is a
second-order system whose natural frequency and damping do not depend on speed. The defaults are
critically damped (no overshoot across the lane) with a 1.0 m spatial time constant: the loop
without delay, which the latency compensation gives back. The derivative is taken on the
*measurement* (the filtered offset), not on the error, so a change of the set distance does not
kick the steering; it is low-pass filtered. Output is limited in angle and rate like the servo.

What a PD leaves, two slow terms take out: a curvature feed-forward, learned in curves, for the
offset a long curve leaves, and an integral on straights for a steering trim. A speed loop on the
measured speed makes up for wheels that turn slower than commanded (see FollowParams).
"""

from __future__ import annotations

import math
from collections import deque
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
    #: g = 1 + kd * lookahead / L; k1 = L w^2, k2 = 2 zeta L w for w = 1/1.0 m^-1 and zeta = 1.0
    #: (critical), with kd = 0.1. That is the loop without delay, which the latency compensation
    #: gives; uncompensated, 120 ms of delay overshoot it by 11 cm. (Before the compensation the
    #: gains were w = 1/1.5 m^-1, zeta = 1.2: kp 0.1711, kh 0.4133.)
    kp: float = 0.3850
    kh: float = 0.4388
    kd: float = 0.10
    derivative_tau_s: float = 0.05
    max_steering: float = 0.34
    max_steering_rate: float = 3.0  # rad/s, about the course servo's slew
    speed: float = 4.0  # set speed, m/s
    #: a longer step between two updates is not integrated (a clock that stepped forward, a
    #: follower not ticked meanwhile): its stamps move with it, as after a clock jump (shift)
    max_gap_s: float = 0.5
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
    #: The line's curvature: the change of its heading in the odom frame (tracked heading plus the
    #: car's yaw) per metre travelled, low-passed over ``curvature_m``. Moving a measurement over
    #: a latency must let the line bend, or in a steady curve every such move turns the line away
    #: from the car by the car's own yaw. (The car's yaw cancels out of it: a steering twitch
    #: does not feed back.)
    curvature_m: float = 2.0
    gate_m: float = 0.35  # reject a measurement this far (m) from the prediction ...
    gate_rad: float = 0.1  # ... or this far in heading (a glint's segment, a lane number's stroke) ...
    max_rejects: int = 5  # ... unless this many in a row agree with each other: then restart on it
    #: Latency compensation: measurements move from their capture stamp to now, and the control law
    #: looks ``actuation_latency_s`` ahead (0: it acts on the state of now). Off: the old loop.
    compensate: bool = True
    actuation_latency_s: float = 0.0
    #: What a PD leaves: in a long curve the car settles about 6 cm outside the set distance
    #: (on the track at 4 m/s: 0.09 s a lap), and a steering trim shifts it on a straight. Two
    #: slow terms take them out, each learning from the offset error only within
    #: ``integral_band_m`` of the target (not through a step or a lane change):
    #: * curvature feed-forward ``ff_gain * k`` with the line's curvature k: what a curve needs
    #:   beyond the heading term, learned in curves (d ff_gain / ds = ``ff_rate * err * k``,
    #:   within +-``max_ff_gain`` m), from ``ff_gain0`` (about what it learns on the simulated
    #:   track at 4 m/s); it adds nothing on a straight. (The car's own path curvature in its
    #:   place closes a loop of gain ff_gain / wheelbase around the steering: nearly unstable.)
    #: * an integral of the error (``ki`` per m travelled, at most ``max_integral_steer``), only
    #:   where the line is straight (``|k| < straight_curvature``): a steering trim.
    ff_rate: float = 3.0
    ff_gain0: float = 0.25
    max_ff_gain: float = 1.0
    ki: float = 0.02
    straight_curvature: float = 0.01
    integral_band_m: float = 0.15
    max_integral_steer: float = 0.05
    #: Speed gain: the wheels may turn slower than commanded (a sagging battery). Once the set
    #: speed has been steady for ``speed_settle_s`` and the measured speed is within
    #: ``speed_band`` of it (the car is no longer accelerating towards it), the command gets an
    #: integral of the measured shortfall (``speed_ki`` per s, between 0 and ``speed_headroom`` of
    #: the set speed). It aims ``speed_aim`` above the set speed, so that odometry noise does not
    #: leave it a little short where the car's speed is capped.
    adapt_speed: bool = True
    speed_settle_s: float = 0.5
    speed_band: float = 0.1
    speed_ki: float = 2.0
    speed_headroom: float = 0.1
    speed_aim: float = 0.005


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
        self._kappa = 0.0  # low-passed curvature of the line (1/m)
        self._yaw = 0.0  # the car's yaw and distance since the start, from the motion it was given
        self._dist = 0.0
        self._heading_at: tuple[float, float] | None = None  # (line heading in odom, distance)
        self._t: float | None = None
        self._last_seen: float | None = None
        self._steer = 0.0
        self._speed = 0.0
        self._rejects = 0
        self._rejected_z: np.ndarray | None = None  # the last rejected measurement
        self._prev_y: float | None = None
        self._dy = 0.0
        self.rejected = 0  # measurements dropped by the gate or as malformed (diagnostics)
        # The recent past, for moving a measurement to now and a command to when it acts:
        # (t1, t0, speed, yaw rate) of each prediction step (from t0 to t1), and (t, steering, speed) of each command.
        self._motion: deque[tuple[float, float, float, float]] = deque()
        self._commands: deque[tuple[float, float, float]] = deque()
        self._integral = 0.0  # steering from the integral term (rad)
        self.ff_gain = self.p.ff_gain0  # learned curvature feed-forward (steering per 1/m)
        self.speed_trim = 0.0  # m/s added to the set speed for the wheels' shortfall
        self._set: tuple[float, float] | None = None  # (set speed, since when): is it steady?
        self._speed_t: float | None = None

    # --- tracker ------------------------------------------------------------------------------

    @staticmethod
    def _to_state(y: float, psi: float, x_m: float) -> np.ndarray:
        # Line through (x_m, y) with heading psi; perpendicular offset of the car from it.
        c0 = y - x_m * math.tan(psi)
        return np.array([c0 * math.cos(psi), psi])

    @staticmethod
    def _lateral_at(x: np.ndarray, x_m: float) -> float:
        d, psi = x
        return d / math.cos(psi) + x_m * math.tan(psi)

    @staticmethod
    def _moved(x: np.ndarray, s: float, dyaw: float, curvature: float = 0.0) -> np.ndarray:
        """The line state [d, psi] seen from the car after it drove ``s`` metres and turned
        ``dyaw``, the line bending by ``curvature`` along the way."""
        d, psi = x
        return np.array([d + s * math.sin(psi), psi + curvature * s - dyaw])

    def _predict(self, dt: float, v: float, yaw_rate: float) -> None:
        if self._x is None or dt <= 0:
            return
        s = v * dt
        psi = self._x[1]
        self._x = self._moved(self._x, s, yaw_rate * dt)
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
            self._restart(z)
            return True
        innovation = z - self._x
        if abs(innovation[0]) > self.p.gate_m or abs(innovation[1]) > self.p.gate_rad:
            # A new line (a lane change, a wrong track) persists; glare and paint do not: only a
            # run of rejected measurements that agree with each other restarts the track.
            last = self._rejected_z
            agree = last is not None and abs(z[0] - last[0]) <= self.p.gate_m and abs(z[1] - last[1]) <= self.p.gate_rad
            self._rejects = self._rejects + 1 if agree else 1
            self._rejected_z = z
            self.rejected += 1
            if self._rejects < self.p.max_rejects:
                return False
            self._restart(z)  # the track was wrong (or the car changed lanes): restart on the line
            self._prev_y = None
            self._integral = 0.0
            self._rejects, self._rejected_z = 0, None
            return True
        self._rejects = 0
        self._rejected_z = None
        r = np.diag(np.square(self.p.meas_std)) / max(confidence, 0.05)
        k = self._cov @ np.linalg.inv(self._cov + r)
        self._x = self._x + k @ innovation
        self._cov = (np.eye(2) - k) @ self._cov
        return True

    def _restart(self, z: np.ndarray) -> None:
        self._x = z
        self._cov = np.diag(np.square(self.p.meas_std))

    # --- control ------------------------------------------------------------------------------

    def update(
        self,
        t: float,
        observation: LineObservation | None,
        speed: float | None = None,
        yaw_rate: float | None = None,
        stamp: float | None = None,
    ) -> FollowCommand:
        """One control step at time ``t`` (s) with this frame's lines (None: no frame or no line).

        ``speed`` and ``yaw_rate`` are the car's measured motion (odometry); without them the
        last command is taken as what the car did. ``stamp`` is the frame's capture time (None:
        taken now).
        """
        p = self.p
        if not math.isfinite(t):
            raise ValueError(f"LaneFollower.update: time must be finite, got {t}")
        if self._t is not None and t < self._t:
            raise ValueError(f"LaneFollower.update: time went backwards ({t} < {self._t}); call reset()")
        if self._t is not None and t - self._t > p.max_gap_s:
            self.shift(t - self._t)  # 5 s of dead reckoning at 4 m/s is 20 m: the line is lost, then found far off
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        v = self._speed if speed is None else float(speed)
        w = v * math.tan(self._steer) / p.wheelbase_m if yaw_rate is None else float(yaw_rate)
        self._predict(dt, v, w)

        if dt > 0:
            self._remember(self._motion, t, (t, t - dt, v, w))
            self._yaw += w * dt
            self._dist += abs(v) * dt

        z = self._measurement(observation)
        if z is not None and stamp is not None and p.compensate and stamp < t:
            z = self._since(z, float(stamp), t, v, w)
        if z is not None and self._correct(z, observation.confidence):
            self._last_seen = t
            self._line_curvature()

        if self._x is None or self._last_seen is None:
            return self._command(0.0, self._rate_limit(0.0, dt), "waiting", None, None)

        age = t - self._last_seen
        # The state the command will meet at the wheels (now, without compensation).
        x_ctl = self._ahead(self._x, t, v, w) if p.compensate and p.actuation_latency_s > 0 else self._x
        y = self._lateral_at(x_ctl, p.lookahead_m)
        if self._prev_y is None or dt <= 0:
            self._dy = 0.0
        else:
            raw = (y - self._prev_y) / dt
            a = dt / (p.derivative_tau_s + dt)
            self._dy += a * (raw - self._dy)
        self._prev_y = y
        err = y - p.target_offset_m
        psi, curvature = float(x_ctl[1]), self._kappa
        v_ref = max(abs(v), p.min_speed)
        if abs(err) < p.integral_band_m and age <= p.hold_s:
            ds = abs(v) * dt
            self.ff_gain = min(max(self.ff_gain + p.ff_rate * err * curvature * ds, -p.max_ff_gain), p.max_ff_gain)
            if abs(curvature) < p.straight_curvature:
                bound = p.max_integral_steer
                self._integral = min(max(self._integral + p.ki * err * ds, -bound), bound)
        steer = p.kp * err + p.kh * psi + self.ff_gain * curvature + p.kd * self._dy / v_ref + self._integral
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
        if p.adapt_speed and speed is not None:
            speed_cmd = self._adapt_speed(t, speed_cmd, float(speed))
        return self._command(speed_cmd, steer, state, err, psi)

    def shift(self, step: float) -> None:
        """Move every time the follower keeps by ``step`` s: a clock jump (or a gap) is not time the
        car drove, so the filter, its integrals and the lost-line timers go on as before it."""
        if self._t is not None:
            self._t += step
        if self._last_seen is not None:
            self._last_seen += step
        if self._speed_t is not None:
            self._speed_t += step
        if self._set is not None:
            self._set = (self._set[0], self._set[1] + step)
        self._motion = deque((t1 + step, t0 + step, v, w) for t1, t0, v, w in self._motion)
        self._commands = deque((t + step, steer, speed) for t, steer, speed in self._commands)

    def _adapt_speed(self, t: float, set_speed: float, measured: float) -> float:
        """The command that gives ``set_speed`` at the wheels: it plus the learned shortfall."""
        p = self.p
        dt = 0.0 if self._speed_t is None else t - self._speed_t
        self._speed_t = t
        if self._set is None or abs(set_speed - self._set[0]) > 0.02:
            self._set = (set_speed, t)
        if set_speed < 1.0:
            return set_speed
        if t - self._set[1] >= p.speed_settle_s and measured >= (1.0 - p.speed_band) * set_speed:
            trim = self.speed_trim + p.speed_ki * (set_speed * (1.0 + p.speed_aim) - measured) * dt
            self.speed_trim = min(max(trim, 0.0), p.speed_headroom * set_speed)
        return set_speed + self.speed_trim

    # --- latency ------------------------------------------------------------------------------

    def _remember(self, history: deque, t: float, item: tuple) -> None:
        """Append ``item`` (its first field a time) and forget what is older than any use of it."""
        history.append(item)
        while history[0][0] < t - 0.5 - self.p.actuation_latency_s:  # longer than any useful delay
            history.popleft()

    def _since(self, z: np.ndarray, stamp: float, t: float, v: float, w: float) -> np.ndarray:
        """Measurement ``z`` taken at ``stamp``, moved to ``t`` along the motion of the steps since."""
        steps = [(max(t0, stamp), t1, vk, wk) for t1, t0, vk, wk in self._motion if t1 > stamp]
        start = steps[0][0] if steps else t
        if start > stamp:  # older than the history: the motion of the oldest step stands in
            steps.insert(0, (stamp, start, *(steps[0][2:] if steps else (v, w))))
        for a, b, vk, wk in steps:
            z = self._moved(z, vk * (b - a), wk * (b - a), self._curvature())
        return z

    def _curvature(self) -> float:
        return self._kappa

    def _line_curvature(self) -> None:
        """Update the line's curvature with the heading just measured (every 0.25 m or more)."""
        heading = float(self._x[1]) + self._yaw
        if self._heading_at is None:
            self._heading_at = (heading, self._dist)
            return
        h0, s0 = self._heading_at
        ds = self._dist - s0
        if ds >= 0.25:
            a = min(1.0, ds / self.p.curvature_m)
            self._kappa += a * ((heading - h0) / ds - self._kappa)
            self._heading_at = (heading, self._dist)

    def _ahead(self, x: np.ndarray, t: float, v: float, w: float) -> np.ndarray:
        """The state ``actuation_latency_s`` after ``t``, when a command sent now acts.

        Until then the wheels follow the commands already sent (each acts a latency after it was
        sent); the measured yaw rate ``w`` is what the oldest of them does now, so each later one
        adds the change of its curvature to it.
        """
        lat = self.p.actuation_latency_s
        wheelbase = self.p.wheelbase_m
        acting = self._acting(t - lat)
        acting = 0.0 if acting is None else acting[0]
        base = w - v * math.tan(acting) / wheelbase
        tau = t
        for tk, steer, _ in self._commands:
            if tk + lat <= t:
                continue
            dt = tk + lat - tau
            x = self._moved(x, v * dt, (base + v * math.tan(acting) / wheelbase) * dt, self._kappa)
            tau, acting = tk + lat, steer
        dt = t + lat - tau
        return self._moved(x, v * dt, (base + v * math.tan(acting) / wheelbase) * dt, self._kappa)

    def _acting(self, when: float) -> tuple[float, float] | None:
        """(steering, speed) of the command acting at the wheels at ``when`` (the last one sent by
        then; None before the first)."""
        acting = None
        for tk, steer, speed in self._commands:
            if tk > when + 1e-9:
                break
            acting = (steer, speed)
        return acting

    def _rate_limit(self, steer: float, dt: float) -> float:
        step = self.p.max_steering_rate * dt
        return float(np.clip(steer, self._steer - step, self._steer + step))

    def _command(self, speed, steer, state, err, psi) -> FollowCommand:
        self._speed, self._steer = speed, steer
        if self._t is not None:
            self._remember(self._commands, self._t, (self._t, steer, speed))
        return FollowCommand(speed, steer, state, err, psi)
