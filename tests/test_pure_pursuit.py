"""Pure pursuit on a bicycle model: tracking a circle, a straight line, and reaching the goal."""

import math

import numpy as np
import pytest

from skills.pure_pursuit import PurePursuit
from skills.trajectory import clean_polyline, nearest_point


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


# --- the numba crossing search against the array formulation it replaced, bit for bit --------------
def _circle_hits(a, b, c, r):
    """The previous implementation, verbatim: crossing parameters of segments a->b with circle (c, r)."""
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


def np_step(pp, path, x, y, yaw, speed):
    """PurePursuit.step as it was (numpy arrays throughout)."""
    pts = clean_polyline(path)
    car = np.array([x, y], dtype=float)
    near = nearest_point(pts, car)
    i = near.segment
    seg = pts[i + 1] - pts[i]
    cross = seg[0] * (y - near.point[1]) - seg[1] * (x - near.point[0])
    cte = math.copysign(near.distance, cross) if near.distance > 0 else 0.0
    goal_dist = float(np.hypot(*(pts[-1] - car)))
    goal_reached = goal_dist <= pp.goal_tolerance and i == len(pts) - 2
    hits = _circle_hits(pts[i:-1], pts[i + 1:], car, pp.lookahead_for(speed))
    hits[0][hits[0] < near.t] = np.nan
    ahead = np.where(np.isfinite(hits).any(axis=1))[0]
    if len(ahead):
        k = ahead[0]
        t = np.nanmax(hits[k])
        target = pts[i + k] + t * (pts[i + k + 1] - pts[i + k])
    else:
        target = pts[-1]
    dx, dy = target - car
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    ld2 = lx * lx + ly * ly
    curvature = 2.0 * ly / ld2 if ld2 > 1e-12 else 0.0
    steering = max(-pp.max_steering, min(pp.max_steering, math.atan(pp.wheelbase * curvature)))
    return steering, target, cte, bool(goal_reached), i


def test_step_matches_the_array_formulation_bit_for_bit():
    rng = np.random.default_rng(11)
    pp = PurePursuit(lookahead=0.4, speed_gain=0.3, max_lookahead=1.5)
    checked = 0
    for k in range(300):
        n = int(rng.integers(2, 40))
        heading = np.cumsum(rng.normal(0, rng.choice([0.05, 0.6]), n))
        step = rng.choice([0.05, 0.3]) * rng.exponential(1.0, n) + 1e-3
        path = np.cumsum(np.column_stack([step * np.cos(heading), step * np.sin(heading)]), axis=0)
        path += rng.uniform(-20, 20, 2)
        if k % 5 == 0:
            path = np.round(path, 1)  # grid points: exact tangencies and ties
        for _ in range(8):
            x, y = path[rng.integers(n)] + rng.normal(0, rng.choice([0.0, 0.05, 0.5, 3.0]), 2)
            yaw, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0, 4)
            try:
                want = np_step(pp, path, x, y, yaw, speed)
            except ValueError:
                continue
            cmd = pp.step(path, x, y, yaw, speed)
            got = (cmd.steering, cmd.target, cmd.cross_track_error, cmd.goal_reached, cmd.segment)
            assert got[0].hex() == want[0].hex() and got[2].hex() == want[2].hex()
            assert [v.hex() for v in map(float, got[1])] == [v.hex() for v in map(float, want[1])]
            assert got[3:] == want[3:]
            checked += 1
    assert checked > 2000


def test_a_cleaned_path_gives_the_same_command_without_cleaning_it_again():
    rng = np.random.default_rng(3)
    pp = PurePursuit(0.325, 0.6, 0.3, 1.5)
    for _ in range(50):
        path = np.cumsum(rng.normal(0.0, 0.5, (12, 2)), axis=0)
        path[4] = path[3]  # a duplicate the cleaning drops
        x, y, yaw, v = *rng.normal(0.0, 1.0, 2), float(rng.uniform(-3, 3)), float(rng.uniform(0, 3))
        a = pp.step(path, x, y, yaw, v)
        b = pp.step(clean_polyline(path), x, y, yaw, v, cleaned=True)
        assert (a.steering.hex(), a.cross_track_error.hex(), a.goal_reached, a.segment) == \
               (b.steering.hex(), b.cross_track_error.hex(), b.goal_reached, b.segment)
        assert a.target.tobytes() == b.target.tobytes()


