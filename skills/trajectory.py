"""Polyline geometry for lanes: nearest point, offsetting to the right, bidirectional traversal.

A lane is the centerline shifted to the right of the direction of travel (the original team drove
0.3175 m right of the city centerline). Shifting each segment along its right normal ``[dy, -dx]``
leaves gaps at convex corners and overlaps at concave ones; joining consecutive offset segments
at the intersection of their lines closes both (a mitred offset). All the 2x2 line-line systems
are solved at once with Cramer's rule. Where consecutive segments are parallel or nearly so
(straight on, U-turn, or a corner so sharp that the mitre would shoot far out) the join is
bevelled instead: both offset end points are kept.

A path follower calls ``clean_polyline``, ``slice_by_arc`` and ``nearest_point`` several times a
tick on short stretches, where numpy's per-call overhead is most of the cost. Their loops are numba
kernels doing the very floating-point operations numpy did, in the same order (libm ``hypot``,
correctly rounded ``sqrt``, no fused multiply-add, numpy's clip and interp rules), so every result
is bit for bit what the numpy formulation gave; tests/test_trajectory.py checks that against it.
Sums whose order numpy chooses (pairwise) stay numpy calls.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _clean_kernel(pts: np.ndarray, eps: float) -> tuple[np.ndarray, bool]:
    """The points whose step from their predecessor is longer than ``eps`` (the first always), and
    whether every coordinate is finite."""
    n = pts.shape[0]
    for i in range(n):
        if not (math.isfinite(pts[i, 0]) and math.isfinite(pts[i, 1])):
            return pts[:0].copy(), False
    keep = np.ones(n, dtype=np.bool_)
    m = 1 if n else 0
    for i in range(1, n):
        keep[i] = math.hypot(pts[i, 0] - pts[i - 1, 0], pts[i, 1] - pts[i - 1, 1]) > eps
        m += keep[i]
    out = np.empty((m, 2))
    k = 0
    for i in range(n):
        if keep[i]:
            out[k, 0] = pts[i, 0]
            out[k, 1] = pts[i, 1]
            k += 1
    return out, True


def clean_polyline(points: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(N, 2) float points without consecutive duplicates; needs 2 distinct points."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"a polyline must be a finite (N, 2) array, got shape {pts.shape}")
    out, finite = _clean_kernel(pts, float(eps))
    if not finite:
        raise ValueError(f"a polyline must be a finite (N, 2) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise ValueError("a polyline needs at least 2 distinct points, got 0")
    if len(out) < 2:
        raise ValueError("a polyline needs at least 2 distinct points")
    return out


@njit(cache=True, nogil=True)
def _degenerate_kernel(pts: np.ndarray, eps: float) -> bool:
    for i in range(1, pts.shape[0]):
        if abs(pts[i, 0] - pts[i - 1, 0]) > eps or abs(pts[i, 1] - pts[i - 1, 1]) > eps:
            return False
    return True


def is_degenerate(points: np.ndarray, eps: float = 1e-9) -> bool:
    """No coordinate changes by more than ``eps`` between consecutive points (a slice of zero length)."""
    return bool(_degenerate_kernel(np.asarray(points, dtype=float), float(eps)))


def offset_polyline(points: np.ndarray, d: float, miter_limit: float = 4.0) -> np.ndarray:
    """The polyline shifted ``d`` metres to the right of its direction (left for d < 0).

    Joins are mitred (trimmed or extended to the intersection of the two offset lines) unless the
    mitre point would be more than ``miter_limit * |d|`` from the corner it replaces, which is
    what parallel, antiparallel (U-turn) and near-parallel segments do; those joins keep both
    offset end points. Collinear segments give a single point, as they should.
    """
    pts = clean_polyline(points)
    if d == 0:
        return pts.copy()
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    u = seg / length[:, None]
    normal = np.column_stack([u[:, 1], -u[:, 0]])  # right of travel: [dy, -dx]
    a = pts[:-1] + d * normal  # offset segment starts
    b = pts[1:] + d * normal  # offset segment ends
    if len(pts) == 2:
        return np.vstack([a, b[-1:]])
    # Line i: a_i + s u_i, line i+1: a_{i+1} + t u_{i+1}. Solve [u_i, -u_{i+1}] [s, t] = a_{i+1} - a_i.
    u0, u1 = u[:-1], u[1:]
    rhs = a[1:] - a[:-1]
    det = -(u0[:, 0] * u1[:, 1] - u0[:, 1] * u1[:, 0])
    safe = np.where(np.abs(det) > 1e-12, det, 1.0)
    s = (rhs[:, 0] * -u1[:, 1] - rhs[:, 1] * -u1[:, 0]) / safe
    miter = a[:-1] + s[:, None] * u0
    corner = pts[1:-1]
    straight = (np.abs(det) <= 1e-12) & (np.einsum("ij,ij->i", u0, u1) > 0)
    mitre_ok = (np.abs(det) > 1e-12) & (np.hypot(*(miter - corner).T) <= miter_limit * abs(d))
    # Each join contributes 1 point (mitre, or the shared offset point when collinear) or 2 (bevel).
    first = np.where(mitre_ok[:, None], miter, b[:-1])  # collinear: b_i is a_{i+1}
    second = a[1:]
    two = ~(mitre_ok | straight)
    joins = np.stack([first, second], axis=1)  # (n-2, 2, 2)
    take = np.stack([np.ones_like(two), two], axis=1)
    out = np.vstack([a[:1], joins[take], b[-1:]])
    return clean_polyline(out)


@dataclass(frozen=True)
class Nearest:
    """Where a point projects onto a polyline."""

    segment: int  # index i of the segment points[i] -> points[i + 1]
    t: float  # 0..1 along that segment
    point: np.ndarray  # the projection
    distance: float  # from the query point
    arc_length: float  # from points[0] along the polyline


@njit(cache=True, nogil=True)
def _clip(x: float, lo: float, hi: float) -> float:
    """numpy's clip for floats: NaN stays NaN, else max(x, lo) then min(., hi), first operand on ties."""
    if math.isnan(x):
        return x
    x = x if x > lo else lo
    return x if x < hi else hi


