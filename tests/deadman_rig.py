"""A car on loopback for the deadman: a router process, a driving service, the deadman, and an
observer on the car's keys (what the mux would see). Used by tests/test_deadman.py and
bench/deadman.py.

Every part is a real process over real Zenoh: the router (a Python router session, or zenohd when
given), ``racetree run`` on a tree that drives at a constant speed, ``racetree deadman``. The
observer is a client session of the router that timestamps each drive and safety sample on
arrival (``time.monotonic``), so a latency is "kill sent" to "stop seen by a subscriber of the
safety key" through the router, as on the car.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from bridges import cdr
from racetree.deploy.supervise import apply_nice
from racetree.deploy.units import DEADMAN_NICE, ROUTER_NICE
from tests.conftest import free_port

REPO = Path(__file__).resolve().parents[1]
DRIVE_TREE = "name: drive\nroot:\n  type: ConstantDrive\n  speed: 1.0\n"
PROFILE = """name: deadman_rig
zenoh: {mode: client}
clock: wall
rates: {tick_hz: 40}
"""

ROUTER_SCRIPT = """
import json, sys, threading, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
session = zenoh.open(conf)
print("router up", flush=True)
threading.Event().wait()
"""


def wait_port(port: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.02)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


class Rig:
    def __init__(self, workdir: Path, zenohd: Path | None = None, prioritised: bool = True):
        self.dir = Path(workdir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.zenohd = zenohd
        # the deployed units' Nice= for the router and the deadman (root only, as on the car)
        self.prioritised = prioritised and os.geteuid() == 0
        (self.dir / "drive.yaml").write_text(DRIVE_TREE)
        (self.dir / "profile.yaml").write_text(PROFILE)
        self.router: subprocess.Popen | None = None
        self.service: subprocess.Popen | None = None
        self.deadman: subprocess.Popen | None = None
        self.lock = threading.Lock()
        self.samples: list[tuple[float, str, float]] = []  # (monotonic, "drive"|"safety", speed)
        self.events: list[tuple[float, dict]] = []
        self.observer: zenoh.Session | None = None
        self._env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")

    # --- processes ---------------------------------------------------------------------------
    def _spawn(self, name: str, argv: list[str], nice: int = 0) -> subprocess.Popen:
        log = open(self.dir / f"{name}.log", "ab")  # noqa: SIM115 (the child owns it)
        nice = nice if self.prioritised else 0
        try:
            return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self._env, cwd=self.dir,
                                    preexec_fn=(lambda: apply_nice(nice)) if nice else None)
        finally:
            log.close()

    def start_router(self) -> None:
        if self.zenohd is not None:
            conf = self.dir / "zenohd.json5"
            conf.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [self.endpoint]},
                                        "scouting": {"multicast": {"enabled": False}}}))
            self.router = self._spawn("router", [str(self.zenohd), "-c", str(conf)], ROUTER_NICE)
        else:
            self.router = self._spawn("router", [sys.executable, "-c", ROUTER_SCRIPT, self.endpoint], ROUTER_NICE)
        wait_port(self.port, 20)

    def start_service(self) -> None:
        self.service = self._spawn("service", [sys.executable, "-m", "racetree", "run", "drive.yaml", "--profile",
                                               "profile.yaml", "--connect", self.endpoint, "--quiet"])

    def start_deadman(self) -> None:
        self.deadman = self._spawn("deadman", [sys.executable, "-m", "racetree", "deadman", "--profile", "profile.yaml",
                                               "--connect", self.endpoint], DEADMAN_NICE)

    def connect_observer(self) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("connect/timeout_ms", "-1")  # after a router restart, keep trying, often
        conf.insert_json5("connect/retry", '{"period_init_ms": 20, "period_max_ms": 50, "period_increase_factor": 1.0}')
        self.observer = zenoh.open(conf)
        for key, kind in (("drive", "drive"), ("vesc/low_level/input/safety", "safety")):
            self.observer.declare_subscriber(key, lambda s, kind=kind: self._on_drive(kind, s))
        self.observer.declare_subscriber("racetree/events", self._on_event)

    def _on_drive(self, kind: str, sample) -> None:
        now = time.monotonic()
        try:
            speed = cdr.DRIVE.decode(sample.payload.to_bytes()).speed
        except cdr.DecodeError:  # the tests' own garbage
            return
        with self.lock:
            self.samples.append((now, kind, speed))

    def _on_event(self, sample) -> None:
        now = time.monotonic()
        with self.lock:
            self.events.append((now, json.loads(sample.payload.to_bytes())))

    def start(self) -> None:
        self.start_router()
        self.connect_observer()
        self.start_deadman()
        self.start_service()

    def stop(self) -> None:
        if self.observer is not None:
            self.observer.close()
        for proc in (self.service, self.deadman, self.router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()

    def __enter__(self) -> Rig:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- observations ------------------------------------------------------------------------
    def since(self, t: float, kind: str | None = None) -> list[tuple[float, str, float]]:
        with self.lock:
            return [s for s in self.samples if s[0] >= t and (kind is None or s[1] == kind)]

    def events_since(self, t: float, kind: str) -> list[dict]:
        with self.lock:
            return [e for at, e in self.events if at >= t and e.get("type") == kind]

    def wait_driving(self, timeout: float = 30.0) -> None:
        """Wait until the service drives and the deadman has let go: moving drive commands for
        0.3 s with no stop on the safety key in that window."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            now = time.monotonic()
            window = self.since(now - 0.3)
            if (any(k == "drive" and v > 0 for _, k, v in window) and not any(k == "safety" for _, k, _v in window)
                    and self.deadman_running()):
                return
            time.sleep(0.05)
        raise TimeoutError(f"the service did not drive with the deadman released within {timeout:g} s; "
                           f"logs in {self.dir}")

    def deadman_running(self) -> bool:
        return self.deadman is not None and self.deadman.poll() is None

    def first_stop_after(self, t: float, timeout: float = 3.0) -> float | None:
        """Seconds from ``t`` to the first stop on the safety key after it, or None."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            stops = [s for s in self.since(t, "safety") if s[2] == 0.0]
            if stops:
                return stops[0][0] - t
            time.sleep(0.005)
        return None

    def kill_service(self) -> float:
        """SIGKILL the driving service; returns the monotonic time the signal was sent."""
        return _kill(self.service, time.monotonic)

    def kill_router(self) -> float:
        """SIGKILL the router; returns the wall time (the deadman's log is in wall time)."""
        return _kill(self.router, time.time)

    def restart_router(self, down_s: float) -> tuple[float, float]:
        """SIGKILL the router, keep it down ``down_s``, start it again: (monotonic time of the kill,
        monotonic time it listens again)."""
        killed = time.monotonic()
        self.kill_router()
        time.sleep(down_s)
        self.start_router()
        return killed, time.monotonic()

    def first_drive_after(self, t: float, timeout: float = 5.0) -> float | None:
        """Monotonic arrival of the first moving drive command after ``t``, or None."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            moving = [s for s in self.since(t, "drive") if s[2] > 0]
            if moving:
                return moving[0][0]
            time.sleep(0.005)
        return None

    def deadman_log_events(self) -> list[dict]:
        """The deadman's events as it logged them (journald's copy: it has them with no router too)."""
        events = []
        for line in (self.dir / "deadman.log").read_text().splitlines():
            if line.startswith("{"):
                events.append(json.loads(line))
        return events

    def stop_logged_after(self, wall: float, timeout: float = 3.0) -> float:
        """Wall time of the deadman's first logged ``deadman_stop`` after ``wall``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in self.deadman_log_events():
                if e["type"] == "deadman_stop" and e["wall"] >= wall - 0.001:
                    return e["t"]
            time.sleep(0.01)
        raise TimeoutError(f"the deadman logged no stop after {wall}")

    def router_lost_after(self, wall: float, timeout: float = 3.0) -> float | None:
        """Seconds from ``wall`` to the deadman's logged decision that the router is lost, or None."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in self.deadman_log_events():
                if e["wall"] >= wall - 0.001 and "router_lost" in e.get("reasons", ()):
                    return e["t"] - wall
            time.sleep(0.01)
        return None


def wall_of(monotonic: float) -> float:
    """A monotonic instant of this process as wall time (the deadman logs wall time)."""
    return time.time() - (time.monotonic() - monotonic)


def _kill(proc: subprocess.Popen | None, clock) -> float:
    assert proc is not None
    t = clock()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return t
