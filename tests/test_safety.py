"""The LiDAR safety corridor and the ObstacleAhead leaf."""

import math

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.safety import ObstacleAhead
from bridges.types import Odometry, Scan
from racetree.clock import SimClock
from skills.safety import BeamDirections, corridor_clearance, corridor_returns, stopping_distance

ANGLES = np.linspace(-3 * math.pi / 4, 3 * math.pi / 4, 1081)


def wall_scan(distance_ahead: float, half_width: float = 0.1) -> np.ndarray:
    """Open space (inf) but for a post of the given half width straight ahead."""
    ranges = np.full(ANGLES.shape, np.inf, dtype=np.float32)
    hits = np.abs(distance_ahead * np.tan(ANGLES)) <= half_width
    hits &= np.abs(ANGLES) < math.pi / 2
    ranges[hits] = distance_ahead / np.cos(ANGLES[hits])
    return ranges


def test_stopping_distance_closed_form():
    assert stopping_distance(0.0) == 0.0
    assert stopping_distance(4.0, decel=8.0, latency=0.1) == pytest.approx(0.4 + 1.0)


def test_corridor_sees_post_ahead_and_ignores_side_and_invalid_returns():
    assert corridor_clearance(wall_scan(2.0), ANGLES, 0.25) == pytest.approx(2.0, abs=1e-6)
    side = np.full(ANGLES.shape, np.inf, dtype=np.float32)
    side[np.argmin(np.abs(ANGLES - math.pi / 2))] = 0.5  # a wall 0.5 m to the left
    assert corridor_clearance(side, ANGLES, 0.25) == math.inf
    junk = np.full(ANGLES.shape, np.nan, dtype=np.float32)
    junk[540] = 0.01  # below range_min: the driver's "no return"
    assert corridor_clearance(junk, ANGLES, 0.25, range_min=0.02) == math.inf
    assert corridor_clearance(wall_scan(2.0), ANGLES, 0.25, x_offset=0.3) == pytest.approx(2.3, abs=1e-6)
    assert corridor_clearance(np.full(ANGLES.shape, np.inf), ANGLES, 0.25) == math.inf


@pytest.fixture
def leaf():
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(100.0)
    node = ObstacleAhead(name="obstacle")
    node.setup(clock=clock)
    writer = py_trees.blackboard.Client(name="writer")
    for key in ("/sensors/scan", "/sensors/scan_received", "/sensors/odom"):
        writer.register_key(key, access=Access.WRITE)
    writer.set("/sensors/odom", None)
    return node, writer, clock


def tick(node):
    node.tick_once()
    return node.status


def test_obstacle_ahead_depends_on_speed(leaf):
    node, writer, _ = leaf
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, wall_scan(1.5)))
    writer.set("/sensors/scan_received", 100.0)
    writer.set("/sensors/odom", Odometry(100.0, 0, 0, 0, speed=0.5))
    assert tick(node) == Status.FAILURE  # 1.5 m is plenty at 0.5 m/s (reach max(1.0, 0.47) m)
    writer.set("/sensors/odom", Odometry(100.0, 0, 0, 0, speed=4.0))
    assert tick(node) == Status.SUCCESS  # at 4 m/s it needs 0.4 + 1.33 + 0.4 m


def test_clearing_needs_clear_s_of_free_corridor(leaf):
    node, writer, clock = leaf
    step = float(ANGLES[1] - ANGLES[0])
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), step, 0.02, 30.0, wall_scan(0.8)))
    writer.set("/sensors/scan_received", 100.0)
    assert tick(node) == Status.SUCCESS
    writer.set("/sensors/scan", Scan(100.1, float(ANGLES[0]), step, 0.02, 30.0, wall_scan(9.0)))
    clock.set(100.3)
    writer.set("/sensors/scan_received", 100.3)
    assert tick(node) == Status.SUCCESS and node.feedback_message.startswith("clearing")
    clock.set(100.6)
    writer.set("/sensors/scan_received", 100.6)
    assert tick(node) == Status.FAILURE


def test_single_noisy_beam_is_ignored(leaf):
    node, writer, _ = leaf
    ranges = np.full(ANGLES.shape, np.inf, dtype=np.float32)
    ranges[540] = 0.5
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, ranges))
    writer.set("/sensors/scan_received", 100.0)
    assert tick(node) == Status.FAILURE


