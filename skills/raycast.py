"""Ray casting on an occupancy grid, for the simulated LiDAR and the particle filter's sensor model.

Both callers cast hundreds of thousands of rays per second on one core, so the march is compiled
and uses two kinds of step. Far from walls it *sphere-traces*: the Euclidean distance transform
(precomputed once) says how far the ray can jump without touching a blocking cell. Near walls,
where those jumps become tiny, it switches to an exact cell-by-cell grid walk (Amanatides-Woo
DDA), so the range is the distance to the boundary of the first blocking cell the ray enters, not an
approximation that creeps towards it.

Cells outside the grid do not block: a ray that leaves the map returns ``max_range``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy import ndimage

from skills.maps import OccupancyMap

_SQRT2 = math.sqrt(2.0)


@njit(cache=True, nogil=True, inline="always")
def _start(ox, oy, ct, st):
    """A ray's constants: 1/|cos|, 1/|sin|, the steps' signs, and its first cell."""
    inv_x = math.inf if ct == 0.0 else 1.0 / abs(ct)
    inv_y = math.inf if st == 0.0 else 1.0 / abs(st)
    sx = 1 if ct > 0.0 else -1
    sy = 1 if st > 0.0 else -1
    return inv_x, inv_y, sx, sy, int(math.floor(ox)), int(math.floor(oy))


@njit(cache=True, nogil=True, inline="always")
def _step(dist, rows, cols, ox, oy, ct, st, inv_x, inv_y, sx, sy, t, ci, ri, max_cells):
    """One step of the march at range ``t`` in cell (ri, ci): (done, t, ci, ri), t the range when done."""
    if not t < max_cells:
        return True, max_cells, ci, ri
    if ri < 0 or ri >= rows or ci < 0 or ci >= cols:
        return True, max_cells, ci, ri
    # One load per step: ``dist`` (the distance transform of the free cells) is 0 exactly at the
    # blocking cells and at least 1 elsewhere, so it answers "blocked?" too.
    d = dist[ri, ci]
    if d < 0.5:
        return True, t, ci, ri
    # From anywhere in this cell, the blocked region is at least dist - sqrt(2) cells away
    # (dist is measured between cell centres; both cells are unit squares).
    safe = d - _SQRT2
    if safe > 1.0:
        t += safe
        ci = int(math.floor(ox + t * ct))
        ri = int(math.floor(oy + t * st))
    else:
        # Exact step into the next cell the ray enters; the cell index moves by an integer,
        # so rounding can never leave the walk stuck on a boundary.
        fx = min(max(ox + t * ct - ci, 0.0), 1.0)
        fy = min(max(oy + t * st - ri, 0.0), 1.0)
        tx = math.inf if ct == 0.0 else ((1.0 - fx) if sx > 0 else fx) * inv_x
        ty = math.inf if st == 0.0 else ((1.0 - fy) if sy > 0 else fy) * inv_y
        if tx < ty:
            t += tx
            ci += sx
        else:
            t += ty
            ri += sy
    return False, t, ci, ri


@njit(cache=True, fastmath=False)
def _cast_one(blocked, dist, ox, oy, ct, st, max_cells):
    """March one ray in cell units (x along columns, y along rows) and return its range in cells.
    ``dist`` must be RayCaster's distance field of ``blocked`` (0 at its blocking cells), the
    only grid read; ``blocked`` gives the shape."""
    rows, cols = blocked.shape
    inv_x, inv_y, sx, sy, ci, ri = _start(ox, oy, ct, st)
    t = 0.0
    done = False
    while not done:
        done, t, ci, ri = _step(dist, rows, cols, ox, oy, ct, st, inv_x, inv_y, sx, sy, t, ci, ri, max_cells)
    return t


@njit(cache=True, nogil=True)
def _cast_two(blocked, dist, oxa, oya, cta, sta, oxb, oyb, ctb, stb, max_cells):
    """Two rays' ranges, each exactly as :func:`_cast_one`'s, marched in one loop: a step is a
    chain of dependent operations and a hard-to-predict branch, and two independent chains
    interleaved keep the core busy while each waits (0.12 -> 0.085 ms for a frame's 672 rays)."""
    rows, cols = blocked.shape
    ixa, iya, sxa, sya, cia, ria = _start(oxa, oya, cta, sta)
    ixb, iyb, sxb, syb, cib, rib = _start(oxb, oyb, ctb, stb)
    ta = 0.0
    tb = 0.0
    da = False
    db = False
    while not (da and db):
        if not da:
            da, ta, cia, ria = _step(dist, rows, cols, oxa, oya, cta, sta, ixa, iya, sxa, sya, ta, cia, ria, max_cells)
        if not db:
            db, tb, cib, rib = _step(dist, rows, cols, oxb, oyb, ctb, stb, ixb, iyb, sxb, syb, tb, cib, rib, max_cells)
    return ta, tb


@njit(cache=True, nogil=True)  # no GIL: the simulator's camera thread casts beside its LiDAR
def _cast_many(blocked, dist, lx, ly, th, max_cells, out):
    n = lx.size
    for k in range(0, n - 1, 2):
        out[k], out[k + 1] = _cast_two(blocked, dist, lx[k], ly[k], math.cos(th[k]), math.sin(th[k]),
                                       lx[k + 1], ly[k + 1], math.cos(th[k + 1]), math.sin(th[k + 1]), max_cells)
    if n % 2:
        out[n - 1] = _cast_one(blocked, dist, lx[n - 1], ly[n - 1], math.cos(th[n - 1]), math.sin(th[n - 1]),
                               max_cells)


@njit(cache=True, nogil=True, inline="always")
def _ray_local(x, y, yaw, c, s, offsets, angles, frame, k):
    """Ray k of a body at (x, y, yaw) in the map's cells: origin and angle, numpy's arithmetic."""
    x0, y0, c0, s0, yaw0, res = frame
    ox = x + c * offsets[k, 0] - s * offsets[k, 1]
    oy = y + s * offsets[k, 0] + c * offsets[k, 1]
    dx, dy = ox - x0, oy - y0
    lx, ly = (c0 * dx + s0 * dy) / res, (-s0 * dx + c0 * dy) / res
    th = (yaw + angles[k]) - yaw0
    return lx, ly, th


@njit(cache=True, nogil=True)
def _cast_rigid(blocked, dist, x, y, yaw, c, s, offsets, angles, frame, max_range, max_cells, out):
    """``cast`` of rays fixed to a body at (x, y, yaw), with numpy's arithmetic in numpy's order:
    ray k leaves ``offsets[k]`` (body frame) at ``angles[k]`` (body frame); ``frame`` is the
    map's (origin x, origin y, cos, sin, yaw, resolution). Rays are marched in pairs (_cast_two)."""
    res = frame[5]
    n = angles.size
    for k in range(0, n - 1, 2):
        la, ma, tha = _ray_local(x, y, yaw, c, s, offsets, angles, frame, k)
        lb, mb, thb = _ray_local(x, y, yaw, c, s, offsets, angles, frame, k + 1)
        ca, cb = _cast_two(blocked, dist, la, ma, math.cos(tha), math.sin(tha), lb, mb, math.cos(thb), math.sin(thb),
                           max_cells)
        out[k] = np.float32(min(ca * res, max_range))
        out[k + 1] = np.float32(min(cb * res, max_range))
    if n % 2:
        la, ma, tha = _ray_local(x, y, yaw, c, s, offsets, angles, frame, n - 1)
        cells = _cast_one(blocked, dist, la, ma, math.cos(tha), math.sin(tha), max_cells)
        out[n - 1] = np.float32(min(cells * res, max_range))


class RayCaster:
    """Ray casting on an OccupancyMap (occupied or unknown cells block)."""

    def __init__(self, occ_map: OccupancyMap, max_range: float, blocked: np.ndarray | None = None):
        if not (max_range > 0 and math.isfinite(max_range)):
            raise ValueError(f"max_range must be a positive finite number of metres, got {max_range}")
        if blocked is None:
            blocked = occ_map.occupied
        blocked = np.ascontiguousarray(blocked, dtype=np.bool_)
        if blocked.shape != occ_map.shape:
            raise ValueError(f"blocked has shape {blocked.shape}, the map {occ_map.shape}")
        self.map = occ_map
        self.max_range = float(max_range)
        self._blocked = blocked
        if blocked.any():
            dist = ndimage.distance_transform_edt(~blocked)
        else:  # nothing to hit anywhere: every ray may jump to max range at once
            dist = np.full(blocked.shape, 1e9)
        self._dist = np.ascontiguousarray(dist, dtype=np.float64)
        self._max_cells = self.max_range / occ_map.resolution
        x0, y0, yaw0 = occ_map.origin
        self._frame = (x0, y0, math.cos(yaw0), math.sin(yaw0), yaw0, occ_map.resolution)  # as the map's own

    @property
    def blocked(self) -> np.ndarray:
        """The blocking cells [row, col] (for compiled callers that fuse casting with scoring)."""
        return self._blocked

    @property
    def distance_cells(self) -> np.ndarray:
        """Distance (in cells) from each cell centre to the nearest blocking cell centre."""
        return self._dist

    def cast(self, x, y, theta) -> np.ndarray:
        """x, y (metres, map frame) and theta (radians, map frame) broadcastable float arrays;
        returns float32 ranges of the same broadcast shape, max_range where nothing is hit."""
        x, y, theta = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64),
                                          np.asarray(theta, dtype=np.float64))
        shape = x.shape
        lx, ly = self.map.world_to_local(x.ravel(), y.ravel())
        res = self.map.resolution
        lx = np.ascontiguousarray(lx / res)
        ly = np.ascontiguousarray(ly / res)
        th = np.ascontiguousarray(theta.ravel() - self.map.origin[2])
        out = np.empty(lx.size, dtype=np.float64)
        _cast_many(self._blocked, self._dist, lx, ly, th, self._max_cells, out)
        out *= res
        np.minimum(out, self.max_range, out=out)
        return out.astype(np.float32).reshape(shape)

    def cast_rigid(self, x: float, y: float, yaw: float, offsets: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """The float32 ranges ``cast`` gives, bit for bit, for rays fixed to a body at (x, y, yaw):
        ray k leaves body point ``offsets[k]`` (N x 2) at body angle ``angles[k]`` (a LiDAR's
        beams, a camera's columns). One compiled call instead of a dozen array operations,
        each of which lets go of the GIL and then waits to take it back from the simulator's
        other threads."""
        offsets = np.ascontiguousarray(offsets, dtype=np.float64)
        angles = np.ascontiguousarray(angles, dtype=np.float64)
        if angles.ndim != 1 or offsets.shape != (angles.size, 2):
            raise ValueError(f"offsets must be (N, 2) for N angles, got {offsets.shape} for {angles.shape}")
        out = np.empty(angles.size, dtype=np.float32)
        _cast_rigid(self._blocked, self._dist, float(x), float(y), float(yaw), math.cos(yaw), math.sin(yaw),
                    offsets, angles, self._frame, self.max_range, self._max_cells, out)
        return out
