"""The faster camera renders the very bytes the camera rendered before it was made faster.

Runs are compared sample for sample across versions and the track mission's lap times depend on
these images, so ``_Reference`` below is a frozen copy of the per-frame code as it was (numpy wall
polygons, per-billboard casts, three fresh OpenCV arrays for exposure and noise, a copied cache):
every frame along the city lane, with billboards, exposure and noise, must equal it exactly.
Two changes of the frames were made on purpose since (docs/benchmarks.md, issue 12: the camera's
render made cheaper): the floor's levels of detail (floor_lod=True, the default), bounded below and in
test_sim_camera.py, while the reference samples every floor pixel from the full texture (the
camera's exact mode, ``_exact``, floor_lod=False); and the sensor noise added with the exposure
in one pass, before the clipping, which ``_ref_degrade`` states in numpy.
"""

from __future__ import annotations

import copy
import math

import cv2
import numpy as np
import pytest

from sim.camera import _SPRITES, HEIGHT, WALL_FACE_BGR, Billboard, Camera, CameraParams, Exposure
from sim.engine import SimConfig, Simulation
from sim.world import load_world, resolve_world
from skills.raycast import RayCaster
from skills.trajectory import offset_polyline


def _exact(**kw) -> CameraParams:
    return CameraParams(floor_lod=False, **kw)


class _Reference(Camera):
    """The pre-speed-up render, kept verbatim (only the names of the hooks differ)."""

    def render(self, x, y, yaw, billboards=(), rng=None, exposure=None):
        if exposure is None and rng is not None:
            exposure = self.draw_exposure(rng)
        img = self._ref_floor_and_walls(x, y, yaw)
        self._ref_draw_billboards(img, x, y, yaw, billboards)
        if exposure is not None:
            img = self._ref_degrade(img, exposure)
        return img

    def _ref_floor_and_walls(self, x, y, yaw):
        key = (x, y, yaw)
        if self._static is not None and self._static[0] == key:
            return self._static[1].copy()
        c, s = math.cos(yaw), math.sin(yaw)
        r = self.p.texture_res
        car_to_world = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
        world_to_tex = np.array([[1 / r, 0.0, -self._x0 / r - 0.5], [0.0, -1 / r, self._y1 / r - 0.5], [0, 0, 1]])
        v0 = self._v0
        shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
        m = world_to_tex @ car_to_world @ self.h.matrix @ shift
        img = self._background.copy()
        floor = img[v0:]
        cv2.warpPerspective(self._texture_bgra, m, (img.shape[1], HEIGHT - v0), dst=self._floor_bgra,
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(70, 72, 75, 255))
        cv2.cvtColor(self._floor_bgra, cv2.COLOR_BGRA2BGR, dst=floor)
        cv2.copyTo(self._background[v0:], self._not_floor, floor)
        self._ref_draw_walls(img, x, y, yaw)
        self._static = (key, img.copy())
        return img

    def _ref_draw_walls(self, img, x, y, yaw):
        if self.caster is None:
            return
        c, s = math.cos(yaw), math.sin(yaw)
        n, d = self._col_near, self._col_dir
        ox, oy = x + c * n[:, 0] - s * n[:, 1], y + s * n[:, 0] + c * n[:, 1]
        theta = yaw + np.arctan2(d[:, 1], d[:, 0])
        limit = self.caster.max_range - 1e-3
        dist = self.caster.cast(ox, oy, theta).astype(np.float64)
        hit = dist < limit
        if not hit.any():
            return
        base = n + dist[:, None] * d
        v_base = self.h.to_image(base)[:, 1]
        depth = np.maximum(base[:, 0], 0.05)
        v_top = v_base - self.focal * self.world.wall_height / depth
        v_base = np.where(hit & np.isfinite(v_base), v_base, -1.0)
        wall = np.zeros(img.shape[:2], dtype=np.uint8)
        ok = v_base >= 0
        edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
        polys = []
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            u = np.arange(a, b + 1, dtype=np.float64)
            top = np.clip(np.r_[v_top[a:b], v_top[b - 1]], -1.0, HEIGHT)
            bot = np.clip(np.r_[v_base[a:b], v_base[b - 1]], -1.0, HEIGHT)
            outline = np.r_[np.column_stack([u - 0.5, top]), np.column_stack([u - 0.5, bot])[::-1]]
            polys.append(np.round(outline * 16).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillPoly(wall, polys, 1, cv2.LINE_8, shift=4)
        shade = np.clip(1.0 - 0.045 * dist, 0.45, 1.0)
        colors = (np.array(WALL_FACE_BGR, dtype=np.float64)[None, :] * shade[:, None]).astype(np.uint8)
        faces = cv2.repeat(colors[None, :, :], HEIGHT, 1)
        cv2.copyTo(faces, wall, img)
        base_rows = np.clip(np.round(v_base).astype(int), 0, HEIGHT - 1)
        cols = np.flatnonzero(hit & (v_base >= 0))
        img[base_rows[cols], cols] = (40, 40, 42)

    def _ref_draw_billboards(self, img, x, y, yaw, billboards):
        c, s = math.cos(yaw), math.sin(yaw)
        items = []
        for b in billboards:
            dx, dy = b.x - x, b.y - y
            fx, fy = c * dx + s * dy, -s * dx + c * dy
            dist = math.hypot(dx, dy)
            if fx < 0.25 or dist > self.p.max_view:
                continue
            if self.caster is not None:
                free = float(self.caster.cast(x, y, math.atan2(dy, dx)))
                if free < dist - 0.2:
                    continue
            items.append((fx, fy, dist, b))
        for fx, fy, _, b in sorted(items, key=lambda it: -it[2]):
            uv = self.h.to_image(np.array([[fx, fy]]))[0]
            if not np.isfinite(uv).all():
                continue
            facing = math.cos(b.yaw) * (x - b.x) + math.sin(b.yaw) * (y - b.y) > 0
            _SPRITES[b.kind.split("_")[0]](img, float(uv[0]), float(uv[1]), self.focal / fx, b.kind, facing)

    def _ref_degrade(self, img, exposure):
        p = self.p
        gain, bias = exposure.gain, exposure.bias
        if p.blur_sigma > 0:
            if gain != 1.0 or bias != 0.0:
                img = cv2.convertScaleAbs(img, alpha=gain, beta=bias)
            img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma)
        if exposure.noise >= 0:
            # The sensor model since the exposure and noise became one pass (issue 12): the noise is
            # added before the clipping, after the exposure (or the blur), rounded half up.
            if p.blur_sigma > 0:
                gain, bias = 1.0, 0.0
            v = img.astype(np.float32) * np.float32(gain) + (self._noise[exposure.noise].astype(np.float32)
                                                            + np.float32(bias + 0.5))
            return np.clip(v, 0, 255).astype(np.uint8)
        if p.blur_sigma <= 0 and (gain != 1.0 or bias != 0.0):
            img = cv2.convertScaleAbs(img, alpha=gain, beta=bias)
        return img


