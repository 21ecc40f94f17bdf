"""Input watchdogs: an input that a leaf ticked this tick depends on and that is older than its
``limits.max_age`` stops the car, with the reason, until it is fresh again.

Why here and not in the tree: a tree guards what its author thought of (``ObstacleAhead`` fails
safe after its own 0.5 s), and the service cannot tell a guarded leaf from an unguarded one. At
4 m/s half a second is 2 m driven blind. The watchdog does not replace the tree's guards; it puts
a floor under them: per input one deadline (docs/reliability.md), applied to whatever the running
branch reads, so a branch that is not ticked (a fallback for a dead camera, the mission while a
safety stop holds) does not stop the car for inputs only it would use.

The watchdog only proposes: a stop at :data:`WATCHDOG_PRIORITY` (above every tree priority) for
each tick with a stale input, withdrawn at the first tick without one. The tree keeps ticking and
keeps its state, so the mission resumes where it was when the input comes back.

Ages come from the blackboard's ``/sensors/<ch>_received`` (whoever wrote it: the service, or a
leaf such as ``Localize`` that makes the pose itself), against the service clock. An input not
received yet has its deadline from the first tick: the tree's own start-up (a lane follower
waiting for its first frame) is left alone, a camera that never comes stops the car. A clock jump is
moved out of those stamps (:func:`shift_received`) before they are compared, and an age below zero
(a stamp from the future, which no jump handling should leave behind) counts as stale.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import py_trees
from numba import njit
from py_trees.blackboard import Blackboard

from behaviors.proposals import Priority

#: above SAFETY: a stale input overrules every branch of the tree, including its own safety stops
WATCHDOG_PRIORITY = int(Priority.SAFETY) + 50
SOURCE = "watchdog"
#: how far in the future a receive stamp may be before it counts as stale (float noise only)
FUTURE_TOLERANCE_S = 1e-3


#: a scan with fewer beams than this fraction (and at least one) finite and within its
#: range_min..range_max says nothing about the walls: it is no fresh scan (a LiDAR on open ground
#: still returns from the floor and the near objects on far more than 5 % of its beams)
MIN_VALID_BEAMS = 0.05
#: stride of the bytes a frame is compared by (a prime, so it does not fall on the same column of
#: every row): 8 kB of a 758 kB bgr8 frame, a 2 us comparison; a real camera's noise changes them
FRAME_STRIDE = 97
#: ticked-leaf sequences whose readers TickedReads keeps (a tree has a handful; bounded all the same)
READER_PATHS = 256


def scan_usable(scan) -> bool:
    """Whether a scan has returns to go by: enough beams finite and within the sensor's range.

    A decoded scan (float32 ranges, float limits) is counted by :func:`_usable_f32`, which stops at
    the count needed (a scan with returns reaches it within its first tenth) and compares in
    float32, as numpy does a float32 array with a Python float: 1.2 us against 12 for the numpy
    expression (four passes over the ranges), 40 scans a simulated second on the receive thread."""
    r = scan.ranges
    lo, hi = scan.range_min, scan.range_max
    if type(r) is np.ndarray and r.dtype == _F32 and r.ndim == 1 and type(lo) is float and type(hi) is float \
            and -_F32_MAX <= lo <= _F32_MAX and -_F32_MAX <= hi <= _F32_MAX:
        return _usable_f32(r, np.float32(lo), np.float32(hi), max(1.0, MIN_VALID_BEAMS * r.size))
    ok = np.count_nonzero((r >= lo) & (r <= hi))  # NaN compares False
    return bool(ok >= max(1, MIN_VALID_BEAMS * len(r)))


_F32 = np.dtype(np.float32)
_F32_MAX = float(np.finfo(np.float32).max)


@njit(cache=True, nogil=True)
def _usable_f32(r, lo, hi, need):  # pragma: no cover - compiled
    """Whether at least ``need`` of ``r`` lie in lo..hi (float32 comparisons; NaN is never in)."""
    ok = 0
    for i in range(r.size):
        v = r[i]
        if v >= lo and v <= hi:
            ok += 1
            if ok >= need:
                return True
    return False


class FrameRepeat:
    """Tells a frozen camera (the same picture again, with new stamps) from a live one: a live
    sensor's noise changes every frame, so a frame whose subsampled bytes equal the previous
    frame's is a driver repeating itself, not news."""

    def __init__(self, stride: int = FRAME_STRIDE):
        self.stride = stride
        self._last: bytes | None = None  # the last frame's subsampled bytes, or
        self._last_frame: np.ndarray | None = None  # the last frame itself (flat), if nothing can change it

    def repeated(self, pixels: np.ndarray) -> bool:
        flat = pixels.reshape(-1)
        u8 = flat.dtype == _U8
        sample = None
        if self._last_frame is not None and u8:
            # Compared at the same bytes, stopping at the first that differs (a live camera's
            # first few): ~1 us, where gathering the 7.8 kB sample touches a cache line every 97
            # bytes (11 us, a frame 30 times a simulated second on the receive thread).
            same = _same_sample(self._last_frame, flat, self.stride)
        elif self._last_frame is not None:
            sample = flat[::self.stride].tobytes()
            same = sample == self._last_frame[::self.stride].tobytes()
        elif self._last is not None:
            sample = flat[::self.stride].tobytes()
            same = sample == self._last
        else:
            same = False
        if u8 and _immutable(flat):  # a frame on its received payload: kept as it is, not copied
            self._last, self._last_frame = None, flat
        else:
            self._last = sample if sample is not None else flat[::self.stride].tobytes()
            self._last_frame = None
        return same


