"""Offset, trim/extend and traversal geometry."""

import math

import numpy as np
import pytest

from skills.trajectory import (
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
