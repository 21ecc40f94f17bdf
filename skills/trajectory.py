"""Polyline geometry for lanes: nearest point, offsetting to the right, bidirectional traversal.

A lane is the centerline shifted to the right of the direction of travel (the original team drove
0.3175 m right of the city centerline). Shifting each segment along its right normal ``[dy, -dx]``
leaves gaps at convex corners and overlaps at concave ones; joining consecutive offset segments
at the intersection of their lines closes both (a mitred offset). All the 2x2 line-line systems
are solved at once with Cramer's rule. Where consecutive segments are parallel or nearly so
(straight on, U-turn, or a corner so sharp that the mitre would shoot far out) the join is
bevelled instead: both offset end points are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def clean_polyline(points: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(N, 2) float points without consecutive duplicates; needs 2 distinct points."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
        raise ValueError(f"a polyline must be a finite (N, 2) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise ValueError("a polyline needs at least 2 distinct points, got 0")
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > eps
    pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("a polyline needs at least 2 distinct points")
    return pts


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


def nearest_point(points: np.ndarray, p) -> Nearest:
    """The closest point of the polyline to ``p`` (projection onto every segment at once)."""
    pts = np.asarray(points, dtype=float)
    p = np.asarray(p, dtype=float)
    a = pts[:-1]
    seg = pts[1:] - a
    len2 = np.einsum("ij,ij->i", seg, seg)
    t = np.clip(np.einsum("ij,ij->i", p - a, seg) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    proj = a + t[:, None] * seg
    dist = np.hypot(*(proj - p).T)
    i = int(np.argmin(dist))
    lengths = np.sqrt(len2)
    arc = float(lengths[:i].sum() + t[i] * lengths[i])
    return Nearest(i, float(t[i]), proj[i], float(dist[i]), arc)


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


def slice_by_arc(points: np.ndarray, s0: float, s1: float, cum: np.ndarray | None = None) -> np.ndarray:
    """The part of the polyline between arc lengths s0 and s1 (reversed when s1 < s0).

    ``cum``: the polyline's :func:`arc_lengths`, for a caller that slices one path every tick."""
    pts = np.asarray(points, dtype=float)
    if cum is None:
        cum = arc_lengths(pts)
    lo, hi = sorted((float(np.clip(s0, 0, cum[-1])), float(np.clip(s1, 0, cum[-1]))))
    x = np.interp([lo, hi], cum, pts[:, 0])
    y = np.interp([lo, hi], cum, pts[:, 1])
    inner = pts[(cum > lo) & (cum < hi)]
    out = np.vstack([[x[0], y[0]], inner, [x[1], y[1]]])
    return out[::-1].copy() if s1 < s0 else out
