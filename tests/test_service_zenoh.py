"""The service over real Zenoh on loopback: goals from a third-party CLI, bad input, lockstep, stop."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import py_trees
import pytest

from bridges import cdr
from bridges.types import Image, Scan
from racetree.loader import load
from racetree.profile import Profile
from racetree.service import Service, channels_read
from tests.conftest import zenoh_session

TREE = """
name: test
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Go
      memory: false
      children:
        - type: HaveGoals
        - type: ConstantDrive
          speed: 1.25
          steering_angle: 0.1
    - type: Stop
      priority: idle
      reason: no goals
"""


# The same tree behind a safety branch that reads the LiDAR (and odometry, for the speed).
SCAN_TREE = TREE.replace("""  children:
    - type: Sequence
      name: Go""", """  children:
    - type: Sequence
      name: Safety
      memory: false
      children:
        - type: ObstacleAhead
        - type: Stop
          priority: safety
          reason: obstacle
    - type: Sequence
      name: Go""", 1)


def wait_for(predicate, timeout=5.0, every=0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError("condition not met in time")


@pytest.fixture
def tree_spec(tmp_path):
    path = tmp_path / "tree.yaml"
    path.write_text(textwrap.dedent(TREE))
    return load(path)


def start_service(spec, endpoint, clock="wall", tick_hz=50.0):
    profile = Profile(name="test", clock=clock, tick_hz=tick_hz)
    profile.zenoh.mode = "peer"
    service = Service(spec, profile, name="svc", connect=[endpoint])
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    return service, thread


@pytest.fixture
def running(tree_spec, router_endpoint):
    service, thread = start_service(tree_spec, router_endpoint)
    yield service
    service.stop()
    thread.join(timeout=5)


@pytest.fixture
def running_scan(tmp_path, router_endpoint):
    path = tmp_path / "scan_tree.yaml"
    path.write_text(textwrap.dedent(SCAN_TREE))
    service, thread = start_service(load(path), router_endpoint)
    yield service
    service.stop()
    thread.join(timeout=5)


class Collector:
    def __init__(self, session, key, decode):
        self.items = []
        self.sub = session.declare_subscriber(key, lambda s: self.items.append(decode(s.payload.to_bytes())))


def status(client):
    replies = [r for r in client.get("racetree/status", timeout=2.0) if r.ok is not None]
    assert replies, "no status reply"
    return json.loads(replies[0].ok.payload.to_bytes())


ZENOH_CLI = shutil.which("zenoh", path=str(Path(sys.executable).parent))


@pytest.mark.skipif(ZENOH_CLI is None, reason="zenoh-cli (the `zenoh` command) is not installed in this venv")
def test_goal_from_third_party_cli_reaches_blackboard_and_status(running, router_endpoint, client):
    zenoh_cli = ZENOH_CLI
    subprocess.run([zenoh_cli, "--mode", "client", "--connect", router_endpoint, "put", "-k", "racetree/goals",
                    "-v", '{"goals": [[1, 2]]}'], check=True, timeout=30, capture_output=True)
    st = wait_for(lambda: (s := status(client))["goals"] == [[1.0, 2.0]] and s)
    assert st["goals_version"] == 1 and st["state"] == "running"
    assert py_trees.blackboard.Blackboard.get("/mission/goals") == [(1.0, 2.0)]
    # and the tree acted on it: the drive branch now wins
    wait_for(lambda: status(client)["drive"]["source"] == "ConstantDrive")


def test_malformed_goals_are_rejected_on_events_and_mission_goes_on(running, client):
    events = Collector(client, "racetree/events", json.loads)
    time.sleep(0.2)
    client.put("racetree/goals", '{"goals": [[5, 6]]}')
    wait_for(lambda: status(client)["goals"] == [[5.0, 6.0]])
    bad = {
        "not json": "not JSON",
        '{"goals": [[1, 2, 3]]}': "goal 0 must be [x, y]",
        '{"goals": [[NaN, 1]]}': "NaN is not a valid coordinate",
        json.dumps({"goals": [[0, 0]] * 500}): "too many goals: 500",
    }
    for payload in bad:
        client.put("racetree/goals", payload)
    rejected = wait_for(lambda: (r := [e for e in events.items if e["type"] == "goal_rejected"]) and len(r) == 4 and r)
    for event, reason in zip(rejected, bad.values(), strict=True):
        assert reason in event["reason"]
    st = status(client)
    assert st["goals"] == [[5.0, 6.0]] and st["goals_rejected"] == 4 and st["state"] == "running"
    ticks = st["ticks"]["count"]
    wait_for(lambda: status(client)["ticks"]["count"] > ticks + 5)  # still ticking
    client.put("racetree/goals", '{"goals": [[7, 8]], "mode": "append"}')
    wait_for(lambda: status(client)["goals"] == [[5.0, 6.0], [7.0, 8.0]])


def test_corrupt_sensor_message_is_dropped_and_counted(running_scan, client):
    events = Collector(client, "racetree/events", json.loads)
    time.sleep(0.2)
    client.put("scan", b"\x00\x01\x00\x00 definitely not a LaserScan")
    wait_for(lambda: status(client)["sensors"].get("scan", {}).get("dropped") == 1)
    scan = Scan(1.0, -2.35, 0.0044, 0.02, 30.0, np.full(1081, 5.0, np.float32))
    client.put("scan", cdr.SCAN.encode(scan))
    st = wait_for(lambda: (s := status(client))["sensors"]["scan"]["received"] == 1 and s)
    assert "not a valid sensor_msgs/msg/LaserScan" in st["sensors"]["scan"]["last_error"]
    assert st["state"] == "running"
    dropped = wait_for(lambda: [e for e in events.items if e["type"] == "sensor_dropped"])
    assert dropped[0]["channel"] == "scan"
    got = wait_for(lambda: py_trees.blackboard.Blackboard.get("/sensors/scan"))
    assert len(got.ranges) == 1081


def test_only_the_sensors_the_tree_reads_are_subscribed(running_scan, client):
    """SCAN_TREE reads the LiDAR and odometry: camera frames put on the car's key never reach it."""
    assert running_scan.sensors == ("scan", "odom")
    image = cdr.IMAGE.encode(Image(1.0, np.zeros((376, 672, 3), np.uint8)))
    scan = cdr.SCAN.encode(Scan(1.0, -2.35, 0.0044, 0.02, 30.0, np.full(1081, 5.0, np.float32)))
    for _ in range(3):
        client.put("zed/zed_node/rgb/image_rect_color", image)
        client.put("scan", scan)
    wait_for(lambda: running_scan.inbox.summary().get("scan", {}).get("received") == 3)
    time.sleep(0.2)  # each frame went out before a scan that has been counted
    st = status(client)
    assert "image" not in st["sensors"] and st["sensors"]["scan"]["received"] == 3
    assert st["sensors_unused"] == ["image", "pose", "initialpose"]


