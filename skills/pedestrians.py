"""People near the lane, from the LiDAR: cluster a scan, track the clusters, say who is in the way.

A 2-D LiDAR sees a person as a short arc of returns (legs, or a body about 0.5 m across), walls as
long runs, and both the same way scan after scan. What tells a person from a pillar or a parked box
is that the person moves, so:

* :func:`clusters` splits a scan, in beam order, wherever two consecutive returns are more than
  ``gap`` apart, and keeps the runs no wider than a person (``max_width``): walls drop out.
* :class:`Tracker` follows the cluster centres in the map frame (so what stands still stays still
  while the car drives): nearest-neighbour association inside a ``gate``, velocity from a
  least-squares line over the last ``window`` seconds, tracks forgotten ``max_missed`` seconds
  after their last sighting. A track counts as a person once it has moved ``min_travel`` metres.
* :func:`in_the_way` takes the lane ahead (a polyline, the route from the car on) and reports the
  people standing in it or whose straight-line prediction over ``horizon`` seconds enters it,
  with the distance along the lane to where they are or will be.

A cluster that never moved is not a person here: it is an obstacle for the safety corridor (and,
if it stays, for the recovery), not a reason to wait forever at traffic priority.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from skills.trajectory import arc_lengths, nearest_point

if TYPE_CHECKING:
    from skills.maps import OccupancyMap


@dataclass(frozen=True)
class Cluster:
    x: float  # centre of the returns, in the frame of the points
    y: float
    width: float  # distance between the run's first and last return, m
    n: int  # returns


def scan_points(ranges: np.ndarray, angles: np.ndarray, range_min: float = 0.0, max_range: float = math.inf,
                x_offset: float = 0.0, directions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The finite returns in [range_min, max_range) as (N, 2) points in the car frame, in beam order.

    ``directions``: cos and sin of ``angles`` (skills.safety.BeamDirections), for a caller that
    reads every scan of one LiDAR; numpy's cos and sin give each beam the same value over all
    beams as over the kept ones, so the points are bit for bit the same."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r >= range_min) & (r < max_range)
    r = r[ok]
    if directions is not None and directions[0].shape == ok.shape and directions[0].dtype == np.float64:
        return np.column_stack([r * directions[0][ok] + x_offset, r * directions[1][ok]])
    a = np.asarray(angles, dtype=np.float64)[ok]
    return np.column_stack([r * np.cos(a) + x_offset, r * np.sin(a)])


@njit(cache=True, nogil=True)
def _scan_in_map_kernel(r: np.ndarray, cos_a: np.ndarray, sin_a: np.ndarray, range_min: float, max_range: float,
                        x_offset: float, x: float, y: float, c: float, s: float, cells: np.ndarray, use_map: bool,
                        ox: float, oy: float, mc: float, ms: float, res: float) -> np.ndarray:
    """scan_points, to_map and OccupancyMap.lookup in one pass, each with numpy's operations in
    numpy's order (no fused multiply-add)."""
    out = np.empty((r.shape[0], 2))
    rows, cols = cells.shape
    m = 0
    for i in range(r.shape[0]):
        ri = r[i]
        if not (math.isfinite(ri) and ri >= range_min and ri < max_range):
            continue
        px = ri * cos_a[i] + x_offset
        py = ri * sin_a[i]
        mx = x + c * px - s * py
        my = y + s * px + c * py
        if use_map:
            dx = mx - ox
            dy = my - oy
            col = math.floor((mc * dx + ms * dy) / res)
            row = math.floor((-ms * dx + mc * dy) / res)
            # numpy casts the floors to int64 and compares: the same for every finite cell, and
            # NaN or a huge floor is outside either way
            if not (row >= 0 and row < rows and col >= 0 and col < cols) or not cells[int(row), int(col)]:
                continue
        out[m, 0] = mx
        out[m, 1] = my
        m += 1
    return out[:m].copy()


