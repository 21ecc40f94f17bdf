"""The watchdogs of a service on the sim clock over real Zenoh, in lockstep with a stand-in
simulator: a stale scan stops the car at the first tick past its deadline, a simulation that
restarts is followed without its step being taken for time, and a silent clock is reported."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from bridges import cdr
from bridges.types import Odometry, Scan
from racetree.loader import load
from racetree.profile import Profile
from racetree.service import Service
from tests.conftest import zenoh_session
from tests.test_service_zenoh import Collector, wait_for
from tests.watchdog_rig import guarded_tree

TREE = guarded_tree("    - {type: ConstantDrive, name: Drive, speed: 1.0, reason: driving}\n")

RANGES = np.full(1081, 5.0, np.float32)


def stamped(t: float) -> tuple[bytes, bytes]:
    """A scan and odometry stamped ``t`` (on the sim clock a sample is no younger than its stamp)."""
    return (cdr.SCAN.encode(Scan(t, -2.35, 0.0044, 0.06, 30.0, RANGES)),
            cdr.ODOMETRY.encode(Odometry(t, 0.0, 0.0, 0.0, speed=1.0)))


class Sim:
    """Puts the samples of one step, then its clock, and waits for the drive stamped with it."""

    def __init__(self, session):
        self.session = session
        self.drives = Collector(session, "drive", cdr.DRIVE.decode)
        self.events: list[dict] = []
        session.declare_subscriber("racetree/events", lambda s: self.events.append(json.loads(s.payload.to_bytes())))
        self.pubs = {k: session.declare_publisher(k) for k in ("scan", "odom", "clock")}

    def step(self, t: float, scan: bool = True) -> float:
        scan_bytes, odom_bytes = stamped(t)
        if scan:
            self.pubs["scan"].put(scan_bytes)
        self.pubs["odom"].put(odom_bytes)
        self.pubs["clock"].put(cdr.CLOCK.encode(t))
        drive = wait_for(lambda: next((d for d in self.drives.items if abs(d.stamp - t) < 1e-6), None),
                         timeout=3.0, every=0.001)
        return drive.speed


@pytest.fixture
def sim_service(tmp_path, router_endpoint):
    (tmp_path / "tree.yaml").write_text(TREE)
    profile = Profile(name="test", clock="sim", tick_hz=50.0)
    profile.limits.max_age["clock"] = 0.5
    service = Service(load(tmp_path / "tree.yaml"), profile, name="svc", connect=[router_endpoint])
    thread = threading.Thread(target=service.run, daemon=True)
    session = zenoh_session("peer", connect=[router_endpoint])
    sim = Sim(session)
    thread.start()
    wait_for(lambda: [r for r in session.liveliness().get("racetree/alive/*", timeout=1.0) if r.ok])
    time.sleep(0.2)
    yield service, sim
    service.stop()
    thread.join(timeout=5)
    session.close()


def test_stale_scan_stop_a_reset_and_a_silent_clock(sim_service):
    service, sim = sim_service
    t = 100.0
    for _ in range(5):
        t = round(t + 0.02, 4)
        assert sim.step(t) == 1.0 or t < 100.05  # the first tick or two: samples on their way
    last_scan = t
    # no scan from now on: 0.15 s later the car is driving still, 0.16 s later (the next tick) it is held
    speeds = {}
    while t < last_scan + 0.2:
        t = round(t + 0.02, 4)
        speeds[round(t - last_scan, 4)] = sim.step(t, scan=False)
    assert speeds[0.14] == 1.0 and speeds[0.16] == 0.0, speeds
    stale = wait_for(lambda: next((e for e in sim.events if e["type"] == "input_stale"), None), timeout=2.0)
    assert stale["channel"] == "scan" and stale["reason"] == "stale scan: 0.16 s old (max 0.15 s)"
    t = round(t + 0.02, 4)
    assert sim.step(t) == 1.0  # the scan is back: driving at the same tick
    # the event goes out after the tick's drive: it may land a moment after the drive did
    wait_for(lambda: any(e["type"] == "input_fresh" and e["channel"] == "scan" for e in sim.events), timeout=2.0)

    # the simulation restarts at 0: the next tick is there at once, and the scan received 0.02 s
    # before the restart is 0.02 s old after it (not stamped 100 s in the future: a stop); the
    # leaves are told the step (RaceBehaviour.clock_jumped) to move timers of their own
    told = []
    leaf = next(n for n in service.tree.root.iterate() if n.name == "Drive")
    leaf.clock_jumped = told.append
    assert sim.step(0.0, scan=False) == 1.0
    jump = wait_for(lambda: next((e for e in sim.events if e["type"] == "clock_jump"), None), timeout=2.0)
    assert jump["step_s"] == pytest.approx(-t) and jump["clock"] == "sim"
    assert told == [pytest.approx(-t)]
    assert sim.step(0.02) == 1.0

    # the clock falls silent: no tick, so no command; said once, and once when it is back
    time.sleep(0.8)
    status = service.status()
    assert status["watchdog"]["clock"]["stale"] and status["watchdog"]["clock"]["age_s"] > 0.5
    assert status["watchdog"]["clock_jumps"] == 1
    assert sim.step(0.04) == 1.0
    wait_for(lambda: any(e["type"] == "input_fresh" and e["channel"] == "clock" for e in sim.events), timeout=2.0)
    clock_stale = [e for e in sim.events if e["type"] == "input_stale" and e["channel"] == "clock"]
    assert len(clock_stale) == 1 and "no tick runs" in clock_stale[0]["reason"]
