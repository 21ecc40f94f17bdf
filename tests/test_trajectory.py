"""Offset, trim/extend and traversal geometry."""

import math

import numpy as np
import pytest

from skills.trajectory import (
    arc_lengths,
    clean_polyline,
    heading_range,
    is_degenerate,
    nearest_point,
    offset_polyline,
    orient_for_heading,
    slice_by_arc,
)


def test_straight_segment_offsets_right():
    out = offset_polyline([[0, 0], [10, 0]], 1.0)
    np.testing.assert_allclose(out, [[0, -1], [10, -1]])  # right of +x is -y
    np.testing.assert_allclose(offset_polyline([[0, 0], [10, 0]], -1.0), [[0, 1], [10, 1]])


def test_right_angle_left_turn_is_extended_and_right_turn_trimmed():
    # left turn: the right side is the outside, offset segments are extended to meet at (11, -1)
    out = offset_polyline([[0, 0], [10, 0], [10, 10]], 1.0)
    np.testing.assert_allclose(out, [[0, -1], [11, -1], [11, 10]])
    # right turn: the right side is the inside, the segments are trimmed to meet at (9, 1)
    out = offset_polyline([[0, 0], [10, 0], [10, -10]], 1.0)
    np.testing.assert_allclose(out, [[0, -1], [9, -1], [9, -10]])


def test_offset_keeps_distance_from_every_segment():
    rng = np.random.default_rng(0)
    angles = np.cumsum(rng.uniform(-1.0, 1.0, 12))
    pts = np.cumsum(np.column_stack([np.cos(angles), np.sin(angles)]) * 5.0, axis=0)
    d = 0.3175
    out = offset_polyline(pts, d)
    assert len(out) == len(pts)  # turns below 1 rad are all mitred
    # every vertex is d to the right of the lines of both segments it joins

    def signed(p, q, v):
        u = (q - p) / np.linalg.norm(q - p)
        return u[0] * (v - p)[1] - u[1] * (v - p)[0]  # > 0 on the left

    for i in range(1, len(pts) - 1):
        assert signed(pts[i - 1], pts[i], out[i]) == pytest.approx(-d, abs=1e-9)
        assert signed(pts[i], pts[i + 1], out[i]) == pytest.approx(-d, abs=1e-9)


def test_collinear_segments_merge_and_duplicates_are_dropped():
    out = offset_polyline([[0, 0], [5, 0], [5, 0], [10, 0]], 2.0)
    np.testing.assert_allclose(out, [[0, -2], [5, -2], [10, -2]])


def test_u_turn_and_near_parallel_are_bevelled():
    # 180-degree turn: the two offset lines are parallel, no intersection -> keep both ends
    out = offset_polyline([[0, 0], [10, 0], [0, 0.0001]], 1.0)
    assert len(out) == 4 and np.isfinite(out).all()
    np.testing.assert_allclose(out[1], [10, -1])
    assert np.linalg.norm(out[2] - [10, 1]) < 1e-3
    out = offset_polyline([[0, 0], [10, 0], [0, 0]], 1.0)  # exact U-turn
    np.testing.assert_allclose(out, [[0, -1], [10, -1], [10, 1], [0, 1]])
    # a very shallow angle is still mitred (the mitre is close to the corner)
    out = offset_polyline([[0, 0], [10, 0], [20, 0.01]], 1.0)
    assert len(out) == 3


def test_bad_polylines():
    with pytest.raises(ValueError, match="2 distinct"):
        offset_polyline([[1, 1], [1, 1]], 1.0)
    with pytest.raises(ValueError, match="finite"):
        offset_polyline([[0, 0], [np.nan, 1]], 1.0)


def test_nearest_point_and_bidirectional_traversal():
    pts = np.array([[0, 0], [10, 0], [10, 10]], dtype=float)
    near = nearest_point(pts, (4, 2))
    assert near.segment == 0 and near.t == pytest.approx(0.4) and near.distance == pytest.approx(2)
    assert near.arc_length == pytest.approx(4)
    same, flipped = orient_for_heading(pts, (4, 0.5), 0.1)
    assert not flipped and same is pts
    rev, flipped = orient_for_heading(pts, (4, 0.5), math.pi)
    assert flipped and np.array_equal(rev, pts[::-1])


