"""The simulated 2-D LiDAR: the map through the shared ray caster, pedestrians as circles on top.

Defaults are the course scanner (1081 beams over 270 degrees at 40 Hz). Beams that hit nothing
within ``max_range`` return ``inf``, as a Hokuyo driver reports no return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from skills.maps import OccupancyMap
from skills.raycast import RayCaster


@dataclass(frozen=True)
class LidarParams:
    beams: int = 1081
    fov: float = math.radians(270.0)
    rate_hz: float = 40.0
    max_range: float = 10.0
    min_range: float = 0.06
    noise_std: float = 0.01  # metres
    mount_x: float = 0.27  # forward of base_link

    @property
    def angle_min(self) -> float:
        return -self.fov / 2

    @property
    def angle_increment(self) -> float:
        return self.fov / (self.beams - 1)


class Lidar:
    def __init__(self, occ_map: OccupancyMap, params: LidarParams | None = None, caster: RayCaster | None = None):
        self.p = params or LidarParams()
        self.caster = caster or RayCaster(occ_map, self.p.max_range)
        self._rel = (self.p.angle_min + self.p.angle_increment * np.arange(self.p.beams)).astype(np.float64)
        self._mount = np.tile([self.p.mount_x, 0.0], (self.p.beams, 1))  # every beam leaves the same point
        self._last = None  # (pose, theta, map ranges) of the last scan: a car standing still casts once

    def origin(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        return x + self.p.mount_x * math.cos(yaw), y + self.p.mount_x * math.sin(yaw)

    def scan(self, x: float, y: float, yaw: float, circles: list[tuple[float, float, float]] = (),
             rng: np.random.Generator | None = None) -> np.ndarray:
        """float32 ranges for the car at (x, y, yaw); ``circles`` are (cx, cy, r) obstacles."""
        ox, oy = self.origin(x, y, yaw)
        key = (x, y, yaw)
        if self._last is not None and self._last[0] == key:
            _, theta, ranges = self._last  # never written in place below
        else:
            theta = yaw + self._rel
            ranges = self.caster.cast_rigid(x, y, yaw, self._mount, self._rel).astype(np.float64)
            self._last = (key, theta, ranges)
        near = [c for c in circles if math.hypot(c[0] - ox, c[1] - oy) - c[2] <= self.p.max_range]
        cos_t, sin_t = (np.cos(theta), np.sin(theta)) if near else (_NONE, _NONE)
        noisy = rng is not None and self.p.noise_std > 0
        noise = rng.normal(0.0, self.p.noise_std, ranges.shape) if noisy else _NONE
        out = np.empty(ranges.shape, dtype=np.float32)
        _finish(ranges, cos_t, sin_t, np.array(near, dtype=np.float64).reshape(-1, 3), ox, oy, noise,
                self.p.min_range, self.p.max_range, out)
        return out


_NONE = np.empty(0, dtype=np.float64)


@njit(cache=True, nogil=True)
def _finish(ranges, cos_t, sin_t, circles, ox, oy, noise, min_range, max_range, out):
    """Pedestrians (circles, in order) over the map's ranges, then noise and the clamps: numpy's
    arithmetic in numpy's order, so the scan is the one the array version gave, bit for bit."""
    for k in range(ranges.size):
        r = ranges[k]
        for j in range(circles.shape[0]):
            ocx, ocy, rad = ox - circles[j, 0], oy - circles[j, 1], circles[j, 2]
            b = ocx * cos_t[k] + ocy * sin_t[k]
            disc = b * b - (ocx * ocx + ocy * ocy - rad * rad)
            if disc >= 0:
                t = -b - math.sqrt(disc)
                if t > 0 and t < r:
                    r = t
        far = r >= max_range - 1e-6
        if noise.size:
            r = r + noise[k]
        out[k] = np.inf if far else np.float32(max(r, min_range))
