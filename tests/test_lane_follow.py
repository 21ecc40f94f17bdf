import math

import numpy as np
import pytest

from skills.lane_follow import FollowParams, LaneFollower, LineObservation

LANE_W = 1.05


class StraightLane:
    """A kinematic bicycle on a straight lane along world X; the left line at Y = 0."""

    def __init__(self, y0: float, heading: float = 0.0, wheelbase: float = 0.325):
        self.x, self.y, self.th, self.L = 0.0, y0, heading, wheelbase

    def step(self, speed: float, steer: float, dt: float) -> None:
        self.x += speed * math.cos(self.th) * dt
        self.y += speed * math.sin(self.th) * dt
        self.th += speed * math.tan(steer) / self.L * dt

    def line_at(self, line_y: float, x_m: float = 0.6) -> tuple[float, float]:
        """(lateral y at x_m ahead, heading) of the world line Y = line_y in the car frame."""
        y = (line_y - self.y - x_m * math.sin(self.th)) / math.cos(self.th)
        return (y, -self.th)

    def observe(self, left=True, right=True) -> LineObservation:
        return LineObservation(
            self.line_at(0.0) if left else None,
            self.line_at(-LANE_W) if right else None,
        )


def _run(car, follower, seconds, dt=0.02, frame_every=2, observe=None, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    t = 0.0
    cmd = follower.update(t, car.observe())
    for k in range(int(seconds / dt)):
        car.step(cmd.speed, cmd.steering, dt)
        t += dt
        obs = None
        if k % frame_every == 0:
            obs = observe(t, car) if observe else car.observe()
            if obs is not None and noise and obs.left is not None:
                obs = LineObservation((obs.left[0] + rng.normal(0, noise), obs.left[1] + rng.normal(0, noise / 2)), obs.right)
        cmd = follower.update(t, obs)
        out.append((t, car.y, car.th, cmd))
    return out


@pytest.mark.parametrize("speed", [1.5, 4.0])
@pytest.mark.parametrize("start_offset", [-0.3, 0.3])
def test_step_response_settles_without_overshoot(speed, start_offset):
    # Target: left line 0.5 m to the left, i.e. car at Y = -0.5. Start 0.3 m off.
    p = FollowParams(speed=speed)
    car = StraightLane(y0=-0.5 + start_offset)
    trace = _run(car, LaneFollower(p), seconds=6.0)
    ys = np.array([y for _, y, _, _ in trace])
    ts = np.array([t for t, *_ in trace])
    err = ys + 0.5
    # Never crosses to the other side of the target by more than 3 cm (no overshoot) ...
    overshoot = max(0.0, -np.sign(start_offset) * err.min() if start_offset > 0 else err.max())
    assert overshoot < 0.03, f"overshoot {overshoot:.3f} m"
    # ... stays inside the lane (left line Y=0, right Y=-1.05, car half-width ~0.15 m) ...
    assert ys.max() < -0.15 and ys.min() > -LANE_W + 0.15
    # ... and settles: within 3 cm after 2.5 s x (4 m/s / speed) of travel-equivalent time.
    settle_t = 10.0 / speed
    assert np.all(np.abs(err[ts > settle_t]) < 0.03), f"residual {np.abs(err[ts > settle_t]).max():.3f}"
    assert all(c.state in ("tracking", "holding") for *_, c in trace)


@pytest.mark.parametrize("rate", [3.0, 50.0])
def test_steering_limit_and_rate_limit(rate):
    p = FollowParams(speed=3.0, max_steering_rate=rate)
    car = StraightLane(y0=-0.5 + 0.45, heading=0.5)
    trace = _run(car, LaneFollower(p), seconds=3.0)
    steer = np.array([c.steering for *_, c in trace])
    assert np.abs(steer).max() <= p.max_steering + 1e-12
    assert np.abs(np.diff(steer)).max() <= rate * 0.02 + 1e-9
    if rate > 10:
        assert np.abs(steer).max() == pytest.approx(p.max_steering)  # the angle limit is hit
    else:
        assert np.abs(np.diff(steer)).max() == pytest.approx(rate * 0.02)  # the rate limit is hit


def test_noisy_measurements_keep_the_car_in_lane():
    car = StraightLane(y0=-0.5)
    trace = _run(car, LaneFollower(), seconds=8.0, noise=0.05, seed=1)
    ys = np.array([y for _, y, _, _ in trace])
    assert np.abs(ys + 0.5).max() < 0.15


def test_brief_dropout_is_held_then_slow_then_stop_then_resume():
    p = FollowParams(speed=2.0, hold_s=0.3, stop_after_s=1.0)
    car = StraightLane(y0=-0.5)

    def observe(t, c):
        if 1.0 < t < 1.25 or 3.0 < t < 5.0:
            return None
        return c.observe()

    trace = _run(car, LaneFollower(p), seconds=6.0, observe=observe)
    by_t = {round(t, 2): c for t, _, _, c in trace}
    # Brief (0.25 s) dropout: full speed, estimate held.
    for t in (1.1, 1.2, 1.24):
        assert by_t[t].speed == pytest.approx(2.0) and by_t[t].state == "holding"
        assert by_t[t].offset_error == pytest.approx(0.0, abs=0.05)
    # Longer: slowing between hold_s and stop_after_s, then stopped.
    assert by_t[3.5].state == "slowing" and 0 < by_t[3.5].speed < 2.0
    assert by_t[3.3].speed > by_t[3.6].speed
    assert by_t[4.2].state == "stopped" and by_t[4.2].speed == 0.0
    # Line back: resumes at full speed.
    assert by_t[5.5].state in ("tracking", "holding") and by_t[5.5].speed == pytest.approx(2.0)
    ys = np.array([y for _, y, _, _ in trace])
    assert np.abs(ys + 0.5).max() < 0.1


def test_right_line_stands_in_for_a_missing_left_line():
    car = StraightLane(y0=-0.2)
    trace = _run(car, LaneFollower(), seconds=5.0, observe=lambda t, c: c.observe(left=False))
    assert abs(trace[-1][1] + 0.5) < 0.03
    assert trace[-1][3].state in ("tracking", "holding")


def test_neighbour_line_outlier_is_gated_and_counted():
    car = StraightLane(y0=-0.5)
    follower = LaneFollower()

    def observe(t, c):
        if abs(t - 2.0) < 0.03:  # one frame reports the next lane's line as the left line
            y, psi = c.line_at(LANE_W)
            return LineObservation((y, psi), None)
        return c.observe()

    trace = _run(car, follower, seconds=3.0, observe=observe)
    assert follower.rejected >= 1
    ys = np.array([y for _, y, _, _ in trace])
    assert np.abs(ys + 0.5).max() < 0.02


def test_persistent_jump_restarts_the_track():
    follower = LaneFollower(FollowParams(max_rejects=3))
    for k in range(5):
        follower.update(0.05 * k, LineObservation((0.5, 0.0), None), speed=0.0, yaw_rate=0.0)
    for k in range(5, 12):
        cmd = follower.update(0.05 * k, LineObservation((1.4, 0.0), None), speed=0.0, yaw_rate=0.0)
        if k < 7:
            assert cmd.offset_error == pytest.approx(0.0, abs=0.01)  # gated: still the old line
    assert cmd.offset_error == pytest.approx(0.9, abs=0.05)


def test_no_line_yet_waits_stopped():
    cmd = LaneFollower().update(0.0, None)
    assert cmd.state == "waiting" and cmd.speed == 0.0 and cmd.steering == 0.0


def test_bad_time_and_malformed_lines():
    f = LaneFollower()
    f.update(1.0, LineObservation((0.5, 0.0), None))
    with pytest.raises(ValueError, match="backwards"):
        f.update(0.5, None)
    with pytest.raises(ValueError, match="finite"):
        f.update(float("nan"), None)
    cmd = f.update(1.2, LineObservation((float("nan"), 0.0), None))
    assert f.rejected == 1 and cmd.state == "holding"


def test_from_lane_estimate():
    from skills.lane import LaneEstimate

    est = LaneEstimate(((0, 300), (200, 180)), None, 0.8, (300, 144), (0.55, 0.05), None)
    obs = LineObservation.from_estimate(est)
    assert obs.left == (0.55, 0.05) and obs.right is None and obs.confidence == 0.8


# --- latency compensation, curvature, trim and speed (issue 16) -------------------------------


def _delayed_run(delay, actuation, compensate, seconds=4.0, y0=-0.8, speed_gain=1.0, steer_trim=0.0):
    """StraightLane with a camera (30 Hz) whose frames arrive ``delay`` s after capture, carrying
    their capture stamp, and commands that act ``actuation`` s after they are sent; physics in
    5 ms steps, ticks every 20 ms. Returns (lateral errors per tick, the follower, commands)."""
    car = StraightLane(y0=y0)
    f = LaneFollower(FollowParams(compensate=compensate, actuation_latency_s=actuation))
    queue, frames, acting = [], [], (0.0, 0.0)
    next_frame, v, errs, cmds = 0.0, 0.0, [], []
    for k in range(int(seconds / 0.02)):
        t = 0.02 * k
        for j in range(4 if k else 0):
            tt = t - 0.02 + 0.005 * j
            while queue and queue[0][0] <= tt + 1e-9:
                acting = queue.pop(0)[1]
            if tt + 1e-9 >= next_frame:
                frames.append((next_frame + delay, next_frame, car.observe()))
                next_frame += 1 / 30
            v = speed_gain * acting[0]
            car.step(v, acting[1] + steer_trim, 0.005)
        obs = stamp = None
        while frames and frames[0][0] <= t + 1e-9:
            _, stamp, obs = frames.pop(0)
        cmd = f.update(t, obs, v, v * math.tan(acting[1] + steer_trim) / car.L, stamp)
        queue.append((t + actuation, (cmd.speed, cmd.steering)))
        errs.append(car.y + 0.5)
        cmds.append(cmd)
    return np.array(errs), f, cmds


def test_a_delayed_frame_moved_to_now_matches_a_fresh_one():
    # Driving at 4 m/s, heading 0.1 rad towards the line: a frame 80 ms old, with its stamp, is
    # the line where the car was; moved along the motion since, it is the line of now.
    fresh, late = LaneFollower(FollowParams(compensate=True)), LaneFollower(FollowParams(compensate=True))
    car = StraightLane(y0=-0.6, heading=0.1)
    history = []
    for k in range(10):
        t = 0.02 * k
        history.append((t, car.observe()))
        a = fresh.update(t, history[-1][1], 4.0, 0.0)
        old = [obs for ts, obs in history if ts <= t - 0.08 + 1e-9]
        b = late.update(t, old[-1] if old else None, 4.0, 0.0, t - 0.08 if old else None)
        car.step(4.0, 0.0, 0.02)
    assert b.offset_error == pytest.approx(a.offset_error, abs=0.002)
    assert b.heading == pytest.approx(a.heading, abs=1e-6)
    uncompensated = LaneFollower(FollowParams(compensate=False))
    for k in range(10):
        c = uncompensated.update(0.02 * k, history[max(0, k - 4)][1], 4.0, 0.0, 0.02 * max(0, k - 4))
    assert abs(c.offset_error - a.offset_error) > 0.02  # 32 cm driven at 0.1 rad: 3 cm off


def test_compensation_keeps_the_step_response_at_120_ms():
    # The gains are those of a loop without delay: compensated, 120 ms of camera delay and 40 ms
    # of actuation leave the step response as it was; uncompensated, it overshoots by 10 cm.
    ideal, _, _ = _delayed_run(0.0, 0.0, True)
    comp, _, _ = _delayed_run(0.12, 0.04, True)
    nocomp, _, _ = _delayed_run(0.12, 0.04, False)
    assert ideal.max() < 0.015 and comp.max() < 0.015
    assert nocomp.max() > 0.08


def test_a_steering_trim_is_integrated_out_on_a_straight():
    errs, f, _ = _delayed_run(0.06, 0.04, True, seconds=12.0, y0=-0.5, steer_trim=-0.01)
    assert abs(errs[-50:]).max() < 0.01
    assert f._integral == pytest.approx(0.01, abs=0.003)


def test_the_speed_loop_makes_up_for_slow_wheels():
    errs, f, cmds = _delayed_run(0.06, 0.04, True, seconds=6.0, y0=-0.5, speed_gain=0.95)
    assert cmds[-1].speed * 0.95 == pytest.approx(4.0 * 1.005, rel=0.003)  # aims 0.5 % over
    assert cmds[-1].speed <= 4.0 * 1.1
    # No measured speed (nothing to learn from): the set speed.
    assert LaneFollower().update(0.0, LineObservation((0.5, 0.0), None)).speed == 4.0


def _tracking(speed: float = 4.0, **params) -> LaneFollower:
    f = LaneFollower(FollowParams(speed=speed, **params))
    for k in range(100):  # 2 s on a straight line 0.5 m to the left, as the follower wants it
        f.update(k * 0.02, LineObservation((0.5, 0.0), None, 0.6), speed=speed, yaw_rate=0.0)
    return f


def test_a_clock_jump_moved_out_of_the_follower_is_not_time_passing():
    """A simulator reset (the service calls FollowLane.clock_jumped), then the clock stepping
    forward again: no 5 s of dead reckoning, no lost line, no fresh start losing the trims."""
    f = _tracking()
    trim, ff = f.speed_trim, f.ff_gain
    f.shift(-5.0)  # the clock ran back 5 s
    back = f.update(1.98 - 5.0 + 0.02, None, speed=4.0, yaw_rate=0.0)
    assert back.state == "tracking" and back.speed > 3.0
    # forward again, unannounced (the sim clock cannot tell it from ticks): a gap past max_gap_s
    fwd = f.update(2.02, None, speed=4.0, yaw_rate=0.0)
    assert fwd.state == "tracking" and fwd.speed > 3.0 and abs(fwd.steering) < 0.05, fwd
    assert f.speed_trim == pytest.approx(trim, abs=0.005) and f.ff_gain == pytest.approx(ff, abs=0.005)  # two ticks on
    # without the gap rule the same step is 5 s without a line: the car stops
    g = _tracking(max_gap_s=math.inf)
    assert g.update(1.98 + 5.0, None, speed=4.0, yaw_rate=0.0).state == "stopped"