def test_slice_by_arc_both_directions():
    pts = np.array([[0, 0], [10, 0], [10, 10]], dtype=float)
    np.testing.assert_allclose(slice_by_arc(pts, 5, 15), [[5, 0], [10, 0], [10, 5]])
    np.testing.assert_allclose(slice_by_arc(pts, 15, 5), [[10, 5], [10, 0], [5, 0]])
    np.testing.assert_allclose(slice_by_arc(pts, 2, 4), [[2, 0], [4, 0]])


# --- the numba kernels against the numpy formulation they replaced, bit for bit ---------------------
# These are the previous implementations, verbatim: the kernels promise the same floating-point
# operations in the same order, so every float must match to the bit (float.hex: the sign of zero too).
def np_clean_polyline(points, eps=1e-9):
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


def np_nearest_point(points, p):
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
    return i, float(t[i]), proj[i], float(dist[i]), arc


def np_slice_by_arc(points, s0, s1, cum=None):
    pts = np.asarray(points, dtype=float)
    if cum is None:
        cum = arc_lengths(pts)
    lo, hi = sorted((float(np.clip(s0, 0, cum[-1])), float(np.clip(s1, 0, cum[-1]))))
    x = np.interp([lo, hi], cum, pts[:, 0])
    y = np.interp([lo, hi], cum, pts[:, 1])
    inner = pts[(cum > lo) & (cum < hi)]
    out = np.vstack([[x[0], y[0]], inner, [x[1], y[1]]])
    return out[::-1].copy() if s1 < s0 else out


def np_heading_range(ahead, min_step=1e-6):
    d = np.diff(ahead, axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > min_step]
    if len(d) < 2:
        return 0.0
    return float(np.ptp(np.unwrap(np.arctan2(d[:, 1], d[:, 0]))))


def np_degenerate(pts):
    return not bool((np.abs(np.diff(pts, axis=0)) > 1e-9).any())


def _bits(a) -> list[str]:
    return [float(v).hex() for v in np.asarray(a, dtype=float).ravel()]


def _random_paths(rng, count):
    """Wiggly routes (metres, map-sized coordinates), with exact repeats, near-repeats and U-turns."""
    for k in range(count):
        n = int(rng.integers(2, 60))
        heading = np.cumsum(rng.normal(0, rng.choice([0.05, 0.5, 2.0]), n))
        step = rng.choice([0.01, 0.2, 1.0]) * rng.exponential(1.0, n)
        pts = np.cumsum(np.column_stack([step * np.cos(heading), step * np.sin(heading)]), axis=0)
        pts += rng.uniform(-30, 30, 2)
        if k % 3 == 0 and n > 3:  # duplicates and sub-eps steps for clean_polyline
            j = rng.integers(1, n - 1, 3)
            pts[j] = pts[j - 1] + rng.choice([0.0, 3e-10, -6e-10, 2e-9], (3, 1))
        if k % 7 == 0:
            pts = np.round(pts, 1)  # on a grid: exact ties in distances and arc lengths
        yield pts


def test_kernels_match_the_numpy_formulation_bit_for_bit():
    rng = np.random.default_rng(7)
    compared = 0
    for pts in _random_paths(rng, 400):
        try:
            want = np_clean_polyline(pts)
        except ValueError as exc:
            with pytest.raises(ValueError, match=str(exc).split(",")[0]):
                clean_polyline(pts)
            continue
        got = clean_polyline(pts)
        assert got.shape == want.shape and _bits(got) == _bits(want)
        assert is_degenerate(pts) == np_degenerate(pts)
        cum = arc_lengths(want)
        for _ in range(5):
            q = want[rng.integers(len(want))] + rng.normal(0, rng.choice([0.0, 0.1, 3.0]), 2)
            if rng.random() < 0.2:
                q = np.round(q, 1)
            i, t, point, dist, arc = np_nearest_point(want, q)
            near = nearest_point(want, q)
            assert (near.segment, near.t.hex(), _bits(near.point), near.distance.hex(), near.arc_length.hex()) == \
                (i, t.hex(), _bits(point), dist.hex(), arc.hex())
            s0, s1 = rng.uniform(-2, float(cum[-1]) + 2, 2)
            for a, b in ((s0, s1), (s1, s0), (s0, s0), (-0.0, s1), (float(cum[-1]), s0), (float(cum[rng.integers(len(cum))]), s1)):
                got_s = slice_by_arc(want, a, b, cum)
                want_s = np_slice_by_arc(want, a, b, cum)
                assert got_s.shape == want_s.shape and _bits(got_s) == _bits(want_s), (a, b)
                assert heading_range(got_s) == np_heading_range(want_s)
                assert heading_range(got_s).hex() == np_heading_range(want_s).hex()
                compared += 1
    assert compared > 5000


