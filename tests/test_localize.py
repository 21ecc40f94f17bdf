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


class ManualClock:
    """A clock the test sets; ``sim`` says which schedule the leaf follows."""

    def __init__(self, sim: bool):
        self.sim = sim
        self.t = 0.0

    def now(self) -> float:
        return self.t


def board(*keys):
    w = py_trees.blackboard.Client(name="writer")
    for key in keys:
        w.register_key(key, access=Access.WRITE)
        w.set(key, None)
    return w


KEYS = ("/sensors/scan", "/sensors/odom", "/sensors/initialpose", "/sensors/pose", "/sensors/pose_received")


def drive(node, clock, w, caster, ticks, first=0, car_pose=None, sleep=0.0):
    """Tick ``node`` at 50 Hz from tick ``first`` while the car drives +x at 0.5 m/s from (2, 3),
    scans at 25 Hz; ``car_pose(k)`` says whether the car's own pose comes with tick k's scan.
    Returns per tick the pose the leaf left on the board, the truth, and the tick's CPU time."""
    out = []
    for k in range(first, first + ticks):
        t = 0.02 * k
        clock.t = t
        x, y, yaw = 2.0 + 0.5 * t, 3.0, 0.0
        w.set("/sensors/odom", Odometry(t, x - 2.0, 0.0, 0.0, 0.5))
        if k % 2 == 0:
            w.set("/sensors/scan", Scan(t, ANGLE_MIN, ANGLE_INC, 0.06, 10.0, scan_at(caster, x, y, yaw)))
            if car_pose is not None and car_pose(k):
                w.set("/sensors/pose", Odometry(t, x, y, yaw, 0.5, 0.0, "map"))
                w.set("/sensors/pose_received", t)
        t0 = time.thread_time()  # CPU of this thread: what the tick itself computed, not waits for the GIL
        node.tick_once()
        cpu = time.thread_time() - t0
        assert node.status == Status.FAILURE  # it never decides
        out.append((node.read("pose"), (x, y, yaw), cpu))
        time.sleep(sleep)
    return out


def ready(node):
    for _ in range(500):  # the worker builds its filter first
        if node.worker.mcl is not None:
            return
        time.sleep(0.01)
    raise AssertionError(node.worker.error)


def test_wall_clock_tracks_from_a_wrong_start_without_blocking_the_tick(room):
    occ, path = room
    py_trees.blackboard.Blackboard.clear()
    clock = ManualClock(sim=False)
    node = Localize(name="loc", map=str(path), start=[2.3, 3.3], start_yaw=0.05, particles=1000)
    node.setup(clock=clock)
    w = board(*KEYS)
    try:
        ready(node)
        # the worker gets 4 ms between ticks, as it would beside a real tick
        run = drive(node, clock, w, RayCaster(occ, 10.0), 200, sleep=0.004)
        errors = [math.hypot(p.x - x, p.y - y) for p, (x, y, _), _ in run[100:]]
        assert node.worker.updates >= 5 and node.mode == "mcl"
        assert np.mean(errors) < 0.12, (np.mean(errors), node.feedback_message)
        assert node.read("pose_received") is not None and node.read("pose").frame_id == "map"
        # an update takes tens of ms; the tick that hands over scans and reads the pose does not wait for it
        per_update = node.worker.cpu_s / node.worker.updates
        slowest = max(cpu for _, _, cpu in run[1:])
        assert slowest < 0.25 * per_update, (slowest, per_update)
        # an initial pose restarts the filter there, with the spread its covariance gives
        cov = np.zeros(36)
        cov[0] = cov[7] = 0.04
        cov[35] = 0.01
        w.set("/sensors/initialpose", Pose(5.0, 3.0, 5.0, 1.0, "map", cov))
        node.tick_once()
        assert node.read("pose").x == pytest.approx(3.0) and node.read("pose").y == pytest.approx(5.0)
        def cloud_there():  # the worker restarts the filter when it next takes work, within 2 s
            return np.hypot(*(node.worker.mcl.particles[:, :2].mean(axis=0) - (3.0, 5.0))) < 0.1

        for _ in range(200):
            if cloud_there():
                break
            time.sleep(0.01)
        assert cloud_there()
        spread = node.worker.mcl.particles[:, :2]
        assert 0.1 < spread[:, 0].std() < 0.3  # 0.2 m from the covariance, not start_std's 0.3
    finally:
        node.shutdown()
    assert node.worker is None