_U8 = np.dtype(np.uint8)


def _immutable(a: np.ndarray) -> bool:
    """Whether nothing can write into ``a``'s memory: a read-only view on a bytes object."""
    if a.flags.writeable:
        return False
    base = a.base
    while isinstance(base, np.ndarray):
        if base.flags.writeable:
            return False
        base = base.base
    return type(base) is bytes


@njit(cache=True, nogil=True)
def _same_sample(a, b, stride):  # pragma: no cover - compiled
    """Whether ``a[::stride]`` equals ``b[::stride]`` (as their bytes would: same length, same bytes)."""
    if (a.size + stride - 1) // stride != (b.size + stride - 1) // stride:
        return False
    for i in range(0, a.size, stride):  # noqa: SIM110 - a loop numba compiles
        if a[i] != b[i]:
            return False
    return True


def warm_kernels() -> None:
    """Compile (or load from numba's cache) the kernels of :func:`scan_usable` and
    :class:`FrameRepeat` for the arrays a decoder gives them, so that the first scan and frame do
    not wait for a compile on the receive thread, in front of a clock."""
    ranges = np.frombuffer(np.ones(8, np.float32).tobytes(), np.float32)
    scan_usable(_Ranges(ranges, 0.1, 10.0))
    scan_usable(_Ranges(ranges.copy(), 0.1, 10.0))
    frames = FrameRepeat()
    for _ in range(2):
        frames.repeated(np.frombuffer(bytes(12), np.uint8).reshape(2, 2, 3))


@dataclass
class _Ranges:
    ranges: np.ndarray
    range_min: float
    range_max: float


def sensor_reads(node: py_trees.behaviour.Behaviour, channels: Iterable[str]) -> tuple[str, ...]:
    """The sensor channels a node reads (``/sensors/<ch>`` or ``/sensors/<ch>_received``, after
    its remappings), less those it declares it copes with when stale (``tolerates_stale``)."""
    keys: set[str] = set()
    for client in node.blackboards:
        keys.update(client.remappings.get(k, k) for k in client.read)
    tolerated = set(getattr(node, "tolerates_stale", lambda: ())())
    return tuple(ch for ch in channels if ch not in tolerated
                 and (f"/sensors/{ch}" in keys or f"/sensors/{ch}_received" in keys))


