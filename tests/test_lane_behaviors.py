"""trees/track_racing.yaml end to end without Zenoh: the real loader, arbiter, clock and leaves,
a kinematic car, the simulator's camera on the shipped track world, and a synthetic LiDAR."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import py_trees
import pytest

from behaviors.proposals import Priority
from bridges.types import Image, Odometry, Scan
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from racetree.loader import load

TREE = Path(__file__).resolve().parents[1] / "trees" / "track_racing.yaml"
TICK = 0.02
N_BEAMS = 1081


class Rig:
    def __init__(self, laps: int | None = None):
        py_trees.blackboard.Blackboard.clear()
        spec = load(TREE)
        if laps is not None:
            for node in spec.root.iterate():
                if node.kind.name == "CountLaps":
                    node.params["laps"] = laps
        self.clock = SimClock()
        self.clock.set(0.0)
        self.arbiter = Arbiter(self.clock)
        self.events = Events(None, self.clock)
        self.tree = py_trees.trees.BehaviourTree(spec.build())
        self.tree.setup(timeout=5.0, clock=self.clock, arbiter=self.arbiter, events=self.events, profile=None)
        self.bb = py_trees.blackboard.Client(name="rig")
        for key in ("/sensors/image", "/sensors/odom", "/sensors/scan", "/sensors/scan_received"):
            self.bb.register_key(key=key, access=py_trees.common.Access.WRITE)

    def tick(self, t: float, image=None, odom=None, obstacle_at: float | None = None):
        """One service tick; ``obstacle_at`` puts a 10-beam object that far straight ahead."""
        self.clock.set(t)
        ranges = np.full(N_BEAMS, np.inf, np.float32)
        if obstacle_at is not None:
            ranges[N_BEAMS // 2 - 5 : N_BEAMS // 2 + 5] = obstacle_at
        self.bb.set("/sensors/scan", Scan(t, -math.radians(135), math.radians(270) / (N_BEAMS - 1), 0.05, 30.0, ranges))
        self.bb.set("/sensors/scan_received", t)
        if image is not None:
            self.bb.set("/sensors/image", image)
        if odom is not None:
            self.bb.set("/sensors/odom", odom)
        self.tree.tick()
        return self.arbiter.decide()


@pytest.fixture(scope="module")
def track():
    sim_world = pytest.importorskip("sim.world")
    sim_camera = pytest.importorskip("sim.camera")
    world = sim_world.load_world(sim_world.resolve_world("track"))
    return world, sim_camera.Camera(world, seed=4)


def _distance_to_left_line(world, x, y):
    """Distance from (x, y) to the own lane's left line (lane 1: the inner line)."""
    line = world.lane_lines[0]
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / np.maximum((ab**2).sum(axis=1), 1e-12), 0, 1)
    px, py = a[:, 0] + t * ab[:, 0], a[:, 1] + t * ab[:, 1]
    return float(np.hypot(px - x, py - y).min())


def test_follows_the_lane_and_stops_for_an_obstacle(track):
    world, cam = track
    rig = Rig()
    x, _, yaw = world.start
    offset = next(n.params["offset"] for n in load(TREE).root.iterate() if n.kind.name == "FollowLane")
    y = float(world.lane_lines[0][0, 1]) - (offset + 0.15)  # start 15 cm right of the running line
    speed = steer = 0.0
    rng = np.random.default_rng(0)
    decisions = []
    obstacle_x = None
    for k in range(int(7.0 / TICK)):
        t = k * TICK
        image = None
        if k % 2 == 0:  # 25 Hz camera, with the simulator's noise
            image = Image(t, cam.render(x, y, yaw, rng=rng))
        if obstacle_x is None and t >= 3.0:
            obstacle_x = x + 2.5  # a box appears 2.5 m ahead in the lane (the start straight is along x)
        gap = obstacle_x - x if obstacle_x is not None and t < 4.5 else None
        d = rig.tick(t, image, Odometry(t, x, y, yaw, speed, speed * math.tan(steer) / 0.325), gap)
        decisions.append((t, d, abs(_distance_to_left_line(world, x, y) - offset), gap))
        # Kinematic car with a first-order speed response (no instant 0 -> 4 m/s).
        speed += np.clip(d.speed - speed, -8.0 * TICK, 4.0 * TICK)
        steer = d.steering_angle
        x += speed * math.cos(yaw) * TICK
        y += speed * math.sin(yaw) * TICK
        yaw += speed * math.tan(steer) / 0.325 * TICK
    before = [d for t, d, *_ in decisions if 2.0 <= t < 3.0]
    assert all(d.priority == Priority.MISSION and d.reason.startswith("lane") for d in before)
    assert max(d.speed for d in before) == pytest.approx(4.0)
    # Safety stops the car once the box is within its stopping distance plus margin (~2.1 m at
    # 4 m/s), and the car never reaches it.
    stop_at = next(g for t, d, _, g in decisions if g is not None and d.priority == Priority.SAFETY)
    assert 1.5 < stop_at <= 2.5
    gaps = [g for *_, g in decisions if g is not None]
    assert min(gaps) > 0.2, f"came within {min(gaps):.2f} m of the obstacle"
    after = [d for t, d, *_ in decisions if t >= 5.5]
    assert all(d.priority == Priority.MISSION for d in after) and max(d.speed for d in after) > 3.0
    offsets = [off for _, _, off, _ in decisions]
    assert max(offsets) <= 0.16  # no overshoot beyond the start error
    assert max(off for t, _, off, _ in decisions if t > 2.0) < 0.05  # settled on the lane


