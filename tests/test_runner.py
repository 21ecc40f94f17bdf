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
        clock.receive(k * 0.01)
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


def test_sim_clock_queues_clocks_that_come_ahead_of_the_tick():
    """A simulator may put the next clocks before the service has ticked this one: each still gets
    its tick, in order, and now() moves only when the runner advances."""
    clock = SimClock()
    for t in (0.0, 0.02, 0.04):
        clock.receive(t)
    clock.receive(0.03)  # backwards: ignored
    assert clock.received == 3 and clock.now() == 0.0 and clock.index == 0
    assert clock.advance(float("-inf"), timeout=0.1) and (clock.now(), clock.index) == (0.0, 1)
    assert clock.advance(0.02 - 1e-5, timeout=0.1) and (clock.now(), clock.index) == (0.02, 2)
    assert clock.advance(0.04 - 1e-5, timeout=0.1) and (clock.now(), clock.index) == (0.04, 3)
    assert not clock.advance(0.06 - 1e-5, timeout=0.05)  # nothing due yet: a timeout, time unchanged
    assert clock.now() == 0.04
    # A clock faster than the ticks: the ones within a period of the last tick are passed over.
    clock.receive(0.05)
    clock.receive(0.06)
    assert clock.advance(0.06 - 1e-5, timeout=0.1) and (clock.now(), clock.index) == (0.06, 5)


def test_sim_inbox_shows_a_tick_what_came_before_its_clock():
    """Samples that arrive ahead of a clock wait for the tick that clock starts, however late the
    tick runs, and count as received at that tick's time; the newest per channel wins."""
    from racetree.bus import SensorInbox

    clock = SimClock()
    inbox = SensorInbox(clock)
    inbox.put("odom", "odom@0")
    clock.receive(0.0)
    inbox.put("odom", "odom@0.02a")
    inbox.put("scan", "scan@0.02")
    inbox.put("odom", "odom@0.02b")
    clock.receive(0.02)
    inbox.put("odom", "odom@0.04")
    clock.receive(0.04)
    assert inbox.take() == {}  # no tick yet: nothing is visible
    clock.advance(float("-inf"), timeout=0.1)
    assert inbox.take() == {"odom": ("odom@0", 0.0)}
    clock.advance(0.02 - 1e-5, timeout=0.1)
    inbox.put("odom", "odom@0.06")  # arrives during tick 0.02, after clock 0.04: not for this tick
    assert inbox.take() == {"odom": ("odom@0.02b", 0.02), "scan": ("scan@0.02", 0.02)}
    clock.advance(0.04 - 1e-5, timeout=0.1)
    assert inbox.take() == {"odom": ("odom@0.04", 0.04)}
    assert inbox.summary()["odom"]["received"] == 5


def test_wall_inbox_passes_samples_straight_through():
    from racetree.bus import SensorInbox

    clock = WallClock()
    inbox = SensorInbox(clock)
    before = clock.now()
    inbox.put("scan", "scan")
    (value, received), = inbox.take().values()
    # ``received`` is the wall clock at the take less the monotonic time since the put: two clocks,
    # and a float at 1.8e9 s resolves 0.24 us, so it may land that much past a later now()
    assert value == "scan" and before - 1e-6 <= received <= clock.now() + 1e-6