def test_steering_alone_is_the_commands_steering_bit_for_bit():
    rng = np.random.default_rng(3)
    for _ in range(300):
        pts = clean_polyline(np.cumsum(rng.normal(size=(int(rng.integers(2, 60)), 2)), axis=0))
        pp = PurePursuit(0.325, float(rng.uniform(0.3, 3.0)), float(rng.uniform(0.0, 0.5)), 3.0, 0.34)
        x, y, yaw, speed = rng.normal() * 3, rng.normal() * 3, float(rng.uniform(-4, 4)), float(rng.uniform(0, 3))
        assert pp.steering(pts, x, y, yaw, speed).hex() == pp.step(pts, x, y, yaw, speed, cleaned=True).steering.hex()
    # a path it cannot hand straight to its kernels (float32) goes through step
    f32 = np.array([[0.0, 0.0], [2.0, 1.0]], dtype=np.float32)
    assert PurePursuit().steering(f32, 0.0, 0.0, 0.0) == PurePursuit().step(f32, 0.0, 0.0, 0.0, cleaned=True).steering


def test_follow_step_is_the_step_by_step_geometry_bit_for_bit():
    """FollowPath's one-call geometry against slice_by_arc, nearest_point, PurePursuit.step and
    heading_range as FollowPath called them; a degenerate pursuit slice is left to those (ok False)."""
    from skills.pure_pursuit import follow_step
    from skills.trajectory import (
        _unwrapped_range,
        arc_lengths,
        heading_range,
        is_degenerate,
        slice_by_arc,
    )

    rng = np.random.default_rng(2)
    pp = PurePursuit(0.325, 0.4, 0.3, 1.5, 0.34, 0.3)
    fallbacks = 0
    for trial in range(600):
        n = int(rng.integers(2, 70))
        path = np.cumsum(rng.normal(size=(n, 2)) * rng.uniform(0.05, 1.0), axis=0)
        if trial % 10 == 0:
            path[1:] = path[0] + 1e-12 * trial  # a route of zero length
        cum = arc_lengths(path)
        progress = float(rng.uniform(-0.5, cum[-1] + 0.5)) if trial % 3 else 0.0
        x, y = (path[rng.integers(0, n)] + rng.normal(size=2) * 0.3).tolist()
        yaw, speed, reach = float(rng.uniform(-4, 4)), float(rng.uniform(-1, 3)), 1.0 + float(rng.uniform(0, 3))
        ok, s, remaining, to_end, d, cross, tx, ty, steps = follow_step(
            path, cum, progress, x, y, 1.5, float(pp.lookahead_for(speed)), 1.0, reach)
        lo = max(0.0, progress - 1.0)
        w = slice_by_arc(path, lo, min(float(cum[-1]), progress + 3.0), cum)
        s0 = progress if is_degenerate(w) else lo + nearest_point(clean_polyline(w), (x, y)).arc_length
        w2 = slice_by_arc(path, max(0.0, s0 - 0.5), min(float(cum[-1]), s0 + 1.5 + 2.0), cum)
        if is_degenerate(w2):
            assert not ok
            fallbacks += 1
            continue
        assert ok and s.hex() == s0.hex() and remaining.hex() == (float(cum[-1]) - s0).hex()
        assert to_end.hex() == float(np.hypot(path[-1][0] - x, path[-1][1] - y)).hex()
        cmd = pp.step(clean_polyline(w2), x, y, yaw, speed, cleaned=True)
        assert (math.copysign(d, cross) if d > 0 else 0.0).hex() == cmd.cross_track_error.hex()
        assert pp._steer(tx - x, ty - y, yaw).hex() == cmd.steering.hex()
        turn = float(_unwrapped_range(np.arctan2(steps[:, 1], steps[:, 0]))) if len(steps) >= 2 else 0.0
        ahead = slice_by_arc(path, max(0.0, s0 - 1.0), min(cum[-1], s0 + reach), cum)
        assert turn.hex() == heading_range(ahead, 1e-6).hex()
    assert 0 < fallbacks < 100
