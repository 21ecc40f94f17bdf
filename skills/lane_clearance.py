"""A lane that gives way to walls: where the offset lane runs too near a mapped wall, it moves
towards the centerline, never onto it.

The city lane is the centerline shifted a fixed 0.3175 m to the right. Where a corridor narrows on
the lane's side (the course basement's diagonal corridor passes a pillar 0.46 m from its
centerline, 0.14 m from the return lane), a car on that lane either scrapes the wall or is held by
its own safety stop. So each stretch of lane whose clearance (the map's distance transform,
``OccupancyMap.clearance``) is below ``want`` is moved back towards the centerline, to the largest
offset that has ``want``; where no offset down to ``min_offset`` has it, to the one that splits the
room evenly between the wall and the centerline (the offset ``o`` maximising ``min(o,
clearance)``). The shift fades in and out at ``slope`` metres per metre of lane, so the car is not
asked to jump sideways.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from scipy import ndimage

from skills.maps import OccupancyMap
from skills.trajectory import arc_lengths, clean_polyline, nearest_point

ClearanceFn = Callable[[np.ndarray], np.ndarray]  # (N, 2) map points -> (N,) metres to the nearest wall


def clearance_lookup(occ: OccupancyMap) -> ClearanceFn:
    """Metres to the nearest blocking cell at map points, bilinear between cell centres (0 off the map)."""
    grid = occ.clearance()

    def at(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        lx, ly = occ.world_to_local(pts[:, 0], pts[:, 1])
        return ndimage.map_coordinates(grid, [ly / occ.resolution - 0.5, lx / occ.resolution - 0.5], order=1,
                                       mode="constant", cval=0.0)
    return at


def _resample(line: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    cum = arc_lengths(line)
    s = np.unique(np.concatenate([np.arange(0.0, cum[-1], step), cum]))
    return np.column_stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])]), s


def give_way_to_walls(lane: np.ndarray, centerline: np.ndarray, clearance: ClearanceFn, want: float,
                      min_offset: float, slope: float = 0.15, step: float = 0.05,
                      tolerance: float = 0.005) -> np.ndarray:
    """``lane`` with every point nearer than ``want`` to a wall moved towards ``centerline``.

    ``centerline`` is the stretch the lane was offset from (its nearest point is where a lane point
    moves towards); ``clearance`` gives metres to the nearest wall at map points; no point is moved
    nearer than ``min_offset`` to the centerline, nor moved at all when it already is. Returns the
    lane unchanged (the same array values) when nothing is too near a wall, else a new polyline from
    the same first to the same last point (both may move), simplified to ``tolerance``.
    """
    pts = clean_polyline(lane)
    line = clean_polyline(centerline)
    dense, s = _resample(pts, step)
    if bool((clearance(dense) >= want).all()):
        return pts.copy()
    feet = np.array([nearest_point(line, p).point for p in dense])
    rel = dense - feet
    offset = np.hypot(rel[:, 0], rel[:, 1])
    movable = offset > min_offset
    unit = np.where(movable[:, None], rel / np.where(offset > 0, offset, 1.0)[:, None], 0.0)
    # Candidate offsets from the lane's own down to min_offset, in 1 cm steps, for every point.
    frac = np.linspace(0.0, 1.0, max(2, int(np.ceil((offset.max() - min_offset) / 0.01)) + 1))
    cand = offset[:, None] - frac[None, :] * np.maximum(offset - min_offset, 0.0)[:, None]  # (N, K), descending
    where = feet[:, None, :] + cand[..., None] * unit[:, None, :]
    clr = clearance(where.reshape(-1, 2)).reshape(cand.shape)
    ok = clr >= want
    first_ok = np.where(ok.any(axis=1), ok.argmax(axis=1), -1)
    balanced = np.argmax(np.minimum(cand, clr), axis=1)
    pick = np.where(first_ok >= 0, first_ok, balanced)
    need = np.where(movable, offset - cand[np.arange(len(cand)), pick], 0.0)
    if not (need > 1e-9).any():
        return pts.copy()
    # Fade: the shift at s is at least every required shift less slope x the distance to it.
    shift = np.zeros_like(need)
    for k in np.flatnonzero(need > 1e-9):
        shift = np.maximum(shift, need[k] - slope * np.abs(s - s[k]))
    shift = np.minimum(shift, np.maximum(offset - min_offset, 0.0))
    moved = dense - shift[:, None] * unit
    simple = cv2.approxPolyDP(moved.astype(np.float32).reshape(-1, 1, 2), tolerance, False).reshape(-1, 2)
    keep = [0]
    for k in range(1, len(moved) - 1):  # approxPolyDP's vertices, at full precision
        if np.any(np.all(np.abs(simple - moved[k].astype(np.float32)) == 0, axis=1)):
            keep.append(k)
    keep.append(len(moved) - 1)
    return clean_polyline(moved[keep])