@njit(cache=True, nogil=True)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:
    """numpy's pairwise_sum of ``a[lo:lo + n]`` for n <= 128: a plain loop below 8 elements,
    8 accumulators otherwise."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        k = lo + i
        r0 += a[k]
        r1 += a[k + 1]
        r2 += a[k + 2]
        r3 += a[k + 3]
        r4 += a[k + 4]
        r5 += a[k + 5]
        r6 += a[k + 6]
        r7 += a[k + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def _pairwise_sum(a: np.ndarray, lo: int, n: int) -> float:
    """``a[lo:lo + n].sum()`` as numpy sums float64 (its pairwise_sum: blocks of up to 128, above
    that the two halves split at a multiple of 8, summed and added); tests/test_trajectory.py
    checks it against numpy on every length up to thousands. The halving runs on an explicit
    stack: numba's cache cannot load a recursive function (it segfaults)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    los = np.empty(256, dtype=np.int64)
    ns = np.empty(256, dtype=np.int64)
    combine = np.empty(256, dtype=np.bool_)
    vals = np.empty(128)
    los[0], ns[0], combine[0] = lo, n, False
    top, vtop = 1, 0
    while top > 0:
        top -= 1
        if combine[top]:  # both halves done: left + right
            vals[vtop - 2] = vals[vtop - 2] + vals[vtop - 1]
            vtop -= 1
            continue
        start, m = los[top], ns[top]
        if m <= 128:
            vals[vtop] = _block_sum(a, start, m)
            vtop += 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        combine[top] = True  # after both halves; the left one is on top, so its value is pushed first
        los[top + 1], ns[top + 1], combine[top + 1] = start + n2, m - n2, False
        los[top + 2], ns[top + 2], combine[top + 2] = start, n2, False
        top += 3
    return vals[0]


