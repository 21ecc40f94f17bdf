"""Monte Carlo localization in a small asymmetric room, with scans from the ray caster."""

import math

import numpy as np
import pytest

from skills.localization import MCL, MCLConfig, beam_table
from skills.maps import OccupancyMap
from skills.raycast import RayCaster

RES = 0.05
N_RAYS = 181
ANGLE_MIN, ANGLE_INC = -0.75 * math.pi, 1.5 * math.pi / (N_RAYS - 1)


def room():
    """10 m x 8 m with an off-centre pillar and a notch, so no pose looks like another."""
    occ = np.zeros((160, 200), dtype=bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    occ[40:60, 120:130] = True  # pillar
    occ[120:160, 30:40] = True  # notch from the top wall
    occ[70:74, 20:60] = True  # a low wall
    return OccupancyMap.from_grid(occ, RES, (1.0, -2.0, 0.3), source="room")


def circle_poses(occ_map, n, radius=2.0):
    """A drive round a circle in the room's local frame, returned in the map frame."""
    cx, cy = 5.0, 4.0
    th = np.linspace(0, 1.5 * math.pi, n)
    lx, ly = cx + radius * np.cos(th), cy + radius * np.sin(th)
    c, s = math.cos(0.3), math.sin(0.3)
    x, y = 1.0 + c * lx - s * ly, -2.0 + s * lx + c * ly
    return np.column_stack([x, y, th + math.pi / 2 + 0.3])


def rel(a, b):
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, (b[2] - a[2] + math.pi) % (2 * math.pi) - math.pi])


def drive(mcl, lidar, poses, rng):
    beams = ANGLE_MIN + ANGLE_INC * np.arange(N_RAYS)
    errors = []
    for k in range(1, len(poses)):
        mcl.motion_update(rel(poses[k - 1], poses[k]) * (1 + rng.normal(0, 0.03)))
        p = poses[k]
        scan = lidar.cast(p[0], p[1], p[2] + beams).astype(float) + rng.normal(0, 0.02, N_RAYS)
        mcl.sensor_update(scan, ANGLE_MIN, ANGLE_INC)
        est, cov = mcl.estimate()
        errors.append((math.hypot(est[0] - p[0], est[1] - p[1]),
                       abs((est[2] - p[2] + math.pi) % (2 * math.pi) - math.pi), cov))
    return errors


CFG = MCLConfig(n_particles=600, n_beams=60, max_range=8.0)


def test_beam_table_is_a_distribution_per_expected_range():
    table = beam_table(CFG)
    p = np.exp(table.astype(float))
    assert table.shape == (161, 161)
    np.testing.assert_allclose(p.sum(axis=0), 1.0, atol=1e-5)
    # the most likely measurement is the expected one (away from max range)
    assert np.all(np.argmax(p[:-1, 10:150], axis=0) == np.arange(10, 150))
    wide = np.exp(beam_table(CFG, sigma_hit=0.5).astype(float))
    assert wide[100, 100] < p[100, 100] and wide[110, 100] > p[110, 100]


def test_tracks_a_drive():
    occ_map = room()
    rng = np.random.default_rng(0)
    lidar = RayCaster(occ_map, 30.0)
    poses = circle_poses(occ_map, 60)
    mcl = MCL(occ_map, CFG, rng=rng, raycaster=RayCaster(occ_map, CFG.max_range))
    mcl.initialize(poses[0], std=(0.2, 0.2, 0.05))
    errors = drive(mcl, lidar, poses, rng)
    pos = np.array([e[0] for e in errors[10:]])
    yaw = np.degrees([e[1] for e in errors[10:]])
    assert pos.mean() < 0.05 and pos.max() < 0.15
    assert yaw.mean() < 1.5
    cov = errors[-1][2]
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) >= -1e-12)
    assert not mcl.lost


def test_recovers_from_a_wrong_start():
    occ_map = room()
    rng = np.random.default_rng(1)
    lidar = RayCaster(occ_map, 30.0)
    poses = circle_poses(occ_map, 50)
    mcl = MCL(occ_map, CFG, rng=rng, raycaster=RayCaster(occ_map, CFG.max_range))
    wrong = poses[0] + np.array([2.0, -1.5, 0.6])
    mcl.initialize(wrong, std=(0.1, 0.1, 0.05))
    errors = drive(mcl, lidar, poses, rng)
    pos = np.array([e[0] for e in errors])
    assert pos[0] > 1.0 or mcl.injected  # it starts lost ...
    assert pos[-15:].max() < 0.15  # ... and ends localized


def corridor():
    """24 m x 2 m with alcoves of different widths on alternate sides: a pose shifted along the
    axis sees walls where it expects them on most beams, and differs only at the alcoves."""
    occ = np.ones((60, 500), dtype=bool)
    occ[10:50, 10:490] = False
    for c0, width, top in ((100, 10, True), (170, 30, False), (230, 16, True), (300, 40, False), (360, 12, True)):
        if top:
            occ[50:58, c0:c0 + width] = False
        else:
            occ[2:10, c0:c0 + width] = False
    return OccupancyMap.from_grid(occ, RES, source="corridor")


