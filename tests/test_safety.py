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
