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


def round_left_corners(lane: np.ndarray, offset: float, radius: float, half_width: float,
                       margin: float = 0.1, min_turn: float = math.radians(30), max_turn: float = math.radians(150),
                       blend_slope: float = 0.15, min_blend: float = 1.0, step: float = 0.1) -> np.ndarray:
    """``lane`` (the centerline offset ``offset`` m to the right, mitred) with each left turn of
    ``min_turn`` to ``max_turn`` at a vertex replaced by an arc of ``radius`` that keeps a body of
    ``half_width`` ``margin`` metres right of the centerline corner.

    The arc is joined by straights rising at most ``blend_slope`` (lateral per metre, at least
    ``min_blend`` m long). Corners whose reworked stretches would overlap the previous one are left
    as they are, as are right turns (the lane is on their inside, away from the centerline).
    Returns a new (N, 2) polyline from the same first to the same last point.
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
    for i in range(1, len(pts) - 1):
        u0, u1 = u[i - 1], u[i]
        turn = math.atan2(u0[0] * u1[1] - u0[1] * u1[0], float(u0 @ u1))
        if not (min_turn <= turn <= max_turn):
            continue
        n0 = np.array([-u0[1], u0[0]])  # left normals
        n1 = np.array([-u1[1], u1[0]])
        bis = _unit(n0 + n1)
        v = pts[i]
        corner = v + offset / math.cos(turn / 2) * bis  # the centerline corner this mitre came from
        centre = corner + (radius - half_width - margin) * bis
        a0 = centre - radius * n0
        a1 = centre - radius * n1
        e0 = float((v - a0) @ n0)  # outward swing of the arc's ends from the lane lines
        e1 = float((v - a1) @ n1)
        s0 = cum[i] + float((a0 - v) @ u0) - max(min_blend, abs(e0) / blend_slope)
        s1 = cum[i] + float((a1 - v) @ u1) + max(min_blend, abs(e1) / blend_slope)
        if s0 < done or s1 > total:
            continue  # too close to the previous corner or an end of the lane: leave it sharp
        h0 = math.atan2(-n0[1], -n0[0])
        n_arc = max(2, math.ceil(radius * turn / step) + 1)
        phi = h0 + np.linspace(0.0, turn, n_arc)
        arc = centre + radius * np.column_stack([np.cos(phi), np.sin(phi)])
        pieces.append(slice_by_arc(pts, done, s0))
        pieces.append(arc)
        done = s1
    if not pieces:
        return pts.copy()
    pieces.append(slice_by_arc(pts, done, total))
    return clean_polyline(np.vstack(pieces))