@pytest.fixture(scope="module")
def city():
    world = load_world(resolve_world("city"))
    sim = Simulation(world, SimConfig(seed=0, camera_enabled=False))
    return world, sim, RayCaster(world.map, CameraParams().wall_range)


def lane_frames(world, sim, n: int, step: float = 0.85, stand_every: int = 0, start: float = 0.0):
    """Poses every ``step`` metres from ``start`` along the lane a lane follower drives, with the engine's
    billboards (lights change, pedestrians walk) at 30 Hz; every ``stand_every``-th pose repeats."""
    line = offset_polyline(world.lane, 0.3175)
    seg = np.diff(line, axis=0)
    arc = np.r_[0.0, np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))]
    out = []
    k = 0
    for i in range(n):
        if stand_every and i % stand_every == stand_every - 1:
            pose = out[-1][:3]
        else:
            s = (start + k * step) % arc[-1]
            k += 1
            j = min(int(np.searchsorted(arc, s, side="right")) - 1, len(seg) - 1)
            yaw = math.atan2(seg[j, 1], seg[j, 0]) + 0.05 * math.sin(0.3 * i)  # a little weave
            pose = (float(np.interp(s, arc, line[:, 0])), float(np.interp(s, arc, line[:, 1])), yaw)
        sim.t = i / 30.0
        out.append((*pose, sim.billboards()))
    return out


def test_city_lane_frames_are_identical_to_the_reference(city):
    world, sim, caster = city
    new = Camera(world, _exact(), caster=caster, seed=0)
    ref = _Reference(world, _exact(), caster=caster, seed=0)
    rng_new, rng_ref = np.random.default_rng(7), np.random.default_rng(7)
    kept, copies = [], []
    drawn = 0
    for i, (x, y, yaw, bb) in enumerate(lane_frames(world, sim, 150, stand_every=7)):
        if i % 3 == 0:  # drawn by the renderer from an rng, as the engine does inline
            ex = new.draw_exposure(copy.deepcopy(rng_new))
            got, want = new.render(x, y, yaw, bb, rng=rng_new), ref.render(x, y, yaw, bb, rng=rng_ref)
        else:  # drawn by the caller, as the engine does for its render thread
            ex = new.draw_exposure(rng_new)
            assert ex == ref.draw_exposure(rng_ref)
            got, want = new.render(x, y, yaw, bb, exposure=ex), ref.render(x, y, yaw, bb, exposure=ex)
        assert got.dtype == np.uint8 and got.shape == want.shape and got.flags.c_contiguous
        assert np.array_equal(got, want), f"frame {i} at {(x, y, yaw)} differs"
        # The same pose again without sprites: the cached floor must not have kept them.
        bare = new.render(x, y, yaw, exposure=ex)
        assert np.array_equal(bare, ref.render(x, y, yaw, exposure=ex)), f"frame {i} without sprites differs"
        drawn += not np.array_equal(got, bare)
        kept.append(got)
        copies.append(got.copy())
    assert drawn > 20  # billboards were really on screen in many frames
    # Every frame handed out is its own array: later renders never write into an earlier one.
    assert len({id(k) for k in kept}) == len(kept)
    assert all(np.array_equal(k, c) for k, c in zip(kept, copies, strict=True))


