"""Own-lane boundaries in a front camera frame.

The original team thresholded grey > 150, skeletonized and took the strongest Hough line with a
negative slope. That picks whatever is bright and long: painted lane numbers, blue lines, the
straight lines crossing the track in the curves, another lane's line. Here the choice is made
from the geometry of a lane instead:

1. *White* is bright in every channel (``min(B, G, R)``): the red track and the blue lines drop
   out without a colour model.
2. Every row and every column is cut into runs of white pixels; a run no wider than a painted
   stripe can look there (a ground width through the homography) leaves one centre point. Wide
   paint (numbers, triangles) mostly vanishes; stripes become thin curves that a probabilistic
   Hough transform turns into segments cheaply.
3. Lane lines are parallel on the ground, so their images meet at one vanishing point (VP) on the
   horizon row. Candidate VPs (pairwise intersections, and each segment's crossing of the
   horizon) are scored by the segments pointing at them, each distinct line's vote capped, so a
   lane's several lines beat one long straight crossing line. Lines not pointing at the VP are
   dropped.
4. The VP's lines are grouped into physical lines and any wider on the ground than a painted
   stripe (a number's stroke can point at the VP too) is dropped.
5. Around the VP the lines are ordered like their lateral offsets on the ground. The car is on
   the ray from the VP to the bottom-centre pixel; the own lane is the pair of lines around that
   ray that are nearest and about a lane width apart (measured near the car, where the
   homography holds, with a tolerance growing with distance since it does not hold far away).

Curves: Hough segments are straight, so a curve becomes several segments; the near one points at
the VP (the lane's tangents beside the car are parallel) and is the one reported, which is also
what the lane follower needs.

Everything runs at half resolution (stripes are 4+ px wide at full resolution): about 2 ms a
frame on one core, against 8-12 ms for the original pipeline (bench/lane_speed.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np
from numba import njit

from skills.homography import Homography

Segment = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class LaneParams:
    """Tuning for :func:`detect_lane`; the defaults fit the course ZED camera (672x376)."""

    #: min(B, G, R) above this is white paint; the red track and blue lines stay below ~120.
    white_min: int = 140
    #: Image row of the horizon, where ground-parallel lines meet. The homography's own horizon
    #: (147-167 px, tilted) is 6-22 px too low: its pairs span rows 170-222 only and extrapolate
    #: poorly (FACTS.md). The lane line pairs of the course frames converge at rows 138-150, flat,
    #: so the camera's is 144.
    #: None means "the homography's own horizon line": right for a camera rendered through the
    #: homography (the simulator), wrong by 6-22 px for the real course camera.
    horizon_v: float | None = 144.0
    #: How far a vanishing point may sit from the horizon (car pitch, curves).
    horizon_tol_px: float = 15.0
    #: Rows above are wall and ceiling.
    roi_top: int = 140
    #: The car's own bumper, (u0, v0, u1, v1) in full-resolution pixels, never a lane line.
    bumper: tuple[int, int, int, int] = (15, 362, 170, 376)
    #: Work at 1/scale resolution.
    scale: int = 2
    #: Widest a stripe may look across an image row, as a ground width (m): a 5 cm stripe seen
    #: at up to ~65 deg to the car's axis, plus blur.
    max_stripe_ground_m: float = 0.14
    #: ... and never narrower than this many full-resolution pixels (far rows, blur).
    min_run_limit_px: float = 8.0
    hough_threshold: int = 10
    min_segment_px: float = 24.0  # full resolution
    max_gap_px: float = 8.0  # full resolution
    #: Segments closer to horizontal than this cannot be a lane boundary seen from inside the lane;
    min_abs_angle_deg: float = 8.0
    #: ... but down to this they still vote for the vanishing point: other lanes' lines far off
    #: to the side are shallow and tell which way the lanes run.
    min_vote_angle_deg: float = 4.0
    #: A segment belongs to the VP's family when it points at the VP within this angle.
    family_tol_deg: float = 3.0
    #: A VP's vote counts each distinct line (a sector of this many degrees around it) only up to
    #: a cap (px of segment length).
    line_sector_deg: float = 1.5
    line_vote_cap_px: float = 250.0
    #: Where the car is in the image: straight ahead at the bottom row.
    ref_px: tuple[float, float] = (336.0, 375.0)
    #: Lane width on the ground (m) and how far the two boundaries may deviate from it.
    lane_width_m: float = 1.05
    lane_width_tol_m: float = 0.4
    #: Ground distance (m) at which boundaries are compared; near, where the homography is good.
    check_x_m: float = 0.6
    #: Painted lane lines are 5 cm wide; wider white (numbers, triangles) is not a boundary.
    max_stripe_width_m: float = 0.125
    #: Line length (px) beyond which its length no longer adds to the evidence for it.
    strong_line_px: float = 100.0
    #: Stripe widths are measured only this near (m), where the homography holds.
    width_check_max_m: float = 1.5
    #: The homography's ground error grows with distance: lane-width tolerance scales with the
    #: distance (m) of a line's nearest point beyond this.
    trusted_range_m: float = 1.0
    homography: Homography = field(default_factory=Homography.course, compare=False)


DEFAULT_PARAMS = LaneParams()


@dataclass(frozen=True)
class LaneEstimate:
    """The own lane's boundaries, each ((u1, v1), (u2, v2)) near end first, or None."""

    left: Segment | None
    right: Segment | None
    confidence: float  # 0..1
    vanishing_point: tuple[float, float] | None = None
    #: Each boundary on the ground, (lateral offset y in m at ``check_x_m`` ahead, heading in
    #: rad), both in the car frame (x forward, y left), through the homography; None if unknown.
    left_ground: tuple[float, float] | None = None
    right_ground: tuple[float, float] | None = None
    debug: dict[str, np.ndarray] | None = field(default=None, repr=False, compare=False)


