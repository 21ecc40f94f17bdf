"""The front camera: the floor through the course homography, upright billboards on top.

The course's four calibration pairs fit no plausible pinhole (FACTS.md), and the car's software
maps pixels to the ground through that homography. So the floor is rendered through the very same
homography: one 3x3 matrix takes an output pixel to the ground (car frame), the car pose takes it to
the map frame, and a top-down texture of the floor (lines, numbers, tape, crosswalks, walls) is
sampled there with ``cv2.warpPerspective``. A ground point therefore lands exactly where the
homography says, by construction. Upright objects (traffic lights, stop signs, pedestrians) have
their base placed through the homography too; only their size in pixels comes from a fitted
pinhole's focal length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from sim.world import World
from skills.homography import Homography, fit_pinhole
from skills.raycast import RayCaster

WIDTH, HEIGHT = 672, 376
WALL_BGR = (70, 72, 75)
SKY_BGR = (200, 200, 195)
_LEVELS = 3  # the floor texture's levels of detail: full, half and quarter resolution
_WARP_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_BORDER = (*WALL_BGR, 255)
WALL_FACE_BGR = (175, 180, 182)  # upright walls, shaded darker with distance


@dataclass(frozen=True)
class CameraParams:
    rate_hz: float = 30.0
    texture_res: float = 0.02  # metres per texture pixel
    max_view: float = 12.0  # metres of floor rendered ahead; beyond is "wall"
    wall_range: float = 30.0  # metres to which upright walls are drawn (the engine's ray range)
    noise_std: float = 3.0  # grey levels of per-pixel sensor noise
    gain_std: float = 0.06  # relative std of the per-frame exposure
    bias_std: float = 4.0  # grey levels of per-frame brightness offset
    blur_sigma: float = 0.0  # Gaussian blur in pixels (0: off)
    # Levels of detail of the floor (see Camera._plan_floor): rows where every pixel's footprint
    # spans more than ``lod_footprint`` (2 * ``lod_footprint``) texture pixels sample a half
    # (quarter) resolution, area-averaged texture, as a camera's pixel averages the floor it sees
    # (sqrt 2: a GPU's nearest mipmap, the level log2(footprint) rounds to); rows where the texture
    # is magnified so much that every other pixel lies within ``lod_spacing`` texture pixels of the
    # next are sampled at every other column (and row) and interpolated. False: every pixel
    # sampled from the full texture (the render as it was before, for comparisons).
    floor_lod: bool = True
    lod_spacing: float = 0.6
    lod_footprint: float = 2 ** 0.5
    # Capture to delivery: a frame stamped at capture reaches the service this much later, as a
    # real camera's exposure, readout and transfer take tens of ms (the ZED's are 30-70 ms). The
    # Zenoh node delivers it before the first clock at or after stamp + latency; one tick or more
    # also lets the frame render beside the service's tick instead of ahead of its own clock.
    latency_s: float = 0.02
    # Imperfections (off by default; sim.imperfections has a realistic set).
    exposure_time_s: float = 0.0  # motion blur: a yaw rate w smears each frame by focal * w * this (px)
    drop_rate: float = 0.0  # fraction of frames lost (USB, a busy driver): drawn per frame
    # Hall lights on a square grid (``light_spacing`` m): within ``light_radius`` of one the scene is
    # up to 1 + ``light_gain`` brighter, and the auto exposure follows with ``auto_exposure_s``
    # (first order), so a frame is over-exposed coming under a light and dark leaving it.
    light_gain: float = 0.0
    light_spacing: float = 8.0
    light_radius: float = 2.5
    auto_exposure_s: float = 0.3


@dataclass(frozen=True)
class Billboard:
    """An upright object in the map frame. ``kind``: light_red, light_amber, light_green, stop_sign, pedestrian;
    ``yaw`` the way its face points (signs and lights show their back from behind)."""

    kind: str
    x: float
    y: float
    yaw: float = 0.0


@dataclass(frozen=True)
class Exposure:
    """The random part of one frame: exposure gain, brightness offset, index of the noise frame
    (-1: none)."""

    gain: float = 1.0
    bias: float = 0.0
    noise: int = -1
    smear: float = 0.0  # horizontal motion blur, px


class Camera:
    def __init__(self, world: World, params: CameraParams | None = None, homography: Homography | None = None,
                 caster: RayCaster | None = None, seed: int = 0):
        self.p = params or CameraParams()
        self.h = homography or Homography.course()
        self.focal = fit_pinhole().f
        self.caster = caster
        self.world = world
        self._build_texture(world)
        self._build_mask()
        self._build_wall_rays()
        self._auto_exposure = None  # (time, gain) of the last frame's auto exposure
        rng = np.random.default_rng(seed)
        # A small bank of noise frames, whole grey levels as int8, added with the exposure in one
        # compiled pass (_expose).
        self._noise = []
        for _ in range(6 if self.p.noise_std > 0 else 0):
            n = np.rint(rng.normal(0, self.p.noise_std, (HEIGHT, WIDTH, 3)))
            self._noise.append(np.clip(n, -127, 127).astype(np.int8))

    # --- the floor texture ---------------------------------------------------------------------
    def _build_texture(self, world: World) -> None:
        r = self.p.texture_res
        xmin, ymin, xmax, ymax = world.map.bounds_world()
        self._x0, self._y1 = xmin, ymax
        cols, rows = int(math.ceil((xmax - xmin) / r)), int(math.ceil((ymax - ymin) / r))
        tex = np.empty((rows, cols, 3), dtype=np.uint8)
        tex[:] = world.floor_bgr
        # Walls: sample the occupancy grid at every texture pixel (nearest cell).
        m = world.map
        c, s = math.cos(m.origin[2]), math.sin(m.origin[2])
        # texture (j, i) -> world (xmin + (j + .5) r, ymax - (i + .5) r) -> grid (col, row) - .5, row flipped
        # because grid row 0 is the bottom: we sample an up-down flipped copy of the grid.
        wx = np.array([r, 0.0, xmin + 0.5 * r])
        wy = np.array([0.0, -r, ymax - 0.5 * r])
        lx = (c * wx + s * wy) - np.array([0, 0, c * m.origin[0] + s * m.origin[1]])
        ly = (-s * wx + c * wy) - np.array([0, 0, -s * m.origin[0] + c * m.origin[1]])
        gcol = lx / m.resolution - np.array([0, 0, 0.5])
        grow = ly / m.resolution - np.array([0, 0, 0.5])
        nrows = m.grid.shape[0]
        flipped_row = -grow + np.array([0, 0, nrows - 1])
        affine = np.vstack([gcol, flipped_row]).astype(np.float64)
        blocked = np.flipud((m.grid != 0).astype(np.uint8) * 255)
        walls = cv2.warpAffine(blocked, affine, (cols, rows), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=255)
        tex[walls > 0] = WALL_BGR
        width_px = max(1, int(round(world.line_width / r)))
        lines = world.lane_lines if world.lane_lines else [world.lane]
        for line in lines:
            pts = np.round(self.world_to_texture(line[:, 0], line[:, 1]) * 16).astype(np.int32)
            cv2.polylines(tex, [pts.reshape(-1, 1, 2)], False, world.line_bgr, width_px, cv2.LINE_AA, shift=4)
        for cw in world.crosswalks:
            self._paint_crosswalk(tex, cw)
        for mk in world.markings:
            self._paint_text(tex, mk)
        self.texture = tex

    @property
    def texture(self) -> np.ndarray:
        """The top-down floor texture, bgr8 (assigning a new one is allowed)."""
        return self._texture

    @texture.setter
    def texture(self, tex: np.ndarray) -> None:
        # The warp samples a 4-channel copy: OpenCV's bilinear remap has a vector path for 4
        # channels that it lacks for 3 (0.5 ms instead of 1.1-1.4 ms per frame here), and every
        # channel is interpolated on its own, so the BGR result is bit-for-bit the same.
        self._texture = tex
        self._texture_bgra = cv2.cvtColor(np.ascontiguousarray(tex, dtype=np.uint8), cv2.COLOR_BGR2BGRA)
        # The coarser levels of detail: each pixel the mean of 2x2 of the level above (an odd last
        # row or column is padded with its own copy), so pixel k's centre is where the formula
        # for twice the resolution puts it.
        self._levels = [self._texture_bgra]
        for _ in range(_LEVELS - 1 if self.p.floor_lod else 0):
            t = self._levels[-1]
            t = np.pad(t, ((0, t.shape[0] % 2), (0, t.shape[1] % 2), (0, 0)), mode="edge")
            self._levels.append(cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA))
        self._static = None  # the floor-and-walls image of the last pose, stale with the old texture

    def world_to_texture(self, x, y) -> np.ndarray:
        """Map-frame metres -> texture pixel coordinates (col, row), pixel centres at integers."""
        r = self.p.texture_res
        return np.column_stack([(np.asarray(x) - self._x0) / r - 0.5, (self._y1 - np.asarray(y)) / r - 0.5])

    def _paint_crosswalk(self, tex: np.ndarray, cw) -> None:
        along = np.array([math.cos(cw.yaw), math.sin(cw.yaw)])  # walking direction
        across = np.array([-along[1], along[0]])  # road direction
        stripe = 0.3
        n = int(cw.length / (2 * stripe))
        for k in range(n + 1):
            a = -cw.length / 2 + k * 2 * stripe
            b = min(a + stripe, cw.length / 2)
            quad = [np.array([cw.x, cw.y]) + along * u + across * v for u, v in
                    [(a, -cw.width / 2), (b, -cw.width / 2), (b, cw.width / 2), (a, cw.width / 2)]]
            q = np.array(quad)
            pts = np.round(self.world_to_texture(q[:, 0], q[:, 1]) * 16).astype(np.int32)
            cv2.fillPoly(tex, [pts.reshape(-1, 1, 2)], (240, 240, 240), cv2.LINE_AA, shift=4)

    def _paint_text(self, tex: np.ndarray, mk) -> None:
        r = self.p.texture_res
        size_px = mk.size / r
        scale = size_px / 22.0  # FONT_HERSHEY_SIMPLEX is about 22 px tall at scale 1
        thick = max(1, int(size_px / 8))
        (tw, th), _ = cv2.getTextSize(mk.text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        side = int(math.hypot(tw, th) + 4 * thick)
        patch = np.zeros((side, side), dtype=np.uint8)
        cv2.putText(patch, mk.text, ((side - tw) // 2, (side + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, 255,
                    thick, cv2.LINE_AA)
        rot = cv2.getRotationMatrix2D((side / 2, side / 2), math.degrees(mk.yaw - math.pi / 2), 1.0)
        patch = cv2.warpAffine(patch, rot, (side, side))
        cx, cy = self.world_to_texture(mk.x, mk.y)[0]
        c0, r0 = int(cx - side / 2), int(cy - side / 2)
        if c0 < 0 or r0 < 0 or c0 + side > tex.shape[1] or r0 + side > tex.shape[0]:
            return
        region = tex[r0:r0 + side, c0:c0 + side]
        alpha = (patch.astype(np.float32) / 255.0)[..., None]
        region[:] = (region * (1 - alpha) + np.array(self.world.line_bgr) * alpha).astype(np.uint8)

    # --- what the camera sees of the floor -------------------------------------------------------
    def _build_mask(self) -> None:
        u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
        m = self.h.matrix
        w = m[2, 0] * u + m[2, 1] * v + m[2, 2]
        w_ref = m[2, 0] * (WIDTH / 2) + m[2, 1] * (HEIGHT - 1) + m[2, 2]  # bottom centre sees the floor
        with np.errstate(divide="ignore", invalid="ignore"):
            gx = (m[0, 0] * u + m[0, 1] * v + m[0, 2]) / w
            gy = (m[1, 0] * u + m[1, 1] * v + m[1, 2]) / w
        floor = (np.sign(w) == np.sign(w_ref)) & (gx > 0) & (np.hypot(gx, gy) < self.p.max_view)
        rows = np.flatnonzero(floor.any(axis=1))
        self._v0 = int(rows[0]) if len(rows) else HEIGHT  # rows above never show the floor
        self._not_floor = (~floor).astype(np.uint8)[self._v0:]
        # Only the far rows (beyond max_view) have pixels that are not floor: the mask is copied there.
        nf = np.flatnonzero(self._not_floor.any(axis=1))
        self._not_floor_rows = slice(int(nf[0]), int(nf[-1]) + 1) if len(nf) else slice(0, 0)
        self._floor_bgra = np.empty((HEIGHT - self._v0, WIDTH, 4), dtype=np.uint8)  # reused every frame
        self._plan_floor(floor)
        bg = np.empty((HEIGHT, WIDTH, 3), dtype=np.uint8)
        horizon = np.array([self.h.horizon_v(x) for x in range(WIDTH)])
        above = v < horizon[None, :] - 25
        bg[:] = WALL_BGR
        bg[above] = SKY_BGR
        self._background = bg
        self._static_img = np.empty_like(bg)  # the last pose's floor and walls (see _floor_and_walls)
        self._sprite_img = np.empty_like(bg)  # a frame's sprites' rows (see render)
        self._wall_top = 0  # _static_img's rows above this and v0 are the background's

    def _plan_floor(self, floor: np.ndarray) -> None:
        """Split the floor rows v0.. into strips of one level of detail each: (first row, end row,
        texture level L (2**-L of the resolution), column step, row step, first and end column,
        sample buffer or None).

        A pixel's footprint is the ground distance to its neighbour along the row (across) and to
        the next row (down). Far rows, where every floor pixel's down footprint exceeds
        ``lod_footprint`` * 2**(L-1) texture pixels, sample level L (up to a quarter resolution):
        the proper average there, as a GPU's mipmap, and 4-16x less memory where the warp strides
        through the texture. Rows
        where every pixel's footprint is at most ``lod_spacing`` / 2 texels of their level are
        sampled at every other column (and row, for the down footprint) and the rest interpolated
        between samples: there the texture is magnified 3-20x and bilinear of bilinear differs
        from it by a grey level or two."""
        v0, r = self._v0, self.p.texture_res
        n = HEIGHT - v0
        if not self.p.floor_lod or n <= 0:
            self._set_strips([(v0, HEIGHT, 0, 1, 1, 0, WIDTH)])
            return
        u, v = np.meshgrid(np.arange(WIDTH + 1, dtype=np.float64), np.arange(v0, HEIGHT + 1, dtype=np.float64))
        g = self.h.to_ground(np.column_stack([u.ravel(), v.ravel()])).reshape(n + 1, WIDTH + 1, 2)
        across = np.linalg.norm(g[:-1, 1:] - g[:-1, :-1], axis=2)
        down = np.linalg.norm(g[1:, :-1] - g[:-1, :-1], axis=2)
        seen = floor[v0:]
        with np.errstate(invalid="ignore"):
            least = np.where(seen, down, np.inf).min(axis=1)  # the half texture only where all pixels want it
            across = np.where(seen, across, 0.0).max(axis=1)  # half the samples only where all allow it
            down = np.where(seen, down, 0.0).max(axis=1)
        kinds = []
        f = self.p.lod_footprint
        for k in range(n):
            if not np.isfinite(least[k]) or not (np.isfinite(down[k]) and np.isfinite(across[k])):
                level = _LEVELS - 1
            elif least[k] > f * r:  # level L where every pixel's footprint exceeds f 2**(L-1) texture pixels
                level = min(int(math.log2(least[k] / (f * r)) + 1), _LEVELS - 1)
            else:
                level = 0
            limit = self.p.lod_spacing * r * 2 ** level / 2  # a pixel's footprint, at most, to skip every other
            kinds.append((level, 2 if across[k] <= limit else 1, 2 if level == 0 and down[k] <= limit else 1))
        # Footprints shrink down the image: the kinds come in runs, each warped as one band; a
        # two-row-step band takes one sample row more than half its rows (the last odd row
        # interpolates towards the sample one row below the band).
        bands = []
        k = 0
        while k < n:
            e = k
            while e < n and kinds[e] == kinds[k]:
                e += 1
            bands.append((v0 + k, v0 + e, *kinds[k]))
            k = e
        # A far row sees the floor only in a range of columns (the rest is beyond max_view, its
        # texture samples strewn over metres): such rows are warped in strips of a few rows over
        # the columns they see, so the warp does not fetch texture that is then thrown away.
        cols = [(int(np.argmax(row)), WIDTH - int(np.argmax(row[::-1]))) if row.any() else (0, 0) for row in seen]
        strips = []
        for a, b, level, cs, rs in bands:
            c = a
            while c < b:
                e = c
                if cols[c - v0] == (0, WIDTH) or rs > 1:
                    while e < b and cols[e - v0] == (0, WIDTH):
                        e += 1
                    e = b if rs > 1 else e
                else:
                    e = min(c + 5, b)
                lo = min(cols[k - v0][0] for k in range(c, e))
                hi = max(cols[k - v0][1] for k in range(c, e))
                lo -= lo % 2  # even: the samples lie on the image's even columns
                if hi > lo:
                    strips.append((c, e, level, cs, rs, lo, hi))
                c = e
        self._set_strips(strips)

    def _set_strips(self, strips: list[tuple]) -> None:
        """Each strip's warp, ready to run: (level, output size, destination, upsampling or None),
        and the matrices that take a frame's floor matrix to the strip's (``_floor_and_walls``
        makes all of them in two stacked products: a dozen small numpy calls a frame less)."""
        v0 = self._v0
        words = self._floor_bgra.view(np.uint32)[..., 0]
        self._bands = strips
        self._strips = []
        left, right = [], []
        for a, b, level, cs, rs, lo, hi in strips:
            right.append([[cs, 0.0, lo], [0.0, rs, a - v0], [0.0, 0.0, 1.0]])
            f = 0.5 ** level  # texture px -> level px: centres (k + .5) * 2**L - .5 (level 0: identity)
            left.append([[f, 0.0, 0.5 * f - 0.5], [0.0, f, 0.5 * f - 0.5], [0.0, 0.0, 1.0]])
            if cs == 1:
                self._strips.append((level, (hi - lo, b - a), self._floor_bgra[a - v0:b - v0, lo:hi], None))
            else:
                rows = b - a if rs == 1 else (b - a) // 2 + 1
                buf = np.empty((rows, (hi - lo) // 2 + 1, 4), dtype=np.uint8)
                up = (buf.view(np.uint32)[..., 0], words[a - v0:b - v0, lo:hi], rs)
                self._strips.append((level, (buf.shape[1], buf.shape[0]), buf, up))
        self._strip_left, self._strip_right = np.array(left), np.array(right)

    def _build_wall_rays(self) -> None:
        """Each image column sees a line on the floor (the homography's preimage of the column). A
        ray along it from the column's bottom pixel finds the wall that column sees; the wall's base
        maps back onto the same column, so walls stand exactly where the floor meets them."""
        u = np.arange(WIDTH, dtype=np.float64)
        near = self.h.to_ground(np.column_stack([u, np.full(WIDTH, HEIGHT - 1.0)]))
        v_far = np.array([self.h.horizon_v(c) for c in u]) + 6.0
        far = self.h.to_ground(np.column_stack([u, np.maximum(v_far, self._v0 + 1.0)]))
        d = far - near
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        self._col_near, self._col_dir = near, d
        self._col_angle = np.arctan2(d[:, 1], d[:, 0])

    def _draw_walls(self, img: np.ndarray, x: float, y: float, yaw: float) -> int:
        """The walls, on the pose's floor; returns the first row they may have painted (HEIGHT:
        none)."""
        if self.caster is None:
            return HEIGHT
        ranges = self.caster.cast_rigid(x, y, yaw, self._col_near, self._col_angle)
        # Each column's wall base and top rows, in one compiled call (a dozen array operations in
        # numpy, each of which lets go of the GIL and waits to take it back from the physics).
        dist, hit, v_base, v_top = _wall_geometry(ranges, self._col_near, self._col_dir, self.h.inverse,
                                                  self.caster.max_range - 1e-3, self.focal * self.world.wall_height)
        if not hit.any():
            return HEIGHT
        # One polygon per run of columns that see a wall: along the tops, back along the bases.
        # Built, filled and painted in compiled code: as numpy calls per run they cost a frame
        # 0.3 ms of the GIL that the physics thread beside the camera wants.
        # Filled and painted as cv2.fillPoly(mask, ..., cv2.LINE_8, shift=4) and a paint of the
        # mask would: one pass straight into the frame, without the mask to clear, fill and scan.
        pts, starts = _wall_outlines(v_top, v_base, hit)
        return _fill_walls(img, pts, starts, dist, v_base, hit)

    def render(self, x: float, y: float, yaw: float, billboards: list[Billboard] = (),
               rng: np.random.Generator | None = None, exposure: Exposure | None = None) -> np.ndarray:
        """A bgr8 frame for the car's base_link at (x, y, yaw).

        The frame's randomness is drawn from ``rng`` first (:meth:`draw_exposure`), or given as
        ``exposure``, so a caller can draw it in the run's order and render on another thread.
        Every call returns a new array, which the camera never touches again."""
        if exposure is None and rng is not None:
            exposure = self.draw_exposure(rng)
        static = self._floor_and_walls(x, y, yaw)
        items = self._visible_billboards(x, y, yaw, billboards)
        # The pose's image is the cache, never handed out: every returned frame is a new array (the
        # caller encodes and sends it later, on another thread). So it is copied only when sprites
        # are drawn on it; otherwise the exposure pass reads it and writes the new frame.
        img = None
        if items:
            placed = self._place_billboards(x, y, yaw, items)
            rows = self._sprite_rows(placed) if exposure is not None and self._one_pass(exposure) else None
            if rows is not None:
                # Only the rows the sprites can touch are copied and drawn on (in a full-size
                # scratch frame, so that OpenCV clips at the same edges); the exposure pass reads
                # them from there and the rest from the pose's image.
                r0, r1 = rows
                scratch = self._sprite_img
                scratch[r0:r1] = static[r0:r1]
                self._draw_billboards(scratch, placed)
                return self._degrade(static, exposure, owned=False, rows=(scratch, r0, r1))
            img = static.copy()
            self._draw_billboards(img, placed)
        if exposure is not None:
            return self._degrade(static if img is None else img, exposure, owned=img is not None)
        return static.copy() if img is None else img

    def _floor_and_walls(self, x: float, y: float, yaw: float) -> np.ndarray:
        """What depends on the pose alone, in a buffer the camera keeps: read it, never write it.
        The car stands still for seconds at a time (the start, each goal, red lights), so the
        last pose's image is reused when the pose is exactly the same: the floor warp and the wall
        cast are most of a frame."""
        key = (x, y, yaw)
        img = self._static_img
        if self._static is not None and self._static == key:
            return img
        c, s = math.cos(yaw), math.sin(yaw)
        r = self.p.texture_res
        car_to_world = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
        world_to_tex = np.array([[1 / r, 0.0, -self._x0 / r - 0.5], [0.0, -1 / r, self._y1 / r - 0.5], [0, 0, 1]])
        v0 = self._v0
        shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])  # render rows v0.. only
        m = world_to_tex @ car_to_world @ self.h.matrix @ shift
        self._static = None  # the buffer is being redrawn: a failure below must not leave it valid
        # Rows v0.. are all written below, by the floor or the mask; above, the last pose's walls
        # are wiped from the first row they reached.
        top = self._wall_top
        img[top:v0] = self._background[top:v0]
        self._wall_top = 0  # until the walls are drawn: a failure below leaves every row to wipe
        floor = img[v0:]
        levels = self._levels
        for (level, size, dst, up), mb in zip(self._strips, self._strip_left @ (m @ self._strip_right), strict=True):
            cv2.warpPerspective(levels[level], mb, size, dst=dst, flags=_WARP_FLAGS, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=_BORDER)
            if up is not None:
                _upsample(*up)
        cv2.cvtColor(self._floor_bgra, cv2.COLOR_BGRA2BGR, dst=floor)
        rows = self._not_floor_rows
        if rows.stop > rows.start:
            cv2.copyTo(self._background[v0:][rows], self._not_floor[rows], floor[rows])
        self._wall_top = min(self._draw_walls(img, x, y, yaw), v0)
        self._static = key
        return img

    # --- upright objects -------------------------------------------------------------------------
    def _visible_billboards(self, x, y, yaw, billboards) -> list:
        """The billboards in view and not behind a wall, as (fx, fy, dist, billboard)."""
        c, s = math.cos(yaw), math.sin(yaw)
        items = []
        for b in billboards:
            dx, dy = b.x - x, b.y - y
            fx, fy = c * dx + s * dy, -s * dx + c * dy  # car frame
            dist = math.hypot(dx, dy)
            if fx < 0.25 or dist > self.p.max_view:
                continue
            items.append((fx, fy, dist, b, math.atan2(dy, dx)))
        if self.caster is not None and items:
            # One cast for all of them (each ray's range is the same as cast alone), through the
            # compiled rigid cast from the origin of a body at yaw 0: cast's ranges bit for bit,
            # without its dozen array operations (0.1 ms a frame).
            angles = np.array([it[4] for it in items])
            free = self.caster.cast_rigid(x, y, 0.0, np.zeros((angles.size, 2)), angles)
            items = [it for it, f in zip(items, free.tolist(), strict=True) if not f < it[2] - 0.2]
        return [it[:4] for it in items]

    def _place_billboards(self, x, y, yaw, items) -> list:
        """Where each visible billboard stands in the image, farthest first: (u, v, pixels per
        metre, kind, facing)."""
        placed = []
        for fx, fy, _, b in sorted(items, key=lambda it: -it[2]):
            uv = self.h.to_image(np.array([[fx, fy]]))[0]
            if not np.isfinite(uv).all():
                continue
            facing = math.cos(b.yaw) * (x - b.x) + math.sin(b.yaw) * (y - b.y) > 0
            placed.append((float(uv[0]), float(uv[1]), self.focal / fx, b.kind, facing))
        return placed

    @staticmethod
    def _sprite_rows(placed) -> tuple[int, int] | None:
        """The image rows the sprites can touch, with room to spare: a sprite stands on its base
        row v and reaches at most 1.01 m up (the pedestrian's head; a disc is at least a pixel),
        and antialiasing adds a pixel around it. None: no row."""
        lo, hi = float(HEIGHT), 0.0
        for _, v, ppm, _, _ in placed:
            lo = min(lo, v - 1.1 * ppm - 4.0)
            hi = max(hi, v + 5.0)
        r0, r1 = max(int(math.floor(max(lo, 0.0))), 0), min(int(math.ceil(min(hi, float(HEIGHT)))), HEIGHT)
        return (r0, r1) if r1 > r0 else None

    def _one_pass(self, exposure: Exposure) -> bool:
        """Whether ``_degrade`` takes ``exposure`` in its one compiled pass (no blur, no smear)."""
        return exposure.noise >= 0 and self.p.blur_sigma <= 0 and exposure.smear < 0.25

    def _draw_billboards(self, img, placed) -> None:
        for u, v, ppm, kind, facing in placed:
            _SPRITES[kind.split("_")[0]](img, u, v, ppm, kind, facing)

    def draw_exposure(self, rng: np.random.Generator) -> Exposure:
        """One frame's gain, brightness offset and noise frame, drawn from ``rng`` in a fixed order."""
        p = self.p
        gain = 1.0 + p.gain_std * rng.standard_normal()
        bias = p.bias_std * rng.standard_normal()
        noise = int(rng.integers(len(self._noise))) if self._noise else -1
        return Exposure(gain, bias, noise)

    def conditions(self, exposure: Exposure, t: float, x: float, y: float, yaw: float, yaw_rate: float) -> Exposure:
        """``exposure`` with this frame's light and motion: the hall lights' brightness through the
        auto exposure, and the yaw smear. Call once per frame, in time order (the auto exposure
        is a state). Unchanged when those imperfections are off."""
        p = self.p
        gain, smear = exposure.gain, 0.0
        if p.light_gain > 0:
            s = p.light_spacing
            vx, vy = x + 1.5 * math.cos(yaw), y + 1.5 * math.sin(yaw)  # the floor the camera sees
            dx, dy = (vx + s / 2) % s - s / 2, (vy + s / 2) % s - s / 2
            d = math.hypot(dx, dy)
            scene = 1.0 + p.light_gain * (0.5 + 0.5 * math.cos(math.pi * d / p.light_radius) if d < p.light_radius else 0.0)
            if self._auto_exposure is None:
                ae = 1.0 / scene
            else:
                t0, ae = self._auto_exposure
                ae += (1.0 / scene - ae) * min(1.0, (t - t0) / p.auto_exposure_s)
            self._auto_exposure = (t, ae)
            gain *= scene * ae
        if p.exposure_time_s > 0:
            smear = self.focal * abs(yaw_rate) * p.exposure_time_s
        if gain == exposure.gain and smear == 0.0:
            return exposure
        return Exposure(gain, exposure.bias, exposure.noise, smear)

    def _degrade(self, img: np.ndarray, exposure: Exposure, owned: bool = True,
                 rows: tuple[np.ndarray, int, int] | None = None) -> np.ndarray:
        """The frame as the sensor delivers it: exposure, blur, noise. Writes ``img`` in place if
        ``owned``, else leaves it alone; always returns an array the caller may keep.

        The noise is added before the result is clipped to 0..255, as a sensor's read noise comes
        before its converter saturates: gain, offset and noise in one compiled pass over the frame
        (a third of the time of OpenCV's convertScaleAbs, add and subtract, three passes).
        ``rows`` (src, r0, r1): rows r0..r1 are read from ``src`` instead (the sprites' rows; only
        with :meth:`_one_pass`'s exposures, and ``owned`` False)."""
        p = self.p
        gain, bias = exposure.gain, exposure.bias
        scaled = gain != 1.0 or bias != 0.0
        noisy = exposure.noise >= 0
        smear = exposure.smear >= 0.25
        if p.blur_sigma > 0 or smear:  # the blur sits between exposure and noise: three passes
            if scaled:
                img = cv2.convertScaleAbs(img, alpha=gain, beta=bias)
            if p.blur_sigma > 0:
                img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma)
            if smear:
                img = cv2.filter2D(img, -1, _smear_kernel(exposure.smear), borderType=cv2.BORDER_REPLICATE)
            if noisy:
                out = np.empty_like(img)
                _expose(img.reshape(-1), self._noise[exposure.noise].reshape(-1), out.reshape(-1), np.float32(1.0),
                        np.float32(0.5))
                img = out
            return img
        if not (scaled or noisy):
            return img if owned else img.copy()
        out = img if owned else np.empty_like(img)
        if rows is not None:
            src, r0, r1 = rows
            noise = self._noise[exposure.noise]
            g, o = np.float32(gain), np.float32(bias + 0.5)
            for a, b, s in ((0, r0, img), (r0, r1, src), (r1, HEIGHT, img)):
                if b > a:
                    _expose(s[a:b].reshape(-1), noise[a:b].reshape(-1), out[a:b].reshape(-1), g, o)
        elif noisy and owned:
            _expose_in_place(img.reshape(-1), self._noise[exposure.noise].reshape(-1), np.float32(gain),
                             np.float32(bias + 0.5))
        elif noisy:
            _expose(img.reshape(-1), self._noise[exposure.noise].reshape(-1), out.reshape(-1), np.float32(gain),
                    np.float32(bias + 0.5))
        else:
            cv2.convertScaleAbs(img, out, alpha=gain, beta=bias)
        return out