def test_heading_range_matches_numpy_unwrap_on_turns_past_pi():
    rng = np.random.default_rng(3)
    for _ in range(300):
        # steps turning by up to +-3.5 rad, exact multiples of pi/2 and exact reversals included
        turns = rng.choice([rng.uniform(-3.5, 3.5), math.pi, -math.pi, math.pi / 2, 0.0], 20)
        h = np.cumsum(turns)
        pts = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([np.cos(h), np.sin(h)]), axis=0)])
        assert heading_range(pts).hex() == np_heading_range(pts).hex()
    assert heading_range([[0, 0], [1, 0]]) == 0.0  # one step: no swing


def test_kernels_take_views_and_read_only_arrays():
    pts = np.array([[0, 0], [5, 0], [5, 5], [0, 5]], dtype=float)
    view = pts[::-1]  # not contiguous
    ro = pts.copy()
    ro.flags.writeable = False
    for p in (view, ro, pts.tolist()):
        want = np_clean_polyline(p)
        assert _bits(clean_polyline(p)) == _bits(want)
        assert nearest_point(p, (1.0, 1.0)).arc_length == np_nearest_point(p, (1.0, 1.0))[4]
        assert _bits(slice_by_arc(p, 1.0, 7.5)) == _bits(np_slice_by_arc(p, 1.0, 7.5))
    with pytest.raises(ValueError, match="finite"):
        clean_polyline([[0, 0], [np.inf, 1]])
    with pytest.raises(ValueError, match="got 0"):
        clean_polyline(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="N >= 2"):
        nearest_point([[0, 0]], (1, 1))
    with pytest.raises(ValueError, match="arc lengths"):
        slice_by_arc(pts, 0, 1, cum=np.zeros(3))


def test_route_cache_keeps_a_routes_quantities_and_drops_them_for_another_route():
    from skills.trajectory import RouteCache, arc_lengths, clean_polyline, is_degenerate

    cache = RouteCache()
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    route = cache.of(path)
    assert cache.of(path) is route
    np.testing.assert_array_equal(route.arc_lengths, arc_lengths(path))
    assert route.arc_lengths is route.arc_lengths
    np.testing.assert_array_equal(route.clean, clean_polyline(path))
    assert route.degenerate is False
    same = path.copy()  # equal, but another route object: computed afresh
    assert cache.of(same) is not route and cache.of(same).points is same
    point = np.array([[1.0, 1.0], [1.0, 1.0]])
    assert cache.of(point).degenerate is True and is_degenerate(point)
    bad = np.array([[0.0, 0.0], [np.nan, 1.0]])
    for _ in range(2):  # a failure is not kept: it fails again
        with pytest.raises(ValueError):
            _ = cache.of(bad).clean


def test_the_nearest_points_arc_length_sums_as_numpy_does():
    """The kernel's pairwise sum against numpy's sum, on every length up to 1100 and a few far
    beyond (numpy's blocks of 8 and 128 and its halving)."""
    from skills.trajectory import _pairwise_sum

    rng = np.random.default_rng(4)
    for n in [*range(1100), 4095, 8192, 8200, 20011]:
        a = rng.uniform(0.0, 1.0, n) * 10.0 ** rng.uniform(-4, 3, n)
        assert _pairwise_sum(a, 0, n).hex() == float(a.sum()).hex()
        lo = int(rng.integers(0, n)) if n else 0
        assert _pairwise_sum(a, lo, n - lo).hex() == float(a[lo:].sum()).hex()
