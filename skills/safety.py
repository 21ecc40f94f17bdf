"""The LiDAR safety check: what is inside the corridor the car will sweep before it can stop?

Pure geometry on one scan, so the check can run on every scan, be tested on hand-made scans, and be
reused by the simulator's scorer. The corridor is the car's width plus a margin, straight ahead;
its length is at least a fixed look-ahead and at least the stopping distance at the current speed
(latency plus braking) plus a margin.
"""

from __future__ import annotations

import numpy as np


def stopping_distance(speed: float, decel: float = 6.0, latency: float = 0.1) -> float:
    """Metres travelled from now until stopped: ``latency`` at ``speed``, then braking at ``decel``."""
    v = abs(float(speed))
    return v * latency + v * v / (2.0 * decel)


def corridor_returns(ranges: np.ndarray, angles: np.ndarray, half_width: float,
                     range_min: float = 0.0, x_offset: float = 0.0) -> np.ndarray:
    """Distances ahead (m, from the car's origin) of the returns with x > 0 and |y| <= half_width.

    ``x_offset`` is the LiDAR's position ahead of the car's origin. Returns below ``range_min`` and
    non-finite ones are not returns (a driver's way of saying "nothing"), so they are ignored
    rather than treated as obstacles at 0 m.
    """
    r = np.asarray(ranges, dtype=np.float64)
    valid = np.isfinite(r) & (r >= range_min)
    r, a = r[valid], np.asarray(angles)[valid]
    x = r * np.cos(a) + x_offset
    y = r * np.sin(a)
    return x[(x > 0.0) & (np.abs(y) <= half_width)]


def corridor_clearance(ranges: np.ndarray, angles: np.ndarray, half_width: float,
                       range_min: float = 0.0, x_offset: float = 0.0) -> float:
    """Distance to the nearest return in the corridor; inf when it is clear."""
    x = corridor_returns(ranges, angles, half_width, range_min, x_offset)
    return float(x.min()) if len(x) else float("inf")
