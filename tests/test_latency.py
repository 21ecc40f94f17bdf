"""racetree.latency and the inbox's arrival times: what the status's ``latency`` is made of."""

from __future__ import annotations

import time

import pytest

from racetree.bus import SensorInbox
from racetree.clock import SimClock, WallClock
from racetree.latency import LatencyRecorder


def test_percentiles_come_within_two_percent_and_the_max_is_exact():
    rec = LatencyRecorder()
    for k in range(1, 1001):  # 1 .. 1000 us
        rec.record("scan", k * 1e-6)
    rec.record("image", 0.0)
    s = rec.summary()
    assert s["scan"]["count"] == 1000
    for name, q in (("p50_ms", 0.5), ("p90_ms", 0.9), ("p99_ms", 0.99)):
        assert s["scan"][name] == pytest.approx(q, rel=0.025)
    assert s["scan"]["max_ms"] == 1.0
    assert s["image"] == {"count": 1, "p50_ms": 0.0, "p90_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}


def test_a_tick_records_the_age_of_the_samples_it_took_first():
    inbox, rec = SensorInbox(WallClock()), LatencyRecorder()
    inbox.put("scan", "old")
    inbox.put("scan", "new")  # the older one is superseded, never used
    time.sleep(0.02)
    assert inbox.take()["scan"][0] == "new"
    rec.used(inbox.taken, time.monotonic())
    assert inbox.take() == {} and inbox.taken == {}  # nothing new: nothing recorded next tick
    rec.used(inbox.taken, time.monotonic())
    s = rec.summary()["scan"]
    assert s["count"] == 1 and 20.0 <= s["max_ms"] < 1000.0
    assert inbox.summary()["scan"]["superseded"] == 1


def test_on_the_sim_clock_a_held_sample_keeps_its_arrival_and_the_skipped_ones_count():
    clock = SimClock()
    inbox = SensorInbox(clock)
    inbox.put("odom", 1)
    inbox.put("odom", 2)
    arrived = time.monotonic()
    clock.receive(0.0)
    assert clock.advance(float("-inf"), timeout=1.0)
    assert inbox.take()["odom"][0] == 2
    assert inbox.taken["odom"] <= arrived
    assert inbox.summary()["odom"]["superseded"] == 1


def test_tick_stats_keep_every_ticks_percentiles_beyond_their_window():
    from racetree.runner import TickStats

    stats = TickStats(keep=10)
    for k in range(100):
        stats.record(0.050 if k < 50 else 0.001)  # the slow half is out of the window by now
    s = stats.summary()
    assert s["max_ms"] == 1.0
    assert s["since_start"]["max_ms"] == 50.0 and s["since_start"]["p90_ms"] == pytest.approx(50.0, rel=0.025)
