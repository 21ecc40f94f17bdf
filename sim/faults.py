"""Faults the simulator injects into what it sends (``racetree sim --fault SPEC``), and what the car
did while an input was stale.

A fault is ``CHANNEL-KIND@START:DURATION[,PARAM]`` (docs/sim.md): ``scan-dropout@20:0.5`` drops
every LiDAR scan taken in [20, 20.5) s of simulated time. The simulator routes each sensor sample
through :class:`FaultInjector`, which decides at which tick it goes out, how often, and whether its
value or its bytes are spoiled on the way. Faults never draw from the run's random generator, so a
run with a fault is the run without it up to the fault's start.

Staleness is judged the way the service can judge it, by arrival: an input is stale at time t when
the newest sample that *carries news* arrived more than its maximum age before t. A sample that is
late by a fault (delayed, reordered, a frozen camera's repeat) counts as arriving that much earlier,
so a stream whose content is older than the maximum age is stale however often it arrives; a
corrupt payload or a scan that is mostly NaN carries nothing. For each fault the report gives the
stale intervals it caused, when the car was commanded to stop in each (its reaction time after the
input's deadline), and how far the car moved once the deadline, a reaction allowance and its
braking time were past: ``moved_while_stale``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sim.engine import Sample

SENSORS = ("scan", "image", "odom", "pose")
CHANNELS = (*SENSORS, "clock")


@dataclass(frozen=True)
class Kind:
    channels: tuple[str, ...]
    help: str
    param: str | None = None  # what PARAM means; None: the kind takes none
    default: float | str | None = None
    check: Callable[[Any], str | None] | None = None  # a problem with the value, or None
    choices: tuple[str, ...] = ()  # PARAM is one of these words (else a number)


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _fraction(v: float) -> str | None:
    return None if 0 < v <= 1 else "must be in (0, 1]"


def _nonzero(v: float) -> str | None:
    return None if v != 0 else "must not be 0"


def _copies(v: float) -> str | None:
    return None if v == int(v) and 2 <= v <= 100 else "must be a whole number in [2, 100]"


KINDS: dict[str, Kind] = {
    "dropout": Kind(CHANNELS, "nothing is sent (the clock too: the service cannot tick)"),
    "delay": Kind(SENSORS, "each sample arrives PARAM s late, in order", "seconds late", 0.2, _positive),
    "reorder": Kind(SENSORS, "samples arrive in swapped pairs, the older after the newer"),
    "duplicate": Kind(SENSORS, "each sample is sent PARAM times", "copies", 2, _copies),
    "corrupt": Kind(CHANNELS, "payloads are spoiled: truncated to half, or garbled (every byte after the "
                              "4-byte CDR header inverted)", "truncate|garble", "truncate", choices=("truncate", "garble")),
    "nan": Kind(("scan",), "a PARAM fraction of the beams read NaN (a scan less than half numbers carries nothing)",
                "fraction of beams", 0.3, _fraction),
    "inf": Kind(("scan",), "a PARAM fraction of the beams read inf (no return)", "fraction of beams", 0.3, _fraction),
    "freeze": Kind(("scan", "image"), "the first sample of the window is sent again and again, with new stamps"),
    "flood": Kind(("scan", "image"), "each sample is sent PARAM times over its period (PARAM x the rate)",
                  "rate factor", 10, _copies),
    "jump": Kind(("clock",), "the clock reads PARAM s off (negative: time runs back, as at a simulator reset), "
                             "and right again after the window", "seconds", -5.0, _nonzero),
}

_SPEC = re.compile(r"^(?P<channel>[a-z]+)-(?P<kind>[a-z]+)@(?P<start>[^:,]+):(?P<duration>[^,]+)(?:,(?P<param>.*))?$")


class FaultError(ValueError):
    """A fault SPEC that cannot be injected; the message names the SPEC and what is wrong."""


@dataclass(frozen=True)
class Fault:
    channel: str
    kind: str
    start: float
    duration: float
    param: float | str | None
    spec: str

    @property
    def end(self) -> float:
        return self.start + self.duration

    def covers(self, t: float) -> bool:
        return self.start - 1e-9 <= t < self.end - 1e-9


def grammar() -> str:
    """The SPEC grammar and every kind, for ``--help`` and error messages."""
    lines = ["CHANNEL-KIND@START:DURATION[,PARAM] (seconds of simulated time), e.g. scan-dropout@20:0.5"]
    for name, k in KINDS.items():
        param = f" PARAM: {k.param} (default {k.default})" if k.param else ""
        lines.append(f"  {name} ({'|'.join(k.channels)}): {k.help}.{param}")
    return "\n".join(lines)


def parse_fault(spec: str) -> Fault:
    m = _SPEC.match(spec.strip())
    if m is None:
        raise FaultError(f"--fault {spec!r}: expected CHANNEL-KIND@START:DURATION[,PARAM], e.g. scan-dropout@20:0.5")
    channel, kind_name = m["channel"], m["kind"]
    kind = KINDS.get(kind_name)
    if kind is None:
        raise FaultError(f"--fault {spec!r}: unknown kind {kind_name!r}; kinds: {', '.join(KINDS)}")
    if channel not in kind.channels:
        raise FaultError(f"--fault {spec!r}: {kind_name} applies to {', '.join(kind.channels)}, not {channel!r}")
    times = {}
    for name in ("start", "duration"):
        try:
            times[name] = float(m[name])
        except ValueError:
            raise FaultError(f"--fault {spec!r}: {name} {m[name]!r} is not a number of seconds") from None
        if not math.isfinite(times[name]):
            raise FaultError(f"--fault {spec!r}: {name} must be finite")
    if times["start"] < 0:
        raise FaultError(f"--fault {spec!r}: start must be >= 0 s")
    if times["duration"] <= 0:
        raise FaultError(f"--fault {spec!r}: duration must be > 0 s")
    param: float | str | None = None
    if m["param"] is not None:
        if kind.param is None:
            raise FaultError(f"--fault {spec!r}: {kind_name} takes no parameter")
        if kind.choices:
            if m["param"] not in kind.choices:
                raise FaultError(f"--fault {spec!r}: {kind_name}'s parameter is one of {', '.join(kind.choices)}")
            param = m["param"]
        else:
            try:
                param = float(m["param"])
            except ValueError:
                raise FaultError(f"--fault {spec!r}: {kind_name}'s parameter ({kind.param}) is not a number") from None
    elif kind.param is not None:
        param = kind.default
    if kind.check is not None and param is not None:
        problem = kind.check(param) if math.isfinite(param) else "must be finite"
        if problem:
            raise FaultError(f"--fault {spec!r}: {kind_name}'s {kind.param} {problem}")
    return Fault(channel, kind_name, times["start"], times["duration"], param, spec.strip())


def parse_faults(specs: list[str]) -> list[Fault]:
    """Every SPEC parsed; two faults on one channel whose windows overlap are refused (what each
    did could not be told apart)."""
    faults = sorted((parse_fault(s) for s in specs), key=lambda f: (f.channel, f.start))
    for a, b in zip(faults, faults[1:], strict=False):
        if a.channel == b.channel and b.start < a.end - 1e-9:
            raise FaultError(f"--fault {a.spec!r} and {b.spec!r}: windows on {a.channel} overlap")
    return sorted(faults, key=lambda f: f.start)


def parse_max_ages(items: list[str]) -> dict[str, float]:
    """``CHANNEL=SECONDS`` items (``--max-age scan=0.1``)."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in CHANNELS:
            raise FaultError(f"--max-age {item!r}: expected CHANNEL=SECONDS with CHANNEL one of {', '.join(CHANNELS)}")
        try:
            out[name] = float(value)
        except ValueError:
            raise FaultError(f"--max-age {item!r}: {value!r} is not a number of seconds") from None
        if not (math.isfinite(out[name]) and out[name] > 0):
            raise FaultError(f"--max-age {item!r}: must be > 0 s")
    return out


