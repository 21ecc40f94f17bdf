"""The simulated LiDAR against analytic distances in a box world, with and without a pedestrian."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.lidar import Lidar, LidarParams
from sim.testing import box_world
from sim.world import load_world

ROOM = (6.0, 4.0)  # free floor [0.5, 6.5] x [0.5, 4.5]


def _box_ranges(ox, oy, theta, x0=0.5, x1=6.5, y0=0.5, y1=4.5):
    c, s = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x1 - ox) / c, np.where(c < 0, (x0 - ox) / c, np.inf))
        ty = np.where(s > 0, (y1 - oy) / s, np.where(s < 0, (y0 - oy) / s, np.inf))
    return np.minimum(tx, ty)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return load_world(box_world(tmp_path_factory.mktemp("room"), size=ROOM, start=(2.0, 2.0, 0.0)))


@pytest.mark.parametrize("pose", [(2.0, 2.0, 0.0), (3.3, 1.7, 0.7), (5.2, 3.9, -2.5)])
def test_ranges_match_the_box(room, pose):
    p = LidarParams(noise_std=0.0)
    lidar = Lidar(room.map, p)
    ranges = lidar.scan(*pose)
    assert ranges.shape == (1081,) and ranges.dtype == np.float32
    ox, oy = lidar.origin(*pose)
    theta = pose[2] + p.angle_min + p.angle_increment * np.arange(p.beams)
    expected = _box_ranges(ox, oy, theta)
    assert np.abs(ranges - expected).max() < 0.005
    assert p.angle_increment * (p.beams - 1) == pytest.approx(math.radians(270))


def test_noise_is_small_and_seeded(room):
    lidar = Lidar(room.map, LidarParams(noise_std=0.01))
    a = lidar.scan(2.0, 2.0, 0.0, rng=np.random.default_rng(3))
    b = lidar.scan(2.0, 2.0, 0.0, rng=np.random.default_rng(3))
    clean = Lidar(room.map, LidarParams(noise_std=0.0)).scan(2.0, 2.0, 0.0)
    assert np.array_equal(a, b)
    assert 0.005 < float(np.std(a - clean)) < 0.015


def test_pedestrian_circle_shadows_the_wall(room):
    lidar = Lidar(room.map, LidarParams(noise_std=0.0))
    ranges = lidar.scan(2.0, 2.0, 0.0, [(4.27, 2.0, 0.25)])
    mid = 540  # straight ahead
    assert ranges[mid] == pytest.approx(4.27 - 2.27 - 0.25, abs=1e-4)
    # A beam that grazes past the circle still sees the wall.
    side = lidar.scan(2.0, 2.0, 0.0, [(4.27, 3.0, 0.25)])
    assert side[mid] == pytest.approx(6.5 - 2.27, abs=0.005)


def test_no_return_is_inf(tmp_path):
    world = load_world(box_world(tmp_path, size=(30.0, 4.0), start=(2.0, 2.0, 0.0)))
    ranges = Lidar(world.map, LidarParams(noise_std=0.0, max_range=10.0)).scan(2.0, 2.0, 0.0)
    assert np.isinf(ranges[540]) and np.isfinite(ranges[0])


def test_a_repeated_pose_gives_the_scan_a_fresh_lidar_casts(room):
    """The map cast of the last pose is reused while the car stands still; pedestrians and noise
    are still per scan, and nothing written to a returned scan leaks into the next."""
    lidar = Lidar(room.map, LidarParams(noise_std=0.01))
    ped = [(4.27, 2.0, 0.25)]
    poses = [((2.0, 2.0, 0.0), ()), ((2.0, 2.0, 0.0), ped), ((3.3, 1.7, 0.7), ()), ((2.0, 2.0, 0.0), ())]
    for k, (pose, circles) in enumerate(poses):
        got = lidar.scan(*pose, circles, rng=np.random.default_rng(k))
        fresh = Lidar(room.map, LidarParams(noise_std=0.01)).scan(*pose, circles, rng=np.random.default_rng(k))
        assert np.array_equal(got, fresh)
        got[:] = 0


def _array_scan(lidar: Lidar, x, y, yaw, circles, rng):
    """The scan as array operations, as sim.lidar computed it before its compiled pass (frozen):
    runs are compared sample for sample across versions, so the compiled scan must equal it."""
    p = lidar.p
    ox, oy = lidar.origin(x, y, yaw)
    theta = yaw + lidar._rel
    ranges = lidar.caster.cast(ox, oy, theta).astype(np.float64)
    if circles:
        dx, dy = np.cos(theta), np.sin(theta)
        for cx, cy, r in circles:
            if math.hypot(cx - ox, cy - oy) - r > p.max_range:
                continue
            ocx, ocy = ox - cx, oy - cy
            b = ocx * dx + ocy * dy
            c = ocx * ocx + ocy * ocy - r * r
            disc = b * b - c
            with np.errstate(invalid="ignore"):
                t = -b - np.sqrt(disc)
            hit = (disc >= 0) & (t > 0)
            ranges = np.where(hit & (t < ranges), t, ranges)
    far = ranges >= p.max_range - 1e-6
    if rng is not None and p.noise_std > 0:
        ranges = ranges + rng.normal(0.0, p.noise_std, ranges.shape)
    ranges = np.maximum(ranges, p.min_range)
    ranges[far] = np.inf
    return ranges.astype(np.float32)


@pytest.mark.parametrize("noise_std", [0.0, 0.01])
def test_scan_equals_the_array_version_bit_for_bit(noise_std):
    """Along the city's lane, with two pedestrians near and far, and one behind a wall."""
    from sim.world import resolve_world

    world = load_world(resolve_world("city"))
    lidar = Lidar(world.map, LidarParams(noise_std=noise_std))
    lane = world.lane
    rng_poses = np.random.default_rng(7)
    for k in range(0, len(lane) - 1, max(1, len(lane) // 60)):
        (x, y), (x2, y2) = lane[k], lane[k + 1]
        yaw = math.atan2(y2 - y, x2 - x) + rng_poses.normal(0, 0.2)
        circles = [(x + 1.5 * math.cos(yaw), y + 1.5 * math.sin(yaw), 0.25), (x - 3.0, y + 2.0, 0.3),
                   (x + 40.0, y, 0.25)][: k % 4]
        got = lidar.scan(x, y, yaw, circles, np.random.default_rng(k))
        want = _array_scan(lidar, x, y, yaw, circles, np.random.default_rng(k))
        assert got.dtype == np.float32 and got.tobytes() == want.tobytes(), k