def test_blind_is_unsafe_unless_configured(leaf):
    node, writer, clock = leaf
    writer.set("/sensors/scan", None)
    writer.set("/sensors/scan_received", None)
    assert tick(node) == Status.SUCCESS and node.feedback_message == "no fresh scan"
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, wall_scan(9.0)))
    writer.set("/sensors/scan_received", 100.0)
    assert tick(node) == Status.FAILURE
    clock.set(101.0)  # the scan is now 1 s old
    assert tick(node) == Status.SUCCESS and node.feedback_message == "no fresh scan"


def test_reach_is_held_while_stopped_so_the_car_does_not_creep(leaf):
    node, writer, clock = leaf
    step = float(ANGLES[1] - ANGLES[0])
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), step, 0.02, 30.0, wall_scan(1.4)))
    writer.set("/sensors/scan_received", 100.0)
    writer.set("/sensors/odom", Odometry(100.0, 0, 0, 0, speed=3.0))
    assert tick(node) == Status.SUCCESS  # reach at 3 m/s: 0.3 + 0.75 + 0.4 = 1.45 m
    for k in range(1, 20):  # stopped now (reach alone would shrink to 1.0 m); the post is 1.4 m ahead
        t = 100.0 + 0.1 * k
        clock.set(t)
        writer.set("/sensors/scan_received", t)
        writer.set("/sensors/odom", Odometry(t, 0, 0, 0, speed=0.0))
        assert tick(node) == Status.SUCCESS


def np_corridor_returns(ranges, angles, half_width, range_min=0.0, x_offset=0.0):
    """The previous numpy implementation, verbatim: the reference for the kernel."""
    r = np.asarray(ranges, dtype=np.float64)
    valid = np.isfinite(r) & (r >= range_min)
    r, a = r[valid], np.asarray(angles)[valid]
    x = r * np.cos(a) + x_offset
    y = r * np.sin(a)
    return x[(x > 0.0) & (np.abs(y) <= half_width)]


def test_corridor_matches_the_numpy_formulation_bit_for_bit_with_and_without_cached_directions():
    """Also: cos/sin over all beams, then the valid ones picked, equals cos/sin of the valid ones
    (numpy may use SIMD kernels for them: a value must not depend on the element's position)."""
    rng = np.random.default_rng(5)
    dirs = BeamDirections()
    for k in range(300):
        n = int(rng.choice([1081, 1080, 720, 17]))
        angles = ANGLES if n == 1081 else np.linspace(-2.3, 2.3, n)
        if k % 10 == 0:
            angles = angles.astype(np.float32)
        ranges = rng.uniform(0.0, 12.0, n).astype(np.float32 if k % 2 else np.float64)
        bad = rng.random(n) < rng.random()
        ranges[bad] = rng.choice([np.inf, np.nan, 0.01], bad.sum())
        if k % 4 == 1:
            ranges.flags.writeable = False  # a decoded scan's: float32, read-only, into the kernel as it is
        hw, rmin, xo = rng.uniform(0.05, 1.0), rng.choice([0.0, 0.02]), rng.choice([0.0, 0.27])
        want = np_corridor_returns(ranges, angles, hw, rmin, xo)
        for got in (corridor_returns(ranges, angles, hw, rmin, xo),
                    corridor_returns(ranges, angles, hw, rmin, xo, dirs.of(angles))):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_beam_directions_follow_the_angles():
    dirs = BeamDirections()
    a = np.linspace(-1.0, 1.0, 5)
    first = dirs.of(a)
    assert dirs.of(a.copy()) is first  # equal angles: kept
    a[2] = 0.5  # the caller's array changed in place: not stale
    np.testing.assert_array_equal(dirs.of(a)[0], np.cos(a))
    np.testing.assert_array_equal(dirs.of(ANGLES)[1], np.sin(ANGLES))


def test_obstacle_ahead_sees_a_scan_of_another_lidar(leaf):
    node, writer, _ = leaf
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, wall_scan(9.0)))
    writer.set("/sensors/scan_received", 100.0)
    assert tick(node) == Status.FAILURE
    narrow = np.linspace(-0.5, 0.5, 101)  # a different field of view: the cached directions are not reused
    ranges = np.full(narrow.shape, np.inf, dtype=np.float32)
    ranges[45:56] = 0.6 / np.cos(narrow[45:56])
    writer.set("/sensors/scan", Scan(100.0, float(narrow[0]), float(narrow[1] - narrow[0]), 0.02, 30.0, ranges))
    assert tick(node) == Status.SUCCESS


