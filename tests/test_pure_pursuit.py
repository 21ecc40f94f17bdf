"""Pure pursuit on a bicycle model: tracking a circle, a straight line, and reaching the goal."""

import math

import numpy as np
import pytest

from skills.pure_pursuit import PurePursuit


def simulate(pp, path, pose, speed, steps, dt=0.02):
    x, y, yaw = pose
    log = []
    for _ in range(steps):
        cmd = pp.step(path, x, y, yaw, speed)
        log.append(cmd)
        if cmd.goal_reached:
            break
        x += speed * math.cos(yaw) * dt
        y += speed * math.sin(yaw) * dt
        yaw += speed / pp.wheelbase * math.tan(cmd.steering) * dt
    return (x, y, yaw), log


def test_tracks_a_circle():
    radius = 3.0
    th = np.linspace(0, 2 * math.pi * 0.999, 400)
    circle = np.column_stack([radius * np.cos(th), radius * np.sin(th)])  # counter-clockwise
    pp = PurePursuit(lookahead=0.9)
    # start 0.3 m outside the circle, heading along it
    (x, y, _), log = simulate(pp, circle, (radius + 0.3, 0.0, math.pi / 2), 2.0, 700)
    errors = np.array([abs(c.cross_track_error) for c in log])
    assert errors[0] == pytest.approx(0.3, abs=1e-3)
    settled = errors[150:600]  # after 3 s
    assert settled.max() < 0.06
    steer = np.array([c.steering for c in log[150:600]])
    # steady state: pure pursuit steers a bit more than atan(L / R) because it cuts inside
    assert steer.mean() == pytest.approx(math.atan(0.325 / radius), rel=0.15)
    assert abs(math.hypot(x, y) - radius) < 0.1


def test_cross_track_sign_and_goal_reached_on_a_line():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    pp = PurePursuit(lookahead=0.9, speed_gain=0.2)
    cmd = pp.step(line, 1.0, 0.5, 0.0, 1.0)
    assert cmd.cross_track_error == pytest.approx(0.5)  # left of the path is positive
    assert cmd.steering < 0  # steer right, back to the line
    assert pp.lookahead_for(1.0) == pytest.approx(1.1)
    (x, y, _), log = simulate(pp, line, (0.0, -0.4, 0.2), 2.0, 1000)
    assert log[-1].goal_reached
    assert x == pytest.approx(10.0, abs=0.35) and abs(y) < 0.1


def test_does_not_cut_a_hairpin_and_bidirectional():
    hairpin = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.6], [0.0, 0.6]])
    pp = PurePursuit(lookahead=0.9)
    cmd = pp.step(hairpin, 1.0, 0.0, 0.0)
    assert cmd.target[1] == pytest.approx(0.0) and cmd.target[0] > 1.0  # ahead on the first leg
    both = PurePursuit(lookahead=0.9, bidirectional=True)
    cmd = both.step(np.array([[0.0, 0.0], [10.0, 0.0]]), 5.0, 0.0, math.pi)
    assert cmd.target[0] == pytest.approx(4.1)  # the reversed line, driving towards x = 0
    with pytest.raises(ValueError):
        PurePursuit(lookahead=0)