@njit(cache=True, nogil=True)
def _nearest_kernel(pts: np.ndarray, px: float, py: float) -> tuple[int, float, float, float, float, float]:
    """(segment, t, projection x, y, distance, arc length) of the point nearest to (px, py):
    the first of equal distances, or the first NaN one, as numpy's argmin; the arc length is
    numpy's (pairwise) sum of the segment lengths before it plus t times its own."""
    n = pts.shape[0] - 1
    lengths = np.empty(max(n, 0))
    best, best_t, best_x, best_y, best_d = -1, 0.0, 0.0, 0.0, 0.0
    for k in range(n):
        ax, ay = pts[k, 0], pts[k, 1]
        sx, sy = pts[k + 1, 0] - ax, pts[k + 1, 1] - ay
        len2 = sx * sx + sy * sy
        t = _clip(((px - ax) * sx + (py - ay) * sy) / (len2 if len2 > 0 else 1.0), 0.0, 1.0)
        qx, qy = ax + t * sx, ay + t * sy
        d = math.hypot(qx - px, qy - py)
        lengths[k] = math.sqrt(len2)
        if best < 0 or (not math.isnan(best_d) and (d < best_d or math.isnan(d))):
            best, best_t, best_x, best_y, best_d = k, t, qx, qy, d
    return best, best_t, best_x, best_y, best_d, _pairwise_sum(lengths, 0, best) + best_t * lengths[best]


def nearest_point(points: np.ndarray, p) -> Nearest:
    """The closest point of the polyline to ``p`` (projection onto every segment)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError(f"nearest_point needs an (N >= 2, 2) polyline, got shape {pts.shape}")
    i, t, qx, qy, d, arc = _nearest_kernel(pts, float(p[0]), float(p[1]))
    return Nearest(i, t, np.array([qx, qy]), d, arc)


def orient_for_heading(points: np.ndarray, p, heading: float) -> tuple[np.ndarray, bool]:
    """Bidirectional traversal: the polyline reversed when the heading opposes its nearest segment.

    Returns (points in the direction to drive, whether they were reversed).
    """
    pts = np.asarray(points, dtype=float)
    near = nearest_point(pts, p)
    seg = pts[near.segment + 1] - pts[near.segment]
    if seg[0] * np.cos(heading) + seg[1] * np.sin(heading) < 0:
        return pts[::-1].copy(), True
    return pts, False


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative length at each vertex (0 at the first)."""
    pts = np.asarray(points, dtype=float)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


