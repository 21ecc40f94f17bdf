"""A leaf that raises, and the Zenoh router restarted under a running mission."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.faults.conftest import CRASH, JUMP, ROUTER_DOWN, ROUTER_END, ZENOHD
from tests.faults.harness import braking_s, halted

# The first test to read a run waits for it: on a loaded host, minutes.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

REACTION_S = 0.1 + 0.04  # the reaction allowed after the fault, plus the car's actuation latency


def test_crashed_leaf_stops_the_car_and_the_service_keeps_ticking(fault_runs):
    run = fault_runs["track"].wait()
    t0, t1 = CRASH[0], CRASH[0] + CRASH[1]
    # The leaf fails alone, with its error as the reason (not the whole tick, caught around it).
    said = [e for e in run.events if e["type"] == "leaf_fault" and "injected crash" in e.get("error", "")]
    assert said and t0 <= said[0]["t"] <= t0 + 0.05, [e for e in run.events if "crash" in json.dumps(e)][:3]
    speed = run.distance(t0 - 0.5, t0) / 0.5
    assert halted(run, t0 + REACTION_S + braking_s(speed) + 0.1, t1), run.distance(t0, t1)
    assert run.missed_ticks() == 0  # the service answered every tick through the crash
    assert run.distance(t1, t1 + 2.0) > 1.0  # and drives on once the leaf stops raising


def test_router_restart_the_service_reconnects_and_the_mission_resumes(fault_runs):
    if not ZENOHD.exists():
        pytest.skip(f"zenohd not built at {ZENOHD} (make test builds it: scripts/build_zenoh_bridge.sh)")
    run = fault_runs["router"].wait()
    router = run.router
    assert router.killed_at is not None and router.killed_at >= ROUTER_DOWN[0], "the router was never restarted"
    assert run.report["infractions"] == dict.fromkeys(run.report["infractions"], 0), run.report
    assert run.report["sim_time_s"] >= ROUTER_END - 0.05
    assert run.missed_ticks() > 0  # the outage was seen: no drive commands while the router was down
    t = router.killed_at
    speed = run.distance(t - 0.5, t) / 0.5
    tt, x, y = run.trace.T
    step = np.hypot(np.diff(x, prepend=x[0]), np.diff(y, prepend=y[0]))  # metres per 0.1 s sample
    # The car's mux ran out the last command (0.25 s) and braked: the car stood while cut off...
    rest = (tt > t) & (step < 1e-4)
    assert rest.any(), "the car never stopped while the router was down"
    stood = float(tt[rest][0])
    assert stood <= t + 0.25 + REACTION_S + braking_s(speed) + 0.2, f"at rest only {stood - t:.2f} s after the cut"
    # ...and the mission resumed once the service was back, within 1.2 s of the router's
    # return (0.1-0.8 s seen at load 14-24; Zenoh's own retry takes about 2 s).
    moving = (tt > stood) & (step > 1e-3)
    assert moving.any() and run.distance(stood, ROUTER_END) > 5.0, run.distance(stood, ROUTER_END)
    resumed = float(tt[moving][0]) - t
    assert resumed <= ROUTER_DOWN[1] + 1.2, f"the car drove again {resumed:.2f} s after the router went down"

def test_clock_jump_back_and_forward_the_service_ticks_on_and_the_car_stays_in_lane(fault_runs):
    run = fault_runs["track"].wait()
    entry = run.fault(JUMP)
    assert entry["samples"] > 0 and entry["missed_ticks"] == 0, entry  # a tick at every clock, however it reads
    assert run.distance(entry["start_s"], entry["end_s"]) > 1.0  # the car drove on through the jump
    assert any(e["type"] == "clock_jump" for e in run.events)
    # Neither the step back nor the step forward is time without a line: the follower never let go.
    let_go = [e for e in run.events if e["type"] in ("drive_source", "preempted") and e["t"] >= entry["start_s"]
              and e.get("reason") in ("lane stopped", "lane slowing", "lane waiting")]
    assert not let_go, let_go
    assert run.report["infractions"] == dict.fromkeys(run.report["infractions"], 0), run.report