# --- the corridor along the arc the car will drive -----------------------------------------------

def circles_scan(circles, outside=(), angles=ANGLES, x_offset=0.0) -> np.ndarray:
    """A scan of posts ``circles`` [(cx, cy, r)] seen from outside and walls ``outside`` [(cx, cy, r)]
    that enclose the LiDAR (a curve's outer wall), in the car's frame, LiDAR at (x_offset, 0)."""
    c, s = np.cos(angles), np.sin(angles)
    ranges = np.full(angles.shape, np.inf)
    for cx, cy, r in [*circles, *outside]:
        ox, oy = x_offset - cx, -cy
        b = ox * c + oy * s
        disc = b * b - (ox * ox + oy * oy - r * r)
        ok = disc >= 0
        root = np.sqrt(np.where(ok, disc, 0.0))
        t = np.where(-b - root > 0, -b - root, -b + root)  # the near root, or the far one from inside
        hit = ok & (t > 0)
        ranges = np.where(hit, np.minimum(ranges, t), ranges)
    return ranges.astype(np.float32)


def on_arc(radius: float, s: float) -> tuple[float, float]:
    """The point s metres along a left arc of ``radius`` from the car's origin."""
    return radius * math.sin(s / radius), radius * (1.0 - math.cos(s / radius))


def test_arc_corridor_sees_a_post_on_the_curve_that_the_straight_one_misses():
    from skills.safety import arc_corridor_returns
    px, py = on_arc(1.5, 1.0)  # (0.93, 0.32): beyond a 0.25 m straight corridor
    ranges = circles_scan([(px, py, 0.05)])
    assert corridor_clearance(ranges, ANGLES, 0.25) == math.inf
    s = arc_corridor_returns(ranges, ANGLES, 0.25, 1 / 1.5)
    assert len(s) >= 3 and s.min() == pytest.approx(1.0 - 0.05, abs=0.03)
    # the same post mirrored is on a right-hand arc
    mirrored = circles_scan([(px, -py, 0.05)])
    assert arc_corridor_returns(mirrored, ANGLES, 0.25, -1 / 1.5).min() == pytest.approx(0.95, abs=0.03)
    assert len(arc_corridor_returns(mirrored, ANGLES, 0.25, 1 / 1.5)) == 0  # not on the left arc


def test_arc_corridor_ignores_the_outer_wall_of_the_curve_it_follows():
    from skills.safety import arc_corridor_returns
    radius = 1.5
    wall = circles_scan([], outside=[(0.0, radius, radius + 0.5)])  # outer wall 0.5 m outside the arc
    straight = corridor_clearance(wall, ANGLES, 0.25)
    assert straight == pytest.approx(math.sqrt(2.0 ** 2 - 1.75 ** 2), abs=0.02)  # the straight one: a wall at 0.97 m
    assert len(arc_corridor_returns(wall, ANGLES, 0.25, 1 / radius)) == 0
    # nor does it reach behind the car: a wall circle all round, half a turn is the end
    assert len(arc_corridor_returns(wall, ANGLES, 0.25, 1 / 0.6)) == 0


def test_arc_corridor_with_zero_curvature_is_the_straight_one_bit_for_bit():
    from skills.safety import arc_corridor_returns
    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.0, 5.0, ANGLES.shape).astype(np.float32)
    want = corridor_returns(ranges, ANGLES, 0.3, 0.02, 0.27)
    assert arc_corridor_returns(ranges, ANGLES, 0.3, 0.0, 0.02, 0.27).tobytes() == want.tobytes()
    # and a huge radius agrees with it to the millimetre
    got = arc_corridor_returns(ranges, ANGLES, 0.3, 1e-5, 0.02, 0.27)
    assert len(got) == len(want) and np.allclose(np.sort(got), np.sort(want), atol=1e-3)


def test_arc_curvature_is_tan_steering_over_wheelbase_and_slow_speed_brakes_to_the_stop_zone():
    from skills.safety import arc_curvature, slow_speed
    assert arc_curvature(0.34) == pytest.approx(math.tan(0.34) / 0.325)
    assert arc_curvature(-0.2, 0.5) == pytest.approx(-math.tan(0.2) / 0.5)
    assert slow_speed(2.5, 0.5, 1.0, 0.3) == pytest.approx(2.0)  # sqrt(2 * 1 * 2)
    assert slow_speed(0.52, 0.5, 1.0, 0.3) == 0.3  # the floor
    assert slow_speed(0.2, 0.5, 1.0, 0.3) == 0.3  # inside the stop zone already: the floor


