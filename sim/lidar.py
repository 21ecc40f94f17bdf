"""The simulated 2-D LiDAR: the map through the shared ray caster, pedestrians as circles on top.

Defaults are the course scanner (1081 beams over 270 degrees at 40 Hz). Beams that hit nothing
within ``max_range`` return ``inf``, as a Hokuyo driver reports no return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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
            ranges = self.caster.cast(ox, oy, theta).astype(np.float64)
            self._last = (key, theta, ranges)
        if circles:
            dx, dy = np.cos(theta), np.sin(theta)
            for cx, cy, r in circles:
                if math.hypot(cx - ox, cy - oy) - r > self.p.max_range:
                    continue
                ocx, ocy = ox - cx, oy - cy
                b = ocx * dx + ocy * dy
                c = ocx * ocx + ocy * ocy - r * r
                disc = b * b - c
                with np.errstate(invalid="ignore"):
                    t = -b - np.sqrt(disc)
                hit = (disc >= 0) & (t > 0)
                ranges = np.where(hit & (t < ranges), t, ranges)
        far = ranges >= self.p.max_range - 1e-6
        if rng is not None and self.p.noise_std > 0:
            ranges = ranges + rng.normal(0.0, self.p.noise_std, ranges.shape)
        ranges = np.maximum(ranges, self.p.min_range)
        ranges[far] = np.inf
        return ranges.astype(np.float32)
