"""Runs of ``python -m sim`` with a fault schedule, the real service over real Zenoh, and what
they left behind: the report (its ``faults`` section), the service's events and the driven path."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
TRACK_TREE = ROOT / "trees" / "track_racing.yaml"
# The service with the test-only leaves registered (tests/faults/leaves.py), run as `racetree run`.
SERVICE = [sys.executable, "-c", "import sys, tests.faults.leaves; from racetree.cli import main; sys.exit(main())"]


def crashing_tree(out: Path, at_s: float, for_s: float) -> Path:
    """The track tree with a leaf that raises during [at_s, at_s + for_s) first in its race."""
    doc = yaml.safe_load(TRACK_TREE.read_text())
    race = next(c for c in doc["root"]["children"] if c.get("name") == "Race")
    race["children"].insert(0, {"type": "RaiseDuring", "name": "Crashing leaf", "at_s": at_s, "for_s": for_s})
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


@dataclass
class Run:
    """A simulator run in the background; :meth:`wait` gives its outputs."""

    name: str
    out: Path
    procs: list[subprocess.Popen]
    started: float = field(default_factory=time.monotonic)
    wall_s: float = 0.0
    stderr: str = ""
    report: dict = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    trace: np.ndarray | None = None
    service_rc: int | None = None
    helpers: list[subprocess.Popen] = field(default_factory=list)  # stopped when the simulator is done
    router: object | None = None  # the zenohd a run goes through, when a test restarts it

    def stop_helpers_with_the_sim(self) -> None:
        """The helpers (a busy process) go as soon as the simulator is done, not when a test asks."""
        def watch():
            self.procs[0].wait()
            for proc in self.helpers:
                stop(proc)
        threading.Thread(target=watch, daemon=True).start()

    def wait(self, timeout: float = 900.0) -> Run:
        if self.report:
            return self
        sim, *service = self.procs
        try:
            sim.wait(timeout=timeout)
        finally:
            for proc in [*service, *self.helpers]:
                stop(proc)
            if sim.poll() is None:
                sim.kill()
        self.wall_s = time.monotonic() - self.started
        self.service_rc = service[0].returncode if service else None
        self.stderr = (self.out / "stderr.txt").read_text()
        path = self.out / "report.json"
        assert path.exists(), f"{self.name}: no report\n{self.stderr[-3000:]}"
        self.report = json.loads(path.read_text())
        self.events = [json.loads(line) for line in (self.out / "events.jsonl").read_text().splitlines() if line]
        self.trace = np.loadtxt(self.out / "trace.csv", delimiter=",", skiprows=1, ndmin=2)
        return self

    def fault(self, spec: str) -> dict:
        return next(f for f in self.wait().report["faults"] if f["fault"] == spec)

    def distance(self, t0: float, t1: float) -> float:
        """Metres driven in [t0, t1] (from the 0.1 s trace)."""
        t, x, y = self.wait().trace.T
        sel = (t >= t0) & (t <= t1)
        return float(np.hypot(np.diff(x[sel]), np.diff(y[sel])).sum())

    def missed_ticks(self) -> int:
        line = next((ln for ln in self.wait().stderr.splitlines() if ln.startswith("sim: ") and "missed ticks" in ln), "")
        return int(line.split()[1]) if line else 0


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Wait for a router to listen on 127.0.0.1:port (or its process to exit)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def start_sim(name: str, out: Path, args: list[str], faults: list[str], service_tree: Path | None = None,
              port: int | None = None, connect: str | None = None) -> Run:
    """``python -m sim ARGS --fault ...``; with ``service_tree`` the service is started here (with
    the test-only leaves) instead of by the simulator."""
    out.mkdir(parents=True, exist_ok=True)
    # A fresh machine compiles the numba kernels first (the suite runs before the rest): no hurry.
    cmd = [sys.executable, "-m", "sim", *args, "--quiet", "--startup-timeout", "300", "--report", str(out / "report.json"),
           "--events", str(out / "events.jsonl"), "--trace", str(out / "trace.csv")]
    cmd += [a for f in faults for a in ("--fault", f)]
    if connect:
        cmd += ["--connect", connect]
    if service_tree is not None:
        cmd += ["--no-service", "--port", str(port)]
    stderr = (out / "stderr.txt").open("w")
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr)]
    if service_tree is not None:
        wait_listening(port, procs[0])
        procs.append(subprocess.Popen([*SERVICE, "run", str(service_tree), "--profile", "sim", "--connect",
                                       connect or f"tcp/127.0.0.1:{port}"], cwd=ROOT, stdout=stderr, stderr=stderr))
    return Run(name, out, procs)


def halted(run: Run, t0: float, t1: float, tolerance_m: float = 0.01) -> bool:
    """The car did not move in [t0, t1]."""
    return t1 <= t0 or run.distance(t0, t1) <= tolerance_m


def braking_s(speed: float, decel: float = 6.0) -> float:
    return abs(speed) / decel if math.isfinite(speed) else math.inf
