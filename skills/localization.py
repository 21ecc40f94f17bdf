"""Monte Carlo localization (particle filter) on an occupancy map.

* Motion: the odometry delta in the car frame, perturbed per particle with noise that grows with
  the distance and turn driven (plus a small floor, so a parked car's cloud does not collapse).
* Sensor: the beam model's hit/short/max/rand mixture, precomputed once as a table indexed by
  (measured, expected) range bins, so an update is one ray cast and one table look-up per beam.
  Per-beam likelihoods are multiplied in log space and squashed (raised to ``1/squash``): 100
  beams are not independent, and without the squash one good particle takes all the weight.
* Resampling: low-variance (systematic) when the effective sample size drops. The same algorithm
  as filterpy's ``systematic_resample``, but drawing from the filter's own generator: filterpy's
  uses numpy's global one, which would make seeded simulator runs unrepeatable.
* Recovery: when the likelihood collapses, random particles are injected (half near the current
  estimate, since a few metres off is the common failure, half anywhere on free space), each the
  best of several random candidates scored against the current scan. Collapse
  is judged two ways. Mostly by how many beams of the best hypotheses pass *through* a mapped
  wall (measured range well beyond the expected one): unmapped clutter (people, boxes, other
  cars) only ever shortens beams, so it cannot trigger this, whereas a likelihood-ratio trigger
  (augmented MCL's w_fast / w_slow) fires on clutter and scatters a good cloud. A wrong pose in
  open space sees only "short" beams, though, so a short-term average of the per-beam likelihood
  falling far below what a correct pose scores (``collapse_fraction``) also counts.
* Annealing while lost: when the best hypotheses' beams go through walls, particles are
  weighted with a second, much wider beam model (``sigma_hit_lost``) computed from the same ray
  casts. Not on a mere likelihood collapse (``wide_on_collapse``): heavy clutter lowers the
  correct pose's likelihood too, and under the wide model a freshly injected wrong pose took
  the estimate 8 m away from a correct cloud (80 boxes on the benchmark route: 0.77 m mean
  error with it, 0.016 m without). With the sharp model a pose 0.5 m or 10 degrees off scores
  no better than a wrong corridor, so freshly injected particles near the truth would not be
  told apart; the wide one pulls the cloud towards them, and the sharp one takes over once the
  scans match again.
* Probe along the heading: in a long corridor a cloud shifted along the axis explains nearly
  every beam, so neither trigger above fires, yet the true pose explains the scan tens of nats
  better. Every ``probe_every`` updates a line of poses along the estimate's heading (with that
  heading and, since a corridor driven the other way looks alike too, its reverse) is scored,
  the best few are refined by a local pattern search, and if one beats every particle by
  ``probe_margin`` half the cloud moves there; the next scans decide between the two.
* Widening search: injected particles come from near the estimate (half of them keeping its
  heading) until the filter has been lost for ``global_after`` updates, and only then also from
  anywhere: one global candidate in thousands fits a single scan well enough to carry the
  cloud into another corridor, tens of metres from a truth that was a few metres off.
* Estimate: the weighted mean of the particles around the heaviest one, not of the whole cloud,
  which while recovering is spread over several hypotheses and averages to a pose in a wall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from skills.maps import FREE, OccupancyMap
from skills.raycast import RayCaster, _cast_one


@dataclass(frozen=True)
class MCLConfig:
    n_particles: int = 2000
    n_beams: int = 100  # beams used per update, evenly picked from the scan
    max_range: float = 10.0
    # odometry noise: std of (forward, lateral, turn) = a * |distance| + b * |turn| + floor
    trans_noise: float = 0.05  # per metre driven
    lateral_noise: float = 0.02
    rot_noise: float = 0.05  # radians of turn noise per radian turned
    rot_per_metre: float = 0.02  # radians of turn noise per metre driven
    floor_xy: float = 0.003
    floor_theta: float = 0.002
    # beam model mixture (the course's defaults)
    z_hit: float = 0.74
    z_short: float = 0.07
    z_max: float = 0.07
    z_rand: float = 0.12
    sigma_hit: float = 0.08  # metres
    sigma_hit_lost: float = 0.5  # metres, the wide model used while lost
    table_resolution: float = 0.05  # metres per range bin
    squash: float = 2.2
    # resampling and recovery
    resample_ess: float = 0.5  # resample when the effective sample size < this x N
    alpha_fast: float = 0.3  # smoothing of the per-beam likelihood average
    recovery_radius: float = 8.0
    keep_heading: float = 0.5  # fraction of the near candidates drawn with the estimate's heading
    keep_heading_std: float = 0.1  # radians of spread about it
    global_after: int = 20  # lost updates before injected particles may come from anywhere
    max_injection: float = 0.3  # this fraction of particles is redrawn per update while lost
    recovery_candidates: float = 8.0  # random poses scored per injected particle
    recovery_beams: int = 30  # beams they are scored on
    collapse_fraction: float = 0.12  # lost below this x the per-beam likelihood of a perfect match
    through_tolerance: float = 0.3  # metres beyond the expected range that count as through a wall
    lost_fraction: float = 0.15  # lost when this fraction of the best hypotheses' beams go through walls
    wide_on_collapse: bool = False  # weight with the wide model when the best per-beam likelihood collapses
    cluster_radius: float = 1.0  # metres around the heaviest particle that make the estimate
    # probing for a better hypothesis along the heading (corridor aliasing), see MCL._probe
    probe_every: int = 3  # sensor updates between probes (0 = never)
    probe_span: float = 10.0  # metres either way along the estimate's heading
    probe_step: float = 0.1  # metres between candidates along the heading
    probe_lateral: tuple[float, ...] = (-0.15, 0.0, 0.15)  # metres across the heading
    probe_reverse: bool = True  # also probe the line with the heading reversed
    probe_beams: int = 50  # beams the candidate grid is scored on (the refinement uses all)
    probe_keep: int = 8  # best distinct candidates refined by local search
    probe_margin: float = 15.0  # log-likelihood (all beams) a refined candidate must win by
    probe_fraction: float = 0.5  # fraction of the particles moved to a winning candidate
    laser_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # laser pose in the car frame


def beam_table(cfg: MCLConfig, sigma_hit: float | None = None) -> np.ndarray:
    """log p(measured bin | expected bin) as an (n, n) float32 table, rows = measured."""
    sigma = cfg.sigma_hit if sigma_hit is None else sigma_hit
    n = int(round(cfg.max_range / cfg.table_resolution)) + 1
    z = np.arange(n) * cfg.table_resolution  # measured
    zs = z[None, :]  # expected, one column each
    zm = z[:, None]
    hit = np.exp(-0.5 * ((zm - zs) / sigma) ** 2)
    hit /= hit.sum(axis=0, keepdims=True)  # normalised over measured ranges, per expected range
    with np.errstate(divide="ignore", invalid="ignore"):
        short = np.where((zm <= zs) & (zs > 0), 2.0 / zs * (1.0 - zm / zs), 0.0)
    short_sum = short.sum(axis=0, keepdims=True)
    short = np.divide(short, short_sum, out=np.zeros_like(short), where=short_sum > 0)
    maxed = np.zeros_like(hit)
    maxed[-1, :] = 1.0
    rand = np.full_like(hit, 1.0 / n)
    p = cfg.z_hit * hit + cfg.z_short * short + cfg.z_max * maxed + cfg.z_rand * rand
    p /= p.sum(axis=0, keepdims=True)
    return np.log(p).astype(np.float32)


@njit(cache=True, nogil=True)  # no GIL: the service localizes on a worker beside its tick
def _log_likelihood(blocked, dist, px, py, pth, beam_angles, meas_bins, table, table2, max_cells,
                    cell_per_bin, res, lx, ly, lth, ox, oy, oyaw, through_bins, out, out2, out3):
    """Per particle: sum over beams of log p(measured | ray cast from the particle), for two
    tables at once (the sharp and the wide model share the ray casts), and the number of beams
    that went through a mapped wall."""
    n_bins = table.shape[0]
    co = math.cos(oyaw)
    so = math.sin(oyaw)
    for i in range(px.size):
        c = math.cos(pth[i])
        s = math.sin(pth[i])
        # laser position in the world, then in the grid's local frame (cells)
        wx = px[i] + c * lx - s * ly
        wy = py[i] + s * lx + c * ly
        dx = wx - ox
        dy = wy - oy
        gx = (co * dx + so * dy) / res
        gy = (-so * dx + co * dy) / res
        base = pth[i] + lth - oyaw
        total = 0.0
        total2 = 0.0
        through = 0
        for b in range(beam_angles.size):
            a = base + beam_angles[b]
            r = _cast_one(blocked, dist, gx, gy, math.cos(a), math.sin(a), max_cells)
            e = int(r / cell_per_bin + 0.5)
            if e >= n_bins:
                e = n_bins - 1
            total += table[meas_bins[b], e]
            total2 += table2[meas_bins[b], e]
            mb = meas_bins[b]
            if mb < n_bins - 1 and mb > e + through_bins:
                through += 1
        out[i] = total
        out2[i] = total2
        out3[i] = through


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Low-variance resampling: indexes drawn with one random offset and n evenly spaced pointers."""
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard against rounding
    return np.searchsorted(cumulative, positions)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class MCL:
    """Particle filter localization. Poses are (x, y, yaw) in the map frame."""

    def __init__(self, occ_map: OccupancyMap, config: MCLConfig | None = None,
                 rng: np.random.Generator | None = None, raycaster: RayCaster | None = None):
        self.cfg = config or MCLConfig()
        self.map = occ_map
        self.rng = rng if rng is not None else np.random.default_rng()
        self.caster = raycaster or RayCaster(occ_map, self.cfg.max_range)
        self.table = beam_table(self.cfg)
        self.table_lost = beam_table(self.cfg, self.cfg.sigma_hit_lost)
        self.lost = False  # whether the last update judged the filter lost (and injected)
        self.wide = False  # whether the last update weighted with the wide model
        self.contradiction = 0.0  # fraction of the best hypotheses' beams through walls
        self.best_log_likelihood = -math.inf  # of the best particle in the last update (all beams)
        free_r, free_c = np.nonzero(occ_map.free)
        if len(free_r) == 0:
            raise ValueError(f"{occ_map.source}: the map has no free cell to localize on")
        self._free_cells = np.column_stack([free_r, free_c])
        n = self.cfg.n_particles
        self.particles = np.zeros((n, 3))
        self.weights = np.full(n, 1.0 / n)
        # per-beam likelihood of a perfect match (measured bin == expected bin), on average
        self.w_perfect = float(np.exp(np.mean(np.diag(self.table))))
        self.w_fast = self.w_perfect
        self.injected = 0  # particles redrawn in the last update (for diagnostics)
        self.probe_switches = 0  # times a probe found a better hypothesis (for diagnostics)
        self._updates = 0
        self._lost_updates = 0  # consecutive updates judged lost
        self._estimate: tuple[np.ndarray, np.ndarray] | None = None

    # --- initialisation ------------------------------------------------------------------------
    def initialize(self, pose, std=(0.3, 0.3, 0.1)) -> None:
        """Particles around a pose (e.g. from an RViz initial-pose click)."""
        n = self.cfg.n_particles
        self.particles = np.asarray(pose, dtype=float) + self.rng.normal(size=(n, 3)) * np.asarray(std, float)
        self.particles[:, 2] = _wrap(self.particles[:, 2])
        self.weights = np.full(n, 1.0 / n)
        self.w_fast = self.w_perfect
        self._lost_updates = 0
        self._estimate = None

    def initialize_global(self) -> None:
        self.particles = self._random_poses(self.cfg.n_particles)
        self.weights = np.full(self.cfg.n_particles, 1.0 / self.cfg.n_particles)
        self.w_fast = self.w_perfect
        self._estimate = None

    def _random_poses(self, n: int, near: np.ndarray | None = None, radius: float = 0.0) -> np.ndarray:
        cells = self._free_cells
        if near is not None:
            cx, cy = self.map.cell_to_world(cells[:, 0], cells[:, 1])
            close = (cx - near[0]) ** 2 + (cy - near[1]) ** 2 <= radius * radius
            if close.any():
                cells = cells[close]
        pick = cells[self.rng.integers(0, len(cells), n)]
        jitter = self.rng.uniform(-0.5, 0.5, size=(n, 2))
        x, y = self.map.cell_to_world(pick[:, 0] + jitter[:, 0], pick[:, 1] + jitter[:, 1])
        return np.column_stack([x, y, self.rng.uniform(-np.pi, np.pi, n)])

    # --- the filter ----------------------------------------------------------------------------
    def motion_update(self, delta) -> None:
        """Apply an odometry delta (dx, dy, dyaw) measured in the car's frame."""
        dx, dy, dth = (float(v) for v in delta)
        cfg = self.cfg
        dist = math.hypot(dx, dy)
        n = len(self.particles)
        sx = cfg.trans_noise * dist + cfg.floor_xy
        sy = cfg.lateral_noise * dist + cfg.floor_xy
        st = cfg.rot_noise * abs(dth) + cfg.rot_per_metre * dist + cfg.floor_theta
        noise = self.rng.normal(size=(n, 3)) * (sx, sy, st)
        ddx = dx + noise[:, 0]
        ddy = dy + noise[:, 1]
        th = self.particles[:, 2]
        c, s = np.cos(th), np.sin(th)
        self.particles[:, 0] += c * ddx - s * ddy
        self.particles[:, 1] += s * ddx + c * ddy
        self.particles[:, 2] = _wrap(th + dth + noise[:, 2])
        if self._estimate is not None:  # move the last estimate with the odometry too
            est, cov = self._estimate
            c0, s0 = math.cos(est[2]), math.sin(est[2])
            moved = np.array([est[0] + c0 * dx - s0 * dy, est[1] + s0 * dx + c0 * dy, _wrap(est[2] + dth)])
            self._estimate = (moved, cov)

    def beam_indices(self, n_ranges: int) -> np.ndarray:
        return np.unique(np.linspace(0, n_ranges - 1, min(self.cfg.n_beams, n_ranges)).round().astype(int))

    def log_likelihood(self, ranges: np.ndarray, angles: np.ndarray, poses: np.ndarray | None = None):
        """Sum of per-beam log likelihoods for every particle (or for ``poses``; ranges/angles
        already downsampled), with the sharp and with the wide beam model, and the fraction of
        beams through walls."""
        cfg = self.cfg
        ranges = np.asarray(ranges, dtype=float)
        bad = ~np.isfinite(ranges) | (ranges <= 0)  # no return: the driver's inf or 0
        r = np.where(bad, cfg.max_range, np.minimum(ranges, cfg.max_range))
        meas = np.minimum((r / cfg.table_resolution + 0.5).astype(np.int64), self.table.shape[0] - 1)
        p = self.particles if poses is None else poses
        out = np.empty(len(p))
        out2 = np.empty(len(p))
        out3 = np.empty(len(p), dtype=np.int64)
        m = self.map
        res = m.resolution
        _log_likelihood(self.caster.blocked, self.caster.distance_cells, p[:, 0].copy(), p[:, 1].copy(),
                        p[:, 2].copy(), np.ascontiguousarray(angles, dtype=np.float64), meas, self.table,
                        self.table_lost, cfg.max_range / res, cfg.table_resolution / res, res,
                        cfg.laser_offset[0], cfg.laser_offset[1], cfg.laser_offset[2],
                        m.origin[0], m.origin[1], m.origin[2],
                        int(round(cfg.through_tolerance / cfg.table_resolution)), out, out2, out3)
        return out, out2, out3 / max(len(angles), 1)

    def sensor_update(self, ranges, angle_min: float, angle_increment: float) -> None:
        """Weight particles by a LaserScan (all its ranges; beams are picked here)."""
        ranges = np.asarray(ranges, dtype=float)
        if ranges.ndim != 1 or len(ranges) == 0:
            raise ValueError(f"a scan must be a non-empty 1-D range array, got shape {ranges.shape}")
        idx = self.beam_indices(len(ranges))
        angles = angle_min + idx * angle_increment
        ll, ll_wide, through = self.log_likelihood(ranges[idx], angles)
        # outside the map or inside a wall: impossible poses
        ok = self._on_free_cells(self.particles)
        ll = np.where(ok, ll, -np.inf)
        ll_wide = np.where(ok, ll_wide, -np.inf)
        # per-beam likelihood of the best hypothesis, smoothed over a few scans
        cfg = self.cfg
        self.best_log_likelihood = float(np.max(ll))
        w_best = float(np.exp(self.best_log_likelihood / len(idx))) if np.isfinite(ll).any() else 0.0
        self.w_fast += cfg.alpha_fast * (w_best - self.w_fast)
        # how much the best hypotheses contradict the map (weights from the sharp model)
        if np.isfinite(ll).any():
            w_sharp = np.exp(ll / cfg.squash - np.max(ll / cfg.squash))
            frac = float(np.dot(w_sharp, through) / w_sharp.sum())
        else:
            frac = 1.0
        self.contradiction = frac
        collapse = cfg.collapse_fraction * self.w_perfect
        self.lost = frac > cfg.lost_fraction or self.w_fast < collapse
        # the model for this scan: sharp as soon as one hypothesis matches this scan sharply,
        # even while the smoothed evidence still says lost (else the wide model would keep the
        # cloud from ever concentrating on it)
        self.wide = frac > cfg.lost_fraction or (cfg.wide_on_collapse and w_best < collapse)
        used = ll_wide if self.wide else ll
        if not np.isfinite(used).any():
            logw = np.zeros(len(used))
        else:
            logw = used / cfg.squash + np.log(self.weights + 1e-300)
        logw -= logw.max()
        w = np.exp(logw)
        self.weights = w / w.sum()
        self._estimate = self._cluster_estimate()
        self._updates += 1
        challenger = None
        if cfg.probe_every > 0 and self._updates % cfg.probe_every == 0 and np.isfinite(ll).any():
            challenger = self._probe(ranges[idx], angles, float(np.max(ll)))
        self._resample_and_inject(ranges[idx], angles)
        if challenger is not None:
            n = len(self.particles)
            k = int(cfg.probe_fraction * n)
            slots = self.rng.choice(n, k, replace=False)
            self.particles[slots] = challenger + self.rng.normal(size=(k, 3)) * (0.05, 0.05, 0.02)
            self.particles[slots, 2] = _wrap(self.particles[slots, 2])
            self.weights = np.full(n, 1.0 / n)
            self.probe_switches += 1

    def _on_free_cells(self, poses: np.ndarray) -> np.ndarray:
        """Which poses stand on a free cell of the map (outside it: not)."""
        rows, cols = self.map.world_to_cell(poses[:, 0], poses[:, 1])
        inside = self.map.in_bounds(rows, cols)
        ok = np.zeros(len(poses), dtype=bool)
        ok[inside] = self.map.grid[rows[inside], cols[inside]] == FREE
        return ok

    def _resample_and_inject(self, ranges: np.ndarray, angles: np.ndarray) -> None:
        cfg = self.cfg
        n = len(self.particles)
        ess = 1.0 / np.sum(self.weights ** 2)
        k = int(cfg.max_injection * n) if self.lost else 0
        self._lost_updates = self._lost_updates + 1 if self.lost else 0
        if ess < cfg.resample_ess * n or k > 0:
            idx = systematic_resample(self.weights, self.rng)
            self.particles = self.particles[idx]
            self.weights = np.full(n, 1.0 / n)
        if k > 0:
            est = self.estimate()[0]
            slots = self.rng.choice(n, k, replace=False)
            self.particles[slots] = self._recovery_poses(k, est, ranges, angles)
        self.injected = k

    def _recovery_poses(self, k: int, est: np.ndarray, ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """k new particles: the best of ``recovery_candidates`` x k random poses (near the
        estimate, and after ``global_after`` lost updates half of them anywhere) scored on a few
        beams of the current scan with the wide model. Scoring is cheap next to the hopelessness
        of blind guesses: with random headings, only about one pose in several thousand lands
        within 0.3 m and 10 degrees of the truth. The search widens only when the near one has
        failed for a while: drawn from the whole map at once, one of thousands of candidates in
        some other corridor fits a single scan well enough to carry the cloud there, tens of
        metres from a truth that was a few metres off."""
        cfg = self.cfg
        n = max(k, int(cfg.recovery_candidates * k))
        half = n // 2 if self._lost_updates > cfg.global_after else n
        cand = np.vstack([self._random_poses(half, est, cfg.recovery_radius), self._random_poses(n - half)])
        # a share of the near ones keep the estimate's heading: walls fix the heading long
        # before the position, and a random heading is right only about once in twenty draws
        kept = int(cfg.keep_heading * half)
        cand[:kept, 2] = _wrap(est[2] + self.rng.normal(0.0, cfg.keep_heading_std, kept))
        pick = np.linspace(0, len(angles) - 1, min(cfg.recovery_beams, len(angles))).round().astype(int)
        _, wide, _ = self.log_likelihood(ranges[pick], angles[pick], cand)
        return cand[np.argsort(wide)[-k:]]

    def _probe(self, ranges: np.ndarray, angles: np.ndarray, best_ll: float) -> np.ndarray | None:
        """A pose that explains the scan much better than every particle, or None.

        In a long corridor a cloud shifted along the axis sees nearly the scan it expects: no beam
        goes through a wall and the per-beam likelihood stays high, so nothing says "lost", yet
        the true pose scores tens of nats better over 100 beams at the first doorway. Random
        injection cannot find it (the sharp beam model ranks a pose 0.1 m off below a wrong
        corridor), so search where the ambiguity is: a line of candidates along the estimate's
        heading, whose lateral offset and heading the walls already fix, then a local pattern
        search on the best few, and a fair comparison with the best particle on the same beams.
        """
        cfg = self.cfg
        est = self._estimate[0] if self._estimate is not None else self.estimate()[0]
        u = np.arange(-cfg.probe_span, cfg.probe_span + 1e-9, cfg.probe_step)
        uu, vv = np.meshgrid(u, np.asarray(cfg.probe_lateral, dtype=float))
        uu, vv = uu.ravel(), vv.ravel()
        c, s = math.cos(est[2]), math.sin(est[2])
        xy = np.column_stack([est[0] + c * uu - s * vv, est[1] + s * uu + c * vv])
        cand = np.column_stack([xy, np.full(uu.size, est[2])])
        if cfg.probe_reverse:  # the same corridor driven the other way sees a similar scan too
            cand = np.vstack([cand, np.column_stack([xy, np.full(uu.size, _wrap(est[2] + math.pi))])])
            uu = np.concatenate([uu, uu])
        ok = self._on_free_cells(cand)
        near = (np.abs(uu) <= 0.5) & (np.abs(_wrap(cand[:, 2] - est[2])) < 1.0)
        cand = cand[ok & ~near]  # the cloud itself covers its first half metre
        if len(cand) == 0:
            return None
        pick = np.linspace(0, len(angles) - 1, min(cfg.probe_beams, len(angles))).round().astype(int)
        coarse, _, _ = self.log_likelihood(ranges[pick], angles[pick], cand)
        # the best few, at least a metre apart, so one good stretch does not take every slot
        keep: list[int] = []
        for j in np.argsort(coarse)[::-1]:
            if all((cand[j, 0] - cand[i, 0]) ** 2 + (cand[j, 1] - cand[i, 1]) ** 2 > 1.0 for i in keep):
                keep.append(int(j))
                if len(keep) == cfg.probe_keep:
                    break
        pose = cand[keep]
        score, _, _ = self.log_likelihood(ranges, angles, pose)
        for step, turn in ((0.1, 0.02), (0.05, 0.01), (0.025, 0.005)):
            moves = np.array([[step, 0, 0], [-step, 0, 0], [0, step, 0], [0, -step, 0],
                              [0, 0, turn], [0, 0, -turn]])
            for _ in range(2):
                trial = (pose[:, None, :] + moves[None, :, :]).reshape(-1, 3)
                ts, _, _ = self.log_likelihood(ranges, angles, trial)
                ts = ts.reshape(len(pose), len(moves))
                j = np.argmax(ts, axis=1)
                better = ts[np.arange(len(pose)), j] > score
                pose[better] = pose[better] + moves[j[better]]
                score[better] = ts[better, j[better]]
        b = int(np.argmax(score))
        if score[b] > best_ll + cfg.probe_margin:
            return pose[b]
        return None

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Pose (x, y, yaw) and its 3x3 covariance, from the last sensor update (moved by the
        odometry since), or from the whole cloud before the first one."""
        if self._estimate is not None:
            return self._estimate[0].copy(), self._estimate[1].copy()
        return self._mean(self.particles, self.weights)

    def _cluster_estimate(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.particles
        best = p[int(np.argmax(self.weights))]
        near = (p[:, 0] - best[0]) ** 2 + (p[:, 1] - best[1]) ** 2 <= self.cfg.cluster_radius ** 2
        near &= np.abs(_wrap(p[:, 2] - best[2])) < 0.5
        w = self.weights[near]
        return self._mean(p[near], w / w.sum())

    @staticmethod
    def _mean(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = float(np.dot(w, p[:, 0]))
        y = float(np.dot(w, p[:, 1]))
        yaw = math.atan2(float(np.dot(w, np.sin(p[:, 2]))), float(np.dot(w, np.cos(p[:, 2]))))
        d = np.column_stack([p[:, 0] - x, p[:, 1] - y, _wrap(p[:, 2] - yaw)])
        cov = (d * w[:, None]).T @ d
        return np.array([x, y, yaw]), cov


def relative_motion(a, b) -> tuple[float, float, float]:
    """The motion from pose ``a`` to pose ``b`` ((x, y, yaw) each, one frame) in the frame of ``a``:
    what :meth:`MCL.motion_update` takes, from two odometry readings."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return c * dx + s * dy, -s * dx + c * dy, float(_wrap(b[2] - a[2]))


def compose(pose, delta) -> tuple[float, float, float]:
    """``pose`` moved by ``delta`` (dx, dy, dyaw in the pose's own frame): the inverse of
    :func:`relative_motion`."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (pose[0] + c * delta[0] - s * delta[1], pose[1] + s * delta[0] + c * delta[1],
            float(_wrap(pose[2] + delta[2])))
