"""Tick a function at a fixed rate on the service's clock, and measure how long each tick took.

On the wall clock the schedule is drift-free (tick k is due at start + k * period) and a tick that
overruns its slot is counted, not caught up: a late steering command is worth less than the next
fresh one. On a simulated clock the runner ticks at each received clock time at least a period after its
last tick, in order, so the service runs exactly as fast as the simulator lets it; there an overrun
is a tick that took longer than a period of wall time (it would have overrun on the car).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from racetree.latency import LatencyRecorder


class TickStats:
    """Durations of recent ticks (wall seconds), counts since start, and the percentiles of every
    tick since start (a histogram: a long run's summary without keeping its ticks)."""

    def __init__(self, keep: int = 2000):
        self.durations: deque[float] = deque(maxlen=keep)
        self._all = LatencyRecorder()
        self.count = 0
        self.overruns = 0
        self._started = time.monotonic()

    def record(self, seconds: float) -> None:
        self.durations.append(seconds)
        self._all.record("tick", seconds)
        self.count += 1

    def summary(self) -> dict[str, float]:
        d = np.asarray(self.durations) * 1000.0
        elapsed = max(time.monotonic() - self._started, 1e-9)
        out = {"count": self.count, "overruns": self.overruns, "wall_hz": round(self.count / elapsed, 2)}
        if len(d):
            out.update(median_ms=round(float(np.median(d)), 3), p99_ms=round(float(np.percentile(d, 99)), 3),
                       max_ms=round(float(d.max()), 3))
            whole = self._all.summary()["tick"]
            out["since_start"] = {k: whole[k] for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms")}
        return out


class Runner:
    def __init__(self, tick: Callable[[], None], clock, period: float):
        if not period > 0:
            raise ValueError(f"tick period must be positive, got {period}")
        self.tick = tick
        self.clock = clock
        self.period = period
        self.stats = TickStats()

    def _timed_tick(self) -> None:
        t0 = time.perf_counter()
        self.tick()
        took = time.perf_counter() - t0
        self.stats.record(took)
        if self.clock.sim and took > self.period:  # on the sim clock: a tick longer than its period
            self.stats.overruns += 1

    def run(self, stop: threading.Event, max_ticks: int | None = None, duration: float | None = None) -> None:
        """Tick until ``stop`` is set, ``max_ticks`` ticks ran, or ``duration`` clock seconds passed."""
        if self.clock.sim:
            self._run_sim(stop, max_ticks, duration)
        else:
            self._run_wall(stop, max_ticks, duration)

    def _done(self, ticks: int, start: float, max_ticks: int | None, duration: float | None) -> bool:
        return (max_ticks is not None and ticks >= max_ticks) or (
            duration is not None and self.clock.now() - start >= duration)

    def _run_wall(self, stop: threading.Event, max_ticks: int | None, duration: float | None) -> None:
        start = self.clock.now()
        due = time.monotonic()
        ticks = 0
        while not stop.is_set() and not self._done(ticks, start, max_ticks, duration):
            self._timed_tick()
            ticks += 1
            due += self.period
            late = time.monotonic() - due
            if late > 0:
                if late > self.period:
                    self.stats.overruns += 1
                due = time.monotonic()  # re-anchor: never burst to catch up
            else:
                stop.wait(-late)

    def _run_sim(self, stop: threading.Event, max_ticks: int | None, duration: float | None) -> None:
        # Tolerate float noise in the simulator's clock steps: a tick is due slightly early.
        eps = self.period * 1e-3
        start: float | None = None
        due = float("-inf")
        ticks = 0
        while not stop.is_set() and not (start is not None and self._done(ticks, start, max_ticks, duration)):
            if not self.clock.advance(due, timeout=0.1):
                continue
            now = self.clock.now()
            start = now if start is None else start
            due = now + self.period - eps
            self._timed_tick()
            ticks += 1