def scan_in_map(ranges: np.ndarray, angles: np.ndarray, range_min: float, max_range: float, x_offset: float,
                pose: tuple[float, float, float], directions: tuple[np.ndarray, np.ndarray] | None = None,
                floor: OccupancyMap | None = None, cells: np.ndarray | None = None) -> np.ndarray:
    """The scan's returns in the map frame, in beam order: ``to_map(scan_points(...), *pose)``,
    and with a ``floor`` only those on its ``cells`` (``floor.lookup(cells, ...)``).

    Bit for bit those functions' points (tests/test_pedestrians.py checks it), in one loop over
    the beams rather than a dozen numpy calls on 1081 of them, when ``directions`` (cos and sin of
    ``angles``, skills.safety.BeamDirections) fit the scan; otherwise it is those calls."""
    # The decoded scan is a read-only float32 view: the kernel takes it as it is (float32 to
    # float64 is exact, and the kernel's arithmetic is float64 either way), with its own
    # compilation (YieldToPedestrian's setup loads both); anything else as a float64 array.
    r = ranges
    if not (type(r) is np.ndarray and r.ndim == 1 and r.dtype in _KERNEL_RANGES and r.flags.c_contiguous):
        r = np.require(ranges, dtype=np.float64, requirements=("C", "W"))
    x, y, yaw = pose
    fits = (directions is not None and directions[0].shape == r.shape and directions[0].dtype == np.float64
            and directions[1].dtype == np.float64)
    if not fits or (floor is not None and (cells is None or cells.shape != floor.shape)):
        pts = to_map(scan_points(ranges, angles, range_min, max_range, x_offset, directions), x, y, yaw)
        return pts if floor is None else pts[floor.lookup(cells, pts[:, 0], pts[:, 1])]
    use_map = floor is not None
    grid = np.asarray(cells, dtype=np.bool_) if use_map else _NO_CELLS
    ox, oy, oyaw = floor.origin if use_map else (0.0, 0.0, 0.0)
    return _scan_in_map_kernel(r, directions[0], directions[1], float(range_min), float(max_range),
                               float(x_offset), float(x), float(y), math.cos(yaw), math.sin(yaw), grid, use_map,
                               float(ox), float(oy), math.cos(oyaw), math.sin(oyaw),
                               float(floor.resolution) if use_map else 1.0)


_NO_CELLS = np.ones((1, 1), dtype=np.bool_)
_KERNEL_RANGES = (np.dtype(np.float32), np.dtype(np.float64))


@njit(cache=True, nogil=True)
def _clusters_kernel(pts: np.ndarray, gap: float, min_points: int, max_width: float) -> np.ndarray:
    """(x, y, width, n) of each kept run, as :func:`clusters_reference` computes them: libm's hypot
    (numpy's), and each centre summed row by row then divided by n, as numpy's mean over axis 0
    of an (n, 2) array sums it."""
    n = pts.shape[0]
    out = np.empty((n, 4))
    k = 0
    start = 0
    for i in range(1, n + 1):
        if i < n and not math.hypot(pts[i, 0] - pts[i - 1, 0], pts[i, 1] - pts[i - 1, 1]) > gap:
            continue
        m = i - start  # the run start..i-1
        width = math.hypot(pts[i - 1, 0] - pts[start, 0], pts[i - 1, 1] - pts[start, 1])
        if m >= min_points and width <= max_width:
            sx = 0.0
            sy = 0.0
            for j in range(start, i):
                sx += pts[j, 0]
                sy += pts[j, 1]
            out[k, 0] = sx / m
            out[k, 1] = sy / m
            out[k, 2] = width
            out[k, 3] = m
            k += 1
        start = i
    return out[:k]


def clusters(points: np.ndarray, gap: float = 0.2, min_points: int = 3, max_width: float = 0.9) -> list[Cluster]:
    """Runs of consecutive points (beam order) closer than ``gap`` to their neighbour, no wider
    than ``max_width`` and of at least ``min_points`` returns.

    One pass over the points (a scan has a hundred runs or so, nearly all walls or single
    returns), bit for bit :func:`clusters_reference` (tests/test_pedestrians.py checks it)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return []
    return [Cluster(x, y, w, int(m)) for x, y, w, m in _clusters_kernel(pts, float(gap), int(min_points),
                                                                        float(max_width)).tolist()]


def clusters_reference(points: np.ndarray, gap: float = 0.2, min_points: int = 3,
                       max_width: float = 0.9) -> list[Cluster]:
    """:func:`clusters` in numpy calls: what it must equal."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return []
    step = np.hypot(*np.diff(pts, axis=0).T)
    cuts = np.flatnonzero(step > gap) + 1
    # The runs' bounds and widths at once, and a mean only for those that pass: a scan has a
    # hundred runs or so, nearly all walls or single returns.
    starts = np.concatenate(([0], cuts))
    ends = np.concatenate((cuts, [len(pts)]))
    width = np.hypot(*(pts[ends - 1] - pts[starts]).T)
    keep = np.flatnonzero((ends - starts >= min_points) & (width <= max_width))
    out = []
    for k in keep:
        c = pts[starts[k]:ends[k]].mean(axis=0)
        out.append(Cluster(float(c[0]), float(c[1]), float(width[k]), int(ends[k] - starts[k])))
    return out


def to_map(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Car-frame points (N, 2) to the map frame of a car at (x, y, yaw)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]])


def pose_at(x: float, y: float, yaw: float, speed: float, yaw_rate: float, dt: float) -> tuple[float, float, float]:
    """The pose ``dt`` seconds on (negative: back) at constant speed and yaw rate, e.g. the
    localized pose taken back to a scan's stamp: at 3 m/s a 30 ms skew puts the map's walls 9 cm
    off their cells, and the part of a wall left outside the wall margin looks like something
    walking along it."""
    if abs(yaw_rate) < 1e-6:
        return x + speed * dt * math.cos(yaw), y + speed * dt * math.sin(yaw), yaw
    r = speed / yaw_rate
    yaw2 = yaw + yaw_rate * dt
    return x + r * (math.sin(yaw2) - math.sin(yaw)), y - r * (math.cos(yaw2) - math.cos(yaw)), yaw2


