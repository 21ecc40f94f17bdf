"""Localize: the service's own MCL on a worker thread; the tick gets a fresh pose without waiting for it."""

import math
import time

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.localize import Localize
from bridges.types import Odometry, Pose, Scan
from racetree.clock import SimClock
from skills.localization import compose, relative_motion
from skills.maps import OccupancyMap, save_map
from skills.raycast import RayCaster

N_BEAMS = 1081
ANGLE_MIN, ANGLE_INC = -3 * math.pi / 4, 1.5 * math.pi / (N_BEAMS - 1)
REL = ANGLE_MIN + ANGLE_INC * np.arange(N_BEAMS)


def test_relative_motion_and_compose_are_inverse():
    a, b = (1.0, 2.0, 0.5), (1.5, 2.7, 1.1)
    d = relative_motion(a, b)
    np.testing.assert_allclose(compose(a, d), b, atol=1e-12)
    assert relative_motion((0, 0, math.pi / 2), (0, 1, math.pi / 2)) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


@pytest.fixture
def room(tmp_path):
    """An L-shaped 8 x 6 m room with a pillar: enough structure for the filter to be sure."""
    occ = np.ones((130, 170), dtype=bool)
    occ[5:125, 5:165] = False
    occ[60:125, 100:165] = True  # the L
    occ[30:40, 40:50] = True  # a pillar
    m = OccupancyMap.from_grid(occ, 0.05)
    save_map(m, tmp_path / "room.yaml")
    return m, tmp_path / "room.yaml"


def scan_at(caster, x, y, yaw, lidar_x=0.27):
    mount = np.tile([lidar_x, 0.0], (N_BEAMS, 1))
    return caster.cast_rigid(x, y, yaw, mount, REL).astype(np.float32)


def test_localize_tracks_a_driven_pose_from_a_wrong_start_without_blocking_the_tick(room):
    occ, path = room
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    node = Localize(name="loc", map=str(path), start=[2.3, 3.3], start_yaw=0.05, particles=1000)
    node.setup(clock=clock)
    w = py_trees.blackboard.Client(name="writer")
    for key in ("/sensors/scan", "/sensors/odom", "/sensors/initialpose"):
        w.register_key(key, access=Access.WRITE)
        w.set(key, None)
    caster = RayCaster(occ, 10.0)
    # the car really starts at (2.0, 3.0), heading +x, and drives at 0.5 m/s; odometry starts at 0
    x, y, yaw = 2.0, 3.0, 0.0
    slowest, errors = 0.0, []
    try:
        for k in range(200):
            t = 0.02 * k
            clock.set(t)
            x = 2.0 + 0.5 * t
            w.set("/sensors/odom", Odometry(t, x - 2.0, 0.0, 0.0, 0.5))
            if k % 2 == 0:
                w.set("/sensors/scan", Scan(t, ANGLE_MIN, ANGLE_INC, 0.06, 10.0, scan_at(caster, x, y, yaw)))
            t0 = time.thread_time()  # CPU of this thread: what the tick itself computed, not waits for the GIL
            node.tick_once()
            slowest = max(slowest, time.thread_time() - t0)
            assert node.status == Status.FAILURE  # it never decides
            pose = node.read("pose")
            if pose is not None and k > 100:
                errors.append(math.hypot(pose.x - x, pose.y - y))
            time.sleep(0.004)  # the worker gets its time, as it would beside a real tick
        assert node.worker.updates >= 5
        assert errors and np.mean(errors) < 0.12, (np.mean(errors), node.feedback_message)
        assert node.read("pose_received") is not None and node.read("pose").frame_id == "map"
        # an update takes tens of ms; the tick that hands over scans and reads the pose does not wait for it
        per_update = node.worker.cpu_s / node.worker.updates
        assert slowest < 0.25 * per_update, (slowest, per_update)
        # an initial pose restarts the filter there
        w.set("/sensors/initialpose", Pose(5.0, 3.0, 5.0, 1.0))
        node.tick_once()
        assert node.worker.latest() is None  # the old estimate is dropped at once
        for _ in range(200):
            centre = node.worker.mcl.particles[:, :2].mean(axis=0)
            if np.hypot(*(centre - (3.0, 5.0))) < 0.1:
                break
            time.sleep(0.01)
        assert np.hypot(*(centre - (3.0, 5.0))) < 0.1
    finally:
        node.shutdown()
    assert node.worker is None


def test_bad_odometry_is_skipped_and_a_malformed_scan_dropped_by_the_worker_not_fatal(room):
    _, path = room
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    node = Localize(name="loc", map=str(path), start=[2.0, 3.0], particles=200)
    node.setup(clock=clock)
    try:
        w = py_trees.blackboard.Client(name="writer")
        for key in ("/sensors/scan", "/sensors/odom"):
            w.register_key(key, access=Access.WRITE)
        w.set("/sensors/odom", Odometry(0.0, math.nan, 0.0, 0.0))
        w.set("/sensors/scan", Scan(0.0, ANGLE_MIN, ANGLE_INC, 0.06, 10.0, np.ones(N_BEAMS, dtype=np.float32)))
        node.tick_once()
        assert node.feedback_message == "odometry not finite: skipped" and node.scan_stamp is None
        node.worker.submit(0.0, np.empty(0, dtype=np.float32), 0.0, 0.01, (0.0, 0.0, 0.0))
        for _ in range(100):
            if node.worker.error:
                break
            time.sleep(0.01)
        assert "non-empty" in node.worker.error
        assert node.worker._thread.is_alive()
    finally:
        node.shutdown()


def test_no_pose_withholds_only_the_pose_and_changes_no_other_draw():
    from sim.engine import SimConfig, Simulation
    from sim.world import load_world, resolve_world
    world = load_world(resolve_world("city"))
    runs = {}
    for enabled in (True, False):
        sim = Simulation(world, SimConfig(seed=4, camera_enabled=False, pose_enabled=enabled))
        samples = sim.start() + sim.advance(0.5)
        runs[enabled] = samples
    assert any(s.channel == "pose" for s in runs[True]) and not any(s.channel == "pose" for s in runs[False])
    scans = {k: [s.value.ranges for s in v if s.channel == "scan"] for k, v in runs.items()}
    assert len(scans[True]) == len(scans[False]) and all(
        np.array_equal(a, b) for a, b in zip(scans[True], scans[False], strict=True))


def test_sim_cli_has_no_pose():
    import argparse

    from sim.cli import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--no-pose"]).no_pose and not parser.parse_args([]).no_pose
