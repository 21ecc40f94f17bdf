"""Where the service's time comes from: the wall, or the simulator's ``clock`` key.

Behaviours and the arbiter only ever call ``clock.now()``; the runner asks the clock when to tick.
With :class:`SimClock` the service ticks in lockstep with a simulator that can run far faster than
real time, and a run is reproducible because nothing reads the wall.
"""

from __future__ import annotations

import threading
import time


class WallClock:
    """Seconds since the epoch (the stamps ROS headers carry on a real car)."""

    sim = False

    def now(self) -> float:
        return time.time()


class SimClock:
    """Time set by ``clock`` samples. ``wait_until`` blocks the runner until time reaches a value."""

    sim = True

    def __init__(self) -> None:
        self._now = 0.0
        self._started = False
        self._cond = threading.Condition()

    def now(self) -> float:
        return self._now

    @property
    def started(self) -> bool:
        return self._started

    def set(self, t: float) -> None:
        """Called from the ``clock`` subscriber; time never runs backwards here."""
        with self._cond:
            if t >= self._now or not self._started:
                self._now = t
                self._started = True
                self._cond.notify_all()

    def wait_until(self, t: float, timeout: float) -> bool:
        """True once time >= t; False after ``timeout`` wall seconds (so shutdown stays responsive)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._started and self._now >= t, timeout=timeout)
