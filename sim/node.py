"""The simulator on Zenoh: the same keys and ROS 2 CDR messages as a car behind zenoh-bridge-ros2dds.

Lockstep (docs/architecture.md): at each tick time t the node publishes the sensor samples that
fell due up to t, then ``clock`` = t, then waits for the drive command stamped t, applies it and
steps physics to t + tick. Zenoh keeps one session's puts in order, so the service's tick at t has
seen every sample published before the clock: a run is a function of the seed. If no drive stamped
t arrives within ``drive_timeout_s`` of wall time the tick counts as missed and the car keeps its
last command (as the car's mux would) until that is ``command_timeout_s`` old in sim time; then it
stops. A safety-mux command (``vesc/low_level/input/safety``) overrides drive while it is fresh.

Because the car's actuation latency (40 ms) is two ticks (20 ms), the command for tick t cannot
act before t + 2 ticks: the node steps physics and renders the sensors up to there while it waits
for that command (``overlap``, ``lookahead`` ticks), holding back their puts and their scoring
until the drive stamped t is in. Camera frames render (and encode) on a worker thread beside the
physics and the wait. So the simulator and the service work in parallel on two cores and the run
is bit-for-bit the one strict ordering gives (tests/test_sim_node.py checks it).

The node's session is the router (mode router, listening on 127.0.0.1, no multicast scouting), so
the service connects to it and nothing else is needed on the machine.
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import zenoh

from bridges.cdr import CLOCK, DRIVE, IMAGE, ODOMETRY, SCAN, DecodeError
from bridges.keystyle import make_style
from bridges.types import Drive
from sim.engine import Sample, Simulation

#: channel -> (ROS topic, codec); the defaults of racetree's sim profile (docs/keys.md)
TOPICS = {
    "scan": ("scan", SCAN),
    "image": ("zed/zed_node/rgb/image_rect_color", IMAGE),
    "odom": ("odom", ODOMETRY),
    "pose": ("pf/pose/odom", ODOMETRY),
    "clock": ("clock", CLOCK),
    "drive": ("drive", DRIVE),
    "safety": ("vesc/low_level/input/safety", DRIVE),
}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_config(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def client_config(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@dataclass
class NodeStats:
    ticks: int = 0
    missed_ticks: int = 0
    drives: int = 0
    safety: int = 0
    dropped: int = 0  # payloads that failed to decode
    last_error: str = ""
    published: dict[str, int] = field(default_factory=dict)


class SimNode:
    def __init__(self, sim: Simulation, session: zenoh.Session, tick_s: float = 0.02, key_style: str = "ros2dds",
                 drive_timeout_s: float = 2.0, command_timeout_s: float = 0.25, safety_fresh_s: float = 0.25,
                 realtime: bool = False, topics: dict | None = None, overlap: bool | None = None):
        self.sim = sim
        self.session = session
        self.tick_s = tick_s
        self.drive_timeout_s = drive_timeout_s
        self.command_timeout_s = command_timeout_s
        self.safety_fresh_s = safety_fresh_s
        self.realtime = realtime
        latency_covers_tick = sim.cfg.car.latency_s >= tick_s - 1e-9
        if overlap and not latency_covers_tick:
            raise ValueError(f"overlap needs the actuation latency ({sim.cfg.car.latency_s} s) >= the tick ({tick_s} s)")
        self.overlap = latency_covers_tick if overlap is None else overlap
        # How many ticks of physics may run ahead of the drive command the node waits for: the
        # command for tick t acts at t + latency, so steps before t + k * tick (k * tick <= latency)
        # do not depend on it. Two ticks with the defaults: the camera frames (3 in 5 ticks) then
        # spread over the ticks instead of all landing in the wait of the tick they fall in.
        self.lookahead = int(math.floor(sim.cfg.car.latency_s / tick_s + 1e-9)) if self.overlap else 0
        self._chunks: deque[list] = deque()  # payloads of the ticks computed ahead, oldest first
        self._computed = 0  # ticks of physics stepped so far
        self.stats = NodeStats()
        self.topics = dict(TOPICS, **(topics or {}))
        style = make_style(key_style)
        self._codecs = {ch: codec for ch, (_, codec) in self.topics.items()}
        # The key style names the keys (exactly what a bridged car uses); the publishers block
        # rather than drop when a queue fills, since a lost sample would change the run.
        self._pubs = {ch: session.declare_publisher(style.key(topic, codec.typename),
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
                      for ch, (topic, codec) in self.topics.items() if ch not in ("drive", "safety")}
        self._cond = threading.Condition()
        self._drives: dict[int, Drive] = {}  # stamp in ns -> command, for ticks not yet consumed
        self._safety: tuple[float, Drive] | None = None  # (sim time stamped, command)
        self._subs = [
            style.subscriber(session, self.topics["drive"][0], DRIVE.typename, self._on_drive),
            style.subscriber(session, self.topics["safety"][0], DRIVE.typename, self._on_safety),
        ]
        # The camera renders (and its frames encode) on one worker thread beside physics, the
        # LiDAR and the wait for the drive; the frames' order and random draws do not change.
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-camera")
        sim.render_on(self._worker)
        self._last_cmd: tuple[float, float, float] = (-1e9, 0.0, 0.0)  # (sim time, speed, steer)
        self._t = 0.0
        self._started = False
        self._wall0 = None

    # --- inputs (Zenoh callback threads) ---------------------------------------------------------
    def _decode(self, payload: bytes) -> Drive | None:
        try:
            return DRIVE.decode(payload)
        except DecodeError as exc:
            with self._cond:
                self.stats.dropped += 1
                self.stats.last_error = str(exc)
            return None

    def _on_drive(self, payload: bytes) -> None:
        d = self._decode(payload)
        if d is None:
            return
        with self._cond:
            self.stats.drives += 1
            key = round(d.stamp * 1e9)
            if key >= round(self._t * 1e9) - 1:  # late answers to past ticks are of no use
                self._drives[key] = d
            self._cond.notify_all()

    def _on_safety(self, payload: bytes) -> None:
        d = self._decode(payload)
        if d is None:
            return
        with self._cond:
            self.stats.safety += 1
            # Freshness by the command's own stamp (the service's clock time), not by when it
            # arrived, so a run does not depend on whether it came just before or after a tick.
            self._safety = (min(d.stamp, self._t), d)

    # --- the loop ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    def _encode(self, samples: list[Sample]) -> list[tuple[str, zenoh.ZBytes | Future]]:
        # A frame still rendering on the worker is encoded there too, right after it (one worker,
        # first in first out), so the main thread never waits for it before the drive comes.
        # Payloads are wrapped in ZBytes here, ahead: put(ZBytes) of a 760 kB frame takes 0.09 ms,
        # put(bytes) 0.23 ms, and the puts are what the service waits for.
        return [(smp.channel, self._worker.submit(self._encode_one, smp) if smp.pending else
                 self._encode_one(smp)) for smp in samples]

    def _encode_one(self, smp: Sample) -> zenoh.ZBytes:
        return zenoh.ZBytes(self._codecs[smp.channel].encode(smp.value))

    def _publish(self, payloads: list[tuple[str, zenoh.ZBytes | Future]]) -> None:
        published = self.stats.published
        for channel, payload in payloads:
            self._pubs[channel].put(payload.result() if isinstance(payload, Future) else payload)
            published[channel] = published.get(channel, 0) + 1

    def tick(self) -> None:
        """One lockstep tick: sensors due, clock t, drive stamped t, physics to t + tick."""
        if not self._started:
            self._started = True
            self._wall0 = time.perf_counter()
            self._publish(self._encode(self.sim.start()))
        t = self._t
        if self.realtime:
            delay = self._wall0 + t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        self._pubs["clock"].put(CLOCK.encode(t))
        self.stats.published["clock"] = self.stats.published.get("clock", 0) + 1
        n = self.stats.ticks
        t_next = round((n + 1) * self.tick_s, 9)
        # The command for tick t reaches the wheels only after the actuation latency, so physics
        # and sensors up to t + lookahead * tick cannot depend on it: compute them, and their CDR
        # payloads, while the service computes its answer. The run is the same as in strict order;
        # only the puts (and the scoring) wait for the drive stamped t.
        while self._computed < n + self.lookahead:
            self._compute_chunk()
        want = round(t * 1e9)
        deadline = time.perf_counter() + self.drive_timeout_s
        with self._cond:
            while not any(abs(k - want) <= 1 for k in self._drives):
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            match = next((k for k in self._drives if abs(k - want) <= 1), None)
            drive = self._drives.pop(match) if match is not None else None
            self._drives = {k: v for k, v in self._drives.items() if k > want}
            safety = self._safety
        if drive is None:
            self.stats.missed_ticks += 1
        else:
            self._last_cmd = (t, drive.speed, drive.steering_angle)
        if safety is not None and t - safety[0] <= self.safety_fresh_s:
            speed, steer = safety[1].speed, safety[1].steering_angle
        elif t - self._last_cmd[0] <= self.command_timeout_s:
            speed, steer = self._last_cmd[1], self._last_cmd[2]
        else:
            speed, steer = 0.0, self._last_cmd[2]
        self.sim.command(speed, steer, at=t)
        self.stats.ticks += 1
        if self._computed < n + 1:
            self._compute_chunk()
        payloads = self._chunks.popleft()
        self.sim.commit(t_next)
        with self._cond:
            self._t = t_next
        self._publish(payloads)

    def _compute_chunk(self) -> None:
        self._computed += 1
        t_end = round(self._computed * self.tick_s, 9)
        self._chunks.append(self._encode(self.sim.advance(t_end, hold=True)))

    def wall_elapsed(self) -> float:
        return 0.0 if self._wall0 is None else time.perf_counter() - self._wall0

    def close(self) -> None:
        self.sim.render_on(None)
        self._worker.shutdown(wait=True, cancel_futures=True)
        for entity in [*self._subs, *self._pubs.values()]:
            with contextlib.suppress(Exception):  # closing anyway; the session may be gone
                entity.undeclare()
