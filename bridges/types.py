"""The plain values that cross the bridge: what skills and behaviours see instead of ROS messages.

Times are seconds as floats (ROS ``stamp`` seconds + nanoseconds * 1e-9). Arrays are numpy, and an
image is a view on the received buffer, not a copy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np


@dataclass(slots=True)
class Scan:
    """A planar LiDAR scan; ``ranges[i]`` is at ``angle_min + i * angle_increment`` (radians)."""

    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # float32, metres; inf or nan where there is no return
    frame_id: str = "laser"
    scan_time: float = 0.0

    @property
    def angles(self) -> np.ndarray:
        """Read-only: every scan of a LiDAR has the same angles, so they are built once."""
        return _angles(self.angle_min, self.angle_increment, len(self.ranges))


@lru_cache(maxsize=8)
def _angles(angle_min: float, angle_increment: float, n: int) -> np.ndarray:
    a = angle_min + angle_increment * np.arange(n)
    a.flags.writeable = False
    return a


@dataclass(slots=True)
class Image:
    """A bgr8 camera frame, ``pixels[row, col, channel]``."""

    stamp: float
    pixels: np.ndarray  # (height, width, 3) uint8, BGR
    frame_id: str = "camera"


@dataclass(slots=True)
class Odometry:
    """A planar pose and twist, from wheel odometry or localization."""

    stamp: float
    x: float
    y: float
    yaw: float
    speed: float = 0.0  # forward velocity in the body frame, m/s
    yaw_rate: float = 0.0  # rad/s
    frame_id: str = "odom"
    child_frame_id: str = "base_link"
    covariance: np.ndarray = field(default_factory=lambda: np.zeros(36))


@dataclass(slots=True)
class Drive:
    """An Ackermann drive command: forward speed (m/s) and front-wheel steering angle (rad)."""

    stamp: float
    speed: float
    steering_angle: float
    steering_angle_velocity: float = 0.0
    acceleration: float = 0.0
    jerk: float = 0.0
    frame_id: str = "base_link"


@dataclass(slots=True)
class PoseList:
    """A list of planar poses (x, y, yaw), e.g. goals clicked in RViz (PoseArray)."""

    stamp: float
    poses: list[tuple[float, float, float]]
    frame_id: str = "map"


@dataclass(slots=True)
class Pose:
    """One planar pose (PoseStamped, or PoseWithCovarianceStamped with its 6x6 covariance).

    Kept apart from :class:`Odometry` because a pose estimate has no twist and no child frame; a
    consumer that gets a Pose knows nothing claimed the car's velocity.
    """

    stamp: float
    x: float
    y: float
    yaw: float
    frame_id: str = "map"
    covariance: np.ndarray | None = None  # (36,) float64, row-major 6x6; None for PoseStamped
