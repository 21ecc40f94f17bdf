"""MCL benchmark on the course basement map: update rate, tracking error, recovery.

    .venv/bin/python bench/localization.py [--seconds S] [--seed N]

A car drives the city centerline (full-lane.traj) with pure pursuit on a bicycle model at 2 m/s.
Its 270-degree, 1081-beam LiDAR is synthesised from the true pose with the same ray caster the
filter uses, in a world with boxes the filter's map does not have (0.3-0.6 m clutter near the
route), plus 2 cm range noise and 2 % spurious short returns; wheel odometry gets 5 % distance
and 3 % turn noise. The filter (2000 particles x 100 beams) updates at 10 Hz on one core.
Runs: (1) started at the true pose with 0.3 m / 0.1 rad spread, the whole drive; (2) started
5 m away from the truth, from evenly spaced places along the route, 10 s of driving each.
Both runs are made side by side for this filter and for the previous one (the same code with
the along-heading probe off, the recovery search drawing from the whole map at once and with
random headings, and the wide beam model used on a likelihood collapse too: the configuration
the issue's first figures came from). Every trial has its own seed.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skills.localization import MCL, MCLConfig  # noqa: E402
from skills.maps import load_centerline, load_map  # noqa: E402
from skills.pure_pursuit import PurePursuit  # noqa: E402
from skills.raycast import RayCaster  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "stata_basement"
N_RAYS, FOV = 1081, math.radians(270)
ANGLE_MIN, ANGLE_INC = -FOV / 2, FOV / (N_RAYS - 1)
SPEED, DT, SENSOR_EVERY = 2.0, 0.05, 2


def drive(occ_map, lane, seconds):
    """True poses every DT along the lane (pure pursuit, kinematic bicycle)."""
    pp = PurePursuit(lookahead=1.2)
    x, y = lane[0]
    yaw = math.atan2(*(lane[1] - lane[0])[::-1])
    poses = [(x, y, yaw)]
    for _ in range(int(seconds / DT)):
        cmd = pp.step(lane, x, y, yaw, SPEED)
        if cmd.goal_reached:
            break
        x += SPEED * math.cos(yaw) * DT
        y += SPEED * math.sin(yaw) * DT
        yaw += SPEED / pp.wheelbase * math.tan(cmd.steering) * DT
        poses.append((x, y, yaw))
    return np.array(poses)


def rel(a, b):
    """Pose b in the frame of pose a."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, (b[2] - a[2] + math.pi) % (2 * math.pi) - math.pi])


def cluttered(occ_map, poses, n_boxes, rng):
    """The simulated world: the map plus boxes near the route that the filter does not know."""
    grid = occ_map.grid.copy()
    res = occ_map.resolution
    for k in rng.choice(len(poses), n_boxes, replace=False):
        x, y, yaw = poses[k]
        side = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2)
        bx, by = x - side * math.sin(yaw), y + side * math.cos(yaw)
        half = rng.uniform(0.15, 0.3)
        r0, c0 = occ_map.world_to_cell(bx - half, by - half)
        r1, c1 = occ_map.world_to_cell(bx + half, by + half)
        r0, r1 = sorted((r0, r1))
        c0, c1 = sorted((c0, c1))
        box = grid[max(r0, 0):r1 + 1, max(c0, 0):c1 + 1]
        box[box == 0] = 100
    del res
    return type(occ_map)(grid, occ_map.resolution, occ_map.origin, occ_map.source + " + clutter")


FILTERS = {
    "this filter": MCLConfig(),
    "previous": MCLConfig(probe_every=0, global_after=0, keep_heading=0.0, wide_on_collapse=True),
}