@njit(cache=True, nogil=True)
def _interp_at(s: float, cum: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
    """numpy.interp of both coordinates at ``s`` (cum non-decreasing): the segment j with
    cum[j] <= s < cum[j + 1], slope * (s - cum[j]) + fp[j], and numpy's special cases."""
    n = cum.shape[0]
    if math.isnan(s):
        return s, s
    if s < cum[0]:
        return pts[0, 0], pts[0, 1]
    if s > cum[n - 1]:
        return pts[n - 1, 0], pts[n - 1, 1]
    lo, hi = 0, n  # last j with cum[j] <= s
    while lo < hi:
        mid = (lo + hi) // 2
        if s >= cum[mid]:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    if j == n - 1 or cum[j] == s:
        return pts[j, 0], pts[j, 1]
    out = np.empty(2)
    for c in range(2):
        slope = (pts[j + 1, c] - pts[j, c]) / (cum[j + 1] - cum[j])
        v = slope * (s - cum[j]) + pts[j, c]
        if math.isnan(v):
            v = slope * (s - cum[j + 1]) + pts[j + 1, c]
            if math.isnan(v) and pts[j, c] == pts[j + 1, c]:
                v = pts[j, c]
        out[c] = v
    return out[0], out[1]


@njit(cache=True, nogil=True)
def _slice_kernel(pts: np.ndarray, cum: np.ndarray, s0: float, s1: float) -> np.ndarray:
    top = cum[cum.shape[0] - 1]
    a, b = _clip(s0, 0.0, top), _clip(s1, 0.0, top)
    lo, hi = (b, a) if b < a else (a, b)  # Python's sorted(): stable on ties
    inner = 0
    for k in range(cum.shape[0]):
        if cum[k] > lo and cum[k] < hi:
            inner += 1
    out = np.empty((inner + 2, 2))
    out[0, 0], out[0, 1] = _interp_at(lo, cum, pts)
    m = 1
    for k in range(cum.shape[0]):
        if cum[k] > lo and cum[k] < hi:
            out[m, 0] = pts[k, 0]
            out[m, 1] = pts[k, 1]
            m += 1
    out[m, 0], out[m, 1] = _interp_at(hi, cum, pts)
    if s1 < s0:
        return out[::-1].copy()
    return out


def slice_by_arc(points: np.ndarray, s0: float, s1: float, cum: np.ndarray | None = None) -> np.ndarray:
    """The part of the polyline between arc lengths s0 and s1 (reversed when s1 < s0).

    ``cum``: the polyline's :func:`arc_lengths`, for a caller that slices one path every tick."""
    pts = np.asarray(points, dtype=float)
    cum = arc_lengths(pts) if cum is None else np.asarray(cum, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0 or cum.shape != (len(pts),):
        raise ValueError(f"slice_by_arc needs an (N, 2) polyline and its N arc lengths, got shapes "
                         f"{pts.shape} and {cum.shape}")
    return _slice_kernel(pts, cum, float(s0), float(s1))


class Route:
    """The quantities of one route that do not change from tick to tick (its arc lengths, its
    cleaned form, whether it is degenerate), each computed on first use and then kept.

    For leaves that read the same route object (``/mission/path``) every tick and used to compute
    these over the whole route every tick. The route is held, so its identity stays its own; a
    route is never changed in place (PlanPath writes a new array), and the kept arrays are read,
    never written, by their users. A computation that raises is not kept: it raises again on the
    next use, as it did when it ran every tick."""

    def __init__(self, points: np.ndarray):
        self.points = points

    @functools.cached_property
    def arc_lengths(self) -> np.ndarray:
        return arc_lengths(self.points)

    @functools.cached_property
    def clean(self) -> np.ndarray:
        return clean_polyline(self.points)

    @functools.cached_property
    def degenerate(self) -> bool:
        return is_degenerate(self.points)


class RouteCache:
    """The :class:`Route` of the last route object asked for: ``of(path)`` is that route's while
    ``path`` is the same object, a fresh one for any other."""

    def __init__(self) -> None:
        self._route: Route | None = None

    def of(self, points: np.ndarray) -> Route:
        if self._route is None or self._route.points is not points:
            self._route = Route(points)
        return self._route


@njit(cache=True, nogil=True)
def _unwrapped_range(h: np.ndarray) -> float:
    """np.ptp(np.unwrap(h)), the same operations in the same order."""
    pi = math.pi
    period = 2.0 * pi
    lo = hi = h[0]
    if math.isnan(h[0]):
        return h[0]
    acc = 0.0
    for k in range(1, h.shape[0]):
        dd = h[k] - h[k - 1]
        m = np.fmod(dd - -pi, period)  # numpy's remainder: fmod (exact), then the sign of the divisor
        if m != 0.0:
            if (period < 0) != (m < 0):
                m += period
        else:
            m = math.copysign(0.0, period)
        ddmod = m + -pi
        if ddmod == -pi and dd > 0:
            ddmod = pi
        ph = ddmod - dd
        if abs(dd) < pi:
            ph = 0.0
        acc = ph if k == 1 else acc + ph
        u = h[k] + acc
        if math.isnan(u):
            return u
        lo = u if u < lo else lo
        hi = u if u > hi else hi
    return hi - lo


@njit(cache=True, nogil=True)
def _steps(pts: np.ndarray, min_length: float) -> np.ndarray:
    """The (dx, dy) of the consecutive steps longer than ``min_length`` (hypot, as np.hypot)."""
    n = pts.shape[0] - 1
    keep = 0
    out = np.empty((max(n, 0), 2))
    for k in range(n):
        dx, dy = pts[k + 1, 0] - pts[k, 0], pts[k + 1, 1] - pts[k, 1]
        if math.hypot(dx, dy) > min_length:
            out[keep, 0] = dx
            out[keep, 1] = dy
            keep += 1
    return out[:keep]


def heading_range(points: np.ndarray, min_step: float = 1e-6) -> float:
    """How far (rad) the heading of the polyline swings: the range of its unwrapped step headings,
    steps of ``min_step`` or less ignored; 0 with fewer than two steps."""
    d = _steps(np.asarray(points, dtype=float), float(min_step))
    if len(d) < 2:
        return 0.0
    # numpy's arctan2 (SIMD on some CPUs: not libm's), then unwrap and range in the kernel
    return float(_unwrapped_range(np.arctan2(d[:, 1], d[:, 0])))