def test_sim_clock_updates_on_a_fixed_schedule_and_repeats_bit_for_bit(room):
    """On the simulated clock the estimate of a scan is applied sim_latency later whatever the
    worker's speed: two runs, one with the tick racing ahead, give the same poses."""
    occ, path = room
    caster = RayCaster(occ, 10.0)
    runs = []
    for sleep in (0.0, 0.005):
        py_trees.blackboard.Blackboard.clear()
        clock = ManualClock(sim=True)
        node = Localize(name="loc", map=str(path), start=[2.3, 3.3], start_yaw=0.05, particles=500,
                        sim_period=0.1, sim_latency=0.06)
        node.setup(clock=clock)
        w = board(*KEYS)
        try:
            runs.append(drive(node, clock, w, caster, 150, sleep=sleep))
            assert node.worker.updates == 30  # one every 0.1 s for 3 s, none skipped
        finally:
            node.shutdown()
    a, b = ([(p.x, p.y, p.yaw) for p, _, _ in run] for run in runs)
    assert a == b
    err = [math.hypot(p.x - x, p.y - y) for p, (x, y, _), _ in runs[0][75:]]
    assert np.mean(err) < 0.12
    # until the first estimate is due (0.06 s) the pose is the start moved on by the odometry
    first = [p for p, _, _ in runs[0][:3]]
    for k, p in enumerate(first):
        assert (p.x, p.y, p.yaw) == pytest.approx(compose((2.3, 3.3, 0.05), (0.01 * k, 0.0, 0.0)), abs=1e-12)
    assert runs[0][3][0].x != pytest.approx(compose((2.3, 3.3, 0.05), (0.03, 0.0, 0.0))[0], abs=1e-6)


def test_the_car_pose_passes_through_the_filter_takes_over_without_it_and_hands_back(room):
    occ, path = room
    py_trees.blackboard.Blackboard.clear()
    clock = ManualClock(sim=True)
    node = Localize(name="loc", map=str(path), particles=500, handover_s=0.2)
    node.setup(clock=clock)
    w = board(*KEYS)
    caster = RayCaster(occ, 10.0)
    try:
        # nothing to start from: no pose written
        drive(node, clock, w, caster, 1, car_pose=lambda k: False)
        assert node.read("pose") is None and node.mode == "waiting" and "initial pose" in node.feedback_message
        # the car's pose: on the board as it came, the filter idle
        run = drive(node, clock, w, caster, 50, first=1, car_pose=lambda k: True)
        assert node.mode == "car" and node.worker.updates == 0
        assert all(p.stamp == round(0.02 * (k - k % 2), 9) for k, (p, _, _) in enumerate(run[1:], start=2))
        # the car's filter stops at tick 51: 0.2 s later the service's filter takes over from its last pose
        run = drive(node, clock, w, caster, 150, first=51, car_pose=lambda k: False)
        took = next(k for k, (p, _, _) in enumerate(run, start=51) if p.stamp == round(0.02 * k, 9))
        assert 0.2 <= 0.02 * took - 1.0 <= 0.24
        err = [math.hypot(p.x - x, p.y - y) for p, (x, y, _), _ in run[took - 51:]]
        assert max(err) < 0.1 and node.worker.updates > 5 and node.mode == "mcl"
        # and it hands back as soon as the car's pose returns
        run = drive(node, clock, w, caster, 2, first=201, car_pose=lambda k: True)
        assert node.mode == "car" and run[-1][0].stamp == round(0.02 * 202, 9) and run[-1][0].frame_id == "map"
    finally:
        node.shutdown()


class EventSink:
    def __init__(self):
        self.events = []

    def emit(self, kind, **fields):
        self.events.append({"type": kind, **fields})


def test_bad_odometry_a_bad_initial_pose_and_a_malformed_scan_are_dropped_not_fatal(room):
    _, path = room
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    sink = EventSink()
    node = Localize(name="loc", map=str(path), particles=200)
    node.setup(clock=clock, events=sink)
    try:
        w = board(*KEYS)
        w.set("/sensors/odom", Odometry(0.0, math.nan, 0.0, 0.0))
        w.set("/sensors/scan", Scan(0.0, ANGLE_MIN, ANGLE_INC, 0.06, 10.0, np.ones(N_BEAMS, dtype=np.float32)))
        w.set("/sensors/initialpose", Pose(0.0, 2.0, math.inf, 0.0, "map"))
        node.tick_once()
        assert node.feedback_message == "odometry not finite: skipped" and node.read("pose") is None
        assert sink.events[-1]["type"] == "initial_pose_rejected" and "finite" in sink.events[-1]["reason"]
        w.set("/sensors/initialpose", Pose(0.0, 2.0, 3.0, 0.0, "odom"))
        node.tick_once()
        assert sink.events[-1]["type"] == "initial_pose_rejected" and "'odom'" in sink.events[-1]["reason"]
        assert node.mode == "waiting"
        job = node.worker.submit(0.0, np.empty(0, dtype=np.float32), 0.0, 0.01, (0.0, 0.0, 0.0))
        assert node.worker.result(job) is None and "non-empty" in node.worker.error
        assert node.worker._thread.is_alive()
        # a good one starts the filter there
        w.set("/sensors/odom", Odometry(0.0, 0.0, 0.0, 0.0))
        w.set("/sensors/initialpose", Pose(0.0, 2.0, 3.0, 0.0, "map"))
        node.tick_once()
        assert node.mode == "mcl" and (node.read("pose").x, node.read("pose").y) == (2.0, 3.0)
        assert [e["type"] for e in sink.events[-2:]] == ["initial_pose", "localizing"]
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


