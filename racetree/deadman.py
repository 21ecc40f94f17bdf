"""``racetree deadman``: the car-side watcher that holds the car stopped whenever the service is not
driving it.

The car's Ackermann mux keeps obeying the last navigation command until that input times out (if
it has a timeout at all). A service that crashes, hangs or loses its link therefore leaves the car
rolling on its last command. The deadman is a separate small process on the car, started by its own
systemd unit, that puts a stop on the mux's safety input (the profile's ``safety`` key, highest
priority) at the mux's rate while any of these holds:

* ``service_gone``: the service's liveliness token ``racetree/alive/<name>`` is not there (the
  router drops it the moment the service's session dies, SIGKILL included);
* ``drive_stale``: no drive command arrived for more than ``stale_s`` (200 ms): a hung service, or
  one that stopped publishing;
* ``router_lost``: the deadman's own session has no router. Its stops cannot leave the car then,
  but it keeps them going so the first sample on the safety key after the router returns is a
  stop, and the car does not resume on a stale command before the service is back.

It releases (stops putting) once every reason is gone and a drive command newer than the stop
arrived. Each change is an event on ``racetree/events`` (``deadman_stop``, ``deadman_reasons``,
``deadman_release``, with ``source: deadman``) and a JSON line on stderr, which journald keeps
when the router is not there to carry the event.

It shares nothing with the service's code path: it imports the codecs and key styles (``bridges``)
and reads the same car profile for the keys and the session config; no tree, runner or arbiter.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bridges import cdr
from bridges.keystyle import make_style
from bridges.types import Drive
from racetree.profile import Profile, load_profile, zenoh_config

STALE_S = 0.2
RATE_HZ = 50.0  # the course car's mux runs its safety input at 50 Hz (20 ms)
REASONS = ("router_lost", "service_gone", "drive_stale")


@dataclass
class Watch:
    """What the deadman knows, updated from Zenoh's threads and read once per period."""

    alive: set[str] = field(default_factory=set)
    last_drive: float | None = None  # time.monotonic() of the newest drive command
    drives: int = 0
    dropped: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Deadman:
    """Watches one service; :meth:`step` decides and, while stopped, puts one stop."""

    def __init__(self, profile: Profile, name: str = "racetree", connect: list[str] | None = None,
                 stale_s: float = STALE_S, rate_hz: float = RATE_HZ, log=sys.stderr):
        self.profile = profile
        self.name = name
        self.stale_s = stale_s
        self.period = 1.0 / rate_hz
        self._log = log
        self.watch = Watch()
        self.wake = threading.Event()
        self.stopped_since: float | None = None  # monotonic start of the current stop
        self.stopped_wall: float | None = None
        self.reasons: tuple[str, ...] = ()
        self.stops_sent = 0
        style_options = {}
        prefix = ""
        if profile.key_style == "rmw_zenoh":
            ns = profile.zenoh.namespace
            style_options = {"domain": profile.ros_domain, "namespace": ns, "distro": profile.ros_distro,
                             "node": f"{name}_deadman"}
            prefix = f"{ns.strip('/')}/" if ns else ""
        style = make_style(profile.key_style, **style_options)
        self.alive_key = f"{prefix}{profile.key('alive')}/{name}"
        self.events_key = prefix + profile.key("events")
        # Client of the car's router whatever the profile says: the deadman lives beside it. It
        # retries a lost router after 100 ms, then every 500 ms at most (profile.RECONNECT_RETRY;
        # Zenoh's default starts at 1 s): its first stop after the router returns is out soon after.
        self.session = zenoh.open(zenoh_config(profile, connect, mode="client"))
        self._safety = style.publisher(self.session, profile.key("safety"), profile.typename("safety"))
        self._events = self.session.declare_publisher(self.events_key, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._drive_sub = style.subscriber(self.session, profile.key("drive"), profile.typename("drive"), self._on_drive)
        self._alive_sub = self.session.liveliness().declare_subscriber(self.alive_key, self._on_alive, history=True)

    # --- Zenoh threads -----------------------------------------------------------------------
    def _on_drive(self, payload: bytes) -> None:
        try:
            cdr.DRIVE.decode(payload)
        except cdr.DecodeError:
            with self.watch.lock:
                self.watch.dropped += 1
            return
        with self.watch.lock:
            self.watch.last_drive = time.monotonic()
            self.watch.drives += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.watch.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.watch.alive.add(key)
            else:
                self.watch.alive.discard(key)
        if sample.kind != zenoh.SampleKind.PUT:
            self.wake.set()  # the service is gone: decide now, not at the next period

    # --- one period -------------------------------------------------------------------------
    def current_reasons(self, now: float) -> tuple[str, ...]:
        with self.watch.lock:
            alive, last = bool(self.watch.alive), self.watch.last_drive
        found = []
        if not self.session.info.routers_zid():
            found.append("router_lost")
        if not alive:
            found.append("service_gone")
        if last is None or now - last > self.stale_s:
            found.append("drive_stale")
        return tuple(found)

    def step(self, now: float | None = None) -> bool:
        """Decide, emit what changed, and put a stop while stopped. Returns whether it stopped."""
        now = time.monotonic() if now is None else now
        reasons = self.current_reasons(now)
        if self.stopped_since is None:
            if reasons:
                self.stopped_since, self.stopped_wall = now, time.time()
                self.reasons = reasons
                self._emit("deadman_stop", reasons=list(reasons), detail=self._detail(now))
        else:
            with self.watch.lock:
                fresh_after_stop = self.watch.last_drive is not None and self.watch.last_drive > self.stopped_since
            if not reasons and fresh_after_stop:
                self._emit("deadman_release", stopped_s=round(now - self.stopped_since, 3), stops=self.stops_sent)
                self.stopped_since = self.stopped_wall = None
                self.reasons = ()
                return False
            if reasons != self.reasons:
                self.reasons = reasons
                self._emit("deadman_reasons", reasons=list(reasons), stopped_since=round(self.stopped_wall, 3),
                           detail=self._detail(now))
        if self.stopped_since is not None:
            self._safety.put(cdr.DRIVE.encode(Drive(time.time(), 0.0, 0.0)))
            self.stops_sent += 1
            return True
        return False

    def _detail(self, now: float) -> dict[str, Any]:
        with self.watch.lock:
            last = self.watch.last_drive
            return {"alive_key": self.alive_key, "alive": sorted(self.watch.alive),
                    "drive_age_s": None if last is None else round(now - last, 3), "drives": self.watch.drives,
                    "drive_dropped": self.watch.dropped}

    def _emit(self, kind: str, **fields: Any) -> None:
        wall = time.time()
        event = {"t": round(wall, 4), "wall": round(wall, 3), "type": kind, "source": "deadman", **fields}
        line = json.dumps(event, separators=(",", ":"))
        print(line, file=self._log, flush=True)
        try:
            self._events.put(line)
        except Exception as exc:  # a closing session: the log line above already says it
            print(f"deadman: event not published: {exc}", file=self._log, flush=True)

    def run(self, stop: threading.Event) -> None:
        """Step at the mux's rate until ``stop`` is set, on a fixed schedule (no drift), and at
        once when the service's token goes (``wake``); set ``wake`` after ``stop`` to end it."""
        next_at = time.monotonic()
        while not stop.is_set():
            self.step()
            next_at += self.period
            delay = next_at - time.monotonic()
            if delay < -self.period:  # fell behind (a stalled machine): do not burst to catch up
                next_at, delay = time.monotonic(), 0.0
            if self.wake.wait(max(delay, 0.0)):
                self.wake.clear()
                next_at = time.monotonic()

    def close(self) -> None:
        self.session.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="course_car", help="car profile (name or path): keys, key style, session")
    p.add_argument("--name", default="racetree", help="the service to watch: its token racetree/alive/NAME")
    p.add_argument("--connect", action="append", metavar="EP", help="the car's router (overrides the profile); repeatable")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh config file (TLS, credentials); overrides the profile's")
    p.add_argument("--stale-ms", type=float, default=STALE_S * 1000, help="drive commands older than this stop the car (default 200)")
    p.add_argument("--rate", type=float, default=RATE_HZ, help="stops per second while stopped: the mux's rate (default 50)")


def run(args: argparse.Namespace) -> int:
    from racetree.diagnostics import InputError

    try:
        profile = load_profile(args.profile)
    except InputError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.zenoh_config:
        profile.zenoh.config_file = args.zenoh_config
    if not (args.stale_ms > 0 and args.rate > 0):
        print("racetree deadman: --stale-ms and --rate must be positive", file=sys.stderr)
        return 2
    endpoints = args.connect or profile.zenoh.connect
    print(f"racetree deadman: connecting to the router at {', '.join(endpoints) or '(profile default)'}", file=sys.stderr)
    try:
        deadman = Deadman(profile, args.name, args.connect or None, args.stale_ms / 1000, args.rate)
    except Exception as exc:  # no router yet: exit non-zero so systemd restarts us
        print(f"racetree deadman: cannot open a session: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(*_) -> None:
        stop.set()
        deadman.wake.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"racetree deadman: watching {deadman.alive_key} and {profile.key('drive')}; stops go to "
          f"{profile.key('safety')} at {args.rate:g} Hz", file=sys.stderr, flush=True)
    try:
        deadman.run(stop)
    finally:
        deadman.close()
    return 0
