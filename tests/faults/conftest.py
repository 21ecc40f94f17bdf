"""The fault suite's runs, started together once per session (they share the machine's two cores
and finish in about the time of the longest) and waited for by the tests that read them."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bridges.cdr import CLOCK
from sim.node import client_config
from tests.conftest import free_port
from tests.faults.harness import Run, crashing_tree, start_sim, stop, wait_listening

ZENOHD = Path.home() / ".cache" / "racetree" / "zenoh-1.10.2" / "zenohd"

# The track tree depends on the scan, the camera, the odometry and the clock. Each window is long
# enough that a car still driving after the deadline and its braking time is caught, and the next
# one starts once the car is back up to speed. Faults that do not make an input stale share windows
# on different channels.
TRACK_FAULTS = [
    "scan-dropout@3:1.5",
    "image-dropout@7:1.5",
    "odom-dropout@11:1.5",
    "clock-dropout@15:1",
    "scan-corrupt@18:1.5,truncate",
    "image-corrupt@22:1.5,garble",
    "odom-corrupt@26:1.5,garble",
    "scan-nan@30:1.5,1",
    "image-freeze@34:1.5",
    "scan-delay@38:1.5,0.6",
    "scan-nan@42:1,0.3", "image-reorder@42:1", "odom-duplicate@42:1",
    "scan-inf@44:1,0.3", "image-duplicate@44:1", "odom-reorder@44:1",
    "scan-flood@46:1.5,10", "odom-delay@46:1,0.05",
    "scan-reorder@48:1", "image-delay@48:1,0.05",
]
CRASH = (50.0, 1.5)  # the crashing leaf raises in [50, 51.5)
# Time runs back 5 s (a simulator reset) for half a second, then steps forward again, at full
# speed once the car is back up to it after the crash (the last window: it ends in a clock 5 s on).
JUMP = "clock-jump@54:0.5,-5"
TRACK_END = 57.0

# The city tree localizes itself when the car's pose goes stale (behaviors.localize: the service's
# own MCL takes over after 0.2 s and hands back when the pose returns), so a stale pose must not
# stop it; its clock fault comes first, while the car is driving (at 21 s it waits at goal 1).
CITY_FAULTS = [
    "clock-corrupt@1.5:1",
    "pose-dropout@4:1.5",
    "pose-corrupt@8:1.5,garble",
    "pose-delay@12:1,0.05",
    "pose-reorder@16:1", "image-flood@16:1,3",
    "pose-duplicate@18:1",
]
CITY_END = 24.0

# zenohd killed at sim time 6 s, back 1 wall second later. In the city (3 m/s): cut off, the car
# rolls on its last command for the mux's 0.25 s and brakes with its last steering, 1.5 m blind;
# at the track's 4 m/s that is 2.3 m, and a lane follower's held correction crosses lane 1's line.
ROUTER_DOWN = (6.0, 1.0)
ROUTER_END = 14.0


class RouterRestart:
    """zenohd on a free port; killed when the simulated clock passes ``at`` and started again on
    the same port ``down_s`` wall seconds later."""

    def __init__(self, at: float, down_s: float):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.at, self.down_s = at, down_s
        self.killed_at: float | None = None  # the last clock seen before the kill
        self.proc = self._start()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _start(self) -> subprocess.Popen:
        proc = subprocess.Popen([str(ZENOHD), "-l", self.endpoint, "--no-multicast-scouting"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_listening(self.port, proc)
        return proc

    def _watch(self) -> None:
        latest = [0.0]
        session = zenoh.open(client_config(self.endpoint))
        try:
            session.declare_subscriber("clock", lambda s: latest.__setitem__(0, CLOCK.decode(s.payload.to_bytes())))
            while latest[0] < self.at and not self._done.is_set():
                time.sleep(0.005)
            if self._done.is_set():
                return
            self.proc.kill()
            self.proc.wait()
            self.killed_at = latest[0]
        finally:
            session.close()
        time.sleep(self.down_s)
        self.proc = self._start()

    def start(self) -> RouterRestart:
        self._thread.start()
        return self

    def terminate(self) -> None:
        self._done.set()
        self._thread.join(timeout=30)
        self.proc.kill()
        self.proc.wait()


def busy() -> subprocess.Popen:
    """A process that spins on one core for as long as it lives (CPU contention)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


class Runs(dict):
    """The runs by name; a test of a run not started (RACETREE_FAULT_RUNS) is skipped."""

    def __missing__(self, name: str) -> Run:
        pytest.skip(f"run {name!r} not started (RACETREE_FAULT_RUNS={os.environ.get('RACETREE_FAULT_RUNS')})")


@pytest.fixture(scope="session")
def fault_runs(tmp_path_factory) -> dict[str, Run]:
    """The runs: the track (sensor, clock and crash faults, the service started here with the
    test-only leaves), the city (pose and clock faults, beside a busy process), the city through
    zenohd (restarted mid-run); the track's clock jumps at the end. They run side by side;
    each test waits for its own."""
    base = tmp_path_factory.mktemp("faults")
    tree = crashing_tree(base / "track_crashing.yaml", *CRASH)
    # RACETREE_FAULT_RUNS=track,router starts only those (to try one protection removed, say).
    wanted = set(os.environ.get("RACETREE_FAULT_RUNS", "track,city,router").split(","))
    runs = Runs()
    router = None
    try:
        if "track" in wanted:
            runs["track"] = start_sim("track", base / "track", ["--world", "track", "--max-time", str(TRACK_END)],
                                      [*TRACK_FAULTS, JUMP], service_tree=tree, port=free_port())
        if "city" in wanted:
            runs["city"] = start_sim("city", base / "city", ["--world", "city", "--max-time", str(CITY_END)],
                                     CITY_FAULTS)
            runs["city"].helpers.append(busy())
            runs["city"].stop_helpers_with_the_sim()
        if "router" in wanted and ZENOHD.exists():
            router = RouterRestart(*ROUTER_DOWN)
            runs["router"] = start_sim("router", base / "router", ["--world", "city", "--max-time", str(ROUTER_END)],
                                       [], connect=router.endpoint)
            runs["router"].router = router
            router.start()
        yield runs
    finally:
        for run in runs.values():
            for proc in [*run.procs, *run.helpers]:
                stop(proc)
        if router is not None:
            router.terminate()