def test_an_initialpose_over_zenoh_restarts_the_service_filter_there(room, tmp_path, router_endpoint, client):
    """RViz's "2D Pose Estimate" as the ros2dds bridge puts it: geometry_msgs/PoseWithCovarianceStamped
    CDR (written by rosbags, not by bridges.cdr) on the key ``initialpose``."""
    import json

    from bridges import cdr
    from racetree.loader import load
    from tests.test_cdr import T, _header, _pose, ros_bytes
    from tests.test_service_zenoh import Collector, start_service, wait_for

    _, path = room
    tree = tmp_path / "tree.yaml"
    tree.write_text(f"""
root:
  type: Selector
  name: Root
  memory: false
  children:
    - {{type: Localize, map: {path}, particles: 200}}
    - {{type: Stop, priority: idle}}
""")
    py_trees.blackboard.Blackboard.clear()
    events = Collector(client, "racetree/events", json.loads)
    service, thread = start_service(load(tree), router_endpoint)
    try:
        assert "initialpose" in service.sensors
        client.put("odom", cdr.ODOMETRY.encode(Odometry(0.0, 1.0, 0.5, 0.2)))
        client.put("initialpose", b"\x00\x01\x00\x00garbage")  # dropped and counted, never a crash
        cov = np.zeros(36)
        cov[0] = cov[7] = 0.25  # RViz's defaults: 0.5 m, 0.26 rad
        cov[35] = 0.06853892326654787
        msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=_header("map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(3.0, 2.5, 1.0), covariance=cov))
        client.put("initialpose", ros_bytes(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"))
        taken = wait_for(lambda: [e for e in events.items if e["type"] == "initial_pose"])[0]
        assert (taken["x"], taken["y"], taken["yaw"]) == (3.0, 2.5, 1.0) and taken["std"] == [0.5, 0.5, 0.262]
        pose = wait_for(lambda: py_trees.blackboard.Blackboard.get("/sensors/pose"))
        assert (pose.x, pose.y, pose.yaw, pose.frame_id) == pytest.approx((3.0, 2.5, 1.0, "map"))
        counts = wait_for(lambda: (c := service.inbox.summary().get("initialpose", {})).get("dropped") == 1 and c)
        assert counts["received"] == 1
        assert any(e["type"] == "sensor_dropped" and e["channel"] == "initialpose" for e in events.items)
    finally:
        service.stop()
        thread.join(timeout=5)


@pytest.mark.slow
def test_two_no_pose_runs_of_one_seed_give_the_same_run(tmp_path):
    """`racetree sim --no-pose`: the service localizes itself on a worker, yet the run is a function
    of the seed (the filter's schedule is fixed in simulated time). Two runs side by side, so one
    worker is slower than the other."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from sim.testing import box_world

    root = Path(__file__).resolve().parents[1]
    world = box_world(tmp_path / "room")  # 10 x 6 m, start (2, 3) facing +x
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        out.mkdir()
        cmd = [sys.executable, "-m", "racetree", "sim", "--world", str(world), "--goals", "8.5,2.6825", "--no-pose",
               "--seed", "3", "--max-time", "9", "--quiet", "--report", str(out / "report.json"),
               "--trace", str(out / "trace.csv"), "--events", str(out / "events.jsonl")]
        runs.append((out, subprocess.Popen(cmd, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
    results = []
    for out, proc in runs:
        _, err = proc.communicate(timeout=180)
        assert (out / "report.json").exists(), err[-3000:]
        report = json.loads((out / "report.json").read_text())
        for wall in ("wall_time_s", "realtime_factor"):
            del report[wall]
        # the poses and the filter's schedule; not its CPU time nor how long the tick waited for it (wall)
        loc = [{k: v for k, v in e.items() if k not in ("wall", "waits", "waited_ms", "cpu_ms_per_update")}
               for line in (out / "events.jsonl").read_text().splitlines()
               if (e := json.loads(line))["type"] in ("localization", "localizing")]
        results.append((report, (out / "trace.csv").read_text(), loc))
    (report, trace, loc), (report2, trace2, loc2) = results
    assert report["legs_completed"] >= 1 and loc[0]["type"] == "localizing" and loc[-1]["updates"] >= 35
    assert report2 == report and trace2 == trace
    # the service may tick a clock or two past the run's end before it is stopped
    end = report["sim_time_s"]
    assert [e for e in loc2 if e["t"] < end] == [e for e in loc if e["t"] < end]