@pytest.mark.parametrize("probe_every", [3, 0])
def test_corridor_shift_along_the_axis(probe_every):
    """Started 4 m ahead of the truth in the corridor: the shifted cloud explains most beams, so
    the probe along the heading finds the truth within a few updates; without it, only the
    random injection can, and it takes more than 20 updates (4 m of driving) if ever."""
    occ_map = corridor()
    rng = np.random.default_rng(3)
    lidar = RayCaster(occ_map, 30.0)
    x = np.linspace(3.0, 11.0, 40)
    poses = np.column_stack([x, np.full(40, 1.5), np.zeros(40)])
    cfg = MCLConfig(n_particles=600, n_beams=60, max_range=8.0, probe_every=probe_every)
    mcl = MCL(occ_map, cfg, rng=rng, raycaster=RayCaster(occ_map, cfg.max_range))
    mcl.initialize(poses[0] + np.array([4.0, 0.0, 0.0]), std=(0.1, 0.1, 0.03))
    pos = np.array([e[0] for e in drive(mcl, lidar, poses, rng)])
    assert pos[0] > 3.0
    if probe_every:
        assert mcl.probe_switches >= 1
        assert pos[10:].max() < 0.1  # localized within 10 updates (2 m of driving), and stays
    else:
        assert mcl.probe_switches == 0
        assert pos[:20].min() > 1.0


def test_probe_keeps_a_correct_cloud():
    """Tracking from the true pose in the corridor, the probe never finds a better pose."""
    occ_map = corridor()
    rng = np.random.default_rng(4)
    lidar = RayCaster(occ_map, 30.0)
    x = np.linspace(3.0, 20.0, 60)
    poses = np.column_stack([x, 1.5 + 0.2 * np.sin(x), np.full(60, 0.0)])
    poses[:, 2] = np.arctan2(np.gradient(poses[:, 1]), np.gradient(poses[:, 0]))
    mcl = MCL(occ_map, CFG, rng=rng, raycaster=RayCaster(occ_map, CFG.max_range))
    mcl.initialize(poses[0], std=(0.05, 0.05, 0.02))
    pos = np.array([e[0] for e in drive(mcl, lidar, poses, rng)])
    assert mcl.probe_switches == 0
    assert pos.max() < 0.1


def test_recovery_search_widens_only_after_failing_near():
    """Injected particles stay within the recovery radius until ``global_after`` lost updates."""
    occ_map = room()
    cfg = MCLConfig(n_particles=400, n_beams=30, recovery_radius=1.0, global_after=2)
    mcl = MCL(occ_map, cfg, rng=np.random.default_rng(5))
    est = np.array([4.0, 2.0, 0.0])
    ranges = np.full(30, 3.0)
    angles = np.linspace(-2.0, 2.0, 30)
    mcl._lost_updates = 1
    near = mcl._recovery_poses(200, est, ranges, angles)
    assert np.hypot(near[:, 0] - est[0], near[:, 1] - est[1]).max() < 1.1
    mcl._lost_updates = 3
    wide = mcl._recovery_poses(200, est, ranges, angles)
    assert np.hypot(wide[:, 0] - est[0], wide[:, 1] - est[1]).max() > 2.0


def test_bad_scans_and_maps():
    occ_map = room()
    mcl = MCL(occ_map, CFG, rng=np.random.default_rng(2))
    mcl.initialize_global()
    assert occ_map.free[occ_map.world_to_cell(mcl.particles[:, 0], mcl.particles[:, 1])].all()
    with pytest.raises(ValueError, match="1-D"):
        mcl.sensor_update(np.zeros((3, 3)), 0.0, 0.1)
    # inf / nan / zero ranges are "no return", not a crash
    mcl.sensor_update(np.array([np.inf, np.nan, 0.0, 3.0] * 20), ANGLE_MIN, 0.05)
    assert np.isfinite(mcl.estimate()[0]).all()
    with pytest.raises(ValueError, match="no free cell"):
        MCL(OccupancyMap.from_grid(np.ones((5, 5), dtype=bool), 0.1), CFG)


def test_systematic_resample_matches_filterpy_and_is_seeded():
    from filterpy.monte_carlo import systematic_resample as filterpy_resample

    from skills.localization import systematic_resample

    w = np.random.default_rng(3).random(500)
    w /= w.sum()
    ours = systematic_resample(w, np.random.default_rng(4))
    assert np.array_equal(ours, systematic_resample(w, np.random.default_rng(4)))
    np.random.seed(0)
    theirs = filterpy_resample(w)
    # same algorithm: each index appears floor or ceil of n * w times in both
    for idx in (ours, theirs):
        counts = np.bincount(idx, minlength=500)
        assert np.all(np.abs(counts - 500 * w) < 1.0 + 1e-9)