@pytest.fixture
def arc_leaf():
    from racetree.arbiter import Arbiter
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(100.0)
    arbiter = Arbiter(clock)
    node = ObstacleAhead(name="obstacle", arc="path", half_width=0.25, distance=0.5, margin=0.4, slow_zone=1.0,
                         slow_decel=1.0, slow_speed=0.3)
    node.setup(clock=clock, arbiter=arbiter)
    writer = py_trees.blackboard.Client(name="writer")
    for key in ("/sensors/scan", "/sensors/scan_received", "/sensors/odom", "/sensors/pose", "/mission/path"):
        writer.register_key(key, access=Access.WRITE)
    writer.set("/sensors/odom", Odometry(100.0, 0, 0, 0, speed=0.0))
    writer.set("/sensors/scan_received", 100.0)
    writer.set("/sensors/pose", Odometry(100.0, 2.0, 1.0, 0.0))  # the car at (2, 1) heading +x
    # a left arc of radius 1.5 from the car, as the route
    writer.set("/mission/path", np.array([(2.0 + x, 1.0 + y) for x, y in (on_arc(1.5, s) for s in np.linspace(0, 3, 31))]))
    return node, writer, clock, arbiter


def put_scan(writer, ranges):
    writer.set("/sensors/scan", Scan(100.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, ranges))


def test_obstacle_ahead_follows_the_path_arc(arc_leaf):
    node, writer, _, arbiter = arc_leaf
    assert "pose" in node.keys_used() and "pose" not in ObstacleAhead(name="s").keys_used()
    px, py = on_arc(1.5, 0.45)
    put_scan(writer, circles_scan([(px, py, 0.05)]))  # a post on the route's curve, inside the stop zone
    assert tick(node) == Status.SUCCESS
    k = node.read("obstacle")[1]
    assert 1 / 1.5 * 0.8 < k < 1 / 1.5 * 1.2  # pure pursuit's arc to the path is the path's own
    node.blocked_until = -math.inf  # forget the hysteresis
    put_scan(writer, circles_scan([], outside=[(0.0, 1.5, 2.0)]))  # only the curve's outer wall
    assert tick(node) == Status.FAILURE
    writer.set("/mission/path", None)  # no route: the straight corridor, which sees that wall
    put_scan(writer, circles_scan([], outside=[(0.0, 1.5, 1.6)]))  # 0.1 m outside the arc's band
    assert tick(node) == Status.SUCCESS


def test_obstacle_in_the_slow_zone_limits_the_speed_and_lets_the_mission_steer(arc_leaf):
    from behaviors.proposals import Priority, Proposal
    node, writer, clock, arbiter = arc_leaf
    px, py = on_arc(1.5, 1.3)
    put_scan(writer, circles_scan([(px, py, 0.05)]))  # 1.25 m along the arc: beyond the 0.5 m stop zone
    assert tick(node) == Status.FAILURE and node.feedback_message.startswith("slowing")
    arbiter.propose(Proposal(2.5, 0.2, int(Priority.MISSION), "following route", "follow"))
    d = arbiter.decide()
    assert d.source == "follow" and d.steering_angle == 0.2
    assert d.speed == pytest.approx(math.sqrt(2 * 1.0 * (1.25 - 0.5)), abs=0.05)
    put_scan(writer, circles_scan([]))
    assert tick(node) == Status.FAILURE
    assert arbiter.decide().speed < 2.5  # held for clear_s (a flickering return does not flicker it)
    clock.set(100.6)
    writer.set("/sensors/scan_received", 100.6)
    assert tick(node) == Status.FAILURE
    arbiter.propose(Proposal(2.5, 0.2, int(Priority.MISSION), "following route", "follow"))
    assert arbiter.decide().speed == 2.5  # clear for clear_s: the limit is withdrawn


def test_beam_directions_trust_only_a_read_only_array_they_matched():
    from bridges.types import _angles

    dirs = BeamDirections()
    frozen = _angles(-2.0, 0.004, 1001)  # a scan's angles: read-only, one array per LiDAR
    first = dirs.of(frozen)
    assert dirs.of(frozen) is first
    np.testing.assert_array_equal(first[0], np.cos(frozen))
    mine = np.linspace(-1.0, 1.0, 5)  # a writable array is compared every time
    dirs.of(mine)
    mine[2] = 0.5
    np.testing.assert_array_equal(dirs.of(mine)[0], np.cos(mine))
    assert dirs.of(frozen)[0].tobytes() == first[0].tobytes()


