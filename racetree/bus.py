"""The service's one Zenoh session: sensors in, commands out, JSON for people and tools.

Everything that crosses Zenoh goes through here, keyed by the profile's channels, with ROS 2
payloads through ``bridges`` (the profile's key style decides the key form and attachments). Sensor
callbacks run on Zenoh's threads, so they only decode and store the latest value in a
:class:`SensorInbox`; the runner copies that into the blackboard at the start of a tick, which keeps
py_trees single-threaded and a tick's inputs consistent.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from bridges import cdr
from bridges.keystyle import in_order, make_style
from racetree.profile import Profile, zenoh_config  # noqa: F401  (re-exported: the session config lives with the profile)


def client_config(connect: list[str], namespace: str | None = None) -> zenoh.Config:
    """A client session of a tool (viewer, recorder) to a router at ``connect``, no scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    if namespace:
        conf.insert_json5("namespace", json.dumps(namespace))
    return conf


@dataclass
class ChannelStats:
    received: int = 0
    dropped: int = 0
    superseded: int = 0  # samples replaced by a newer one before any tick saw them
    invalid: int = 0  # scans with no usable return (racetree.watchdog.scan_usable)
    frozen: int = 0  # frames identical to the previous one (racetree.watchdog.FrameRepeat)
    last_error: str = ""
    run: int = 0  # samples refused (invalid, frozen) since the last one put


#: samples held per channel on the sim clock: one per clock sample not yet ticked (SimClock's backlog)
HOLD_MAX = 256


