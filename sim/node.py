"""The simulator on Zenoh: the same keys and ROS 2 CDR messages as a car behind zenoh-bridge-ros2dds.

Lockstep (docs/architecture.md): before ``clock`` = t_k goes out, the node puts every sensor sample
due by tick k; the service's tick at t_k sees exactly the samples that came before that clock
(``racetree.bus.SensorInbox``), so where the node puts a sample decides which tick first sees it,
and a run is a function of the seed. A sample is due at the first tick at or after its stamp; a
camera frame at the first tick at or after capture + ``CameraParams.latency_s``, as a real camera
delivers late. The service answers each clock with one drive command stamped t_k. If none comes
within ``drive_timeout_s`` of wall time (or ``peer_alive`` says the service is gone) the tick counts as missed and the car keeps its last command
(as the car's mux would) until that is ``command_timeout_s`` old in sim time; then it stops. A
safety-mux command (``vesc/low_level/input/safety``) overrides drive while it is fresh.

The command for tick k reaches the wheels after the car's actuation latency (40 ms = 2 ticks), so
nothing up to t_{k+2} depends on it: the node runs physics, and puts samples and clocks, up to
``lookahead`` ticks ahead of the drive it waits for. The service so always has the next clocks in
hand, the round trip is off the critical path, and the run is bit-for-bit the one strict ordering
gives (tests/test_sim_node.py checks it); only the scoring waits for each drive. Camera frames
render and encode on a worker thread beside the physics; a put that has to wait for one (a frame
still encoding, or anything behind it) stays in a backlog that the worker itself puts out, in
order, as the frame is done (:meth:`flush` puts it all out at once, e.g. at the end). A frame is
due one tick after its capture, so its render is what the service's next clock most often waits
for: putting it out from the worker spares that clock a wake-up of the main thread.

The node's session is the router (mode router, listening on 127.0.0.1, no multicast scouting), so
the service connects to it and nothing else is needed on the machine.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import zenoh

from bridges.cdr import CLOCK, DRIVE, IMAGE, ODOMETRY, POSE_COV, SCAN, DecodeError, image_parts
from bridges.keystyle import make_style
from bridges.types import Drive
from sim.engine import Sample, Simulation
from sim.faults import Delivery, FaultInjector

#: channel -> (ROS topic, codec); the defaults of racetree's sim profile (docs/keys.md)
TOPICS = {
    "scan": ("scan", SCAN),
    "image": ("zed/zed_node/rgb/image_rect_color", IMAGE),
    "odom": ("odom", ODOMETRY),
    "pose": ("pf/pose/odom", ODOMETRY),
    "initialpose": ("initialpose", POSE_COV),  # with --no-pose, once at the start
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


def client_config(port: int | str) -> zenoh.Config:
    """A client of the router on 127.0.0.1:``port``, or at the endpoint ``port`` names."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    endpoint = port if isinstance(port, str) else f"tcp/127.0.0.1:{port}"
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if isinstance(port, str):
        # A router of its own (zenohd, as on a car) may restart: the car side is back within
        # 0.1-0.5 s of it, as the service is (racetree.profile.RECONNECT_RETRY; Zenoh's default
        # retries after 1 s, then 2 s, then 4 s).
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class FrameWriter:
    """Camera frames' CDR written straight into Zenoh shared memory: the bytes a put sends, with one
    copy of the pixels fewer.

    A frame put as ``ZBytes(bytes)`` is copied three times in this process: joined behind its
    header, copied into the ZBytes, then into the transport's shared memory (Zenoh sends payloads
    over 3 kB that way to a peer on the same machine). Here the pixels go once into a staging
    buffer kept from frame to frame (still warm in the cache), which one copy puts into a buffer of
    the node's own shared-memory pool; the transport sends that buffer as it is (the every-frame
    city run: 11.9 -> 10.2 ms of CPU per simulated second for the frames' encodes and puts). A peer that
    cannot map it (another machine) gets the same bytes inline, as Zenoh converts them. When the
    pool is full (subscribers still holding frames), :meth:`payload` returns None and the frame
    goes the usual way: the same bytes either way.
    """

    POOL_BYTES = 16 << 20  # 22 frames of 672x376, as Zenoh's own transport pool

    def __init__(self, pool_bytes: int = POOL_BYTES):
        self._pool_bytes = pool_bytes
        self._pool = None  # made with the first frame: a run without a camera maps no pool
        self._usable = True
        self._stage = bytearray()
        self._lock = threading.Lock()  # one staging buffer; frames encode on the camera worker

    def payload(self, image) -> zenoh.ZBytes | None:
        """The frame's CDR in a shared-memory buffer, or None (pool full, or no shared memory)."""
        head, pixels = image_parts(image)
        n = len(head) + pixels.nbytes
        with self._lock:
            if self._pool is None and self._usable:
                try:
                    from zenoh import shm

                    self._policy = shm.GarbageCollect()
                    self._pool = shm.ShmProvider.default_backend(self._pool_bytes)
                except Exception:  # noqa: BLE001  (no shared memory on this machine: frames go as bytes)
                    self._usable = False
            if self._pool is None:
                return None
            try:
                buf = self._pool.alloc(n, self._policy)
            except zenoh.ZError:
                return None
            if len(self._stage) != n:
                self._stage = bytearray(n)
            stage = self._stage
            stage[:len(head)] = head
            np.frombuffer(stage, np.uint8, pixels.nbytes, len(head))[:] = pixels.reshape(-1)
            buf[0:n] = stage
        return zenoh.ZBytes(buf)