def run(occ_map, lidar, poses, init, rng, cfg):
    """Drive the filter along poses; per sensor update: time, errors, and how much better the
    true pose explains the scan than the filter's best particle (an observability check)."""
    mcl = MCL(occ_map, cfg, rng=rng, raycaster=RayCaster(occ_map, cfg.max_range))
    mcl.initialize(init, std=(0.3, 0.3, 0.1))
    beam = ANGLE_MIN + ANGLE_INC * np.arange(N_RAYS)
    idx = mcl.beam_indices(N_RAYS)
    pos_err, yaw_err, times, t_sim, gap = [], [], [], [], []
    for k in range(1, len(poses)):
        d = rel(poses[k - 1], poses[k])
        noisy = d * np.array([1 + rng.normal(0, 0.05), 1.0, 1 + rng.normal(0, 0.03)])
        noisy[1] += rng.normal(0, 0.002)
        t0 = time.perf_counter()
        mcl.motion_update(noisy)
        dt_motion = time.perf_counter() - t0
        if k % SENSOR_EVERY:
            continue
        p = poses[k]
        scan = lidar.cast(p[0], p[1], p[2] + beam).astype(float)
        scan += rng.normal(0, 0.02, N_RAYS)
        spurious = rng.random(N_RAYS) < 0.02
        scan[spurious] *= rng.random(spurious.sum())
        t0 = time.perf_counter()
        mcl.sensor_update(scan, ANGLE_MIN, ANGLE_INC)
        est, _ = mcl.estimate()
        times.append(time.perf_counter() - t0 + dt_motion * SENSOR_EVERY)
        truth = mcl.log_likelihood(scan[idx], ANGLE_MIN + idx * ANGLE_INC, p[None])[0][0]
        gap.append(truth - mcl.best_log_likelihood)
        pos_err.append(math.hypot(est[0] - p[0], est[1] - p[1]))
        yaw_err.append(abs((est[2] - p[2] + math.pi) % (2 * math.pi) - math.pi))
        t_sim.append(k * DT)
    return np.array(t_sim), np.array(pos_err), np.degrees(yaw_err), np.array(times), np.array(gap), mcl


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the tracking drive")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--boxes", type=int, default=40, help="unmapped boxes near the route")
    ap.add_argument("--trials", type=int, default=20, help="recovery runs from 5 m off")
    args = ap.parse_args()
    yaml_path = DATA / "stata_basement.yaml"
    if not yaml_path.exists():
        print(f"skipped: {yaml_path} not present")
        return 0
    occ_map = load_map(yaml_path)
    lane = load_centerline(DATA / "full-lane.traj")
    poses = drive(occ_map, lane, args.seconds)
    rng = np.random.default_rng(args.seed)
    lidar = RayCaster(cluttered(occ_map, poses, args.boxes, rng), 30.0)
    print(f"drive: {len(poses) * DT:.1f} s, {np.hypot(*np.diff(poses[:, :2], axis=0).T).sum():.1f} m; "
          f"filter: {MCLConfig().n_particles} particles x {MCLConfig().n_beams} beams, updates at "
          f"{1 / (DT * SENSOR_EVERY):.0f} Hz")

    # ray caster throughput: 2000 x 100 rays from poses all over the map, and from a converged cloud
    caster = RayCaster(occ_map, MCLConfig().max_range)
    free_r, free_c = np.nonzero(occ_map.inflated_free(0.3))
    pick = rng.integers(0, len(free_r), 2000)
    px, py = occ_map.cell_to_world(free_r[pick], free_c[pick])
    pth = rng.uniform(-math.pi, math.pi, 2000)
    beams = np.linspace(-FOV / 2, FOV / 2, 100)
    near = poses[len(poses) // 3] + rng.normal(size=(2000, 3)) * (0.05, 0.05, 0.02)
    for label, (x, y, th) in (("poses all over the map", (px, py, pth)),
                              ("a converged cloud", (near[:, 0], near[:, 1], near[:, 2]))):
        caster.cast(x[:, None], y[:, None], th[:, None] + beams)  # warm up
        reps = []
        for _ in range(5):
            t0 = time.perf_counter()
            caster.cast(x[:, None], y[:, None], th[:, None] + beams)
            reps.append(time.perf_counter() - t0)
        print(f"ray caster ({MCLConfig().max_range:.0f} m max range), {label}: "
              f"{2000 * 100 / np.median(reps) / 1e6:.2f} M rays/s ({np.median(reps) * 1e3:.1f} ms per 2000x100)")

    beams_all = ANGLE_MIN + ANGLE_INC * np.arange(N_RAYS)
    for name, cfg in FILTERS.items():
        t, pe, ye, times, _, mcl = run(occ_map, lidar, poses, poses[0], np.random.default_rng(args.seed), cfg)
        settled = t >= 2.0
        print(f"(1) tracking from the true pose, {name}: update median {np.median(times) * 1e3:.1f} ms "
              f"({1 / np.median(times):.1f} Hz), p90 {np.percentile(times, 90) * 1e3:.1f} ms, max "
              f"{times.max() * 1e3:.1f} ms; after 2 s: mean position error {pe[settled].mean():.3f} m "
              f"(max {pe[settled].max():.3f}), mean heading error {ye[settled].mean():.2f} deg "
              f"(max {ye[settled].max():.2f}); probe switches {mcl.probe_switches}")

    # the probe's cost, timed interleaved with plain updates (the machine's load drifts between
    # the runs above): a converged cloud at 20 places along the route
    plain_cfg = FILTERS["previous"]
    t_update, t_probe = [], []
    for k in np.linspace(0, len(poses) - 1, 20).round().astype(int):
        p = poses[k]
        scan = lidar.cast(p[0], p[1], p[2] + beams_all).astype(float)
        for _ in range(3):
            mcl = MCL(occ_map, plain_cfg, rng=np.random.default_rng(k), raycaster=caster)
            mcl.initialize(p, std=(0.05, 0.05, 0.02))
            t0 = time.perf_counter()
            mcl.sensor_update(scan, ANGLE_MIN, ANGLE_INC)
            t_update.append(time.perf_counter() - t0)
            idx = mcl.beam_indices(N_RAYS)
            t0 = time.perf_counter()
            mcl._probe(scan[idx], ANGLE_MIN + idx * ANGLE_INC, mcl.best_log_likelihood)
            t_probe.append(time.perf_counter() - t0)
    every = FILTERS["this filter"].probe_every
    print(f"probe along the heading: median {np.median(t_probe) * 1e3:.1f} ms, next to "
          f"{np.median(t_update) * 1e3:.1f} ms for a sensor update without it (timed interleaved); run every "
          f"{every} updates it adds {np.median(t_probe) / np.median(t_update) / every * 100:.0f} % on average")

    # (2) started 5 m away from the truth (on free space, same heading), 10 s of driving each
    conv_times: dict[str, list[float]] = {name: [] for name in FILTERS}
    recovering_ms: dict[str, list[float]] = {name: [] for name in FILTERS}
    window = int(10 / DT)
    for trial in range(args.trials):
        k0 = int(trial * (len(poses) - window - 1) / max(args.trials - 1, 1))
        p0 = poses[k0]
        rng = np.random.default_rng(args.seed * 1000 + trial)  # each trial reproducible on its own
        for ang in rng.uniform(0, 2 * math.pi) + np.linspace(0, 2 * math.pi, 32, endpoint=False):
            guess = (p0[0] + 5 * math.cos(ang), p0[1] + 5 * math.sin(ang), p0[2])
            if occ_map.is_free_world(guess[0], guess[1]):
                break
        along = (guess[0] - p0[0]) * math.cos(p0[2]) + (guess[1] - p0[1]) * math.sin(p0[2])
        state = rng.bit_generator.state  # both filters see the same draws from here
        print(f"(2.{trial + 1}) at {k0 * DT:4.1f} s of the drive, started 5 m off at ({guess[0]:.1f}, "
              f"{guess[1]:.1f}), {along:+.1f} m along the heading:")
        for name, cfg in FILTERS.items():
            trial_rng = np.random.default_rng()
            trial_rng.bit_generator.state = state
            t, pe, ye, times, gap, mcl = run(occ_map, lidar, poses[k0:k0 + window], guess, trial_rng, cfg)
            t = t - t[0] + DT * SENSOR_EVERY
            good = (pe < 0.3) & (ye < 5)
            bad = np.nonzero(~good)[0]
            if not len(bad):
                t_conv = t[0]
            elif bad[-1] + 1 < len(t):
                t_conv = t[bad[-1] + 1]
            else:
                t_conv = math.inf
            conv_times[name].append(t_conv)
            recovering_ms[name].append(float(np.median(times[t < min(t_conv, t[-1])])) * 1e3 if t_conv > t[0]
                                       else math.nan)
            after = t >= t_conv
            tail = (f"then {pe[after].mean():.3f} m, {ye[after].mean():.2f} deg" if after.any() else
                    f"final error {pe[-1]:.2f} m, {ye[-1]:.1f} deg")
            off = pe > 1.0
            seen = (f"; while > 1 m off, the true pose explained the scan {np.median(gap[off]):.0f} nats "
                    f"better than the best particle (median of {off.sum()} scans)" if off.any() else "")
            print(f"    {name:>11}: converged (< 0.3 m and < 5 deg from then on) after {t_conv:4.1f} s; {tail}; "
                  f"update median {np.median(times) * 1e3:.1f} ms, probe switches {mcl.probe_switches}{seen}")
    for name in FILTERS:
        conv = np.array(conv_times[name])
        print(f"recovery from 5 m, {name}: {np.sum(conv <= 5.0)}/{len(conv)} runs within 5 s of driving, "
              f"{np.sum(np.isfinite(conv))}/{len(conv)} within 10 s; median {np.median(conv):.1f} s, "
              f"worst {conv.max():.1f} s; per trial: {' '.join(f'{c:.1f}' for c in conv)}; update median while "
              f"recovering {np.nanmedian(recovering_ms[name]):.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
