"""Where the service's time comes from: the wall, or the simulator's ``clock`` key.

Behaviours and the arbiter only ever call ``clock.now()``; the runner asks the clock when to tick.
With :class:`SimClock` the service ticks in lockstep with a simulator that can run far faster than
real time, and a run is reproducible because nothing reads the wall.
"""

from __future__ import annotations

import threading
import time
from collections import deque

#: a wall clock step larger than this between two ticks is a jump (NTP slews by far less)
JUMP_S = 0.1
#: a sim clock sample this far behind the latest restarts the clock (less: a duplicate or reordered one)
RESET_S = 0.5


class WallClock:
    """Seconds since the epoch (the stamps ROS headers carry on a real car)."""

    sim = False

    def __init__(self) -> None:
        self.jumps = 0
        self._wall, self._mono = time.time(), time.monotonic()

    def now(self) -> float:
        return time.time()

    def check_jump(self) -> float:
        """How far the wall clock stepped since the last call beyond the monotonic clock's advance
        (seconds, either sign), or 0.0 when that is within :data:`JUMP_S`."""
        wall, mono = time.time(), time.monotonic()
        step = (wall - self._wall) - (mono - self._mono)
        self._wall, self._mono = wall, mono
        if abs(step) <= JUMP_S:
            return 0.0
        self.jumps += 1
        return step


class SimClock:
    """Time set by ``clock`` samples, one tick at a time.

    The ``clock`` subscriber :meth:`receive` s each time; the runner :meth:`advance` s to the next one
    that is due and ticks there. ``now()`` changes only then, so a whole tick (and everything the
    callbacks stamp meanwhile) sees one time. Received times queue rather than overwrite: a
    simulator that publishes the next clocks before the answer to this one (docs/architecture.md,
    "Lockstep") gets a tick at each of them, in order, none skipped. Clock samples are counted as
    they come (:attr:`received`), and :attr:`index` is the count at the current tick's own sample:
    the sensor inbox uses the two to show a tick exactly what arrived before its clock.
    :meth:`set` puts the time directly, for code that ticks a tree by hand.

    A sample more than :data:`RESET_S` behind the latest is a reset: the waiting times are
    dropped, the next tick is at the new time whatever was due, and :meth:`check_jump` returns the
    step once. Less far behind (a duplicate, a reordered sample) it is ignored and counted
    (:attr:`ignored`).
    """

    sim = True

    def __init__(self, backlog: int = 256) -> None:
        self._now = 0.0
        self._latest = float("-inf")
        self._times: deque[tuple[int, float]] = deque(maxlen=backlog)  # a free-running clock cannot pile up
        self._received = 0
        self._index = 0
        self._started = False
        self._cond = threading.Condition()
        self._reset = False  # a reset sample is waiting: the next advance takes it whatever is due
        self._step = 0.0  # jump not yet reported by check_jump
        self.jumps = 0
        self.ignored = 0
        self.last_sample: float | None = None  # monotonic time of the last sample (racetree.watchdog.ClockWatch)

    def now(self) -> float:
        return self._now

    @property
    def started(self) -> bool:
        return self._started

    @property
    def received(self) -> int:
        """Clock samples received so far (read on the receive thread, in arrival order)."""
        return self._received

    @property
    def index(self) -> int:
        """The current tick's clock sample: the ``received`` count once it had come; 0 before."""
        return self._index

    def receive(self, t: float) -> None:
        """Called from the ``clock`` subscriber; a time that runs backwards is ignored, unless it
        runs back more than :data:`RESET_S` (a reset)."""
        with self._cond:
            self.last_sample = time.monotonic()
            if t <= self._latest - RESET_S and self._started:
                self._times.clear()
                self._reset = True
            elif t <= self._latest:
                self.ignored += 1
                return
            self._latest = t
            self._received += 1
            self._times.append((self._received, t))
            self._cond.notify_all()

    def advance(self, due: float, timeout: float) -> bool:
        """Make the first received time >= ``due`` the current one (earlier ones are passed over)
        and return True; False after ``timeout`` wall seconds without one (so shutdown stays
        responsive)."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._times) and (self._reset or self._times[-1][1] >= due),
                                       timeout=timeout):
                return False
            before = self._now
            if self._reset:
                self._reset = False
                self.jumps += 1
                self._index, self._now = self._times.popleft()
                self._step += self._now - before
                return True
            while self._times[0][1] < due:
                self._times.popleft()
            self._index, self._now = self._times.popleft()
            self._started = True
            return True

    def check_jump(self) -> float:
        """The step of a reset since the last call (negative), or 0.0."""
        with self._cond:
            step, self._step = self._step, 0.0
            return step

    def set(self, t: float) -> None:
        """Put the time directly (tests and tools that tick a tree by hand)."""
        with self._cond:
            self._now = t
            self._started = True