def _smear_kernel(length: float) -> np.ndarray:
    """A horizontal box of ``length`` px (the last tap fractional), normalised: a pan's blur."""
    n = int(math.ceil(length))
    k = np.ones((1, n), np.float32)
    k[0, -1] = length - (n - 1)
    return k / k.sum()


def _pt(u, v):
    return int(round(u * 16)), int(round(v * 16))


def _rect(img, u0, v0, u1, v1, color):
    cv2.rectangle(img, _pt(u0, v0), _pt(u1, v1), color, -1, cv2.LINE_AA, shift=4)


def _disc(img, u, v, r, color):
    cv2.circle(img, _pt(u, v), max(int(round(r * 16)), 16), color, -1, cv2.LINE_AA, shift=4)


def _light(img, u, v, ppm, kind, facing):
    """The light: a black housing with red, amber and green lamps, top to bottom, on a short post
    with a round foot (the course's two-lamp light, its red lamp where it was, grown by the amber
    lamp a real light has below the red)."""
    _rect(img, u - 0.06 * ppm, v - 0.02 * ppm, u + 0.06 * ppm, v, (25, 25, 25))
    _rect(img, u - 0.012 * ppm, v - 0.12 * ppm, u + 0.012 * ppm, v, (30, 30, 30))
    _rect(img, u - 0.07 * ppm, v - 0.52 * ppm, u + 0.07 * ppm, v - 0.12 * ppm, (20, 20, 22))
    if not facing:
        return
    lamps = (("light_red", 0.45, (40, 40, 255), (20, 20, 60)), ("light_amber", 0.32, (20, 170, 255), (15, 45, 65)),
             ("light_green", 0.19, (80, 255, 60), (20, 55, 20)))
    for lamp, height, lit, dark in lamps:
        _disc(img, u, v - height * ppm, 0.045 * ppm, lit if kind == lamp else dark)
    if kind == "light_red":
        _disc(img, u, v - 0.45 * ppm, 0.02 * ppm, (200, 210, 255))
    elif kind == "light_amber":  # a lit lamp's white-hot centre, as the red one has
        _disc(img, u, v - 0.32 * ppm, 0.02 * ppm, (190, 235, 255))