class TickedReads:
    """Which sensor channels the leaves ticked in one tick read, and who reads each.

    The leaves say they were ticked themselves: ``RaceBehaviour.tick`` appends itself to the list
    it got as ``setup(ticked=...)`` (:attr:`leaves`). That costs a list append per leaf, where a
    py_trees visitor costs two calls per ticked node of any kind, and it also sees the leaves an
    ``EternalGuard`` ticks as its condition, which a visitor of the tree's tick does not. What a
    leaf reads is worked out once per leaf (its registrations do not change)."""

    def __init__(self, channels: Iterable[str]):
        self.channels = tuple(channels)
        self.leaves: list[py_trees.behaviour.Behaviour] = []
        self._reads: dict[int, tuple[str, ...]] = {}  # by id(leaf); the tree keeps its leaves alive
        # The answer per sequence of ticked leaves: a tree ticks the same few paths over and over
        # (ids, as above: the leaves stay alive as long as this record).
        self._readers: dict[tuple[int, ...], dict[str, list[str]]] = {}

    def start(self) -> None:
        """Before the tree's tick."""
        self.leaves.clear()

    @property
    def readers(self) -> dict[str, list[str]]:
        """After the tick: channel -> names of the ticked leaves that read it, in tick order.
        The same dict for the same leaves ticked in the same order: do not change it."""
        path = tuple(map(id, self.leaves))
        out = self._readers.get(path)
        if out is None:
            out = self._readers[path] = self._readers_of(self.leaves)
            if len(self._readers) > READER_PATHS:  # a tree with more paths than that: keep the newest
                del self._readers[next(iter(self._readers))]
        return out

    def _readers_of(self, leaves: list[py_trees.behaviour.Behaviour]) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for leaf in leaves:
            reads = self._reads.get(id(leaf))
            if reads is None:
                reads = self._reads[id(leaf)] = sensor_reads(leaf, self.channels)
            for ch in reads:
                names = out.get(ch)
                if names is None:
                    out[ch] = [leaf.name]
                elif leaf.name not in names:
                    names.append(leaf.name)
        return out


@dataclass
class Stale:
    """One stale episode of an input: from the tick that found it to the first fresh one."""

    channel: str
    age: float | None  # clock seconds at detection; None: never received
    max_age: float
    since: float  # clock time of detection
    readers: list[str] = field(default_factory=list)
    rejected: tuple[str, int] | None = None  # (why, how many) samples came since the last usable one

    @property
    def reason(self) -> str:
        if self.age is None:
            return f"stale {self.channel}: none received yet (max {self.max_age:.2f} s)"
        if self.age < 0:
            return f"stale {self.channel}: stamped {-self.age:.2f} s in the future"
        if self.rejected:
            why, n = self.rejected
            last = {"invalid": "valid", "frozen": "new"}.get(why, "usable")
            return (f"stale {self.channel}: {self.age:.2f} s since the last {last} {self.channel} "
                    f"(max {self.max_age:.2f} s; {n} {why})")
        return f"stale {self.channel}: {self.age:.2f} s old (max {self.max_age:.2f} s)"


