"""End to end over the ros2dds bridge with the stand-in car (tests/standin_car.py): the service's
protections against faults (docs/reliability.md).

* input watchdog: the LiDAR falls silent -> a stop within the deadline + 100 ms, and the car resumes;
* isolation: a leaf that raises fails alone, the car stops, the service ticks on;
* back-pressure: scans at 10x their rate and camera frames at 10x add no sensor-to-command latency.
"""

from __future__ import annotations

import json
import re
import statistics
import threading
import time

import pytest
import zenoh
from py_trees.common import Status

from behaviors import registry
from behaviors.base import RaceBehaviour
from behaviors.proposals import Priority
from racetree.loader import load
from racetree.profile import MAX_AGE_DEFAULTS, load_profile
from racetree.service import Service
from tests.conftest import ros2dds_bridge, standin_car  # noqa: F401 - fixtures
from tests.watchdog_rig import SPEED, Rig, Sensors, guarded_tree, profile_text

DEADLINE = MAX_AGE_DEFAULTS["scan"]


class Flaky(RaceBehaviour):
    """Drives at a constant speed; raises ZeroDivisionError in update while ``FAIL`` is set."""

    FAIL = threading.Event()
    instances: list[Flaky] = []

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        Flaky.instances.append(self)

    def update(self) -> Status:
        self.propose(SPEED, 0.0, Priority.MISSION, "flaky drive")
        if Flaky.FAIL.is_set():
            return Status.SUCCESS if 1 / 0 else Status.FAILURE
        return Status.RUNNING


FLAKY_TREE = guarded_tree("    - {type: Flaky, name: Flaky drive}\n",
                          "    - {type: Stop, name: Idle, priority: idle, reason: idle}\n")


@pytest.fixture
def flaky_service(ros2dds_bridge, tmp_path):  # noqa: F811
    """The service in this process (the test leaf is registered here only), on the car's keys;
    before the module's ``racetree run`` starts (one service drives the car at a time)."""
    registry.register(Flaky)
    try:
        (tmp_path / "tree.yaml").write_text(FLAKY_TREE)
        (tmp_path / "profile.yaml").write_text(profile_text())
        service = Service(load(tmp_path / "tree.yaml"), load_profile(str(tmp_path / "profile.yaml")),
                          connect=[ros2dds_bridge.endpoint], mode="client")
    finally:
        registry._LEAVES.pop("Flaky", None)  # the catalogue (docs/trees.md) lists the shipped leaves only
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    yield service
    Flaky.FAIL.clear()
    service.stop()
    thread.join(timeout=5)


def _status(session: zenoh.Session) -> dict:
    replies = [r for r in session.get("racetree/status", timeout=2.0) if r.ok is not None]
    assert replies, "no status reply"
    return json.loads(replies[0].ok.payload.to_bytes())


def _wait_status(session: zenoh.Session, ok, timeout: float = 3.0) -> dict:
    end = time.monotonic() + timeout
    while True:
        st = _status(session)
        if ok(st) or time.monotonic() > end:
            assert ok(st), st
            return st
        time.sleep(0.05)


@pytest.mark.slow
def test_a_leaf_that_raises_fails_alone_the_car_stops_and_the_ticks_go_on(flaky_service, standin_car,  # noqa: F811
                                                                          ros2dds_bridge, tmp_path):  # noqa: F811
    car = standin_car
    rig = Rig(car, ros2dds_bridge.endpoint, tmp_path / "observer").connect()
    try:
        _raise_and_recover(rig)
    finally:
        rig.__exit__()


def _raise_and_recover(rig: Rig) -> None:
    car = rig.car
    rig.wait_steady()
    Flaky.FAIL.set()
    failed = time.monotonic()
    stopped = rig.first(failed, False, 2.0)
    time.sleep(0.3)
    before = _status(rig.session)
    time.sleep(0.3)
    after = _status(rig.session)
    assert after["ticks"]["count"] >= before["ticks"]["count"] + 3  # 40 Hz (12 in 0.3 s): the service ticks on
    node = next(n for n in Flaky.instances if n.name == "Flaky drive")
    assert node.status == Status.FAILURE and node.feedback_message == "ZeroDivisionError: division by zero"
    assert after["node_faults"]["Flaky drive"]["error"] == "ZeroDivisionError: division by zero"
    assert after["node_faults"]["Flaky drive"]["count"] >= 5 and after["faults"] >= 5  # one a tick
    # the fault's stop holds the car (the watchdog may hold it too for a moment, when a loaded host
    # delays a scan: the status is asked until the fault's stop is the one shown)
    drive = _wait_status(rig.session, lambda st: st["drive"]["source"] == "Flaky drive (fault)")["drive"]
    assert drive["speed"] == 0.0 and drive["reason"] == "fault in Flaky drive: ZeroDivisionError: division by zero"
    with car._lock:
        later = [d for t, d in zip(car.drive_arrivals, car.drives, strict=True) if t > stopped]
    assert later and all(d.speed == 0.0 for d in later)
    reported = [e for e in rig.events if e["type"] == "leaf_fault" and e["source"] == "Flaky drive"]
    assert len(reported) == 1 and reported[0]["count"] == 1, reported  # once, not once a tick
    assert stopped - failed < 1.0  # the next tick; loose for a loaded host
    Flaky.FAIL.clear()
    rig.wait_driving(time.monotonic(), 2.0)  # it works again: its stop is lifted