# --- spoiling samples ---------------------------------------------------------------------------

def truncate(payload: bytes) -> bytes:
    """The first half: a message cut short on the link."""
    return payload[:max(1, len(payload) // 2)]


def garble(payload: bytes) -> bytes:
    """Every byte after the 4-byte encapsulation header inverted: lengths point past the end."""
    body = np.frombuffer(payload, np.uint8, offset=min(4, len(payload)))
    return payload[:4] + (body ^ 0xFF).tobytes()


def beam_mask(n: int, fraction: float) -> np.ndarray:
    """A fixed, evenly spread ``fraction`` of ``n`` beams (a golden-ratio sequence, no randomness)."""
    return ((np.arange(n) * 0.6180339887498949) % 1.0) < fraction


def _with_ranges(value: float, fraction: float) -> Callable[[Any], Any]:
    def spoil(scan):
        ranges = np.array(scan.ranges, dtype=np.float32, copy=True)
        ranges[beam_mask(len(ranges), fraction)] = value
        return replace(scan, ranges=ranges)
    return spoil


def _frozen(first: Sample) -> Callable[[Any], Any]:
    def repeat(value):
        old = first.value
        return replace(value, pixels=old.pixels) if hasattr(value, "pixels") else replace(value, ranges=old.ranges)
    return repeat


@dataclass
class Delivery:
    """One put of a sample: at which tick, how its value or bytes are spoiled, and how much older
    its content is than its arrival says (``excess_s``; inf: it carries nothing)."""

    tick: int
    sample: Sample
    transform: Callable[[Any], Any] | None = None
    mangle: Callable[[bytes], bytes] | None = None
    excess_s: float = 0.0


@dataclass
class _Window:
    fault: Fault
    samples: int = 0  # samples the fault touched
    held: list = field(default_factory=list)  # reorder: the older sample of a pair
    first: Sample | None = None  # freeze: the frame repeated
    subscribed: bool | None = None


class FaultInjector:
    """Routes sensor samples and clocks through the scheduled faults and records what arrived
    when, what the car was commanded and where it was, for :meth:`report`."""

    def __init__(self, faults: list[Fault], tick_s: float, latency_s: dict[str, float] | None = None,
                 periods_s: dict[str, float] | None = None):
        self.faults = faults
        self.tick_s = tick_s
        self.latency_s = latency_s or {}
        self.periods_s = periods_s or {}
        self._windows = [_Window(f) for f in faults]
        self._by_channel: dict[str, list[_Window]] = {}
        for w in self._windows:
            self._by_channel.setdefault(w.fault.channel, []).append(w)
        self.arrivals: dict[str, list[tuple[float, float]]] = {}  # channel -> (arrival, news time)
        self.commands: list[tuple[float, float]] = []  # (tick time, commanded speed)
        self.track: list[tuple[float, float, float, float]] = []  # (t, x, y, true speed)
        self.missed_ticks: list[float] = []
        self.latency: dict[int, list[float]] = {}  # tick -> [clock put, drive came] (perf_counter)
        # Whether anyone subscribes to a channel (the service subscribes only to what its leaves
        # read: the tree depends on it); the node binds it to its publishers' matching status.
        self.matching: Callable[[str], bool | None] = lambda channel: None

    def _window(self, channel: str, t: float) -> _Window | None:
        w = next((w for w in self._by_channel.get(channel, ()) if w.fault.covers(t)), None)
        if w is not None and w.samples == 0:
            w.subscribed = self.matching(channel)
        return w

    def _tick_of(self, t: float) -> int:
        return math.ceil(round(t / self.tick_s, 6))

    # --- routing ---------------------------------------------------------------------------------
    def route(self, smp: Sample, tick: int) -> list[Delivery]:
        """The puts of a sample whose natural slot is ``tick``."""
        w = self._window(smp.channel, smp.stamp)
        held = [w2 for w2 in self._by_channel.get(smp.channel, ()) if w2.held and w2 is not w]
        out = [d for w2 in held for d in self._release(w2, tick)]  # a reorder window closed on a lone sample
        if w is None:
            return [Delivery(tick, smp), *out]  # the newer first: the pair stays swapped
        w.samples += 1
        f = w.fault
        kind = f.kind
        if kind == "dropout":
            return out
        if kind == "delay":
            late = self._tick_of(smp.stamp + self.latency_s.get(smp.channel, 0.0) + f.param)
            return [*out, Delivery(max(tick, late), smp, excess_s=f.param)]
        if kind == "reorder":
            if not w.held:
                w.held.append((tick, smp))
                return out
            return [*out, Delivery(tick, smp), *self._release(w, tick)]
        if kind == "duplicate":
            return [*out, *(Delivery(tick, smp) for _ in range(int(f.param)))]
        if kind == "corrupt":
            return [*out, Delivery(tick, smp, mangle=truncate if f.param == "truncate" else garble, excess_s=math.inf)]
        if kind == "nan":
            # A scan less than half numbers says nothing about where the walls are.
            return [*out, Delivery(tick, smp, transform=_with_ranges(math.nan, f.param),
                                   excess_s=math.inf if f.param > 0.5 else 0.0)]
        if kind == "inf":
            return [*out, Delivery(tick, smp, transform=_with_ranges(math.inf, f.param))]
        if kind == "freeze":
            if w.first is None:
                w.first = smp
                return [*out, Delivery(tick, smp)]
            return [*out, Delivery(tick, smp, transform=_frozen(w.first), excess_s=smp.stamp - w.first.stamp)]
        if kind == "flood":
            n = int(f.param)
            period = self.periods_s.get(smp.channel, self.tick_s)
            copies = [Delivery(self._tick_of(smp.stamp + self.latency_s.get(smp.channel, 0.0) + i * period / n),
                               smp, excess_s=i * period / n) for i in range(1, n)]
            return [*out, Delivery(tick, smp), *copies]
        raise AssertionError(kind)

    def _release(self, w: _Window, tick: int) -> list[Delivery]:
        out = [Delivery(tick, s, excess_s=(tick - t0) * self.tick_s) for t0, s in w.held]
        w.held.clear()
        return out

    def clock(self, t: float) -> tuple[bool, Callable[[bytes], bytes] | None, float]:
        """(put the clock of time t at all, how to spoil its bytes, how far off it reads)."""
        w = self._window("clock", t)
        if w is None:
            return True, None, 0.0
        w.samples += 1
        if w.fault.kind == "dropout":
            return False, None, 0.0
        if w.fault.kind == "jump":
            return True, None, float(w.fault.param)
        return True, truncate if w.fault.param == "truncate" else garble, 0.0

    def clock_offset(self, t: float) -> float:
        """How far off the clock of time t reads (without counting it as touched)."""
        w = next((w for w in self._by_channel.get("clock", ()) if w.fault.covers(t)), None)
        return float(w.fault.param) if w is not None and w.fault.kind == "jump" else 0.0

    def missed(self, t: float) -> None:
        """No drive command answered the clock of tick time t."""
        self.missed_ticks.append(t)

    # --- observations ----------------------------------------------------------------------------
    def arrived(self, channel: str, t: float, excess_s: float) -> None:
        """A put went out before the clock of time t; its news is ``excess_s`` older."""
        self.arrivals.setdefault(channel, []).append((t, t - excess_s))

    def commanded(self, t: float, speed: float) -> None:
        self.commands.append((t, speed))

    def observe(self, t: float, x: float, y: float, speed: float) -> None:
        self.track.append((t, x, y, speed))

    # --- the report ------------------------------------------------------------------------------
    def stale_intervals(self, channel: str, max_age: float) -> list[tuple[float, float]]:
        """When the channel was stale: (from, until) with ``from`` its deadline (the newest news +
        ``max_age``) and ``until`` the arrival of fresh news (or the end of the run)."""
        out: list[tuple[float, float]] = []
        arrivals = sorted(self.arrivals.get(channel, ()))
        if not arrivals:
            return out
        end = self.track[-1][0] if self.track else arrivals[-1][0]
        news = -math.inf
        for k, (t, n) in enumerate(arrivals):
            news = max(news, n)
            nxt = arrivals[k + 1][0] if k + 1 < len(arrivals) else end
            due = news + max_age
            if due < nxt - 1e-9:
                start = max(due, t)
                if out and abs(out[-1][1] - start) < 1e-9:
                    out[-1] = (out[-1][0], nxt)
                else:
                    out.append((start, nxt))
        return out

    def _distance(self, t0: float, t1: float) -> float:
        pts = [(x, y) for t, x, y, _ in self.track if t0 - 1e-9 <= t <= t1 + 1e-9]
        return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:], strict=False)))

    def _speed_at(self, t: float) -> float:
        return next((abs(v) for tt, _, _, v in self.track if tt >= t - 1e-9), 0.0)

    def _stop_command(self, t0: float, t1: float) -> float | None:
        """The first tick in [t0, t1) from which the commanded speed stayed 0 up to t1."""
        first = None
        for t, v in self.commands:
            if t >= t1 - 1e-9:
                break
            if v != 0.0:
                first = None
            elif first is None:
                first = t
        before = [v for t, v in self.commands if t < t0 - 1e-9]
        if first is not None and first <= t0 + 1e-9 and before and before[-1] == 0.0:
            return t0  # already stopped when the input went stale
        return first

    def report(self, max_ages: dict[str, float], reaction_s: float, latency_s: float, accel: float,
               decel: float, moved_tolerance_m: float = 0.01) -> list[dict]:
        """One entry per fault: its window, the stale intervals it caused (the input's deadline
        from ``max_ages``), the reaction and ``moved_while_stale``: the distance driven while stale
        after the deadline + ``reaction_s`` + the actuation latency + the time to brake from the
        speed the car could have reached by then."""
        out = []
        for w in self._windows:
            f = w.fault
            age = max_ages[f.channel]
            reach = f.end + age + self.periods_s.get(f.channel, self.tick_s) + self.tick_s
            entry = {"fault": f.spec, "channel": f.channel, "kind": f.kind, "start_s": f.start, "end_s": round(f.end, 6),
                     "samples": w.samples, "subscribed": w.subscribed, "max_age_s": age, "stale": []}
            moved = 0.0
            reactions = []
            for s0, s1 in self.stale_intervals(f.channel, age):
                if s1 <= f.start + 1e-9 or s0 >= reach:
                    continue
                v = min(self._speed_at(s0) + accel * (reaction_s + latency_s), 4.0 * 1.1)
                allowance = reaction_s + latency_s + v / decel
                stop = self._stop_command(s0, s1)
                after = self._distance(s0 + allowance, s1) if s0 + allowance < s1 else 0.0
                moved += after
                reactions.append(None if stop is None else round(stop - s0, 4))
                entry["stale"].append({"from_s": round(s0, 4), "until_s": round(s1, 4),
                                       "speed_at_deadline": round(self._speed_at(s0), 3),
                                       "stop_commanded_s": None if stop is None else round(stop, 4),
                                       "reaction_s": reactions[-1], "allowance_s": round(allowance, 4),
                                       "distance_after_deadline_m": round(self._distance(s0, s1), 4),
                                       "moved_while_stale_m": round(after, 4)})
            known = [r for r in reactions if r is not None]
            entry["reaction_s"] = None if not reactions or len(known) < len(reactions) else max(known)
            entry["moved_while_stale_m"] = round(moved, 4)
            entry["moved_while_stale"] = moved > moved_tolerance_m
            entry["missed_ticks"] = sum(1 for t in self.missed_ticks if f.start - 1e-9 <= t < f.end - 1e-9)
            entry["drive_latency_ms"] = self._latency_in(f.start, f.end)
            out.append(entry)
        return out

    def drive_came(self, tick: int, wall: float) -> None:
        lat = self.latency.get(tick)
        if lat is not None and len(lat) == 1:
            lat.append(wall)

    def clock_put(self, tick: int, wall: float) -> None:
        self.latency[tick] = [wall]

    def _latency_in(self, t0: float, t1: float) -> dict | None:
        """Wall ms from a clock's put to its drive command, inside the window and outside every one."""
        inside, outside = [], []
        for k, lat in self.latency.items():
            if len(lat) != 2:
                continue
            t = k * self.tick_s
            ms = (lat[1] - lat[0]) * 1e3
            if t0 - 1e-9 <= t < t1:
                inside.append(ms)
            elif not any(w.fault.start - 0.5 <= t < w.fault.end + 0.5 for w in self._windows):
                outside.append(ms)
        if not inside or not outside:
            return None
        return {"median": round(float(np.median(inside)), 3), "p99": round(float(np.percentile(inside, 99)), 3),
                "outside_median": round(float(np.median(outside)), 3),
                "outside_p99": round(float(np.percentile(outside, 99)), 3)}