class SensorInbox:
    """Latest decoded value per channel with its receive time; counts what was dropped and why.

    On a simulated clock a tick sees exactly the samples that arrived before its own ``clock``
    sample, even when it runs behind: the simulator may publish the next ticks' samples and clocks
    before the service has answered this one (docs/architecture.md, "Lockstep"), and they wait
    here, in arrival order, until the tick they precede. Each counts as received at that tick's
    time. The simulator decides by where it puts a sample in the stream which tick first sees it,
    so a run stays a function of the seed. On the wall clock nothing waits.

    Nothing queues (back-pressure by dropping the old): a tick uses only the newest sample of a
    channel, so a sample that arrives while an older one waits for the same tick replaces it
    (:attr:`ChannelStats.superseded`) and a channel holds at most one sample per clock sample the
    ticks have not reached, at most :data:`HOLD_MAX`. A flood of scans costs a dictionary store
    each, not memory or a longer tick. On the wall clock a sample's age is measured on the
    monotonic clock, so a wall clock step between its arrival and its tick does not change it.

    Each sample's arrival (``time.monotonic()`` in the callback) is kept with it: :attr:`taken`
    holds those of the samples the last :meth:`take` handed out, for racetree.latency.

    With ``stamp_age`` a sample counts as received no later than its header stamp (``.stamp``):
    a stream that arrives late is as old as its content, where the clocks are comparable (the sim
    clock, whose stamps are sim time; a car whose clock is the service's: ``limits.stamp_age``).
    A stamp ahead of the arrival (clock skew, a clock that ran back) does not make it fresher.
    """

    def __init__(self, clock, stamp_age: bool = False):
        self._clock = clock
        self._stamp_age = stamp_age
        self._hold = bool(getattr(clock, "sim", False))
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[Any, float]] = {}  # value, monotonic arrival (wall) / tick time (sim)
        self._arrival: dict[str, float] = {}  # channel -> arrival of the sample in _latest
        self._held: dict[str, deque[tuple[int, Any, float]]] = {}
        self.stats: dict[str, ChannelStats] = {}
        self.taken: dict[str, float] = {}

    def put(self, channel: str, value: Any) -> None:
        arrival = time.monotonic()
        with self._lock:
            st = self.stats.get(channel)
            if st is None:
                st = self.stats[channel] = ChannelStats()
            st.received += 1
            st.run = 0
            if self._hold:  # tagged with the number of clock samples before it
                held = self._held.get(channel)
                if held is None:
                    held = self._held[channel] = deque(maxlen=HOLD_MAX)
                tag = self._clock.received
                if held and held[-1][0] == tag:  # the same tick would see only this one
                    held[-1] = (tag, value, arrival)
                    st.superseded += 1
                else:
                    held.append((tag, value, arrival))
            else:
                if channel in self._latest:
                    st.superseded += 1
                self._latest[channel] = (value, arrival)
                self._arrival[channel] = arrival

    def drop(self, channel: str, reason: str) -> int:
        with self._lock:
            st = self.stats.setdefault(channel, ChannelStats())
            st.dropped += 1
            st.last_error = reason
            return st.dropped

    def reject(self, channel: str, why: str) -> int:
        """A sample that decoded but carries no news (``invalid``, ``frozen``): counted, not put, so
        the channel's freshness does not advance. Returns how many of that kind so far."""
        with self._lock:
            st = self.stats.setdefault(channel, ChannelStats())
            st.received += 1
            st.run += 1
            setattr(st, why, getattr(st, why) + 1)
            return getattr(st, why)

    def rejected(self) -> dict[str, tuple[str, int]]:
        """Per channel refusing samples now: (why, how many since the last one put)."""
        with self._lock:
            return {ch: ("invalid" if s.invalid else "frozen", s.run) for ch, s in self.stats.items() if s.run}

    def take(self) -> dict[str, tuple[Any, float]]:
        """Everything received since the last take (one value per channel: the newest); on a
        simulated clock, what arrived before the current tick's clock sample."""
        with self._lock:
            now = self._clock.now()
            if self._hold:
                index = self._clock.index
                for channel, held in self._held.items():
                    while held and held[0][0] < index:
                        if channel in self._latest:  # the ticks fell behind: only the newest is used
                            self.stats[channel].superseded += 1
                        _, value, self._arrival[channel] = held.popleft()
                        self._latest[channel] = (value, now)
                latest = self._latest
            else:
                mono = time.monotonic()
                latest = {ch: (value, now - (mono - arrived)) for ch, (value, arrived) in self._latest.items()}
            self._latest = {}
            if self._stamp_age:
                for ch, (value, received) in latest.items():
                    stamp = getattr(value, "stamp", None)
                    if stamp is not None and stamp < received:
                        latest[ch] = (value, stamp)
            self.taken = {channel: self._arrival[channel] for channel in latest}
            return latest

    def summary(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {c: {"received": s.received, "dropped": s.dropped,
                        **({"superseded": s.superseded} if s.superseded else {}),
                        **({"invalid": s.invalid} if s.invalid else {}),
                        **({"frozen": s.frozen} if s.frozen else {}),
                        **({"last_error": s.last_error} if s.last_error else {})}
                    for c, s in self.stats.items()}


class Bus:
    """Opens the session and hands out typed subscriptions and publishers by channel name."""

    def __init__(self, profile: Profile, connect: list[str] | None = None, listen: list[str] | None = None,
                 mode: str | None = None):
        self.profile = profile
        namespace = profile.zenoh.namespace
        if profile.key_style == "rmw_zenoh":
            self.style = make_style("rmw_zenoh", domain=profile.ros_domain, namespace=namespace,
                                    distro=profile.ros_distro, node=profile.name)
            self._json_prefix = f"{namespace.strip('/')}/" if namespace else ""
        else:
            self.style = make_style("ros2dds")
            self._json_prefix = ""
        conf = zenoh_config(profile, connect, listen, mode)
        #: whether the session connects out (to a router or peer), i.e. has a link it can lose
        self.connects_out = json.loads(conf.get_json("connect/endpoints")) not in ([], {}, None)
        self.session = zenoh.open(conf)
        self._handles: list[Any] = []  # keep declarations (and the liveliness token) alive
        self._json_publishers: dict[str, zenoh.Publisher] = {}

    def subscribe_ros(self, channel: str, on_value: Callable[[Any], None], on_error: Callable[[str], None]) -> None:
        """Decode each sample of a ROS channel; a malformed one goes to ``on_error``, never raises."""
        typename = self.profile.typename(channel)
        decode = cdr.codec_for(typename).decode

        def handle(payload: bytes, decode=decode, on_value=on_value, error=cdr.DecodeError) -> None:
            try:
                value = decode(payload)
            except error as exc:
                on_error(str(exc))
                return
            on_value(value)

        self._handles.append(self.style.subscriber(self.session, self.profile.key(channel), typename, handle))

    def ros_publisher(self, channel: str) -> Callable[[Any], None]:
        typename = self.profile.typename(channel)
        codec = cdr.codec_for(typename)
        pub = self.style.publisher(self.session, self.profile.key(channel), typename)
        self._handles.append(pub)
        return lambda value: pub.put(codec.encode(value))

    def json_key(self, channel: str) -> str:
        """Key of a racetree channel (goals, status, events, ...), namespaced in either style."""
        return self._json_prefix + self.profile.key(channel)

    def subscribe_raw(self, channel: str, on_payload: Callable[[bytes], None]) -> None:
        sub = self.session.declare_subscriber(self.json_key(channel), in_order(on_payload))
        self._handles.append(sub)

    def _declare_json(self, channel: str) -> zenoh.Publisher:
        # Above the sensors' DATA priority: a router's queue towards a viewer or a recorder holds
        # the camera's 760 kB frames, and these publishers drop rather than block (a car's tick
        # must not wait), so in the frames' queue a snapshot or an event behind them was dropped
        # (one of ~66 tree snapshots in a 30 s recording). Zenoh keeps a queue per priority.
        pub = self.session.declare_publisher(self.json_key(channel), encoding=zenoh.Encoding.APPLICATION_JSON,
                                             priority=zenoh.Priority.DATA_HIGH)
        self._handles.append(pub)
        return pub

    def json_publisher(self, channel: str) -> Callable[[dict], None]:
        pub = self._declare_json(channel)
        self._json_publishers[channel] = pub
        return lambda obj: pub.put(json.dumps(obj, separators=(",", ":")))

    def has_subscribers(self, channel: str) -> bool:
        """Whether some subscriber of a JSON channel declared so far is known to this session."""
        pub = self._json_publishers.get(channel)
        return pub is not None and pub.matching_status

    def json_text_publisher(self, channel: str) -> Callable[[str], None]:
        """For JSON already encoded (racetree.snapshot joins its text from cached parts)."""
        return self._declare_json(channel).put

    def json_queryable(self, channel: str, answer: Callable[[], dict]) -> None:
        self.json_queryable_at(self.profile.key(channel), answer)

    def json_queryable_at(self, key: str, answer: Callable[[], dict]) -> None:
        """Answer gets on ``key`` (namespaced as the channels are) with ``answer()``, as JSON."""
        key = self._json_prefix + key

        def reply(query: zenoh.Query) -> None:
            query.reply(key, json.dumps(answer(), separators=(",", ":")), encoding=zenoh.Encoding.APPLICATION_JSON)

        self._handles.append(self.session.declare_queryable(key, reply))

    def declare_alive(self, name: str) -> str:
        key = f"{self.json_key('alive')}/{name}"
        self._handles.append(self.session.liveliness().declare_token(key))
        return key

    def close(self) -> None:
        for handle in reversed(self._handles):
            undeclare = getattr(handle, "undeclare", None)
            if undeclare is not None:
                with contextlib.suppress(Exception):  # already gone with a closing session
                    undeclare()
        self._handles.clear()
        self.session.close()


class Events:
    """JSON events on ``racetree/events`` (one object per sample), also kept in memory for status."""

    def __init__(self, publish: Callable[[dict], None] | None, clock, keep: int = 50):
        self._publish = publish
        self._clock = clock
        self._lock = threading.Lock()
        self.recent: list[dict] = []
        self.latest: dict[tuple[str, str | None], dict] = {}  # (type, source) -> its last event
        self._keep = keep

    def emit(self, kind: str, **fields: Any) -> dict:
        event = {"t": round(self._clock.now(), 4), "wall": round(time.time(), 3), "type": kind, **fields}
        with self._lock:
            self.recent.append(event)
            del self.recent[:-self._keep]
            self.latest[(kind, fields.get("source"))] = event
        if self._publish is not None:
            self._publish(event)
        return event
