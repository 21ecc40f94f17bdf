"""The runner: rate on the wall clock, lockstep on the simulated clock, statistics."""

import threading
import time

from racetree.clock import SimClock, WallClock
from racetree.runner import Runner


def test_wall_clock_rate_and_stats():
    ticks = []
    runner = Runner(lambda: ticks.append(time.monotonic()), WallClock(), period=0.01)
    t0 = time.monotonic()
    runner.run(threading.Event(), max_ticks=30)
    elapsed = time.monotonic() - t0
    assert len(ticks) == 30
    assert 0.25 <= elapsed < 0.6  # 30 ticks at 100 Hz: ~0.29 s, drift-free
    s = runner.stats.summary()
    assert s["count"] == 30 and s["median_ms"] >= 0 and s["p99_ms"] >= s["median_ms"]


def test_overrun_is_counted_not_caught_up():
    runner = Runner(lambda: time.sleep(0.03), WallClock(), period=0.01)
    t0 = time.monotonic()
    runner.run(threading.Event(), max_ticks=5)
    assert runner.stats.overruns >= 4
    assert time.monotonic() - t0 < 0.3  # no burst of catch-up ticks after the slow ones


def test_sim_clock_ticks_once_per_period_of_simulated_time():
    clock = SimClock()
    seen = []
    runner = Runner(lambda: seen.append(clock.now()), clock, period=0.02)
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,), kwargs={"duration": 0.2})
    th.start()
    # A simulator publishing its clock at 100 Hz: the 50 Hz service ticks on every other sample.
    for k in range(40):
        clock.set(k * 0.01)
        time.sleep(0.002)
    th.join(timeout=5)
    stop.set()
    assert not th.is_alive()
    assert [round(t, 6) for t in seen[:5]] == [0.0, 0.02, 0.04, 0.06, 0.08]
    assert abs(seen[-1] - 0.2) < 1e-9 and len(seen) == 11


def test_sim_runner_stops_while_waiting_for_a_clock():
    runner = Runner(lambda: None, SimClock(), period=0.02)
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    time.sleep(0.15)
    stop.set()
    th.join(timeout=1)
    assert not th.is_alive() and runner.stats.count == 0
