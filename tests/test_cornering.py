"""skills.cornering: left corners of an offset lane that keep the car's body right of the centerline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skills.cornering import round_left_corners
from skills.trajectory import nearest_point, offset_polyline

D = 0.3175
HALF = 0.15
MARGIN = 0.15


def _dense(path: np.ndarray, n: int = 20) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return np.vstack([a + t * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)])


def _right_of(line: np.ndarray, p) -> float:
    near = nearest_point(line, p)
    seg = line[near.segment + 1] - line[near.segment]
    cross = seg[0] * (p[1] - near.point[1]) - seg[1] * (p[0] - near.point[0])
    return -near.distance if cross > 0 else near.distance


def _turning_radius(path: np.ndarray) -> float:
    """Smallest radius of the circles through consecutive vertex triples."""
    a, b, c = path[:-2], path[1:-1], path[2:]
    ab, bc, ca = (np.hypot(*(q - p).T) for p, q in ((a, b), (b, c), (c, a)))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        r = ab * bc * ca / (2 * cross)
    return float(r.min())


@pytest.mark.parametrize("turn_deg", [45, 90, 135])
def test_a_left_corner_keeps_the_body_clear_of_the_centerline(turn_deg):
    turn = math.radians(turn_deg)
    centre = np.array([[0.0, 0.0], [10.0, 0.0], [10.0 + 10 * math.cos(turn), 10 * math.sin(turn)]])
    lane = offset_polyline(centre, D)
    out = round_left_corners(lane, D, 1.2, HALF, MARGIN)
    assert np.allclose(out[0], lane[0]) and np.allclose(out[-1], lane[-1])
    sag = 0.1**2 / (8 * 1.2)
    # it starts right of the centerline and never comes nearer to it than the body needs, so it
    # never crosses it (a signed distance is ambiguous next to a sharp vertex)
    assert _right_of(centre, out[0]) > 0
    clear = min(nearest_point(centre, p).distance for p in _dense(out))
    assert clear >= HALF + MARGIN - sag - 1e-9
    assert _turning_radius(out) >= 1.2 - 1e-6  # drivable: above the car's 0.92 m turning radius
    # the sharp lane itself is the offset everywhere: a car cannot follow its corner
    assert min(nearest_point(centre, p).distance for p in _dense(lane)) == pytest.approx(D)


def test_right_turns_straight_lanes_and_corners_near_the_ends_are_left_alone():
    right_turn = offset_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]]), D)
    assert np.array_equal(round_left_corners(right_turn, D, 1.2, HALF), right_turn)
    straight = offset_polyline(np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]), D)
    assert np.array_equal(round_left_corners(straight, D, 1.2, HALF), straight)
    short = offset_polyline(np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 5.0]]), D)  # no room to blend in
    assert np.array_equal(round_left_corners(short, D, 1.2, HALF), short)


def test_every_corner_of_a_loop_is_rounded():
    loop = np.array([[0, 0], [20, 0], [20, 10], [0, 10], [0, 0]], dtype=float)
    lane = offset_polyline(loop, D)
    out = round_left_corners(lane, D, 1.2, HALF, MARGIN)
    for corner in loop[1:4]:
        assert np.hypot(*(_dense(out) - corner).T).min() >= HALF + MARGIN - 0.002
    assert len(out) > len(lane) + 3 * 10


def test_a_radius_the_body_does_not_fit_is_refused():
    lane = offset_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), D)
    with pytest.raises(ValueError, match="corner radius"):
        round_left_corners(lane, D, 0.2, HALF, MARGIN)


def test_a_right_corner_becomes_a_fillet_inside_it_and_a_short_jog_one_corner():
    from skills.cornering import round_corners

    centre = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]])  # a right turn: the lane on its inside
    lane = offset_polyline(centre, D)
    out = round_corners(lane, D, 1.2, HALF, MARGIN, right_radius=1.2)
    assert np.allclose(out[0], lane[0]) and np.allclose(out[-1], lane[-1])
    assert _turning_radius(out) >= 1.2 - 1e-6  # drivable, where the sharp corner was not
    # inside the sharp lane corner, so never nearer the centerline than the lane itself
    assert min(nearest_point(centre, p).distance for p in _dense(out)) >= D - 1e-9
    assert np.hypot(*(_dense(out) - lane[1]).T).min() > 0.4  # the fillet's middle: 1.2 (sqrt 2 - 1) = 0.5 m in
    # the course's 0.8 m jog (two right turns of about 45 degrees) is one corner, rounded as one
    jog = np.array([[0.0, 0.0], [10.0, 0.0], [10.57, -0.57], [10.57, -10.0]])
    out = round_corners(offset_polyline(jog, D), D, 1.2, HALF, MARGIN, right_radius=1.2)
    assert _turning_radius(out) >= 1.2 - 1e-6
    assert min(nearest_point(jog, p).distance for p in _dense(out)) >= D - 1e-3