@pytest.mark.parametrize("params", [
    _exact(),
    _exact(noise_std=0.0),
    _exact(noise_std=0.0, gain_std=0.0, bias_std=0.0),
    _exact(blur_sigma=1.0),
    _exact(blur_sigma=0.8, noise_std=0.0),
], ids=["default", "no-noise", "clean", "blur", "blur-no-noise"])
def test_every_kind_of_exposure_matches_the_reference(city, params):
    """Identity and saturating exposures, none at all, noise on and off, blur between exposure
    and noise; standing still (the cached floor) with and without sprites."""
    world, sim, caster = city
    new = Camera(world, params, caster=caster, seed=3)
    ref = _Reference(world, params, caster=caster, seed=3)
    noise = [-1] + list(range(len(new._noise)))
    exposures = [None, Exposure(), Exposure(1.0, 0.0, noise[-1]), Exposure(3.0, 120.0, noise[1 % len(noise)]),
                 Exposure(0.3, -60.0, -1), Exposure(1.0, 0.5, noise[-1]), Exposure(0.97, -2.5, noise[0]),
                 Exposure(-1.0, 300.0, -1)]
    frames = lane_frames(world, sim, 24, step=0.4, stand_every=3, start=20.0)  # a light in view
    for i, (x, y, yaw, bb) in enumerate(frames):
        ex = exposures[i % len(exposures)]
        sprites = bb if i % 2 else ()
        got, want = new.render(x, y, yaw, sprites, exposure=ex), ref.render(x, y, yaw, sprites, exposure=ex)
        assert np.array_equal(got, want), (i, ex)
        got[:] = 0  # the caller owns its frame: scribbling on it must not reach the cache
        assert np.array_equal(new.render(x, y, yaw, sprites, exposure=ex), want), (i, ex)


def test_no_caster_a_caster_that_sees_nothing_and_a_new_texture(city):
    world, sim, caster = city
    new, ref = Camera(world, _exact(), caster=caster, seed=1), _Reference(world, _exact(), caster=caster, seed=1)
    poses = lane_frames(world, sim, 6, step=1.0)
    for cam_caster in (None, RayCaster(world.map, 0.01), caster):
        new.caster = ref.caster = cam_caster
        new._static = ref._static = None  # the cached floor was drawn with the other caster
        for x, y, yaw, bb in poses:
            ex = Exposure(1.02, 1.0, 2)
            assert np.array_equal(new.render(x, y, yaw, bb, exposure=ex), ref.render(x, y, yaw, bb, exposure=ex))
    x, y, yaw, _ = poses[-1]
    assert np.array_equal(new.render(x, y, yaw), ref.render(x, y, yaw))
    tex = np.full_like(new.texture, 90)
    new.texture = ref.texture = tex  # while standing still: the cached floor must go
    sign = [Billboard("stop_sign", x + 2.0 * math.cos(yaw), y + 2.0 * math.sin(yaw), yaw + math.pi)]
    got = new.render(x, y, yaw, sign)
    assert np.array_equal(got, ref.render(x, y, yaw, sign))
    assert (got == 90).all(axis=2).mean() > 0.2


def test_billboards_at_the_edge_of_a_wall_are_culled_as_before(city):
    """Sprites just in front of, at and behind the wall a ray meets (the 0.2 m margin)."""
    world, sim, caster = city
    new, ref = Camera(world, _exact(), caster=caster, seed=2), _Reference(world, _exact(), caster=caster, seed=2)
    checked = 0
    for x, y, yaw, _ in lane_frames(world, sim, 40, step=2.9):
        for off in (-0.3, 0.0, 0.3):
            a = yaw + off
            free = float(caster.cast(x, y, a))
            if not 1.0 < free < 11.0:
                continue
            bb = [Billboard(kind, x + (free + m) * math.cos(a), y + (free + m) * math.sin(a), a + math.pi)
                  for kind, m in (("pedestrian", -0.1), ("light_red", 0.15), ("stop_sign", 0.25))]
            ex = Exposure(1.0, 0.0, 1)
            assert np.array_equal(new.render(x, y, yaw, bb, exposure=ex), ref.render(x, y, yaw, bb, exposure=ex))
            checked += 1
    assert checked > 10


