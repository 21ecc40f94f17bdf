"""Left corners a car can drive without its body crossing the centerline.

A lane offset ``d`` to the right of a sharp centerline corner has a sharp corner too, and no car
follows that. A fillet tangent to both lane lines keeps the car's body (half width ``w``) right of
the centerline corner only when the fillet's radius is below ``(d*sqrt(2) - w) / (sqrt(2) - 1)``
for a right angle: 0.72 m for the city lane (0.3175 m) and a 0.30 m wide car, which is tighter
than the 0.92 m the car can turn. So the corner has to bulge outwards: the arc's centre is put on
the corner's bisector where the arc's inner edge (radius minus half width) clears the centerline
corner by ``margin``, and the lane swings out to meet it over a short straight blend. The outward
swing is small (0.2 m for the city corners with a 1.2 m radius) because the lane is nearer the
outer wall's side than the centre of a 3 m corridor.
"""

from __future__ import annotations

import math

import numpy as np

from skills.trajectory import arc_lengths, clean_polyline, slice_by_arc


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.hypot(v[..., 0], v[..., 1])[..., None]


def _line_meet(p0: np.ndarray, u0: np.ndarray, p1: np.ndarray, u1: np.ndarray) -> np.ndarray | None:
    """Where the line through p0 along u0 meets the one through p1 along u1 (None: parallel)."""
    det = u0[0] * -u1[1] - u0[1] * -u1[0]
    if abs(det) < 1e-9:
        return None
    r = p1 - p0
    t = (r[0] * -u1[1] - r[1] * -u1[0]) / det
    return p0 + t * u0


def _corners(pts: np.ndarray, u: np.ndarray, cum: np.ndarray, jog: float):
    """The lane's corners as (first vertex, last vertex, corner point, turn): consecutive turns of
    one sense joined by segments shorter than ``jog`` count as one corner at the meeting point of
    the segments before and after them (a chamfered corner, like the course's 0.8 m jog)."""
    turns = [math.atan2(u[i - 1][0] * u[i][1] - u[i - 1][1] * u[i][0], float(u[i - 1] @ u[i]))
             for i in range(1, len(pts) - 1)]
    i = 1
    while i < len(pts) - 1:
        j = i
        while (j + 1 < len(pts) - 1 and cum[j + 1] - cum[j] < jog and turns[j] * turns[i - 1] > 0
               and abs(turns[j]) > 1e-3):
            j += 1
        turn = float(sum(turns[i - 1:j]))
        corner = pts[i] if j == i else _line_meet(pts[i - 1], u[i - 1], pts[j + 1], -u[j])
        if corner is not None and abs(turn) < math.pi:
            yield i, j, corner, turn
        i = j + 1


def round_corners(lane: np.ndarray, offset: float, radius: float, half_width: float,
                  margin: float = 0.1, right_radius: float = 0.0, min_turn: float = math.radians(30),
                  max_turn: float = math.radians(150), blend_slope: float = 0.15, min_blend: float = 1.0,
                  step: float = 0.1, jog: float = 1.5) -> np.ndarray:
    """``lane`` (the centerline offset ``offset`` m to the right, mitred) with each left turn of
    ``min_turn`` to ``max_turn`` replaced by an arc of ``radius`` that keeps a body of
    ``half_width`` ``margin`` metres right of the centerline corner, and, with ``right_radius`` > 0,
    each right turn by a fillet of that radius.

    A left arc is joined by straights rising at most ``blend_slope`` (lateral per metre, at least
    ``min_blend`` m long); near an end of the lane the blend is cut short, the arc never. A right
    turn has the lane on its inside, away from the centerline, but no car follows its sharp corner:
    it swings out across the centerline, so the fillet (tangent to both lane lines, inside the
    corner) is the drivable lane. Turns of one sense less than ``jog`` m apart are one corner.
    Corners whose reworked stretches would overlap the previous one, or leave the lane, are left as
    they are. Returns a new (N, 2) polyline from the same first to the same last point.
    """
    pts = clean_polyline(lane)
    if len(pts) < 3 or offset <= 0:
        return pts.copy()
    if radius <= half_width + margin:
        raise ValueError(f"corner radius {radius} m must exceed half width + margin ({half_width + margin} m)")
    cum = arc_lengths(pts)
    total = float(cum[-1])
    u = _unit(np.diff(pts, axis=0))
    pieces: list[np.ndarray] = []
    done = 0.0  # arc length up to which the output is built
    for i, j, v, turn in _corners(pts, u, cum, jog):
        if not (min_turn <= abs(turn) <= max_turn) or (turn < 0 and right_radius <= 0):
            continue
        u0, u1 = u[i - 1], u[j]
        s_in = cum[i] + float(np.hypot(*(v - pts[i])))  # arc position of the corner point, coming in
        s_out = cum[j] - float(np.hypot(*(pts[j] - v)))  # and going out
        n0 = np.array([-u0[1], u0[0]])  # left normals
        n1 = np.array([-u1[1], u1[0]])
        if turn > 0:
            bis = _unit(n0 + n1)
            corner = v + offset / math.cos(turn / 2) * bis  # the centerline corner this mitre came from
            r = radius
            centre = corner + (r - half_width - margin) * bis
            a0 = centre - r * n0
            a1 = centre - r * n1
            e0 = float((v - a0) @ n0)  # outward swing of the arc's ends from the lane lines
            e1 = float((v - a1) @ n1)
            t0, t1 = s_in + float((a0 - v) @ u0), s_out + float((a1 - v) @ u1)
            s0, s1 = t0 - max(min_blend, abs(e0) / blend_slope), t1 + max(min_blend, abs(e1) / blend_slope)
            h0 = math.atan2(-n0[1], -n0[0])
        else:
            r = right_radius
            tangent = r * math.tan(-turn / 2)
            centre = v - r / math.cos(turn / 2) * _unit(n0 + n1)
            a0, a1 = v - tangent * u0, v + tangent * u1
            t0, t1 = s_in - tangent, s_out + tangent
            s0, s1 = t0, t1
            h0 = math.atan2(n0[1], n0[0])
        if t0 < done or t1 > total or t0 > cum[i] or t1 < cum[j]:
            continue  # too close to the previous corner or an end of the lane: leave it sharp
        s0, s1 = max(s0, done), min(s1, total)
        n_arc = max(2, math.ceil(r * abs(turn) / step) + 1)
        phi = h0 + np.linspace(0.0, turn, n_arc)
        arc = centre + r * np.column_stack([np.cos(phi), np.sin(phi)])
        pieces.append(slice_by_arc(pts, done, s0))
        pieces.append(arc)
        done = s1
    if not pieces:
        return pts.copy()
    pieces.append(slice_by_arc(pts, done, total))
    return clean_polyline(np.vstack(pieces))


def round_left_corners(lane: np.ndarray, offset: float, radius: float, half_width: float,
                       margin: float = 0.1, **kwargs) -> np.ndarray:
    """:func:`round_corners` of the left turns only."""
    return round_corners(lane, offset, radius, half_width, margin, right_radius=0.0, **kwargs)