@pytest.fixture(scope="module")
def rig(ros2dds_bridge, standin_car, tmp_path_factory):  # noqa: F811 - fixtures
    with Rig(standin_car, ros2dds_bridge.endpoint, tmp_path_factory.mktemp("rig")) as rig:
        yield rig


@pytest.mark.slow
def test_a_silent_lidar_stops_the_car_within_the_deadline_and_it_resumes(rig):
    """Without the watchdog the tree's own check (ObstacleAhead, max_age 0.5 s) holds the car
    only after half a second (0.6 m at this speed; measured: 0.53 s at the median). With it the
    stop comes at the first 40 Hz tick past the LiDAR's 0.15 s deadline: 0.18 s at the median on
    this host (docs/reliability.md). The bound here is 0.4 s, not the deadline + 0.1 s of the
    goal, because each figure crosses four processes, and a host at load 20 (this one, with the
    other jobs) stalls one of them for 100-200 ms now and then; medians of 5 silences. The exact
    tick is tested on the sim clock (tests/test_watchdog_zenoh.py)."""
    start = len(rig.events)
    trials = [rig.trial() for _ in range(5)]
    # The last silence's input_fresh event travels on its own key: it may land just after the
    # drive that ended the trial (seen at load 12).
    end = time.monotonic() + 2.0
    while sum(e["type"] == "input_fresh" for e in rig.events[start:]) < 5 and time.monotonic() < end:
        time.sleep(0.01)
    events = rig.events[start:]
    assert statistics.median(t.reaction_s for t in trials) <= DEADLINE + 0.25, trials
    assert statistics.median(t.resume_s for t in trials) <= 0.2, trials  # the first tick after the first scan
    stale = [e for e in events if e["type"] == "input_stale" and e["channel"] == "scan"]
    fresh = [e for e in events if e["type"] == "input_fresh" and e["channel"] == "scan"]
    assert len(stale) >= 5 and len(fresh) >= 5, events
    assert all(e["readers"] == ["Obstacle ahead"] for e in stale), stale
    assert re.fullmatch(r"stale scan: 0\.\d\d s old \(max 0\.15 s\)", stale[0]["reason"]), stale[0]
    preempted = [e for e in events if e["type"] == "preempted" and e["source"] == "watchdog"]
    assert len(preempted) >= 5 and preempted[0]["reason"].startswith(stale[0]["reason"]), preempted
    assert len(rig.car.safety) > 0  # the stop also went to the mux's safety input


@pytest.mark.slow
def test_a_flood_of_scans_and_frames_adds_no_latency_to_the_drive_command(rig, ros2dds_bridge):  # noqa: F811
    """Scan content to command at the car, quiet and flooded, alternated: the LiDAR at 10x its
    rate (400 Hz) and the camera at 10x (150 Hz of 758 kB frames), from a sensor process on the
    Zenoh side. A tick uses only the newest sample of each input: a queue, even a short one,
    would hand the tree a scan older than the newest, and under a flood its wait would grow by 9
    samples a tick."""
    sensors = Sensors(rig.session, ros2dds_bridge.endpoint)
    rig.car.muted.add("scan")  # the sensor process is the LiDAR now
    quiet: list[float] = []
    flooded: list[float] = []
    try:
        for _ in range(2):
            sensors.set(scan_hz=40.0, image_hz=15.0)
            time.sleep(0.1)
            quiet.extend(x for _ in range(5) for x in rig.latency_trial(sensors))
            sensors.set(scan_hz=400.0, image_hz=150.0)
            time.sleep(0.2)  # a queue (if there were one) fills
            before, t0 = _status(rig.session)["sensors"]["scan"], time.monotonic()
            flooded.extend(x for _ in range(5) for x in rig.latency_trial(sensors))
            after, elapsed = _status(rig.session)["sensors"]["scan"], time.monotonic() - t0
    finally:
        rig.car.muted.discard("scan")
        sensors.close()
    # a flood indeed, and the service took it in: most scans were superseded before a tick used them
    received, superseded = after["received"] - before["received"], after["superseded"] - before.get("superseded", 0)
    assert received / elapsed > 200 and superseded > 0.5 * received, (before, after, elapsed)  # 400 Hz put
    # measured on this host: p50 26 ms quiet, 34 ms flooded (docs/reliability.md); the bound leaves
    # room for a loaded host (the flood's bytes load the router too), a queue would add seconds
    q, f = statistics.median(quiet), statistics.median(flooded)
    assert f <= 2 * q + 0.03, (sorted(quiet), sorted(flooded))
