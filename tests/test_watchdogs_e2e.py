"""End to end over the ros2dds bridge with the stand-in car: the input watchdog stops the car when
its LiDAR falls silent, within 100 ms of the deadline, and the mission resumes when it is back."""

from __future__ import annotations

import re
import statistics

import pytest

from racetree.profile import MAX_AGE_DEFAULTS
from tests.conftest import ros2dds_bridge, standin_car  # noqa: F401 - fixtures
from tests.watchdog_rig import Rig

DEADLINE = MAX_AGE_DEFAULTS["scan"]


@pytest.mark.slow
def test_a_silent_lidar_stops_the_car_within_the_deadline_and_it_resumes(ros2dds_bridge, standin_car, tmp_path):  # noqa: F811
    """Without the watchdog the tree's own check (ObstacleAhead, max_age 0.5 s) would hold the
    car only after half a second, 0.6 m at this speed: the stop must come within the LiDAR's
    deadline + 100 ms of the last scan the car published. Medians of 5 silences: a loaded host
    stalls a process (the car's, the bridge's, the service's) for 100 ms now and then."""
    with Rig(standin_car, ros2dds_bridge.endpoint, tmp_path) as rig:
        start = len(rig.events)
        trials = [rig.trial() for _ in range(5)]
        events = rig.events[start:]
    assert statistics.median(t.reaction_s for t in trials) <= DEADLINE + 0.1, trials
    assert statistics.median(t.resume_s for t in trials) <= 0.1, trials  # the first tick after the first scan
    stale = [e for e in events if e["type"] == "input_stale" and e["channel"] == "scan"]
    fresh = [e for e in events if e["type"] == "input_fresh" and e["channel"] == "scan"]
    assert len(stale) >= 5 and len(fresh) >= 5, events
    assert all(e["readers"] == ["Obstacle ahead"] for e in stale), stale
    assert re.fullmatch(r"stale scan: 0\.\d\d s old \(max 0\.15 s\)", stale[0]["reason"]), stale[0]
    preempted = [e for e in events if e["type"] == "preempted" and e["source"] == "watchdog"]
    assert len(preempted) >= 5 and preempted[0]["reason"].startswith(stale[0]["reason"]), preempted
    assert len(standin_car.safety) > 0  # the stop also went to the mux's safety input
