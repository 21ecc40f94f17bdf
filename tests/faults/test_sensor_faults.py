"""Each sensor and clock fault, asserted on its own window of a combined run: the report's
infractions stay 0, an input the tree depends on that goes stale stops the car within one tick
of its deadline (the car does not move once that, the actuation latency and its braking time are
past), the mission resumes when the input is fresh again, and a fault that leaves the input fresh
changes nothing."""

from __future__ import annotations

import pytest

from tests.faults.conftest import CITY_END, CITY_FAULTS, TRACK_END, TRACK_FAULTS

# The first test to read a run waits for it: on a loaded host, minutes.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

TICK = 0.02
# Where the protection is not built yet (strict: the test must start passing when it is).
MISSING: dict[str, str] = {}


def _staling(spec: str) -> bool:
    """Faults after which the input carries no news until the window ends: the car must stop."""
    kind = spec.split("@")[0].split("-", 1)[1]
    param = spec.partition(",")[2]
    return kind in ("dropout", "corrupt", "freeze") or (kind == "delay" and float(param) > 0.3) or (
        kind == "nan" and float(param) > 0.5)


def _cases(run: str, specs: list[str]):
    for spec in specs:
        marks = [pytest.mark.xfail(strict=True, reason=MISSING[spec])] if spec in MISSING else []
        yield pytest.param(run, spec, marks=marks, id=f"{run}:{spec}")


def _car_pose(spec: str) -> bool:
    return spec.startswith("pose-")


STALE_CASES = [*_cases("track", [s for s in TRACK_FAULTS if _staling(s)]),
               *_cases("city", [s for s in CITY_FAULTS if _staling(s) and not _car_pose(s)])]
HANDOVER_CASES = [*_cases("city", [s for s in CITY_FAULTS if _staling(s) and _car_pose(s)])]
FRESH_CASES = [*_cases("track", [s for s in TRACK_FAULTS if not _staling(s)]),
               *_cases("city", [s for s in CITY_FAULTS if not _staling(s)])]


@pytest.mark.parametrize("name", ["track", "city"])
def test_no_infractions_and_no_missed_ticks(fault_runs, name):
    run = fault_runs[name].wait()
    assert run.report["infractions"] == dict.fromkeys(run.report["infractions"], 0), run.report
    assert run.missed_ticks() == 0, run.stderr[-2000:]
    assert run.report["sim_time_s"] >= {"track": TRACK_END, "city": CITY_END}[name] - 0.05


@pytest.mark.parametrize("name, spec", STALE_CASES)
def test_stale_input_stops_the_car(fault_runs, name, spec):
    run = fault_runs[name]
    entry = run.fault(spec)
    assert entry["stale"], f"{spec} never made {entry['channel']} stale: {entry}"  # the fault really happened
    assert entry["moved_while_stale"] is False, entry
    if entry["channel"] != "clock":  # a service without clock cannot command: the car's mux stops it
        assert entry["subscribed"] is True, entry  # the tree depends on it
        assert entry["reaction_s"] is not None and entry["reaction_s"] <= TICK + 1e-6, entry
    last = entry["stale"][-1]
    # The mission resumes once the input is fresh again.
    assert run.distance(last["until_s"], last["until_s"] + 2.0) > 1.0, entry


@pytest.mark.parametrize("name, spec", HANDOVER_CASES)
def test_a_stale_car_pose_hands_over_to_the_services_own_localization(fault_runs, name, spec):
    """The city tree's Localize leaf takes over from a car whose pose goes stale: the car drives
    on, on the service's MCL, and the car's pose is used again once it is back."""
    run = fault_runs[name]
    entry = run.fault(spec)
    assert entry["stale"], f"{spec} never made the pose stale: {entry}"
    start, until = entry["start_s"], entry["stale"][-1]["until_s"]
    kinds = [(e["type"], e["t"]) for e in run.events if e.get("source") == "Localize"]
    assert any(k == "localizing" and start <= t <= until + 0.1 for k, t in kinds), kinds
    assert any(k == "car_pose" and until <= t <= until + 1.0 for k, t in kinds), kinds
    assert run.distance(start + 0.3, until) > 1.0, entry  # it drove on meanwhile: no stop


@pytest.mark.parametrize("name, spec", FRESH_CASES)
def test_fault_that_leaves_the_input_fresh_changes_nothing(fault_runs, name, spec):
    run = fault_runs[name]
    entry = run.fault(spec)
    assert entry["samples"] > 0 and entry["stale"] == [] and entry["moved_while_stale"] is False, entry
    if spec.startswith("scan-flood"):  # 10x the scans add no latency to the drive command
        lat = entry["drive_latency_ms"]
        assert lat["median"] <= 2.0 * lat["outside_median"] + 2.0, lat


@pytest.mark.parametrize("spec, channel", [("scan-corrupt@18:1.5,truncate", "scan"),
                                           ("image-corrupt@22:1.5,garble", "image"),
                                           ("odom-corrupt@26:1.5,garble", "odom")])
def test_corrupt_samples_are_dropped_and_counted(fault_runs, spec, channel):
    run = fault_runs["track"].wait()
    entry = run.fault(spec)
    dropped = [e for e in run.events if e["type"] == "sensor_dropped" and e.get("channel") == channel]
    # Stamped with the service's clock, up to two ticks behind the simulator's (lockstep's lookahead).
    assert dropped and entry["start_s"] - 3 * TICK <= dropped[0]["t"] <= entry["end_s"] + TICK, (entry, dropped)


@pytest.mark.parametrize("spec", ["scan-dropout@3:1.5"])
def test_headline_a_stale_lidar_stops_the_car_within_0_3_s_of_the_last_scan(fault_runs, spec):
    """docs/reliability.md: within 100 ms of the scan's deadline, and the deadline short enough
    that the stop is commanded within 0.3 s of the last scan."""
    (stale,) = fault_runs["track"].fault(spec)["stale"]
    entry = fault_runs["track"].fault(spec)
    assert stale["reaction_s"] <= 0.1, stale
    assert entry["max_age_s"] + stale["reaction_s"] <= 0.3, entry