def _stop(img, u, v, ppm, kind, facing):
    """A stop sign: octagon 0.3 m across, centre 0.45 m up, on a thin post."""
    _rect(img, u - 0.01 * ppm, v - 0.45 * ppm, u + 0.01 * ppm, v, (110, 110, 110))
    cx, cy, rad = u, v - 0.45 * ppm, 0.15 * ppm
    angles = np.radians(22.5 + 45 * np.arange(8))
    octo = np.column_stack([cx + rad * np.cos(angles), cy + rad * np.sin(angles)])
    cv2.fillPoly(img, [np.round(octo * 16).astype(np.int32).reshape(-1, 1, 2)],
                 (235, 235, 235) if facing else (150, 150, 150), cv2.LINE_AA, shift=4)
    if not facing:
        return
    inner = np.column_stack([cx + 0.9 * rad * np.cos(angles), cy + 0.9 * rad * np.sin(angles)])
    cv2.fillPoly(img, [np.round(inner * 16).astype(np.int32).reshape(-1, 1, 2)], (30, 20, 190), cv2.LINE_AA, shift=4)
    if rad > 10:
        scale = rad / 42.0
        thick = max(1, int(rad / 12))
        (tw, th), _ = cv2.getTextSize("STOP", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        cv2.putText(img, "STOP", (int(cx - tw / 2), int(cy + th / 2)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (245, 245, 245), thick, cv2.LINE_AA)


def _pedestrian(img, u, v, ppm, kind, facing):
    """A person-sized figure (a 1.0 m mannequin): legs, torso, head."""
    _rect(img, u - 0.12 * ppm, v - 0.45 * ppm, u - 0.02 * ppm, v, (60, 40, 30))
    _rect(img, u + 0.02 * ppm, v - 0.45 * ppm, u + 0.12 * ppm, v, (60, 40, 30))
    _rect(img, u - 0.16 * ppm, v - 0.85 * ppm, u + 0.16 * ppm, v - 0.43 * ppm, (170, 90, 30))
    _disc(img, u, v - 0.93 * ppm, 0.08 * ppm, (120, 160, 210))


_SPRITES = {"light": _light, "stop": _stop, "pedestrian": _pedestrian}


# --- compiled per-frame kernels (no GIL: the camera renders on a thread beside the physics) --------
@njit(cache=True, nogil=True)
def _wall_geometry(ranges, near, direction, inverse, limit, focal_height):
    """Per column: the wall's distance along the column's floor line (float64), whether it is
    within ``limit``, and the image rows of its base (the homography's inverse, as
    Homography.to_image: NaN behind the horizon) and its top (``focal_height`` / depth above).
    The base's row may differ from numpy's in the last bit (numpy's matrix product sums through
    BLAS); the outlines are rounded to 1/16 px, so the frames are the same."""
    w = ranges.size
    dist = np.empty(w)
    hit = np.empty(w, dtype=np.bool_)
    v_base = np.empty(w)
    v_top = np.empty(w)
    m = inverse
    for k in range(w):
        r = np.float64(ranges[k])
        dist[k] = r
        hit[k] = r < limit
        bx = near[k, 0] + r * direction[k, 0]  # car frame
        by = near[k, 1] + r * direction[k, 1]
        den = (bx * m[2, 0] + by * m[2, 1]) + m[2, 2]
        vb = ((bx * m[1, 0] + by * m[1, 1]) + m[1, 2]) / den if den > 0 else np.nan
        v_base[k] = vb
        v_top[k] = vb - focal_height / max(bx, 0.05)
    return dist, hit, v_base, v_top


@njit(cache=True, nogil=True)
def _wall_outlines(v_top, v_base, hit):
    """The wall polygons in cv2.fillPoly's 1/16-pixel units: one per run of columns whose base is
    on screen, along the tops and back along the bases, rounded half to even like np.round.
    Returns (points (N, 1, 2) int32, run boundaries into points)."""
    w = v_base.size
    ok = np.zeros(w, dtype=np.bool_)
    for k in range(w):
        vb = v_base[k]
        ok[k] = hit[k] and np.isfinite(vb) and vb >= 0.0
    runs = 0
    total = 0
    k = 0
    while k < w:
        if ok[k]:
            a = k
            while k < w and ok[k]:
                k += 1
            runs += 1
            total += 2 * (k - a + 1)
        else:
            k += 1
    pts = np.empty((total, 1, 2), dtype=np.int32)
    starts = np.empty(runs + 1, dtype=np.int64)
    starts[0] = 0
    p = 0
    r = 0
    k = 0
    hmax = float(HEIGHT)
    while k < w:
        if not ok[k]:
            k += 1
            continue
        a = k
        while k < w and ok[k]:
            k += 1
        b = k
        m = b - a
        for j in range(m + 1):
            col = a + j if j < m else b - 1
            pts[p + j, 0, 0] = np.int32(np.rint((a + j - 0.5) * 16.0))
            pts[p + j, 0, 1] = np.int32(np.rint(min(max(v_top[col], -1.0), hmax) * 16.0))
            q = p + 2 * m + 1 - j
            pts[q, 0, 0] = np.int32(np.rint((a + j - 0.5) * 16.0))
            pts[q, 0, 1] = np.int32(np.rint(min(max(v_base[col], -1.0), hmax) * 16.0))
        p += 2 * (m + 1)
        r += 1
        starts[r] = p
    return pts, starts


@njit(cache=True, nogil=True, inline="always")
def _mean(p, q):
    """Per byte, the mean of two packed BGRA pixels rounded down (no byte carries into the next)."""
    return (p & q) + ((p ^ q) >> np.uint32(1) & np.uint32(0x7F7F7F7F))


@njit(cache=True, nogil=True)
def _upsample(src, dst, row_step):
    """Fill ``dst`` (rows x W packed BGRA) from samples at every other column of each row
    (``row_step`` 1) or of every other row (2; the sample rows are dst's even rows and one more
    below): a sample where there is one, the mean of its two or four neighbours between them."""
    h, w = dst.shape
    half = w // 2
    tmp = np.empty(src.shape[1], dtype=np.uint32)
    for r in range(h):
        if row_step == 1 or r % 2 == 0:
            s = src[r // row_step]
        else:
            s0, s1 = src[r // 2], src[r // 2 + 1]
            for j in range(src.shape[1]):
                tmp[j] = _mean(s0[j], s1[j])
            s = tmp
        d = dst[r]
        for j in range(half):
            d[2 * j] = s[j]
            d[2 * j + 1] = _mean(s[j], s[j + 1])
        if w % 2:
            d[w - 1] = s[half]


@njit(cache=True, nogil=True, inline="always")
def _exposed(pixel, noise, gain, offset):
    """One byte of :func:`_expose`, written once for it and :func:`_expose_in_place`."""
    v = np.float32(pixel) * gain + (np.float32(noise) + offset)
    return np.uint8(np.int32(min(max(v, np.float32(0.0)), np.float32(255.0))))


@njit(cache=True, nogil=True)
def _expose(src, noise, dst, gain, offset):
    """``dst = trunc(clip(src * gain + (noise + offset), 0, 255))`` per byte, in float32 (exact:
    the same as numpy's float32 arithmetic in this order; ``offset`` carries the brightness
    offset and the 0.5 that makes the truncation a rounding). No fastmath: a fused multiply-add
    would round differently from the formula."""
    for i in range(src.size):
        dst[i] = _exposed(src[i], noise[i], gain, offset)


@njit(cache=True, nogil=True)
def _expose_in_place(img, noise, gain, offset):
    """:func:`_expose` with ``img`` as source and destination: written as one array, as LLVM
    vectorises the loop only when the source and destination cannot overlap (2.5x)."""
    for i in range(img.size):
        img[i] = _exposed(img[i], noise[i], gain, offset)


@njit(cache=True, nogil=True, inline="always")
def _copy(dst, src, a, b):
    d, s = dst[a:b], src[a:b]
    for j in range(b - a):  # from 0: numba then knows the index is not negative and vectorizes
        d[j] = s[j]


@njit(cache=True, nogil=True, inline="always")
def _tdiv(a, b):
    """C's integer division (truncated towards zero), which OpenCV's drawing code uses."""
    q = abs(a) // abs(b)
    return -q if (a < 0) != (b < 0) else q


@njit(cache=True, nogil=True)
def _clip_segment(w, h, x1, y1, x2, y2):
    """cv2.clipLine's integer rule for a w x h image: (inside, the clipped end points)."""
    right, bottom = w - 1, h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            e = 0 if c1 < 8 else bottom
            x1 += _tdiv((e - y1) * (x2 - x1), y2 - y1)
            y1 = e
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            e = 0 if c2 < 8 else bottom
            x2 += _tdiv((e - y2) * (x2 - x1), y2 - y1)
            y2 = e
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                e = 0 if c1 == 1 else right
                y1 += _tdiv((e - x1) * (y2 - y1), x2 - x1)
                x1 = e
                c1 = 0
            if c2:
                e = 0 if c2 == 1 else right
                y2 += _tdiv((e - x2) * (y2 - y1), x2 - x1)
                x2 = e
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@njit(cache=True, nogil=True, inline="always")
def _put(flat, colors, x, y):
    flat[y, 3 * x] = colors[3 * x]
    flat[y, 3 * x + 1] = colors[3 * x + 1]
    flat[y, 3 * x + 2] = colors[3 * x + 2]


@njit(cache=True, nogil=True, inline="always")
def _segment(flat, colors, w, h, x1, y1, x2, y2):
    """The pixels cv2.line's 8-connected Bresenham walk (LineIterator, left to right) sets between
    two pixel centres, each painted its column's colour."""
    if not (0 <= x1 < w and 0 <= x2 < w and 0 <= y1 < h and 0 <= y2 < h):
        inside, x1, y1, x2, y2 = _clip_segment(w, h, x1, y1, x2, y2)
        if not inside:
            return
    dx, dy = x2 - x1, y2 - y1
    if dx < 0:
        x1, y1, dx, dy = x2, y2, -dx, -dy
    sy = 1
    if dy < 0:
        dy, sy = -dy, -1
    if dy > dx:  # y the major axis
        dx, dy = dy, dx
        mx, my, nx, ny = 0, sy, 1, 0
    else:
        mx, my, nx, ny = 1, 0, 0, sy
    err = dx - 2 * dy
    x, y = x1, y1
    for _ in range(dx + 1):
        _put(flat, colors, x, y)
        if err < 0:
            err += 2 * dx - 2 * dy
            x += mx + nx
            y += my + ny
        else:
            err -= 2 * dy
            x += mx
            y += my


@njit(cache=True, nogil=True)
def _fill_walls(img, pts, starts, dist, v_base, hit):
    """The wall faces, shaded by each column's distance, then the skirting line: the pixels
    ``cv2.fillPoly(mask, polygons, 1, cv2.LINE_8, shift=4)`` sets for the outlines ``pts`` (runs
    split by ``starts``) painted straight into ``img``, with no mask to clear, fill and scan.

    OpenCV's rule, stated again: every edge's end points rounded to pixels are joined by the
    8-connected line (clipped to the image), and each row y is filled between consecutive edge
    crossings in x order, from ceil to floor of their 16.16 fixed-point x, an edge from its upper
    end row (inclusive) to its lower (exclusive), its start moved along itself where the line was
    clipped. A pixel's colour is its column's, so painting in any order gives the mask's paint.
    Returns the first row painted (``h``: none)."""
    h, w = img.shape[0], img.shape[1]
    flat = img.reshape(h, 3 * w)
    colors = np.empty(3 * w, dtype=np.uint8)
    for c in range(w):
        shade = min(max(1.0 - 0.045 * dist[c], 0.45), 1.0)
        for ch in range(3):
            colors[3 * c + ch] = np.uint8(int(WALL_FACE_BGR[ch] * shade))
    one = np.int64(1) << 16
    top = h  # the first row painted
    n = pts.shape[0]
    ey0 = np.empty(n, dtype=np.int64)
    ey1 = np.empty(n, dtype=np.int64)
    ex = np.empty(n, dtype=np.int64)
    edx = np.empty(n, dtype=np.int64)
    total = 0
    for s in range(starts.size - 1):
        a, b = starts[s], starts[s + 1]
        px0 = np.int64(pts[b - 1, 0, 0]) << 12
        py0 = (np.int64(pts[b - 1, 0, 1]) + 8) >> 4
        for i in range(a, b):
            px1 = np.int64(pts[i, 0, 0]) << 12
            py1 = (np.int64(pts[i, 0, 1]) + 8) >> 4
            top = min(top, max(py1, 0))  # every outline and span row is some vertex's or below
            tx0, ty0 = (px0 + (one >> 1)) >> 16, py0
            tx1, ty1 = (px1 + (one >> 1)) >> 16, py1
            _segment(flat, colors, w, h, tx0, ty0, tx1, ty1)
            cy0, cy1 = py0, py1
            if not (0 <= tx0 < w and 0 <= tx1 < w and 0 <= ty0 < h and 0 <= ty1 < h):
                _, tx0, ty0, tx1, ty1 = _clip_segment(w, h, tx0, ty0, tx1, ty1)
                if ty0 != ty1:
                    cy0, cy1 = ty0, ty1
            cx0, cx1 = tx0 << 16, tx1 << 16
            if py0 != py1:
                d = _tdiv(cx1 - cx0, cy1 - cy0)
                edx[total] = d
                if py0 < py1:
                    ey0[total], ey1[total] = py0, py1
                    ex[total] = cx0 + (py0 - cy0) * d
                else:
                    ey0[total], ey1[total] = py1, py0
                    ex[total] = cx1 + (py1 - cy1) * d
                total += 1
            px0, py0 = px1, py1
    if total >= 2:
        y_min, y_max = ey0[0], ey1[0]
        x_min = x_max = ex[0]
        for k in range(total):
            x1 = ex[k] + (ey1[k] - ey0[k]) * edx[k]
            y_min, y_max = min(y_min, ey0[k]), max(y_max, ey1[k])
            x_min, x_max = min(x_min, ex[k], x1), max(x_max, ex[k], x1)
        if not (y_max < 0 or y_min >= h or x_max < 0 or x_min >= (np.int64(w) << 16)):
            order = np.argsort(ey0[:total], kind="mergesort")
            act = np.empty(total, dtype=np.int64)  # the active edges, kept in x order
            na = 0
            nxt = 0
            for y in range(ey0[order[0]], min(y_max, h)):
                k = 0
                for j in range(na):  # drop the edges whose lower end is this row
                    if ey1[act[j]] != y:
                        act[k] = act[j]
                        k += 1
                na = k
                while nxt < total and ey0[order[nxt]] == y:  # add those whose upper end is
                    act[na] = order[nxt]
                    na += 1
                    nxt += 1
                for j in range(1, na):  # insertion sort by x (the list is nearly sorted)
                    e = act[j]
                    q = j - 1
                    while q >= 0 and ex[act[q]] > ex[e]:
                        act[q + 1] = act[q]
                        q -= 1
                    act[q + 1] = e
                if y >= 0:
                    row = flat[y]
                    for j in range(0, na - 1, 2):
                        x1 = (ex[act[j]] + one - 1) >> 16
                        x2 = ex[act[j + 1]] >> 16
                        if x1 < w and x2 >= 0:
                            x1, x2 = max(x1, 0), min(x2, w - 1)
                            _copy(row, colors, 3 * x1, 3 * x2 + 3)
                for j in range(na - na % 2):
                    ex[act[j]] += edx[act[j]]
    for c in range(w):
        vb = v_base[c]
        if hit[c] and np.isfinite(vb) and vb >= 0.0:
            row_i = min(max(int(np.rint(vb)), 0), h - 1)
            img[row_i, c, 0] = 40
            img[row_i, c, 1] = 40
            img[row_i, c, 2] = 42
            top = min(top, row_i)
    return top