@dataclass
class NodeStats:
    ticks: int = 0
    missed_ticks: int = 0
    drives: int = 0
    safety: int = 0
    dropped: int = 0  # payloads that failed to decode
    withheld_clocks: int = 0  # clocks a fault withheld or spoiled: no drive is waited for
    last_error: str = ""
    published: dict[str, int] = field(default_factory=dict)


class SimNode:
    COMMAND_TIMEOUT_S = 0.25  # the car's mux: a command older than this stops the car

    def __init__(self, sim: Simulation, session: zenoh.Session, tick_s: float = 0.02, key_style: str = "ros2dds",
                 drive_timeout_s: float = 120.0, command_timeout_s: float = COMMAND_TIMEOUT_S, safety_fresh_s: float = 0.25,
                 realtime: bool = False, topics: dict | None = None, overlap: bool | None = None,
                 peer_alive: Callable[[], bool] | None = None, faults: FaultInjector | None = None):
        self.sim = sim
        self.faults = faults
        self.session = session
        self.tick_s = tick_s
        # Generous: a slow answer (numba compiling on a cold cache, a loaded machine: a first tick
        # took 47 s at load 15 on a new machine) must not change the run; a service that is gone
        # ends the wait at once through ``peer_alive``.
        self.drive_timeout_s = drive_timeout_s
        self.peer_alive = peer_alive
        self.command_timeout_s = command_timeout_s
        self.safety_fresh_s = safety_fresh_s
        self.realtime = realtime
        latency_covers_tick = sim.cfg.car.latency_s >= tick_s - 1e-9
        if overlap and not latency_covers_tick:
            raise ValueError(f"overlap needs the actuation latency ({sim.cfg.car.latency_s} s) >= the tick ({tick_s} s)")
        self.overlap = latency_covers_tick if overlap is None else overlap
        # How many clocks may go out ahead of the drive command the node waits for: the command
        # for tick n acts at t_n + latency, so physics (and the samples) up to t_n + k * tick,
        # k * tick <= latency, do not depend on it. Two with the defaults: while the service
        # answers clock n, clocks n + 1 and n + 2 are already on their way, and the round trip
        # is off the critical path.
        self.lookahead = int(math.floor(sim.cfg.car.latency_s / tick_s + 1e-9)) if self.overlap else 0
        self._clocks = 0  # clocks published so far (ticks 0 .. _clocks - 1)
        self._backlog: deque[tuple[str, zenoh.ZBytes | Future]] = deque()  # puts behind a frame, in order
        self._flushing = threading.Lock()  # the main thread and the camera worker both put out the backlog
        # Samples waiting for their delivery tick (camera frames: capture + latency), by tick.
        self._due: dict[int, list[tuple[Delivery, Future | None]]] = {}
        # Ticks whose drive is not waited for: their clock was withheld or spoiled by a fault
        # (False), or put while the service was away (True: a missed tick).
        self._no_clock: dict[int, bool] = {}
        # Ticks whose clock a fault put off (clock-jump): the stamp their drive carries, in ns.
        self._odd_stamps: dict[int, int] = {}
        self._camera_latency = sim.cfg.camera.latency_s
        self.stats = NodeStats()
        self.topics = dict(TOPICS, **(topics or {}))
        style = make_style(key_style)
        self._codecs = {ch: codec for ch, (_, codec) in self.topics.items()}
        # The key style names the keys (exactly what a bridged car uses); the publishers block
        # rather than drop when a queue fills, since a lost sample would change the run.
        # The clock is express: it closes what went before it and is what the service waits
        # for, so Zenoh sends it (and the batch it closes) at once rather than batching it.
        self._pubs = {ch: session.declare_publisher(style.key(topic, codec.typename),
                                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                                    express=ch == "clock")
                      for ch, (topic, codec) in self.topics.items() if ch not in ("drive", "safety")}
        if faults is not None:
            faults.matching = lambda channel: self._pubs[channel].matching_status.matching
        self._cond = threading.Condition()
        self._drives: dict[int, Drive] = {}  # stamp in ns -> command, for ticks not yet consumed
        self._safety: list[Drive] = []  # safety commands by stamp, the newest last
        self._subs = [
            style.subscriber(session, self.topics["drive"][0], DRIVE.typename, self._on_drive),
            style.subscriber(session, self.topics["safety"][0], DRIVE.typename, self._on_safety),
        ]
        # The camera renders (and its frames encode) on one worker thread beside physics, the
        # LiDAR and the wait for the drive; the frames' order and random draws do not change.
        self._frames = FrameWriter()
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
            odd = key in self._odd_stamps.values()
            if key >= round(self._t * 1e9) - 1 or odd:  # late answers to past ticks are of no use
                self._drives[key] = d
            if self.faults is not None and not odd:
                self.faults.drive_came(round(d.stamp / self.tick_s), time.perf_counter())
            self._cond.notify_all()

    def _on_safety(self, payload: bytes) -> None:
        d = self._decode(payload)
        if d is None:
            return
        with self._cond:
            self.stats.safety += 1
            # Kept by the command's own stamp (the service's tick time), not by when it came:
            # the tick it belongs to uses it, however far ahead the service has answered.
            if d.stamp >= self._t - self.safety_fresh_s:
                bisect.insort(self._safety, d, key=lambda c: c.stamp)

    # --- the loop ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time up to which drive commands are applied and the run is scored."""
        return self._t

    def tick(self) -> None:
        """One lockstep tick n: the clocks up to n + lookahead are out, take the drive stamped t_n,
        and score up to t_n + tick."""
        if not self._started:
            self._started = True
            self._wall0 = time.perf_counter()
            self._fill(self.lookahead)
        n = self.stats.ticks
        t = self._t
        odd = self._odd_stamps.get(n)  # kept until its drive is taken: the callback looks for it (only this thread writes it)
        want = round(t * 1e9) if odd is None else odd
        # A tick whose clock a fault withheld, or that went out while the service was away, gets
        # no answer: the car's mux goes on without one. One whose clock a fault put off may not
        # (a service that ignores time running back): not worth the long wait.
        wait = 0.0 if n in self._no_clock else self.drive_timeout_s if odd is None else min(self.drive_timeout_s, 2.0)
        deadline = time.perf_counter() + wait
        while True:
            with self._cond:
                match = next((k for k in self._drives if abs(k - want) <= 1), None)
                remaining = deadline - time.perf_counter()
                # The service answers its clocks in order: an answer to a later one means this
                # clock never reached it (lost while the link was down).
                answered_later = any(k > want + 1 for k in self._drives)
                if match is not None or remaining <= 0 or answered_later or (
                        self.peer_alive is not None and not self.peer_alive()):
                    break
                self._cond.wait(min(remaining, 0.5))
        with self._cond:
            drive = self._drives.pop(match) if match is not None else None
            self._odd_stamps.pop(n, None)
            self._drives = {k: v for k, v in self._drives.items() if k > want}
            # The service sends a tick's safety command before its drive, so it is here too.
            safety = next((c for c in reversed(self._safety) if c.stamp <= t + 1e-9), None)
            del self._safety[:sum(1 for c in self._safety if c.stamp < t - self.safety_fresh_s)]
        counts_as_missed = self._no_clock.pop(n, True)
        if drive is None:
            if counts_as_missed:
                self.stats.missed_ticks += 1
                if self.faults is not None:
                    self.faults.missed(t)
            else:
                self.stats.withheld_clocks += 1
        else:
            self._last_cmd = (t, drive.speed, drive.steering_angle)
        if safety is not None and t - safety.stamp <= self.safety_fresh_s:
            speed, steer = safety.speed, safety.steering_angle
        elif t - self._last_cmd[0] <= self.command_timeout_s:
            speed, steer = self._last_cmd[1], self._last_cmd[2]
        else:
            speed, steer = 0.0, self._last_cmd[2]
        self.sim.command(speed, steer, at=t)
        self.stats.ticks += 1
        # The drive for tick n was the last input physics up to t_{n+1+lookahead} needed.
        self._fill(n + 1 + self.lookahead)
        t_next = round((n + 1) * self.tick_s, 9)
        self.sim.commit(t_next)
        if self.faults is not None:
            s = self.sim.scored_state
            self.faults.commanded(t, speed)
            self.faults.observe(self.sim.scored_t, s.x, s.y, s.speed)
        with self._cond:
            self._t = t_next

    def _fill(self, last: int) -> None:
        """Step physics to tick ``last``; before each tick's clock, put the samples due by then."""
        while self._clocks <= last:
            k = self._clocks
            t_k = round(k * self.tick_s, 9)
            if self.faults is not None and k > self.stats.ticks and self.faults.clock_offset(t_k) != \
                    self.faults.clock_offset(round((k - 1) * self.tick_s, 9)):
                return  # a clock that jumps goes out once every earlier tick is answered, as after a reset
            for smp in self.sim.advance(t_k, hold=True) if k > 0 else self.sim.start():
                self._schedule(smp, k)
            if self.realtime:
                delay = self._wall0 + t_k - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            for delivery, encoded in self._due.pop(k, ()):
                self._publish(delivery, encoded, t_k)
            self._put_clock(k, t_k)
            self.flush()  # the tick's samples and its clock, in one go
            self._clocks += 1

    def _put_clock(self, k: int, t_k: float) -> None:
        payload = CLOCK.encode(t_k)
        if self.peer_alive is not None and not self.peer_alive():
            self._no_clock[k] = True  # put into a void: nobody will answer it
        if self.faults is not None:
            send, mangle, offset = self.faults.clock(t_k)
            if offset:
                payload = CLOCK.encode(t_k + offset)
                with self._cond:  # the drive callback looks these up
                    self._odd_stamps[k] = round((t_k + offset) * 1e9)
            if not send or mangle is not None:
                self._no_clock[k] = False
                if not send:
                    return
                payload = mangle(payload)
            else:
                self.faults.clock_put(k, time.perf_counter())
            self.faults.arrived("clock", t_k, 0.0 if mangle is None else math.inf)
        self._put("clock", zenoh.ZBytes(payload))

    def _schedule(self, smp: Sample, k: int) -> None:
        """Queue a sample of tick k for the clock it must precede: its own, or for a camera frame
        the first at or after capture + latency. A frame is encoded on the worker right after it
        renders; its put waits for its slot, so the tick that first sees it never depends on how
        fast the worker was."""
        due = k
        if smp.channel == "image":
            due = max(k, math.ceil(round((smp.stamp + self._camera_latency) / self.tick_s, 6)))
        deliveries = [Delivery(due, smp)] if self.faults is None else self.faults.route(smp, due)
        for d in deliveries:
            encoded = None
            if smp.pending:
                encoded = self._worker.submit(self._encode, smp, d)
                encoded.add_done_callback(self._encoded)
            self._due.setdefault(max(d.tick, k), []).append((d, encoded))

    def _encoded(self, _: Future) -> None:
        """On the worker, as a frame is encoded: put it out with what waits behind it (its clock)
        from here, not from the main thread. The frame is what the service's next clock waits for,
        and a wake-up of the main thread (scheduled, then the GIL) cost 1-2 ms of the service's
        time per tick on a loaded host."""
        self.flush()

    def _publish(self, d: Delivery, encoded: Future | None, t_k: float) -> None:
        channel = d.sample.channel
        if self.faults is not None:
            self.faults.arrived(channel, t_k, d.excess_s)
        self._put(channel, encoded if encoded is not None else self._encode(d.sample, d))

    def _put(self, channel: str, payload: zenoh.ZBytes | Future) -> None:
        """Queue a put: :meth:`_fill` flushes each tick's (behind a frame still encoding, the worker
        puts them as it is done), so every put keeps its place in the stream."""
        published = self.stats.published
        published[channel] = published.get(channel, 0) + 1
        self._backlog.append((channel, payload))

    def flush(self, wait: bool = False) -> None:
        """Put what the frames still encoding hold back, up to the first that is not done (with
        ``wait``, all of it)."""
        backlog = self._backlog
        while True:
            with self._flushing:  # one thread at a time, so every put keeps its place
                while backlog:
                    channel, payload = backlog[0]
                    if isinstance(payload, Future):
                        if not payload.done():
                            break
                        payload = payload.result()
                    backlog.popleft()
                    self._pubs[channel].put(payload)
                if not (wait and backlog):
                    return
                pending = backlog[0][1]
            pending.result()  # outside the lock: the worker puts it out as it is done

    def _encode(self, smp: Sample, d: Delivery | None = None) -> zenoh.ZBytes:
        value = smp.value
        if d is not None and d.transform is not None:
            value = d.transform(value)
        if smp.channel == "image" and (d is None or d.mangle is None) and self._codecs["image"] is IMAGE:
            shared = self._frames.payload(value)
            if shared is not None:
                return shared
        payload = self._codecs[smp.channel].encode(value)
        if d is not None and d.mangle is not None:
            payload = d.mangle(payload)
        # Wrapped in ZBytes: put(ZBytes) of a 760 kB frame takes 0.09 ms, put(bytes) 0.23 ms.
        return zenoh.ZBytes(payload)

    def wall_elapsed(self) -> float:
        return 0.0 if self._wall0 is None else time.perf_counter() - self._wall0

    def close(self) -> None:
        self.sim.render_on(None)
        self._worker.shutdown(wait=True, cancel_futures=True)
        for entity in [*self._subs, *self._pubs.values()]:
            with contextlib.suppress(Exception):  # closing anyway; the session may be gone
                entity.undeclare()
