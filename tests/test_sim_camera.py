"""The camera renders the floor through the course homography; billboards and degradations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sim.camera import HEIGHT, WIDTH, Billboard, Camera, CameraParams
from sim.testing import box_world
from sim.world import load_world
from skills.homography import Homography

CLEAN = CameraParams(noise_std=0.0, gain_std=0.0, bias_std=0.0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return load_world(box_world(tmp_path_factory.mktemp("cam"), size=(12.0, 12.0), start=(3.0, 6.0, 0.0)))


@pytest.mark.parametrize("params, worst", [
    (replace(CLEAN, floor_lod=False), 0.02),  # every pixel from the full texture: within a texel
    # The floor's levels of detail (the default): 1-3 m ahead partly from the half-resolution
    # texture, whose texels average positions (rounded to a level); within 1.5 of its 0.04 m texels.
    (CLEAN, 0.03),
])
def test_ground_point_at_pixel_maps_back_through_the_course_homography(tmp_path, params, worst):
    """Paint a texture whose colours encode each texel's position, render it, decode the ground
    point seen at pixels 1-3 m ahead and compare with what the course homography says."""
    world = load_world(box_world(tmp_path, size=(9.0, 9.0), start=(3.0, 4.5, 0.0)))
    cam = Camera(world, params)
    rows, cols = cam.texture.shape[:2]
    assert rows <= 512 and cols <= 512
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    # Low 8 bits of column and row; the high bits in channel 2 as multiples of 64, so a pixel that
    # blends across a wrap (255 -> 0) shows a channel-2 value off that grid and is skipped.
    cam.texture = np.dstack([j % 256, i % 256, 128 * (j // 256) + 64 * (i // 256)]).astype(np.uint8)
    pose = (3.1, 4.4, 0.4)
    img = cam.render(*pose).astype(int)
    h = Homography.course()
    c, s = math.cos(pose[2]), math.sin(pose[2])
    errors = []
    for v in range(150, HEIGHT, 2):
        for u in range(0, WIDTH, 5):
            gx, gy = h.to_ground(np.array([[u, v]]))[0]
            if not (1.0 <= math.hypot(gx, gy) <= 3.0):
                continue
            b, g, hi = img[v, u]
            if hi % 64 or min(b, g) < 4 or max(b, g) > 251:
                continue
            jj, ii = b + 256 * (hi // 128), g + 256 * ((hi % 128) // 64)
            wx, wy = cam._x0 + (jj + 0.5) * cam.p.texture_res, cam._y1 - (ii + 0.5) * cam.p.texture_res
            ex, ey = pose[0] + c * gx - s * gy, pose[1] + s * gx + c * gy
            errors.append(math.hypot(wx - ex, wy - ey))
    assert len(errors) > 1000
    assert max(errors) <= worst
    assert np.median(errors) <= 0.01


def test_line_on_the_floor_appears_where_the_homography_puts_it(tmp_path):
    lane = np.array([[0.6, 6.5], [12.4, 6.5]])  # a tape line 0.5 m left of the car
    world = load_world(box_world(tmp_path, size=(12.0, 12.0), start=(3.0, 6.0, 0.0), lane=lane))
    cam = Camera(world, CLEAN)
    img = cam.render(3.0, 6.0, 0.0)
    h = Homography.course()
    for d in (1.0, 1.5, 2.0):
        u, v = h.to_image(np.array([[d, 0.5]]))[0]
        pix = img[int(round(v)), int(round(u))].astype(int)
        assert tuple(pix) == pytest.approx(world.line_bgr, abs=40), (d, pix)
        off = h.to_image(np.array([[d, 0.0]]))[0]
        assert tuple(img[int(round(off[1])), int(round(off[0]))]) == world.floor_bgr


def test_billboards_show_state_and_face(world):
    cam = Camera(world, CLEAN)
    red = cam.render(3.0, 6.0, 0.0, [Billboard("light_red", 5.0, 6.0, math.pi)])
    green = cam.render(3.0, 6.0, 0.0, [Billboard("light_green", 5.0, 6.0, math.pi)])
    back = cam.render(3.0, 6.0, 0.0, [Billboard("light_red", 5.0, 6.0, 0.0)])

    def reddish(img):
        b, g, r = (img[..., k].astype(int) for k in range(3))
        return int(((r > 200) & (g < 80) & (b < 80)).sum())

    def greenish(img):
        b, g, r = (img[..., k].astype(int) for k in range(3))
        return int(((g > 200) & (r < 120)).sum())

    assert reddish(red) > 20 and greenish(red) == 0
    assert greenish(green) > 20 and reddish(green) == 0
    assert reddish(back) == 0  # its back is dark
    sign = cam.render(3.0, 6.0, 0.0, [Billboard("stop_sign", 4.5, 5.5, math.pi)])
    assert int(((sign[..., 2] > 150) & (sign[..., 1] < 60)).sum()) > 100
    # Nearer objects are bigger: a pedestrian at 1.5 m covers more pixels than at 4 m.
    plain = cam.render(3.0, 6.0, 0.0)
    near = (cam.render(3.0, 6.0, 0.0, [Billboard("pedestrian", 4.5, 6.0)]) != plain).any(axis=2).sum()
    far = (cam.render(3.0, 6.0, 0.0, [Billboard("pedestrian", 7.0, 6.0)]) != plain).any(axis=2).sum()
    assert near > 3 * far > 0


def test_walls_hide_billboards(tmp_path):
    world = load_world(box_world(tmp_path, size=(4.0, 4.0), start=(1.0, 2.5, 0.0)))
    from skills.raycast import RayCaster
    cam = Camera(world, CLEAN, caster=RayCaster(world.map, 10.0))
    plain = cam.render(1.0, 2.5, 0.0)
    behind = cam.render(1.0, 2.5, 0.0, [Billboard("pedestrian", 6.0, 2.5)])  # outside the room
    assert np.array_equal(plain, behind)


def test_noise_and_blur_are_seeded_options(world):
    noisy = Camera(world, CameraParams(noise_std=4.0, gain_std=0.1, blur_sigma=1.0), seed=5)
    a = noisy.render(3.0, 6.0, 0.0, rng=np.random.default_rng(1))
    b = noisy.render(3.0, 6.0, 0.0, rng=np.random.default_rng(1))
    clean = Camera(world, CLEAN).render(3.0, 6.0, 0.0)
    assert a.shape == (HEIGHT, WIDTH, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert 1.0 < np.abs(a.astype(int) - clean.astype(int)).mean() < 40


def test_walls_stand_where_the_floor_meets_them(tmp_path):
    """A wall 3 m ahead: below its base the floor, above it the wall, the base row where the
    homography puts the floor point at the wall."""
    from sim.camera import WALL_FACE_BGR
    from skills.raycast import RayCaster

    world = load_world(box_world(tmp_path, size=(4.0, 6.0), start=(1.5, 3.5, 0.0)))  # wall at x = 4.5
    cam = Camera(world, CLEAN, caster=RayCaster(world.map, 10.0))
    img = cam.render(1.5, 3.5, 0.0).astype(int)
    h = Homography.course()
    for lateral in (-0.4, 0.0, 0.4):
        u, v = h.to_image(np.array([[3.0, lateral]]))[0]
        col = int(round(u))
        gx = h.to_ground(np.array([[col, v]]))[0]
        u2, v_base = h.to_image(np.array([[3.0, gx[1]]]))[0]
        below, above = img[int(v_base) + 3, col], img[int(v_base) - 3, col]
        assert tuple(below) == world.floor_bgr
        assert all(0.6 * w <= a <= w for a, w in zip(above, WALL_FACE_BGR, strict=True)), above
    # Without a caster (no map knowledge) there are no upright walls.
    plain = Camera(world, CLEAN).render(1.5, 3.5, 0.0)
    assert not np.array_equal(plain, img.astype(np.uint8))


def test_a_repeated_pose_gives_the_frame_a_fresh_camera_draws(world):
    """The floor and walls of the last pose are reused when the car has not moved: the frame must
    be the one an uncached camera renders, billboards and noise still per frame, and a new
    texture must not show the old floor."""
    from sim.camera import Exposure
    from skills.raycast import RayCaster

    caster = RayCaster(world.map, 10.0)
    cam = Camera(world, caster=caster, seed=1)
    still, moved = (3.0, 6.0, 0.1), (3.2, 6.1, 0.15)
    bb = [Billboard("stop_sign", 6.0, 6.0, math.pi)]
    ex = Exposure(1.05, -2.0, 3)
    frames = [cam.render(*pose, billboards=b, exposure=ex) for pose, b in
              [(still, ()), (still, bb), (moved, ()), (still, ())]]
    for (pose, b), got in zip([(still, ()), (still, bb), (moved, ()), (still, ())], frames, strict=True):
        fresh = Camera(world, caster=caster, seed=1).render(*pose, billboards=b, exposure=ex)
        assert np.array_equal(got, fresh)
    assert not np.array_equal(frames[0], frames[1])  # the sign is drawn on the reused floor
    frames[0][:] = 0  # the caller owns its frame: scribbling on it leaves the cache alone
    assert np.array_equal(cam.render(*still, exposure=ex), frames[3])
    cam.texture = np.full_like(cam.texture, 200)
    assert not np.array_equal(cam.render(*still, exposure=ex), frames[3])
