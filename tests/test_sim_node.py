"""The Zenoh node in lockstep with a tiny client that answers every clock with a drive command."""

from __future__ import annotations

import math
import threading
import time

import pytest
import zenoh

from bridges.cdr import CLOCK, DRIVE, IMAGE, ODOMETRY, SCAN
from bridges.types import Drive
from sim.camera import CameraParams
from sim.engine import SimConfig, Simulation
from sim.node import SimNode, client_config, free_port, router_config
from sim.testing import box_world
from sim.world import load_world


class Driver:
    """Stands in for the service: on clock t, publish drive stamped t (optionally a safety stop)."""

    def __init__(self, port: int, speed: float = 1.0, answer=lambda t: True, safety_from: float | None = None):
        self.session = zenoh.open(client_config(port))
        self.speed = speed
        self.answer = answer
        self.safety_from = safety_from
        self.seen: list[tuple[str, float]] = []
        self.lock = threading.Lock()
        self.drive = self.session.declare_publisher("drive")
        self.safety = self.session.declare_publisher("vesc/low_level/input/safety")
        # Direct callbacks (run on Zenoh's receive task, in arrival order): zenoh-python's default
        # runs each subscriber's callback on its own thread, which loses the order across keys.
        self.subs = [self.session.declare_subscriber("clock", zenoh.handlers.Callback(self._on_clock, indirect=False))]
        for key, codec, name in ((("scan", SCAN, "scan")), ("odom", ODOMETRY, "odom"),
                                 ("pf/pose/odom", ODOMETRY, "pose"),
                                 ("zed/zed_node/rgb/image_rect_color", IMAGE, "image")):
            self.subs.append(self.session.declare_subscriber(key, zenoh.handlers.Callback(
                lambda s, c=codec, n=name: self._record(n, c.decode(s.payload.to_bytes()).stamp), indirect=False)))

        self.pose = None
        self.subs.append(self.session.declare_subscriber("pf/pose/odom", zenoh.handlers.Callback(
            lambda s: setattr(self, "pose", ODOMETRY.decode(s.payload.to_bytes())), indirect=False)))

    def _record(self, name, stamp):
        with self.lock:
            self.seen.append((name, stamp))

    def _on_clock(self, sample):
        t = CLOCK.decode(sample.payload.to_bytes())
        self._record("clock", t)
        if self.safety_from is not None and t >= self.safety_from:
            self.safety.put(DRIVE.encode(Drive(t, 0.0, 0.0)))
        if self.answer(t):
            # Steering from the latest pose, so the run depends on which samples came before t.
            steer = 0.0 if self.pose is None else 0.3 * math.sin(3.0 * self.pose.x)
            self.drive.put(DRIVE.encode(Drive(t, self.speed, steer)))

    def close(self):
        self.session.close()


@pytest.fixture()
def setup(tmp_path):
    world = load_world(box_world(tmp_path, size=(12.0, 4.0), start=(1.5, 2.5, 0.0)))
    port = free_port()
    session = zenoh.open(router_config(port))
    made = []

    def make(**kw):
        sim = Simulation(world, SimConfig(seed=1, camera=CameraParams()))
        node = SimNode(sim, session, **kw)
        made.append(node)
        return sim, node

    yield port, make
    for n in made:
        n.close()
    session.close()


def _wait_connected(driver: Driver):
    time.sleep(0.3)


def test_lockstep_with_a_client(setup):
    port, make = setup
    sim, node = make()
    driver = Driver(port, speed=1.0)
    _wait_connected(driver)
    for _ in range(100):  # 2 s
        node.tick()
    time.sleep(0.1)
    driver.close()
    assert node.stats.missed_ticks == 0 and node.stats.dropped == 0
    assert node.t == pytest.approx(2.0)
    # 1 m/s after latency and acceleration: about 1.7 m in 2 s.
    assert 1.4 < sim.car.state.x - 1.5 < 1.9
    seen = driver.seen
    counts = {k: sum(1 for n, _ in seen if n == k) for k in ("clock", "scan", "image", "odom", "pose")}
    assert counts["clock"] == 100
    assert counts["scan"] == counts["pose"] == 81  # 40 Hz over [0, 2]
    assert counts["image"] == 61 and counts["odom"] == 101
    # Every sample stamped <= t arrived before clock t (the tick sees them all).
    last_clock = -1.0
    for name, stamp in seen:
        if name == "clock":
            last_clock = stamp
        else:
            assert stamp > last_clock - 1e-9, (name, stamp, last_clock)


def test_missed_ticks_are_counted_and_the_car_stops(setup):
    port, make = setup
    sim, node = make(drive_timeout_s=0.05)
    driver = Driver(port, speed=2.0, answer=lambda t: t < 0.5)
    _wait_connected(driver)
    for _ in range(75):  # 1.5 s: answers stop at 0.5 s
        node.tick()
    driver.close()
    assert 50 <= node.stats.missed_ticks <= 51  # the very first answer may be slow to route
    assert sim.car.state.speed == 0.0  # the command expired 0.25 s after the last answer


def test_corrupt_drive_is_dropped_and_counted(setup):
    port, make = setup
    sim, node = make(drive_timeout_s=0.2)
    driver = Driver(port, answer=lambda t: False)
    _wait_connected(driver)
    driver.drive.put(b"\x00\x01\x00\x00garbage")
    time.sleep(0.2)
    node.tick()
    driver.close()
    assert node.stats.dropped == 1 and node.stats.missed_ticks == 1
    assert "AckermannDriveStamped" in node.stats.last_error


def test_safety_wins_while_fresh(setup):
    port, make = setup
    sim, node = make()
    driver = Driver(port, speed=2.0, safety_from=1.0)
    _wait_connected(driver)
    for _ in range(50):
        node.tick()
    moving = sim.car.state.speed
    for _ in range(50):
        node.tick()
    driver.close()
    assert moving > 1.5
    assert sim.car.state.speed == 0.0 and node.stats.safety > 0


def test_overlapped_stepping_is_the_strictly_ordered_run(setup):
    """Physics up to t + 2 ticks runs while the service computes tick t's answer; the actuation
    latency (40 ms = 2 ticks of 20 ms) makes that exact: same path as waiting first. The scoring
    (what the report sees) stops at the tick published last."""
    port, make = setup
    finals = []
    for overlap in (True, False):
        sim, node = make(overlap=overlap)
        assert node.overlap is overlap
        assert node.lookahead == (2 if overlap else 0)
        driver = Driver(port, speed=2.0)
        _wait_connected(driver)
        for _ in range(60):
            node.tick()
        driver.close()
        assert node.stats.missed_ticks == 0
        assert sim.scored_t == node.t
        assert sim.t == pytest.approx(node.t + (0.02 if overlap else 0.0))
        s = sim.scored_state
        finals.append((s.x, s.y, s.yaw, s.speed, s.steer, list(sim.scorer.path), dict(node.stats.published)))
    assert finals[0] == finals[1]
    assert finals[0][4] != 0.0  # the pose-dependent steering did act