@lru_cache(maxsize=8)
def _run_limits(h: Homography, height: int, width: int, scale: int, top: int, ground_m: float, min_px: float) -> np.ndarray:
    """Widest allowed run per (reduced) row, in reduced pixels, from the row's lateral scale."""
    rows = top + np.arange(height) * scale + (scale - 1) / 2.0
    cu = width * scale / 2.0
    left = h.to_ground(np.column_stack([np.full_like(rows, cu - 20), rows]))
    right = h.to_ground(np.column_stack([np.full_like(rows, cu + 20), rows]))
    metres_per_px = np.linalg.norm(left - right, axis=1) / 40.0
    with np.errstate(invalid="ignore", divide="ignore"):
        limit = ground_m / metres_per_px
    limit = np.where(np.isfinite(limit) & (left[:, 0] > 0), limit, min_px)
    return np.maximum(limit, min_px) / scale


def _white_mask(image_bgr: np.ndarray, p: LaneParams) -> np.ndarray:
    s = p.scale
    sub = image_bgr[p.roi_top :: s, ::s]
    b, g, r = sub[..., 0], sub[..., 1], sub[..., 2]
    white = cv2.min(cv2.min(b, g), r) > p.white_min
    u0, v0, u1, v1 = p.bumper
    white[max(0, (v0 - p.roi_top) // s) : max(0, (v1 - p.roi_top) // s + 1), u0 // s : u1 // s + 1] = False
    return white


def _run_centres(white: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """uint8 image with one pixel at the centre of each narrow-enough white run.

    Runs are taken along rows and along columns: a steep stripe is thin across a row, a shallow
    one across a column, and either way its centre points form a continuous thin curve.
    """
    out = np.zeros(white.shape, np.uint8)
    _mark_run_centres(white, limits, out)
    return out


@njit(cache=True)
def _mark_run_centres(white, limits, out):  # pragma: no cover - compiled
    h, w = white.shape
    for r in range(h):
        c = 0
        while c < w:
            if white[r, c]:
                s = c
                while c < w and white[r, c]:
                    c += 1
                if c - s <= limits[r]:
                    out[r, (s + c - 1) // 2] = 255
            else:
                c += 1
    for c in range(w):
        r = 0
        while r < h:
            if white[r, c]:
                s = r
                while r < h and white[r, c]:
                    r += 1
                mid = (s + r - 1) // 2
                if r - s <= limits[mid]:
                    out[mid, c] = 255
            else:
                r += 1


def _segments(centres: np.ndarray, p: LaneParams) -> np.ndarray:
    """(N, 4) float segments u1, v1, u2, v2 at full resolution, near end (larger v) first."""
    s = p.scale
    lines = cv2.HoughLinesP(
        centres, 1, math.pi / 180, p.hough_threshold,
        minLineLength=p.min_segment_px / s, maxLineGap=p.max_gap_px / s,
    )
    if lines is None:
        return np.zeros((0, 4))
    seg = lines.reshape(-1, 4).astype(np.float64) * s + (s - 1) / 2.0
    seg[:, 1] += p.roi_top
    seg[:, 3] += p.roi_top
    swap = seg[:, 3] > seg[:, 1]
    seg[swap] = seg[swap][:, [2, 3, 0, 1]]
    return seg[_steepness(seg) >= p.min_vote_angle_deg]


def _steepness(seg: np.ndarray) -> np.ndarray:
    """Angle (deg) of each segment from the image horizontal."""
    return np.degrees(np.arctan2(np.abs(seg[:, 1] - seg[:, 3]), np.abs(seg[:, 2] - seg[:, 0])))


def _pointing_error(seg: np.ndarray, vp: np.ndarray) -> np.ndarray:
    """Angle (rad) between each segment and the direction from its midpoint to the VP.

    ``vp`` is (2,) -> (N,) result, or (V, 2) -> (V, N).
    """
    d = seg[:, 2:4] - seg[:, 0:2]
    m = (seg[:, 0:2] + seg[:, 2:4]) / 2.0
    vx, vy = vp[..., 0, None], vp[..., 1, None]
    tx, ty = vx - m[:, 0], vy - m[:, 1]
    cross = d[:, 0] * ty - d[:, 1] * tx
    dot = np.abs(d[:, 0] * tx + d[:, 1] * ty)
    return np.arctan2(np.abs(cross), dot)


def _vanishing_point(seg: np.ndarray, p: LaneParams) -> tuple[np.ndarray | None, np.ndarray]:
    """Best-supported VP on the horizon band and the family membership mask."""
    n = len(seg)
    if n < 2:
        return None, np.zeros(n, bool)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    order = np.argsort(-length)[:16]  # the longest segments carry the lines
    a = seg[order]
    # Homogeneous lines and all pairwise intersections.
    p1 = np.column_stack([a[:, 0:2], np.ones(len(a))])
    p2 = np.column_stack([a[:, 2:4], np.ones(len(a))])
    lines = np.cross(p1, p2)
    i, j = np.triu_indices(len(a), 1)
    x = np.cross(lines[i], lines[j])
    ok = np.abs(x[:, 2]) > 1e-9
    i, j, x = i[ok], j[ok], x[ok]
    vps = x[:, :2] / x[:, 2:3]
    # A lone lane line also fixes a VP: where it meets the horizon.
    if p.horizon_v is not None:
        horizon = np.array([0.0, 1.0, -p.horizon_v])
    else:
        horizon = p.homography.matrix[2] / np.linalg.norm(p.homography.matrix[2, :2])
    x = np.cross(lines, horizon)
    ok = np.abs(x[:, 2]) > 1e-9
    vps = np.concatenate([vps, x[ok, :2] / x[ok, 2:3]])
    band = _on_horizon(vps, p) & (np.abs(vps[:, 0] - p.ref_px[0]) < 2500)
    vps = vps[band]
    if len(vps) == 0:
        return None, np.zeros(n, bool)
    tol = math.radians(p.family_tol_deg)
    # Score every candidate VP by the length of the segments pointing at it. One long straight
    # line (a crossing line in a curve) would outvote a lane's several lines on raw length; a
    # lane is several parallel lines, so each distinct line (a narrow sector of rays around the
    # VP) counts only up to a cap.
    err = _pointing_error(seg, vps)  # (V, N)
    mid = (seg[:, 0:2] + seg[:, 2:4]) / 2.0
    theta = np.arctan2(mid[None, :, 1] - vps[:, 1, None], mid[None, :, 0] - vps[:, 0, None])
    nbins = int(round(360.0 / p.line_sector_deg))
    sector = ((theta + math.pi) / (2 * math.pi) * nbins).astype(np.int64) % nbins
    votes = np.zeros((len(vps), nbins))
    rows = np.broadcast_to(np.arange(len(vps))[:, None], err.shape)
    inlier = err < tol
    np.add.at(votes, (rows[inlier], sector[inlier]), np.broadcast_to(length, err.shape)[inlier])
    score = np.minimum(votes, p.line_vote_cap_px).sum(axis=1)
    best = int(np.argmax(score))
    members = err[best] < tol
    # Refine: least-squares intersection of the members' lines.
    # (Pieces of one line intersect anywhere along it: keep the refinement only on the horizon.)
    vp = _intersect(seg[members], length[members])
    if vp is None or not _on_horizon(vp[None, :], p)[0]:
        vp = vps[best]
    members = _pointing_error(seg, vp) < tol
    return vp, members


def _on_horizon(vps: np.ndarray, p: LaneParams) -> np.ndarray:
    """Near the horizon: the measured row, or (``horizon_v=None``) the homography's horizon line."""
    if p.horizon_v is not None:
        return np.abs(vps[:, 1] - p.horizon_v) <= p.horizon_tol_px
    h = p.homography.matrix
    with np.errstate(divide="ignore", invalid="ignore"):
        hv = -(h[2, 0] * vps[:, 0] + h[2, 2]) / h[2, 1]
    return np.abs(vps[:, 1] - hv) <= p.horizon_tol_px


def _intersect(seg: np.ndarray, weight: np.ndarray) -> np.ndarray | None:
    d = seg[:, 2:4] - seg[:, 0:2]
    nrm = np.column_stack([-d[:, 1], d[:, 0]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    c = (nrm * seg[:, 0:2]).sum(axis=1)
    a = nrm * weight[:, None] ** 0.5
    b = c * weight**0.5
    sol, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
    return sol if rank == 2 else None


def _side_angle(seg: np.ndarray, vp: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Signed angle (rad) around the VP from the car's ray to each segment's near end.

    Positive is to the car's left (smaller u when the VP is above the car).
    """
    r = ref - vp
    q = seg[:, 0:2] - vp[None, :]
    cross = r[0] * q[:, 1] - r[1] * q[:, 0]
    dot = r[0] * q[:, 0] + r[1] * q[:, 1]
    return np.arctan2(cross, dot)


@dataclass(frozen=True)
class _FamilyLine:
    segment: Segment  # near end first
    angle: float  # around the VP from the car's ray, rad, positive to the left
    length: float  # px, summed over its segments
    lateral: float | None  # ground y (m) at check_x_m, None when it cannot be placed
    heading: float | None  # ground direction (rad) relative to the car's x axis
    width: float | None  # median painted width on the ground (m), None when not measurable
    near_range: float  # ground distance (m) of its near end (inf above the homography horizon)

    @property
    def ground(self) -> tuple[float, float] | None:
        if self.lateral is None or self.heading is None:
            return None
        return (self.lateral, self.heading)


def _family_lines(seg: np.ndarray, vp: np.ndarray, members: np.ndarray, white: np.ndarray, p: LaneParams) -> list[_FamilyLine]:
    """Group the VP family's segments into physical lines (same ray from the VP).

    Lines wider on the ground than a painted stripe (a lane number's stroke, a triangle's edge)
    are dropped: they can point at the VP, but they are 10-25 cm wide, a lane line 5 cm.
    """
    ref = np.asarray(p.ref_px, dtype=np.float64)
    side = _side_angle(seg, vp, ref)
    seglen = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    idx = np.nonzero(members)[0]
    ang = side[idx]
    order = idx[np.argsort(ang)]
    ang = np.sort(ang)
    groups: list[list[int]] = []
    gap = math.radians(1.5)
    for k, i in enumerate(order):
        if groups and ang[k] - ang[k - 1] < gap:
            groups[-1].append(int(i))
        else:
            groups.append([int(i)])
    out = []
    for g in groups:
        s = seg[g]
        pts = np.concatenate([s[:, 0:2], s[:, 2:4]])
        near = pts[np.argmax(pts[:, 1])]
        far = pts[np.argmin(pts[:, 1])]
        line = ((float(near[0]), float(near[1])), (float(far[0]), float(far[1])))
        length = float(seglen[g].sum())
        a = float(np.mean(side[g]))
        lateral, heading = _placement(line, p)
        width = _stripe_width(line, white, heading, p)
        if width is not None and width > p.max_stripe_width_m:
            continue
        g = p.homography.to_ground(np.array([line[0]]))[0]
        near_range = float(np.hypot(*g)) if np.all(np.isfinite(g)) and g[0] > 0 else math.inf
        out.append(_FamilyLine(line, a, length, lateral, heading, width, near_range))
    return out


@njit(cache=True)
def _runs_at(white, rows, cols, search):  # pragma: no cover - compiled
    """Extent [a, b) of the white run at or within ``search`` px of each (row, col)."""
    n = rows.shape[0]
    h, w = white.shape
    a = np.zeros(n, np.int64)
    b = np.zeros(n, np.int64)
    found = np.zeros(n, np.bool_)
    for k in range(n):
        r, c = rows[k], cols[k]
        if r < 0 or r >= h or c < 0 or c >= w:
            continue
        hit = -1
        for off in range(search + 1):
            if c - off >= 0 and white[r, c - off]:
                hit = c - off
                break
            if c + off < w and white[r, c + off]:
                hit = c + off
                break
        if hit < 0:
            continue
        lo = hit
        while lo > 0 and white[r, lo - 1]:
            lo -= 1
        hi = hit
        while hi < w - 1 and white[r, hi + 1]:
            hi += 1
        a[k], b[k], found[k] = lo, hi + 1, True
    return a, b, found


def _stripe_width(line: Segment, white: np.ndarray, heading: float | None, p: LaneParams) -> float | None:
    """Median ground width (m) across the line of the white run it lies on, near points only."""
    (u1, v1), (u2, v2) = line
    if heading is None or v1 - v2 < 4:
        return None
    h, s = p.homography, p.scale
    vs = np.linspace(v2, v1, 12)
    us = u1 + (u2 - u1) * (vs - v1) / (v2 - v1)
    g = h.to_ground(np.column_stack([us, vs]))
    near = np.isfinite(g[:, 0]) & (g[:, 0] > 0) & (np.hypot(g[:, 0], g[:, 1]) < p.width_check_max_m)
    if near.sum() < 3:
        return None
    rows = ((vs[near] - p.roi_top) // s).astype(np.int64)
    cols = np.rint(us[near] / s).astype(np.int64)
    a, b, found = _runs_at(white, rows, cols, 2)
    if found.sum() < 3:
        return None
    v = vs[near][found]
    ends = np.column_stack([a[found] * s, v, b[found] * s, v])
    e = ends.astype(np.float64)
    g = h.to_ground(np.concatenate([e[:, 0:2], e[:, 2:4]]))
    widths = np.linalg.norm(g[: len(e)] - g[len(e) :], axis=1) * abs(math.cos(heading))
    return float(np.median(widths))


@lru_cache(maxsize=8)
def _near_rows(h: Homography, u: float, x_near: float, x_far: float) -> tuple[float, float]:
    """Image rows (at column u) that see the ground x_near and x_far metres ahead."""
    vs = np.arange(160.0, 2000.0, 0.5)
    g = h.to_ground(np.column_stack([np.full_like(vs, u), vs]))
    ok = np.isfinite(g[:, 0]) & (g[:, 0] > 0)
    vs, gx = vs[ok], g[ok, 0]
    return float(np.interp(-x_near, -gx, vs)), float(np.interp(-x_far, -gx, vs))


def _placement(line: Segment, p: LaneParams) -> tuple[float | None, float | None]:
    """Ground y (m) of the line at check_x_m ahead and its ground heading (rad).

    The homography is only trustworthy near the car, and a line seen far away still extends
    straight in the image, so the line is placed from where its extension crosses near rows.
    """
    (u1, v1), (u2, v2) = line
    if abs(v1 - v2) < 1e-6:
        return None, None
    va, vb = _near_rows(p.homography, p.ref_px[0], 0.8 * p.check_x_m, 1.2 * p.check_x_m)
    pts = [(u1 + (u2 - u1) * (v - v1) / (v2 - v1), v) for v in (va, vb)]
    g = p.homography.to_ground(np.array(pts))
    if not np.all(np.isfinite(g)) or abs(g[1, 0] - g[0, 0]) < 1e-6:
        return None, None
    t = (p.check_x_m - g[0, 0]) / (g[1, 0] - g[0, 0])
    heading = math.atan2(g[1, 1] - g[0, 1], g[1, 0] - g[0, 0])
    return float(g[0, 1] + t * (g[1, 1] - g[0, 1])), heading


def _choose_lane(lines: list[_FamilyLine], p: LaneParams) -> tuple[int | None, int | None, float]:
    """Pick the (left, right) pair of family lines that best make a lane around the car.

    Nearest lines win unless a farther one makes a lane-width pair: a painted number's stroke
    inside the lane points at the VP too, but it is half a lane from the real boundary.
    Returns the indices and a 0..1 fit.
    """
    lefts = sorted((i for i, ln in enumerate(lines) if ln.angle > 0), key=lambda i: lines[i].angle)
    rights = sorted((i for i, ln in enumerate(lines) if ln.angle <= 0), key=lambda i: -lines[i].angle)
    best: tuple[float, int | None, int | None, float] = (math.inf, None, None, 0.0)
    for rank_l, li in enumerate([*lefts, None]):
        for rank_r, ri in enumerate([*rights, None]):
            if li is None and ri is None:
                continue
            cost = 0.7 * (rank_l + rank_r)  # prefer the nearest lines
            for i in (li, ri):  # a short segment is weak evidence
                if i is not None:
                    cost += max(0.0, 1.0 - lines[i].length / p.strong_line_px)
            fit = 0.6
            if li is not None and ri is not None:
                yl, yr = lines[li].lateral, lines[ri].lateral
                if yl is not None and yr is not None:
                    reach = max(lines[li].near_range, lines[ri].near_range, p.trusted_range_m)
                    tol = p.lane_width_tol_m * reach / p.trusted_range_m
                    dev = abs((yl - yr) - p.lane_width_m) / tol
                    cost += 2.0 * dev**2
                    fit = max(0.0, 1.0 - dev**2)
            else:
                cost += 1.0  # a lone line explains less than a pair
            if li is None and lefts:
                cost += 1.0 + 0.5 * rank_l
            if ri is None and rights:
                cost += 1.0 + 0.5 * rank_r
            if cost < best[0]:
                best = (cost, li, ri, fit)
    return best[1], best[2], best[3]


def detect_lane(image_bgr: np.ndarray, params: LaneParams | None = None, debug: bool = False) -> LaneEstimate:
    """Left and right boundaries of the lane the car is in.

    ``debug=True`` adds ``LaneEstimate.debug``: the stages as BGR images (``mask``, ``centres``,
    ``segments``, ``result``) at full resolution.
    """
    p = params or DEFAULT_PARAMS
    if not isinstance(image_bgr, np.ndarray) or image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"detect_lane: expected an HxWx3 BGR image, got {getattr(image_bgr, 'shape', type(image_bgr))}")
    if image_bgr.dtype != np.uint8:
        raise ValueError(f"detect_lane: expected uint8 pixels, got {image_bgr.dtype}")
    if image_bgr.shape[0] <= p.roi_top + 2 * p.scale:
        raise ValueError(f"detect_lane: image height {image_bgr.shape[0]} leaves no ground below roi_top={p.roi_top}")
    white = _white_mask(image_bgr, p)
    limits = _run_limits(p.homography, white.shape[0], white.shape[1], p.scale, p.roi_top, p.max_stripe_ground_m, p.min_run_limit_px)
    centres = _run_centres(white, limits)
    seg = _segments(centres, p)
    vp, members = _vanishing_point(seg, p)

    left = right = left_ground = right_ground = None
    lines: list[_FamilyLine] = []
    confidence = 0.0
    if vp is not None and members.any():
        steep = _steepness(seg) >= p.min_abs_angle_deg
        lines = _family_lines(seg, vp, members & steep, white, p)
        li, ri, fit = _choose_lane(lines, p)
        left = None if li is None else lines[li].segment
        right = None if ri is None else lines[ri].segment
        left_ground = None if li is None else lines[li].ground
        right_ground = None if ri is None else lines[ri].ground
        support = sum(ln.length for ln in lines) / 600.0
        confidence = float(min(1.0, support) * fit)

    vp_out = None if vp is None else (float(vp[0]), float(vp[1]))
    est = LaneEstimate(left, right, confidence, vp_out, left_ground, right_ground)
    if debug:
        est = replace(est, debug=_debug_images(image_bgr, p, white, centres, seg, members, lines, est))
    return est


def _debug_images(image_bgr, p, white, centres, seg, members, lines, est) -> dict[str, np.ndarray]:
    h, w = image_bgr.shape[:2]

    def full(small: np.ndarray) -> np.ndarray:
        big = np.zeros((h, w), np.uint8)
        img = small.astype(np.uint8) * (255 if small.dtype == bool else 1)
        up = cv2.resize(img, None, fx=p.scale, fy=p.scale, interpolation=cv2.INTER_NEAREST)
        up = up[: h - p.roi_top, :w]
        big[p.roi_top : p.roi_top + up.shape[0], : up.shape[1]] = up
        return cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)

    def label(img: np.ndarray, text: str) -> np.ndarray:
        cv2.putText(img, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 255), 2)
        return img

    segs = image_bgr.copy()
    for k, (u1, v1, u2, v2) in enumerate(seg):
        colour = (0, 255, 255) if members[k] else (160, 160, 160)
        cv2.line(segs, (int(u1), int(v1)), (int(u2), int(v2)), colour, 2)
    fam = image_bgr.copy()
    for ln in lines:
        (u1, v1), (u2, v2) = ln.segment
        cv2.line(fam, (int(u1), int(v1)), (int(u2), int(v2)), (255, 255, 0), 2)
        if ln.lateral is not None:
            cv2.putText(fam, f"{ln.lateral:+.2f}", (int(u1), int(min(v1, h - 5))), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
    result = image_bgr.copy()
    if est.vanishing_point is not None:
        vu, vv = est.vanishing_point
        if abs(vu) < 1e5 and abs(vv) < 1e5:
            cv2.circle(result, (int(vu), int(vv)), 5, (0, 255, 255), 2)
            cv2.line(result, (int(vu), int(vv)), (int(p.ref_px[0]), int(p.ref_px[1])), (255, 255, 0), 1)
    for line, colour in ((est.left, (0, 255, 0)), (est.right, (255, 0, 255))):
        if line is not None:
            (u1, v1), (u2, v2) = line
            cv2.line(result, (int(u1), int(v1)), (int(u2), int(v2)), colour, 3)
    stages = {
        "mask": label(full(white), "1 white mask"),
        "centres": label(full(centres), "2 run centres"),
        "segments": label(segs, "3 segments (yellow: point at VP)"),
        "lines": label(fam, "4 stripe-width lines, lateral m"),
        "result": label(result, f"5 own lane, conf {est.confidence:.2f}"),
    }
    blank = np.zeros_like(image_bgr)
    tiles = [*stages.values(), blank]
    stages["stages"] = np.vstack([np.hstack(tiles[0:2]), np.hstack(tiles[2:4]), np.hstack(tiles[4:6])])
    return stages