@dataclass
class Track:
    id: int
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    first_seen: float = 0.0
    last_seen: float = 0.0
    travelled: float = 0.0  # furthest distance from where it was first seen, m
    origin: tuple[float, float] = (0.0, 0.0)
    history: list[tuple[float, float, float]] = field(default_factory=list)  # (t, x, y)

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)


class Tracker:
    """Cluster centres (map frame) over time: which are the same object, and how fast it goes."""

    def __init__(self, gate: float = 0.7, window: float = 0.6, max_missed: float = 0.6, min_travel: float = 0.4):
        self.gate = gate
        self.window = window
        self.max_missed = max_missed
        self.min_travel = min_travel
        self.tracks: list[Track] = []
        self._next_id = 1

    def update(self, t: float, centres: np.ndarray) -> list[Track]:
        """Associate this scan's centres ((M, 2), map frame) with the tracks; returns the live tracks."""
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        self.tracks = [tr for tr in self.tracks if t - tr.last_seen <= self.max_missed]
        if len(centres) == 0:  # nothing to associate (most scans): what the steps below leave
            return list(self.tracks)
        # greedy nearest pairs, closest first, each side used once
        pairs = []
        for i, tr in enumerate(self.tracks):
            px, py = tr.x + tr.vx * (t - tr.last_seen), tr.y + tr.vy * (t - tr.last_seen)
            d = np.hypot(centres[:, 0] - px, centres[:, 1] - py)
            pairs += [(float(d[j]), i, j) for j in np.flatnonzero(d <= self.gate)]
        used_t, used_c = set(), set()
        for _, i, j in sorted(pairs):
            if i in used_t or j in used_c:
                continue
            used_t.add(i)
            used_c.add(j)
            self._extend(self.tracks[i], t, centres[j])
        for j in range(len(centres)):
            if j not in used_c:
                x, y = float(centres[j, 0]), float(centres[j, 1])
                self.tracks.append(Track(self._next_id, x, y, first_seen=t, last_seen=t, origin=(x, y),
                                         history=[(t, x, y)]))
                self._next_id += 1
        return list(self.tracks)

    def _extend(self, tr: Track, t: float, c: np.ndarray) -> None:
        tr.history.append((t, float(c[0]), float(c[1])))
        tr.history = [h for h in tr.history if t - h[0] <= self.window]
        tr.x, tr.y, tr.last_seen = float(c[0]), float(c[1]), t
        tr.travelled = max(tr.travelled, math.hypot(tr.x - tr.origin[0], tr.y - tr.origin[1]))
        h = np.asarray(tr.history)
        if len(h) >= 3 and h[-1, 0] - h[0, 0] > 1e-6:
            dt = h[:, 0] - h[:, 0].mean()
            denom = float(dt @ dt)
            tr.vx = float(dt @ (h[:, 1] - h[:, 1].mean())) / denom
            tr.vy = float(dt @ (h[:, 2] - h[:, 2].mean())) / denom

    def is_person(self, tr: Track) -> bool:
        return tr.travelled >= self.min_travel


@dataclass(frozen=True)
class InTheWay:
    track_id: int
    x: float  # where the person is now (map frame)
    y: float
    speed: float
    distance: float  # along the lane from its start to where they are or will be in it, m
    standing: bool  # in the lane now, rather than predicted to enter it


def in_the_way(tracks: list[Track], lane: np.ndarray, half_width: float, horizon: float = 2.0,
               min_speed: float = 0.2, samples: int = 9) -> list[InTheWay]:
    """The tracks in ``lane`` ((K, 2) polyline, map frame, starting at the car) within
    ``half_width`` of it now, or, moving faster than ``min_speed``, predicted (straight line) to
    come within it in ``horizon`` seconds; nearest along the lane first."""
    lane = np.asarray(lane, dtype=np.float64)
    if len(lane) < 2 or arc_lengths(lane)[-1] <= 0:
        return []
    out = []
    for tr in tracks:
        moving = tr.speed >= min_speed
        times = np.linspace(0.0, horizon, samples) if moving else np.zeros(1)
        for k, dt in enumerate(times):
            near = nearest_point(lane, (tr.x + tr.vx * dt, tr.y + tr.vy * dt))
            at_end = near.segment == len(lane) - 2 and near.t >= 1.0 or near.segment == 0 and near.t <= 0.0
            if near.distance <= half_width and not at_end:
                out.append(InTheWay(tr.id, tr.x, tr.y, tr.speed, float(near.arc_length), k == 0))
                break
    return sorted(out, key=lambda w: w.distance)