def _arc_reference(r, cos_a, sin_a, half_width, range_min, x_offset, k):
    """The arc corridor as the kernel computed it before it skipped hypot for returns surely off
    the ring: hypot for every return."""
    radius = 1.0 / k
    abs_r = abs(radius)
    sign = 1.0 if k > 0 else -1.0
    out = np.empty(r.shape[0])
    n = 0
    for i in range(r.shape[0]):
        ri = r[i]
        if not (math.isfinite(ri) and ri >= range_min):
            continue
        x = ri * cos_a[i] + x_offset
        dy = ri * sin_a[i] - radius
        if abs(math.hypot(x, dy) - abs_r) > half_width:
            continue
        swept = (sign * (math.atan2(dy, x) + sign * 0.5 * math.pi)) % (2.0 * math.pi)
        if 0.0 < swept <= math.pi:
            out[n] = swept * abs_r
            n += 1
    return out[:n].copy()


def test_arc_corridor_is_bit_for_bit_the_hypot_for_every_return_formulation():
    """Returns right at the ring's edges too (where the squared-distance bounds must not decide)."""
    from numba import njit

    from skills.safety import arc_corridor_returns

    reference = njit(_arc_reference)
    rng = np.random.default_rng(8)
    dirs = BeamDirections()
    cos_a, sin_a = dirs.of(ANGLES)
    hits = 0
    for trial in range(300):
        k = float(rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-5.9, 0.6))
        hw, rmin, xo = float(rng.uniform(0.05, 1.0)), float(rng.choice([0.0, 0.02])), float(rng.choice([0.0, 0.27]))
        ranges = rng.uniform(0.0, 12.0, len(ANGLES))
        if trial % 2:  # put returns on the ring's edges: |(x, y) - (0, R)| = |R| +- hw
            edge = abs(1.0 / k) + rng.choice([-hw, hw], len(ANGLES)) * (1.0 + rng.normal(0.0, 1e-12, len(ANGLES)))
            # solve |(r cos + xo, r sin - R)| = edge for r >= 0
            b = 2.0 * (xo * cos_a - sin_a / k)
            c = xo * xo + 1.0 / (k * k) - edge * edge
            disc = b * b - 4.0 * c
            ok = disc >= 0
            ranges[ok] = np.maximum(0.0, (-b[ok] + np.sqrt(disc[ok])) / 2.0)
        ranges = ranges.astype(np.float32 if trial % 3 == 0 else np.float64)
        bad = rng.random(len(ANGLES)) < 0.1
        ranges[bad] = np.nan
        if trial % 6 == 3:
            ranges.flags.writeable = False  # float32 and read-only, as a decoded scan
        want = reference(np.asarray(ranges, dtype=np.float64), cos_a, sin_a, hw, rmin, xo, k)
        got = arc_corridor_returns(ranges, ANGLES, hw, k, rmin, xo, dirs.of(ANGLES))
        assert got.tobytes() == want.tobytes()
        hits += len(want)
    assert hits > 20000  # the edges are hit, not only missed


def test_corridor_stats_are_the_numpy_reductions_obstacle_ahead_made():
    """One pass gives what count_nonzero, min and sort-and-index gave, ties, empty and NaN included."""
    from skills.safety import corridor_stats

    rng = np.random.default_rng(5)
    for trial in range(400):
        s = rng.uniform(0.0, 3.0, int(rng.integers(0, 30)))
        if trial % 5 == 0 and len(s):
            s[rng.integers(0, len(s), 3)] = s[0]  # ties
        if trial % 37 == 0 and len(s):
            s[-1] = math.nan
        reach = float(rng.uniform(0.5, 2.0))
        slow_reach = reach + float(rng.choice([0.0, 1.0]))
        k = int(rng.integers(1, 5))
        hits, nearest, slow_n, kth = corridor_stats(s, reach, slow_reach, k)
        assert hits == int(np.count_nonzero(s <= reach))
        want = float(s.min()) if len(s) else math.inf
        assert nearest == want or (math.isnan(want) and math.isnan(nearest))
        slow = np.sort(s[s <= slow_reach])
        assert slow_n == len(slow)
        assert kth == (float(slow[k - 1]) if len(slow) >= k else math.inf)
    with pytest.raises(ValueError):
        corridor_stats(np.zeros(3, dtype=np.float32), 1.0, 1.0, 3)
