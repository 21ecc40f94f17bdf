"""The LiDAR safety check: what is inside the corridor the car will sweep before it can stop?

Pure geometry on one scan, so the check can run on every scan, be tested on hand-made scans, and be
reused by the simulator's scorer. The corridor is the car's width plus a margin, straight ahead;
its length is at least a fixed look-ahead and at least the stopping distance at the current speed
(latency plus braking) plus a margin.

The beam directions of a LiDAR never change, and their cosines and sines over 1081 beams are most
of a check's cost: :class:`BeamDirections` keeps them between scans. numpy's cos and sin give each
element the same value whether computed over all beams or over the valid ones only (checked in
tests/test_safety.py), so the corridor is bit for bit the same with or without them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

WHEELBASE = 0.325  # m, the course car


def stopping_distance(speed: float, decel: float = 6.0, latency: float = 0.1) -> float:
    """Metres travelled from now until stopped: ``latency`` at ``speed``, then braking at ``decel``."""
    v = abs(float(speed))
    return v * latency + v * v / (2.0 * decel)


class BeamDirections:
    """cos and sin of a scan's beam angles, computed again only when the angles change."""

    def __init__(self) -> None:
        self._angles: np.ndarray | None = None
        self._cos_sin: tuple[np.ndarray, np.ndarray] | None = None
        self._frozen: np.ndarray | None = None  # the last read-only array that matched

    def of(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # bridges.types.Scan.angles is one read-only array per LiDAR that owns its data: the very
        # array that matched last time cannot have changed since, so it needs no comparison
        if angles is self._frozen and angles is not None:
            return self._cos_sin
        a = np.asarray(angles)
        # compared by value with a private copy (a few microseconds), so no caller's array can go stale here
        if self._angles is None or a.dtype != self._angles.dtype or not np.array_equal(a, self._angles):
            self._angles = a.copy()
            self._cos_sin = (np.cos(a), np.sin(a))
        self._frozen = a if a is angles and not a.flags.writeable and a.base is None else None
        return self._cos_sin


_KERNEL_RANGES = (np.dtype(np.float32), np.dtype(np.float64))


def _kernel_ranges(ranges) -> np.ndarray:
    """``ranges`` as :func:`_in_corridor` takes them: a scan's float32 (decoded: read-only) or
    float64 array as it is, since float32 to float64 is exact and the kernel's arithmetic is
    float64 either way (no float64 copy of 1081 beams a tick); anything else as float64."""
    if (type(ranges) is np.ndarray and ranges.ndim == 1 and ranges.dtype in _KERNEL_RANGES
            and ranges.flags.c_contiguous):
        return ranges
    return np.asarray(ranges, dtype=np.float64)


def corridor_returns(ranges: np.ndarray, angles: np.ndarray, half_width: float,
                     range_min: float = 0.0, x_offset: float = 0.0,
                     directions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Distances ahead (m, from the car's origin) of the returns with x > 0 and |y| <= half_width.

    ``x_offset`` is the LiDAR's position ahead of the car's origin. Returns below ``range_min`` and
    non-finite ones are not returns (a driver's way of saying "nothing"), so they are ignored
    rather than treated as obstacles at 0 m. ``directions``: cos and sin of ``angles``
    (:class:`BeamDirections`), for a caller that checks every scan of one LiDAR.
    """
    if directions is None:
        r = np.asarray(ranges, dtype=np.float64)
        valid = np.isfinite(r) & (r >= range_min)
        a = np.asarray(angles)[valid]
        return _in_corridor(r[valid], np.cos(a), np.sin(a), float(half_width), -math.inf, float(x_offset))
    r = _kernel_ranges(ranges)
    cos_a, sin_a = directions
    if cos_a.dtype != np.float64 or cos_a.shape != r.shape:  # float32 angles, or the wrong beams
        return corridor_returns(ranges, angles, half_width, range_min, x_offset)
    return _in_corridor(r, cos_a, sin_a, float(half_width), float(range_min), float(x_offset))


@njit(cache=True, nogil=True)
def _in_corridor(r: np.ndarray, cos_a: np.ndarray, sin_a: np.ndarray, half_width: float, range_min: float,
                 x_offset: float, k: float = 0.0) -> np.ndarray:
    """Of the finite returns at or beyond ``range_min``, in beam order, with x = r cos + x_offset
    and y = r sin: straight (``k`` = 0), x of those with x > 0 and |y| <= half_width, rounded as
    numpy rounds them (no fused multiply-add); along the arc of curvature ``k``, the arc length
    of those within half_width of it (:func:`arc_corridor_returns`)."""
    radius = 1.0 / k if k != 0.0 else 0.0  # signed: the centre is at (0, radius), left for a left turn
    abs_r = abs(radius)
    sign = 1.0 if k > 0 else -1.0
    # Squared distances from the centre that are surely outside the ring (a relative margin of
    # 1e-9, far above the few ulps by which x*x + dy*dy and libm's hypot can differ from the exact
    # values): those returns skip hypot, and the others get the very test below, so the result is
    # the same. The inner bound only where the ring's inner edge is well away from the centre.
    outer2 = (abs_r + half_width) * (abs_r + half_width) * (1.0 + 1e-9)
    inner = abs_r - half_width
    inner2 = inner * inner * (1.0 - 1e-9) if inner > 0.5 * abs_r else -1.0
    out = np.empty(r.shape[0])
    n = 0
    for i in range(r.shape[0]):
        ri = r[i]
        if not (math.isfinite(ri) and ri >= range_min):
            continue
        x = ri * cos_a[i] + x_offset
        if k == 0.0:
            if x > 0.0 and abs(ri * sin_a[i]) <= half_width:
                out[n] = x
                n += 1
            continue
        dy = ri * sin_a[i] - radius
        d2 = x * x + dy * dy
        if d2 > outer2 or d2 < inner2 or abs(math.hypot(x, dy) - abs_r) > half_width:
            continue
        # angle swept about the centre from the car (at angle -pi/2 * sign) to the return
        swept = (sign * (math.atan2(dy, x) + sign * 0.5 * math.pi)) % (2.0 * math.pi)
        if 0.0 < swept <= math.pi:
            out[n] = swept * abs_r
            n += 1
    return out[:n].copy()

def corridor_clearance(ranges: np.ndarray, angles: np.ndarray, half_width: float,
                       range_min: float = 0.0, x_offset: float = 0.0) -> float:
    """Distance to the nearest return in the corridor; inf when it is clear."""
    x = corridor_returns(ranges, angles, half_width, range_min, x_offset)
    return float(x.min()) if len(x) else float("inf")


def arc_curvature(steering: float, wheelbase: float = WHEELBASE) -> float:
    """Curvature (1/m, left positive) of the arc a bicycle-model car drives at ``steering`` (rad):
    1 / R with R = L / tan(steering)."""
    return math.tan(float(steering)) / float(wheelbase)


def arc_corridor_returns(ranges: np.ndarray, angles: np.ndarray, half_width: float, curvature: float,
                         range_min: float = 0.0, x_offset: float = 0.0,
                         directions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Distances along the arc (m, from the car's origin) of the returns within ``half_width`` of
    the arc of ``curvature`` (1/m, left positive) that leaves the car's origin along its heading.

    The arc is followed for at most half a turn, so nothing behind the car counts. A curvature
    below 1e-6 /m (a radius over 1 km) is the straight corridor, exactly :func:`corridor_returns`.
    Otherwise a return at (x, y) in the car's frame is in the corridor when its distance from the
    arc's centre (0, R) differs from |R| by at most ``half_width``; its distance along the arc is
    |R| times the angle swept from the car to it about that centre.
    """
    k = float(curvature)
    if abs(k) < 1e-6:
        return corridor_returns(ranges, angles, half_width, range_min, x_offset, directions)
    r = _kernel_ranges(ranges)
    if directions is None or directions[0].dtype != np.float64 or directions[0].shape != r.shape:
        a = np.asarray(angles, dtype=np.float64)
        directions = (np.cos(a), np.sin(a))
    cos_a, sin_a = directions
    return _in_corridor(r, cos_a, sin_a, float(half_width), float(range_min), float(x_offset), k)


@njit(cache=True, nogil=True)
def _stats_kernel(s: np.ndarray, reach: float, slow_reach: float, k: int) -> tuple[int, float, int, float]:
    n = s.shape[0]
    hits = 0
    nearest = math.inf
    slow = 0
    smallest = np.full(max(k, 1), math.inf)  # the k smallest within slow_reach, ascending
    for i in range(n):
        v = s[i]
        if v <= reach:
            hits += 1
        if math.isnan(v):  # numpy's min: NaN if one is, else the least
            if not math.isnan(nearest):
                nearest = v
        elif v < nearest:
            nearest = v
        if v <= slow_reach:
            slow += 1
            if v < smallest[k - 1]:
                j = k - 1
                while j > 0 and smallest[j - 1] > v:
                    smallest[j] = smallest[j - 1]
                    j -= 1
                smallest[j] = v
    return hits, nearest, slow, smallest[k - 1]


def corridor_stats(s: np.ndarray, reach: float, slow_reach: float, k: int) -> tuple[int, float, int, float]:
    """Of corridor distances ``s`` (:func:`arc_corridor_returns`): how many are within ``reach``,
    the least (inf for none; NaN if one is, as ``s.min()``), how many are within ``slow_reach``,
    and the ``k``-th smallest of those (``np.sort(s[s <= slow_reach])[k - 1]``, inf when fewer):
    one pass for ObstacleAhead's four numpy reductions a tick. Comparisons only, so the values
    are those very elements."""
    if k < 1 or type(s) is not np.ndarray or s.dtype != np.float64 or s.ndim != 1:
        raise ValueError(f"corridor_stats needs float64 distances and k >= 1, got {getattr(s, 'dtype', s)!r}, {k}")
    return _stats_kernel(s, float(reach), float(slow_reach), int(k))


def slow_speed(clearance: float, stop_reach: float, decel: float, floor: float) -> float:
    """The speed at which braking at ``decel`` ends ``stop_reach`` short of a return ``clearance``
    metres ahead: sqrt(2 decel (clearance - stop_reach)), and never below ``floor`` (the car still
    creeps on until the stop zone takes over)."""
    room = max(0.0, float(clearance) - float(stop_reach))
    return max(float(floor), math.sqrt(2.0 * float(decel) * room))



def rear_intrusions(ranges: np.ndarray, before: np.ndarray, angles: np.ndarray, half_width: float,
                    reach: float, x_offset: float, reversed_m: float, tolerance: float = 0.15,
                    range_min: float = 0.0) -> np.ndarray:
    """Distances behind (m) of the returns that came into the zone behind the car while it reversed.

    The zone is ``half_width`` either side of the axis and ``reach`` behind the car's back, which
    is ``x_offset`` behind the LiDAR. A return there counts only if its beam is shorter than in
    the scan ``before`` the back-up by more than the ``reversed_m`` driven since plus
    ``tolerance``: reversing brings nothing closer than that, so a wall beside the car, or
    anything that was there already, does not stop it; someone stepping in does.
    """
    r = np.asarray(ranges, dtype=np.float64)
    r0 = np.asarray(before, dtype=np.float64)
    if r0.shape != r.shape:
        raise ValueError(f"scans of different sizes: {r.shape} and {r0.shape}")
    a = np.asarray(angles, dtype=np.float64)
    ok = np.isfinite(r) & (r >= range_min)
    r = np.where(ok, r, 0.0)
    behind = -(r * np.cos(a) + float(x_offset))  # metres behind the car's back
    zone = ok & (behind > 0.0) & (behind <= reach) & (np.abs(r * np.sin(a)) <= half_width)
    closer = ~np.isfinite(r0) | (r < r0 - float(reversed_m) - tolerance)
    return behind[zone & closer]
