"""The Zenoh node in lockstep with a tiny client that answers every clock with a drive command."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import zenoh

from bridges import cdr
from bridges.cdr import CLOCK, DRIVE, IMAGE, ODOMETRY, SCAN
from bridges.types import Drive, Image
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

        # Samples can come ahead of the clock that covers them; like the service, use at tick t
        # only what is stamped up to t.
        self.poses = []
        self.subs.append(self.session.declare_subscriber("pf/pose/odom", zenoh.handlers.Callback(
            lambda s: self.poses.append(ODOMETRY.decode(s.payload.to_bytes())), indirect=False)))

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
            pose = next((p for p in reversed(self.poses) if p.stamp <= t + 1e-9), None)
            steer = 0.0 if pose is None else 0.3 * math.sin(3.0 * pose.x)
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
    node.flush(wait=True)  # what is still held back behind a frame
    time.sleep(0.1)
    driver.close()
    assert node.stats.missed_ticks == 0 and node.stats.dropped == 0
    assert node.t == pytest.approx(2.0)
    # 1 m/s after latency and acceleration: about 1.7 m in 2 s.
    assert 1.4 < sim.car.state.x - 1.5 < 1.9
    seen = driver.seen
    counts = {k: sum(1 for n, _ in seen if n == k) for k in ("clock", "scan", "image", "odom", "pose")}
    # Drives 0..99 applied, clocks 0..102 out: the next tick's, and two more ahead of the drive it
    # waits for (the 40 ms actuation latency). So every sensor's samples over [0, 2.04] s, but
    # camera frames only up to 2.02 s: they arrive 20 ms after capture.
    assert node.lookahead == 2 and sim.t == pytest.approx(2.04)
    assert counts["clock"] == 103
    assert counts["scan"] == counts["pose"] == 82  # 40 Hz
    assert counts["odom"] == 103  # 50 Hz
    assert counts["image"] == 61  # 30 Hz
    # Each sample arrives between the clock before its delivery tick and that tick's clock: its
    # own tick (the first at or after its stamp), or for a frame the first at or after stamp +
    # 20 ms. That position alone decides which tick first sees it.
    clocks = 0
    for name, stamp in seen:
        if name == "clock":
            clocks += 1
            continue
        delay = 0.02 if name == "image" else 0.0
        assert clocks == math.ceil(round((stamp + delay) / 0.02, 6)), (name, stamp, clocks)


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


def test_a_gone_service_ends_the_wait_at_once(setup):
    """The default wait for an answer is long (a slow tick must not change a run), but not when
    the service is known to be gone."""
    port, make = setup
    sim, node = make(peer_alive=lambda: False)
    assert node.drive_timeout_s >= 10
    t0 = time.perf_counter()
    node.tick()
    assert time.perf_counter() - t0 < 1.0 and node.stats.missed_ticks == 1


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
    """Clocks (and physics) up to t + 2 ticks go out while the service computes tick t's answer;
    the actuation latency (40 ms = 2 ticks of 20 ms) makes that exact: same path, and the same
    samples up to each tick, as waiting for each answer first. The scoring (what the report sees)
    stops at the tick whose drive came last."""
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
        node.flush(wait=True)
        time.sleep(0.1)
        driver.close()
        assert node.stats.missed_ticks == 0
        assert sim.scored_t == node.t
        assert sim.t == pytest.approx(node.t + (0.04 if overlap else 0.0))
        s = sim.scored_state
        # Which tick first saw each sample (clocks before it), for all delivered in both runs.
        positions, clocks = [], 0
        for name, stamp in driver.seen:
            clocks += name == "clock"
            if stamp <= node.t - 0.02 + 1e-9:
                positions.append((name, stamp, clocks))
        upto = sorted(positions)
        finals.append((s.x, s.y, s.yaw, s.speed, s.steer, list(sim.scorer.path), upto))
    assert finals[0] == finals[1]
    assert finals[0][4] != 0.0  # the pose-dependent steering did act


def test_frames_from_shared_memory_are_the_encoded_bytes():
    """A frame the node writes into its shared-memory pool is byte for byte IMAGE's CDR, over a
    real link to another session too; a full pool hands the frame back to the usual route."""
    from sim.node import FrameWriter

    rng = np.random.default_rng(3)
    frames = [Image(t, rng.integers(0, 256, shape, dtype=np.uint8), "zed_left_camera_optical_frame")
              for t, shape in ((0.0, (376, 672, 3)), (1.033333, (376, 672, 3)), (2.5, (5, 7, 3)))]
    port = free_port()
    router = zenoh.open(router_config(port))
    client = zenoh.open(client_config(port))
    got: list[bytes] = []
    client.declare_subscriber("frame", zenoh.handlers.Callback(lambda s: got.append(s.payload.to_bytes()),
                                                               indirect=False))
    pub = router.declare_publisher("frame", congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        writer = FrameWriter()
        deadline = time.monotonic() + 3
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        for f in frames:
            payload = writer.payload(f)
            assert payload is not None and payload.as_shm() is not None
            assert payload.to_bytes() == cdr.encode_image(f)
            pub.put(payload)
        deadline = time.monotonic() + 3
        while len(got) < len(frames) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got == [cdr.encode_image(f) for f in frames]
        small = FrameWriter(pool_bytes=1 << 20)  # one 760 kB frame at a time
        held = small.payload(frames[0])
        assert held is not None and small.payload(frames[1]) is None
        del held
        assert small.payload(frames[1]).to_bytes() == cdr.encode_image(frames[1])
    finally:
        client.close()
        router.close()