def test_the_default_levels_of_detail_stay_close_to_the_exact_render(city):
    """The floor's levels of detail (floor_lod=True) change frames on purpose, but only by
    interpolation: near rows by a grey level or so, far rows (the half and quarter resolution
    texture) by a little more, nothing above the floor."""
    world, sim, caster = city
    clean = dict(noise_std=0.0, gain_std=0.0, bias_std=0.0)
    lod = Camera(world, CameraParams(floor_lod=True, **clean), caster=caster)
    exact = Camera(world, _exact(**clean), caster=caster)
    assert len(lod._bands) > 3 and len(exact._bands) == 1
    diffs = []
    for x, y, yaw, bb in lane_frames(world, sim, 40):
        d = np.abs(lod.render(x, y, yaw, bb).astype(np.int16) - exact.render(x, y, yaw, bb).astype(np.int16))
        diffs.append(d.max(axis=2))
    d = np.array(diffs)
    far, near = d[:, lod._v0:195], d[:, 212:]
    assert d.mean() < 0.3 and np.percentile(d, 99) <= 3 and not d[:, :lod._v0].any()
    assert far.mean() < 1.0 and np.percentile(far, 99) <= 20
    assert near.mean() < 0.2 and np.percentile(near, 99) <= 2


def test_the_walls_one_pass_paints_what_fillpoly_and_a_mask_paint_do():
    """``_fill_walls`` restates cv2.fillPoly's LINE_8 rule (Bresenham outlines, scanline spans in
    16.16 fixed point, clipping at the image's edges): random outlines, with tops above the image,
    bases below it, runs at both side edges, tall and flat walls, must paint exactly what OpenCV's
    fillPoly into a mask and the face colours copied through it paint."""
    from sim.camera import WIDTH, _fill_walls, _wall_outlines

    rng = np.random.default_rng(3)
    for k in range(120):
        kind = k % 4
        cols = np.arange(WIDTH)
        if kind == 0:  # anything, tops and bases off the image
            v_base = rng.uniform(-50, 500, WIDTH)
            v_top = v_base - rng.uniform(0, 400, WIDTH)
        elif kind == 1:  # smooth walls, as a corridor's
            v_base = 250 + 100 * np.sin(cols / rng.uniform(5, 100) + rng.uniform(0, 6))
            v_top = v_base - rng.uniform(20, 300) * (1 + 0.5 * np.cos(cols / 50))
        elif kind == 2:  # low walls a pixel or two tall
            v_base = rng.uniform(150, 400, WIDTH)
            v_top = v_base - rng.uniform(0, 5, WIDTH)
        else:  # steps between neighbouring columns
            v_base = np.repeat(rng.uniform(160, 380, WIDTH // 16 + 1), 16)[:WIDTH]
            v_top = np.repeat(rng.uniform(-30, 300, WIDTH // 8 + 1), 8)[:WIDTH]
        hit = rng.random(WIDTH) < (0.7 if kind == 0 else 0.97)
        v_base[rng.random(WIDTH) < 0.02] = np.nan
        dist = rng.uniform(0, 20, WIDTH)
        pts, starts = _wall_outlines(v_top, v_base, hit)
        img = np.full((HEIGHT, WIDTH, 3), 7, dtype=np.uint8)  # no wall colour or skirting is 7
        want = img.copy()
        if starts.size > 1:
            mask = np.zeros((HEIGHT, WIDTH), dtype=np.uint8)
            cv2.fillPoly(mask, [pts[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)], 1, cv2.LINE_8,
                         shift=4)
            shade = np.clip(1.0 - 0.045 * dist, 0.45, 1.0)
            colors = (np.array(WALL_FACE_BGR, dtype=np.float64)[None, :] * shade[:, None]).astype(np.uint8)
            want[mask > 0] = np.broadcast_to(colors, (HEIGHT, WIDTH, 3))[mask > 0]
            ok = hit & np.isfinite(v_base) & (v_base >= 0)
            want[np.clip(np.rint(v_base[ok]).astype(int), 0, HEIGHT - 1), cols[ok]] = (40, 40, 42)
        top = _fill_walls(img, pts, starts, dist, v_base, hit)
        assert np.array_equal(img, want), f"case {k} (kind {kind}) differs"
        # The first row it reports painting is the first that changed (the camera wipes the last
        # pose's walls above the floor from there).
        changed = np.flatnonzero((want != 7).any(axis=(1, 2)))
        assert top == (changed[0] if changed.size else HEIGHT), f"case {k}: top {top}"