def test_counts_laps_then_stops():
    rig = Rig(laps=2)
    radius, v = 12.0, 4.0
    circumference = 2 * math.pi * radius
    t = 0.0
    done_at = None
    lap_period = circumference / v
    for k in range(int(2.3 * lap_period / TICK)):
        t = k * TICK
        a = v * t / radius
        odom = Odometry(t, radius * math.sin(a), radius * (1 - math.cos(a)), a, v, v / radius)
        d = rig.tick(t, None, odom)
        if d.reason == "laps done" and done_at is None:
            done_at = t
    assert done_at == pytest.approx(2 * lap_period, abs=0.1)
    storage = py_trees.blackboard.Blackboard.storage
    assert storage["/mission/laps"] == 2
    assert storage["/mission/lap_times"] == pytest.approx([lap_period] * 2, abs=0.1)
    assert [e["lap"] for e in rig.events.recent if e["type"] == "lap"] == [1, 2]


def test_bad_camera_frames_are_dropped_and_counted():
    rig = Rig()
    follow = next(n for n in rig.tree.root.iterate() if n.name == "Follow lane")
    for k, pixels in enumerate([np.zeros((376, 672), np.uint8), np.zeros((376, 672, 3), np.float32)]):
        d = rig.tick(0.1 * (k + 1), Image(0.1 * (k + 1), pixels))
        assert d.priority == Priority.MISSION and d.speed == 0.0  # no line yet: waiting, stopped
    assert follow.bad_frames == 2 and follow.frames == 0
    assert "frame dropped" in follow.feedback_message


def test_stale_scan_is_an_obstacle():
    rig = Rig()
    rig.clock.set(1.0)
    rig.tree.tick()  # no scan ever written: fail safe
    assert rig.arbiter.decide().priority == Priority.SAFETY


@pytest.mark.slow
def test_one_lap_in_the_simulator_without_a_breach(tmp_path):
    """`racetree sim --world track --laps 1`: simulator and the real service (a subprocess) over
    Zenoh on loopback, camera noise on; one full lap of the 214 m start lane at the 4 m/s cap."""
    import json
    import subprocess
    import sys

    pytest.importorskip("sim.cli")
    root = Path(__file__).resolve().parents[1]
    report = tmp_path / "r.json"
    res = subprocess.run(
        [sys.executable, "-m", "sim", "--world", "track", "--laps", "1", "--seed", "5", "--quiet",
         "--max-time", "80", "--report", str(report)],
        cwd=root, capture_output=True, text=True, timeout=240,
    )
    assert report.exists(), res.stderr[-2000:]
    r = json.loads(report.read_text())
    assert r["completed"] and r["legs_completed"] == 1, r
    assert r["infractions"] == dict.fromkeys(r["infractions"], 0), r
    # The lane is 214.5 m: 53.6 s at 4 m/s is the floor; a standing start costs about 1 s.
    assert len(r["lap_times_s"]) == 1 and r["lap_times_s"][0] < 55.5, r


def test_the_right_line_is_followed_as_the_left_in_a_mirror():
    """``side: right`` (clockwise laps): a frame's lines swap sides and signs, and so does the
    steering, so the same follower keeps the right line at the offset."""
    from skills.lane import LaneEstimate

    def leaf(side):
        from types import SimpleNamespace

        from behaviors.lane import FollowLane

        py_trees.blackboard.Blackboard.clear()
        clock = SimClock()
        clock.set(0.0)
        arbiter = Arbiter(clock)
        f = FollowLane(name="f", side=side, offset=0.3)
        f.setup(clock=clock, arbiter=arbiter, events=Events(None, clock), profile=SimpleNamespace(actuation_latency_s=0.04))
        return f, clock, arbiter

    # The same scene seen by two cars, one the mirror of the other: left line 0.4 m away and
    # turning in (0.05 rad) for the one, right line 0.4 m away and turning in for the other.
    left, _, arb_l = leaf("left")
    right, _, arb_r = leaf("right")
    est_l = LaneEstimate(None, None, 1.0, None, (0.4, 0.05), (-0.65, 0.05))
    est_r = LaneEstimate(None, None, 1.0, None, (0.65, -0.05), (-0.4, -0.05))
    obs_l, obs_r = left._observation(est_l), right._observation(est_r)
    assert obs_r.left == pytest.approx(obs_l.left) and obs_r.right == pytest.approx(obs_l.right)
    for f, est in ((left, est_l), (right, est_r)):
        f.follower.update(0.0, f._observation(est), 2.0, 0.0)
        cmd = f.follower.update(0.02, f._observation(est), 2.0, 0.0)
        f.propose(cmd.speed, f.mirror * cmd.steering, 100, "test")
    assert arb_l.decide().steering_angle > 0.0  # the line is too far left: steer left
    assert arb_r.decide().steering_angle == pytest.approx(-arb_l.decide().steering_angle)
