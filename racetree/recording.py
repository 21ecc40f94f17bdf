"""Record the Zenoh traffic of a mission to MCAP, and put a recording back onto Zenoh with its timing.

The file is what ROS 2 tools expect of a bag in MCAP: profile ``ros2``, each ROS channel on its ROS
topic (``/scan``) with its ``ros2msg`` schema (the full message definition, dependencies included,
as rosbag2 writes it) and raw CDR messages, exactly the bytes that crossed Zenoh. racetree's JSON
keys (``racetree/status``, ``racetree/tree``, ``racetree/events``, ``racetree/goals``) are JSON
channels, and each has a JSON Schema. Where the schema goes is a choice, because the readers
disagree: rosbags (0.11.9) refuses a whole file that has a schema record of encoding
``jsonschema`` (it knows ros2msg, ros2idl and omgidl only), while Foxglove uses such a record to
type the channel. By default (``json_schemas="metadata"``) the JSON channels are schemaless, which
every reader accepts and Foxglove shows as JSON, and their schemas are in a metadata record
``racetree.json_schemas`` (topic -> JSON Schema); ``json_schemas="channel"`` (``racetree record
--jsonschema``) writes them as ``jsonschema`` schema records instead, for Foxglove alone. The mcap
library writes the format (chunks, indexes, CRCs); nothing here writes bytes of it.

Order is kept: the subscribers run on Zenoh's receive thread in arrival order
(bridges.keystyle.in_order) and each message's log time is the receive time made strictly
increasing, so a replay puts the samples back in the order a service saw them. That order is what
the simulator's lockstep means (a sample before the ``clock`` that it precedes), so a recorded
simulated mission runs through a second service tick for tick (tests/test_recording.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from bridges.cdr import CLOCK, DRIVE, TYPESTORE
from bridges.keystyle import in_order
from racetree.bus import client_config
from racetree.profile import CHANNELS, Profile

ROS_CHANNELS = tuple(c for c, (_, t) in CHANNELS.items() if "/msg/" in t)
JSON_CHANNELS = ("goals", "status", "tree", "events")
#: what a service reads: replayed with ``--keys inputs`` to run a recording through a tree again
INPUTS = ("scan", "image", "odom", "pose", "clock", "clicked_goals", "initialpose", "goals")
RECORDER_TOKEN = "racetree/recorder"  # + /<pid>: a liveliness token while recording

JSON_SCHEMAS = {
    "goals": {"type": "object", "description": "racetree goal command (racetree/goals.py)",
              "properties": {"goals": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
                             "mode": {"enum": ["replace", "append"]}, "cancel": {"const": True}}},
    "status": {"type": "object", "description": "racetree service status (docs/keys.md)",
               "properties": {"name": {"type": "string"}, "state": {"type": "string"}, "time": {"type": "number"},
                              "drive": {"type": "object"}, "goals": {"type": "array"}}},
    "tree": {"type": "object", "description": "racetree tree snapshot, py_trees_js shape (racetree/snapshot.py)",
             "properties": {"tick": {"type": "integer"}, "time": {"type": "number"}, "visited_path": {"type": "array"},
                            "behaviours": {"type": "object"}, "decision": {"type": ["object", "null"]}}},
    "events": {"type": "object", "description": "racetree event (docs/keys.md)",
               "properties": {"t": {"type": "number"}, "type": {"type": "string"}}, "required": ["type"]},
}


class RecordingError(ValueError):
    """A recording cannot be made or read as asked (the message says why)."""


def ros_topic(key: str) -> str:
    return "/" + key.strip("/")


def select_channels(names: Iterable[str] | None) -> list[str]:
    """Channel names from ``--keys`` (``inputs`` expands to what a service reads); all by default."""
    if not names:
        return [*ROS_CHANNELS, *JSON_CHANNELS]
    out: list[str] = []
    for name in names:
        chosen = INPUTS if name == "inputs" else (name,)
        for ch in chosen:
            if ch not in ROS_CHANNELS and ch not in JSON_CHANNELS:
                raise RecordingError(f"unknown channel {ch!r}; channels: {', '.join((*ROS_CHANNELS, *JSON_CHANNELS))}, "
                                     "or inputs")
            if ch not in out:
                out.append(ch)
    return out


class Recorder:
    """Subscribes to the chosen channels and writes each sample to an MCAP file until :meth:`close`."""

    def __init__(self, path: str | Path, profile: Profile, connect: list[str], namespace: str | None = None,
                 channels: Iterable[str] | None = None, json_schemas: str = "metadata"):
        if json_schemas not in ("metadata", "channel"):
            raise RecordingError(f"json_schemas must be metadata or channel, got {json_schemas!r}")
        self.path = Path(path)
        chosen = select_channels(channels)
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, compression=CompressionType.LZ4)  # zstd costs 7 ms a camera frame, lz4 1.7
        self._writer.start(profile="ros2", library="racetree")
        self._lock = threading.Lock()
        self._last_ns = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="racetree-record", daemon=True)
        self.counts: dict[str, int] = {}
        self.keys: dict[str, int] = {}  # Zenoh key -> MCAP channel id
        for ch in chosen:
            key = profile.key(ch)
            if ch in JSON_CHANNELS:
                schema = 0
                if json_schemas == "channel":
                    schema = self._writer.register_schema(name=f"racetree/{ch}", encoding="jsonschema",
                                                          data=json.dumps(JSON_SCHEMAS[ch]).encode())
                cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=schema,
                                                    metadata={"racetree.schema": f"racetree/{ch}"})
            else:
                typename = profile.typename(ch)
                text, _ = TYPESTORE.generate_msgdef(typename, ros_version=2)
                schema = self._writer.register_schema(name=typename, encoding="ros2msg", data=text.encode())
                cid = self._writer.register_channel(topic=ros_topic(key), message_encoding="cdr", schema_id=schema,
                                                    metadata={"offered_qos_profiles": ""})
            self.keys[key] = cid
            self.counts[key] = 0
        self._writer.add_metadata("racetree.json_schemas", {
            profile.key(ch): json.dumps(JSON_SCHEMAS[ch]) for ch in chosen if ch in JSON_CHANNELS})
        conf = client_config(connect, namespace)
        try:
            self.session = zenoh.open(conf)
        except Exception:
            self._writer.finish()
            self._file.close()
            raise
        self._subs = [self.session.declare_subscriber(key, in_order(lambda payload, k=key: self._write(k, payload)))
                      for key in self.keys]
        self._closed = False
        self._thread.start()
        self._token = self.session.liveliness().declare_token(f"{RECORDER_TOKEN}/{os.getpid()}")

    def _write(self, key: str, payload: bytes) -> None:
        """On Zenoh's receive thread: stamp and queue. Compressing and writing happen on the writer
        thread, so a camera frame never holds up the samples behind it (or the router sending them)."""
        with self._lock:
            now = max(time.time_ns(), self._last_ns + 1)  # strictly increasing: the arrival order survives sorting
            self._last_ns = now
        self._queue.put((key, payload, now))

    def _drain(self) -> None:
        seq = 0
        while True:
            item = self._queue.get()
            if item is None:
                return
            key, payload, now = item
            seq += 1
            self._writer.add_message(self.keys[key], log_time=now, data=payload, publish_time=now, sequence=seq)
            self.counts[key] += 1

    def close(self) -> dict[str, int]:
        """Stop recording, finish the file (summary, indexes) and return the messages per key."""
        with contextlib.suppress(Exception):  # the router may be gone already
            self._token.undeclare()
            for sub in self._subs:
                sub.undeclare()
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join()
            self._writer.finish()
            self._file.close()
            self.session.close()
        return dict(self.counts)


def read_messages(path: str | Path, topics: Iterable[str] | None = None):
    """(topic, log_time ns, payload bytes, message encoding) in log-time order."""
    if not Path(path).is_file():
        raise RecordingError(f"cannot read {path}: no such file")
    with Path(path).open("rb") as f:
        try:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=list(topics) if topics else None,
                                                            log_time_order=True):
                yield channel.topic, message.log_time, message.data, channel.message_encoding
        except (McapError, ValueError, EOFError) as exc:
            raise RecordingError(f"{path}: not a readable MCAP file: {exc}") from None


def _topics_for(keys: Iterable[str] | None, path: str | Path) -> list[str] | None:
    """MCAP topics to replay for ``--keys`` (channel names, ``inputs``, or topics as recorded)."""
    if not keys:
        return None
    defaults = Profile()
    out = []
    for name in keys:
        if name == "inputs" or name in ROS_CHANNELS or name in JSON_CHANNELS:
            for ch in select_channels([name]):
                key = defaults.key(ch)
                out.append(key if ch in JSON_CHANNELS else ros_topic(key))
        else:
            out.append(name)
    return out


#: clocks a lockstep replay puts ahead of the service's last answer (the tick may be a few clocks long)
LOCKSTEP_AHEAD = 3


class _Answers:
    """The stamp of the newest drive command a service published: the clock time it has ticked to.

    A service on the sim clock publishes one drive command per tick, stamped with the tick's clock
    time (docs/architecture.md, "Lockstep"), so a stamp at or past a clock's time says that clock
    was taken (ticked at, or passed over for a later one)."""

    def __init__(self, session: zenoh.Session, key: str):
        self._cond = threading.Condition()
        self.stamp_ns: int | None = None

        def on_drive(sample: zenoh.Sample) -> None:
            try:
                stamp = DRIVE.decode(sample.payload.to_bytes()).stamp
            except Exception:  # noqa: BLE001 - not a drive command: not an answer
                return
            with self._cond:
                self.stamp_ns = round(stamp * 1e9)
                self._cond.notify_all()

        self._sub = session.declare_subscriber(key, on_drive)

    def wait(self, t_ns: int, timeout: float, stop: threading.Event) -> bool:
        """Until a drive stamped at or after ``t_ns`` came (True), ``stop`` or ``timeout`` (False)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.stamp_ns is None or self.stamp_ns < t_ns - 1:  # 1 ns: the stamp's float rounding
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def replay(path: str | Path, connect: list[str] | None = None, rate: float = 1.0, keys: Iterable[str] | None = None,
           namespace: str | None = None, stop: threading.Event | None = None, listen: list[str] | None = None,
           wait_for: str | None = None, wait_timeout: float = 60.0, lockstep: bool = False,
           lockstep_timeout: float = 120.0) -> int:
    """Put the recording's messages on Zenoh, spaced by their log times / ``rate``; return how many.

    With ``lockstep`` the replay also waits, before it puts a ``clock``, until the service has
    answered (published a drive command stamped at or after) the clock :data:`LOCKSTEP_AHEAD`
    clocks back, as the simulator does; the recorded spacing then resumes from there. At the
    recorded pace alone a service that ticks slower than the recording was made (a lockstep run
    on a quiet host goes at twice real time; the replay on a loaded one) falls behind, and past
    SimClock's 256 waiting clocks it skips some: another run. In lockstep it never falls more
    than a few clocks behind, so the replay goes through the tree tick for tick at any load
    (tests/test_recording.py). A clock not answered within ``lockstep_timeout`` s (the sim's wait
    for a drive: a cold numba compile on a loaded host made one first tick take 47 s) raises."""
    if not rate > 0:
        raise RecordingError(f"rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    topics = _topics_for(keys, path)
    messages = read_messages(path, topics)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"' if listen else '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if namespace:
        conf.insert_json5("namespace", json.dumps(namespace))
    session = zenoh.open(conf)
    publishers: dict[str, zenoh.Publisher] = {}
    sent = 0
    defaults = Profile()
    clock_topic = ros_topic(defaults.key("clock"))
    answers = _Answers(session, defaults.key("drive")) if lockstep else None
    pending: deque[int] = deque()  # clocks put, not known to be answered (ns)
    try:
        if wait_for:
            _wait_token(session, wait_for, wait_timeout, stop)
        start_wall = time.monotonic()
        start_log = None
        for topic, log_time, data, encoding in messages:
            if stop.is_set():
                break
            start_log = log_time if start_log is None else start_log
            delay = start_wall + (log_time - start_log) / 1e9 / rate - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if answers is not None and topic == clock_topic:
                t = CLOCK.decode(data)
                t_ns = round(t * 1e9)
                if pending and t_ns <= pending[-1]:  # the clock ran back (a reset): earlier answers say nothing
                    pending.clear()
                waited = time.monotonic()
                while len(pending) >= LOCKSTEP_AHEAD:
                    if not answers.wait(pending[0], lockstep_timeout, stop):
                        if stop.is_set():
                            return sent
                        raise RecordingError(f"lockstep: no drive command on {defaults.key('drive')} answered the "
                                             f"clock at {pending[0] / 1e9:.3f} s within {lockstep_timeout:g} s "
                                             "(is a service on the sim profile running?)")
                    pending.popleft()
                start_wall += time.monotonic() - waited  # the recorded spacing goes on from here
                pending.append(t_ns)
            key = topic.strip("/")
            pub = publishers.get(key)
            if pub is None:
                enc = zenoh.Encoding.APPLICATION_JSON if encoding == "json" else zenoh.Encoding.ZENOH_BYTES
                # BLOCK, as the simulator's publishers: Zenoh's default (DROP) loses samples once a
                # queue fills, which camera frames do as soon as the service (or the router) falls a
                # little behind on a loaded host, and a lost scan or clock is another run (the
                # watchdog saw a stale scan). Blocked, the replay waits for the slowest subscriber.
                pub = publishers[key] = session.declare_publisher(key, encoding=enc,
                                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(data)
            sent += 1
    finally:
        if answers is not None:
            answers.close()
        for pub in publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        session.close()
    return sent


def _wait_token(session: zenoh.Session, key: str, timeout: float, stop: threading.Event) -> None:
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return
        if time.monotonic() > deadline:
            raise RecordingError(f"no liveliness token on {key} within {timeout:g} s")
        time.sleep(0.1)