def test_a_freshness_guard_subscribes_to_its_own_sensor_only(tmp_path):
    path = tmp_path / "guarded.yaml"
    path.write_text(TREE.replace("        - type: HaveGoals\n", "        - type: HaveGoals\n        - type: SensorFresh\n"
                                 "          sensor: odom\n"))
    py_trees.blackboard.Blackboard.clear()
    load(path).build()
    assert channels_read() == ("odom",)


@pytest.mark.parametrize("tree,expected", [("city_driving", ("scan", "image", "odom", "pose", "initialpose")),
                                           ("track_racing", ("scan", "image", "odom", "pose"))])
def test_the_shipped_trees_read_these_sensors(tree, expected):
    py_trees.blackboard.Blackboard.clear()
    load(Path(__file__).resolve().parents[1] / "trees" / f"{tree}.yaml").build()
    assert channels_read() == expected


def test_liveliness_and_clean_shutdown_publishes_stop(tree_spec, router_endpoint, client):
    drives = Collector(client, "drive", cdr.DRIVE.decode)
    safety = Collector(client, "vesc/low_level/input/safety", cdr.DRIVE.decode)
    service, thread = start_service(tree_spec, router_endpoint)
    alive = wait_for(lambda: [r for r in client.liveliness().get("racetree/alive/*", timeout=1.0) if r.ok])
    assert str(alive[0].ok.key_expr) == "racetree/alive/svc"
    client.put("racetree/goals", '{"goals": [[1, 1]]}')
    moving = wait_for(lambda: [d for d in drives.items if d.speed > 0])
    assert moving[-1].speed == pytest.approx(1.25) and moving[-1].steering_angle == pytest.approx(0.1)
    service.stop()
    thread.join(timeout=5)
    assert not thread.is_alive()
    time.sleep(0.3)
    assert drives.items[-1].speed == 0.0 and drives.items[-1].steering_angle == 0.0
    assert safety.items and safety.items[-1].speed == 0.0
    assert not [r for r in client.liveliness().get("racetree/alive/*", timeout=0.5) if r.ok]


def test_lockstep_on_sim_clock_one_stamped_drive_per_tick(tree_spec, router_endpoint):
    sim = zenoh_session("peer", connect=[router_endpoint])
    try:
        drives = Collector(sim, "drive", cdr.DRIVE.decode)
        service, thread = start_service(tree_spec, router_endpoint, clock="sim", tick_hz=50.0)
        wait_for(lambda: [r for r in sim.liveliness().get("racetree/alive/*", timeout=1.0) if r.ok])
        time.sleep(0.2)
        sim.put("racetree/goals", '{"goals": [[1, 1]]}')
        time.sleep(0.2)
        clock = sim.declare_publisher("clock")
        stamps = []
        for k in range(1, 26):
            t = k * 0.02
            clock.put(cdr.CLOCK.encode(t))
            # lockstep: wait for the command stamped with this tick before advancing time
            wait_for(lambda t=t: any(abs(d.stamp - t) < 1e-6 for d in drives.items), timeout=3.0, every=0.001)
            stamps.append(t)
        ticked = [round(d.stamp, 6) for d in drives.items]
        assert ticked == [round(t, 6) for t in stamps]  # exactly one command per tick, in order
        assert all(d.speed == pytest.approx(1.25) for d in drives.items[1:])
        service.stop()
        thread.join(timeout=5)
    finally:
        sim.close()