class InputWatchdog:
    """Per-tick check of the inputs the running branch reads against their deadlines."""

    def __init__(self, max_age: Mapping[str, float]):
        self.max_age = dict(max_age)
        self.stale: dict[str, Stale] = {}
        self.ages: dict[str, float | None] = {}  # at the last check, of the channels read then
        self.stops = 0  # stale episodes so far
        self.start: float | None = None  # clock time of the first check

    def shift(self, step: float) -> None:
        """A clock jump (racetree.clock): the start moves with the receive stamps."""
        if self.start is not None:
            self.start += step

    def check(self, now: float, received: Mapping[str, float | None], readers: Mapping[str, list[str]],
              rejected: Mapping[str, tuple[str, int]] | None = None,
              ) -> tuple[list[Stale], list[tuple[Stale, float]]]:
        """Compare; returns the episodes that began this tick and those that ended (with how long
        they lasted). An input no ticked leaf reads any more ends its episode too. ``rejected``:
        per channel, the samples refused since its last usable one (why, how many), for the reason."""
        if self.start is None:
            self.start = now
        began: list[Stale] = []
        ages: dict[str, float | None] = {}
        for ch, names in readers.items():
            limit = self.max_age.get(ch)
            if limit is None:
                continue
            t = received.get(ch)
            age = None if t is None else now - t
            ages[ch] = age
            if -FUTURE_TOLERANCE_S <= (now - self.start if age is None else age) <= limit:
                continue  # fresh; an input not received yet has its deadline from the first tick
            if ch not in self.stale:
                self.stale[ch] = Stale(ch, age, limit, now, list(names), (rejected or {}).get(ch))
                self.stops += 1
                began.append(self.stale[ch])
        ended = [(s, now - s.since) for ch, s in list(self.stale.items())
                 if ch not in ages or (ages[ch] is not None and -FUTURE_TOLERANCE_S <= ages[ch] <= self.max_age[ch])]
        for s, _ in ended:
            del self.stale[s.channel]
        self.ages = ages
        return began, ended

    @property
    def reason(self) -> str | None:
        """Why the car is held (every stale input, in the order they went stale), or None."""
        return "; ".join(s.reason for s in self.stale.values()) or None

    def summary(self) -> dict:
        return {"max_age": self.max_age, "stops": self.stops,
                "stale": {ch: {"age_s": None if self.ages.get(ch) is None else round(self.ages[ch], 4),
                               "max_age_s": s.max_age, "since": round(s.since, 4), "readers": s.readers,
                               "reason": s.reason} for ch, s in self.stale.items()}}


def received_times(channels: Iterable[str]) -> dict[str, float | None]:
    """``/sensors/<ch>_received`` of each channel, straight from the blackboard's storage."""
    get = Blackboard.storage.get
    keys = _RECEIVED_KEYS
    return {ch: get(keys.get(ch) or f"/sensors/{ch}_received") for ch in channels}


#: each tick reads these: their names made once (a format per channel per tick otherwise)
_RECEIVED_KEYS = {ch: f"/sensors/{ch}_received" for ch in ("scan", "image", "odom", "pose", "initialpose")}


def shift_received(channels: Iterable[str], step: float) -> None:
    """Move every sensor's receive stamp by a clock jump of ``step`` seconds, so that its age after
    the jump is the age it had before (a jump is not time passing)."""
    storage = Blackboard.storage
    for ch in channels:
        key = f"/sensors/{ch}_received"
        if storage.get(key) is not None:
            storage[key] = storage[key] + step


class ClockWatch:
    """On the sim clock a silent ``clock`` key means no tick: nothing the tree could react with.

    This thread watches the wall time since the last clock sample and says so once per silence
    (``on_stale(age)``) and once when samples come again (``on_fresh(silent_s)``). The service does
    not publish a command meanwhile: a stopped simulator steps no physics, so its car does not move;
    a real car driven on sim time (a replay) is stopped by the deadman, which sees the drive
    commands stop (docs/deploy.md)."""

    def __init__(self, last_sample: Callable[[], float | None], max_age: float,
                 on_stale: Callable[[float], None], on_fresh: Callable[[float], None]):
        self._last = last_sample  # monotonic time of the last clock sample, None before the first
        self.max_age = max_age
        self._on_stale, self._on_fresh = on_stale, on_fresh
        self.stale_since: float | None = None  # monotonic
        self.stops = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="racetree-clock-watch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def age(self) -> float | None:
        last = self._last()
        return None if last is None else time.monotonic() - last

    def _run(self) -> None:
        while not self._stop.wait(min(0.05, self.max_age / 4)):
            self.poll()

    def poll(self) -> None:
        age = self.age()
        if age is None:
            return  # before the first sample the service says it waits for the clock (WAITING_HINT)
        if self.stale_since is None and age > self.max_age:
            self.stale_since = time.monotonic() - age
            self.stops += 1
            self._on_stale(age)
        elif self.stale_since is not None and age <= self.max_age:
            silent = time.monotonic() - age - self.stale_since
            self.stale_since = None
            self._on_fresh(silent)
