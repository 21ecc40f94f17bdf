"""Safety leaves: conditions that preempt everything else through the arbiter's SAFETY priority."""

from __future__ import annotations

import math

import numpy as np
from py_trees.common import Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.registry import register
from skills.safety import BeamDirections, corridor_returns, stopping_distance


@register
class ObstacleAhead(RaceBehaviour):
    """SUCCESS while LiDAR returns are in the corridor the car sweeps before it could stop.

    The corridor is ``half_width`` either side of the car's axis and reaches the larger of
    ``distance`` and the stopping distance at the odometry speed plus ``margin``. Once triggered it
    stays SUCCESS until the corridor has been clear for ``clear_s`` (a flickering return must not
    start and stop the car). A stale or missing scan counts as an obstacle when ``fail_safe``: no
    data, no driving. FAILURE when clear, so ``Sequence[ObstacleAhead, Stop]`` under a reactive
    selector stops the car and resumes by itself.

    Reads ``/sensors/scan``, ``/sensors/scan_received`` and ``/sensors/odom`` (speed).
    """

    PARAMS = {
        "distance": Param(float, 1.0, "minimum look-ahead, m", minimum=0.1),
        "half_width": Param(float, 0.3, "m either side of the car's axis", minimum=0.05),
        "margin": Param(float, 0.4, "kept free beyond the stopping distance, m", minimum=0.0),
        "decel": Param(float, 6.0, "braking deceleration the stopping distance assumes, m/s^2", minimum=0.5),
        "latency": Param(float, 0.1, "command-to-wheel latency, s", minimum=0.0),
        "lidar_x": Param(float, 0.0, "LiDAR position ahead of the car's origin, m"),
        "min_points": Param(int, 3, "returns needed (single-beam noise is ignored)", minimum=1),
        "clear_s": Param(float, 0.5, "s the corridor must be free before it clears", minimum=0.0),
        "max_age": Param(float, 0.5, "s after which a scan is stale", minimum=0.0),
        "fail_safe": Param(bool, True, "treat a missing or stale scan as an obstacle"),
    }
    KEYS = {
        "scan": Key("/sensors/scan"),
        "scan_received": Key("/sensors/scan_received"),
        "odom": Key("/sensors/odom"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        # Load (or compile) the corridor kernel now, not in the first tick (a lockstep simulator
        # waits for that tick's drive command only so long).
        corridor_returns(np.ones(3), np.zeros(3), 0.1, 0.0, 0.0, BeamDirections().of(np.zeros(3)))

    def initialise(self) -> None:
        if not hasattr(self, "blocked_until"):
            self.blocked_until = -math.inf
            self.held_reach = 0.0
            self.directions = BeamDirections()  # the LiDAR's beam cos/sin, kept between scans

    def update(self) -> Status:
        now = self.now()
        scan = self.read("scan")
        received = self.read("scan_received")
        if scan is None or received is None or now - received > self.p.max_age:
            self.feedback_message = "no fresh scan"
            return Status.SUCCESS if self.p.fail_safe else Status.FAILURE
        odom = self.read("odom")
        speed = odom.speed if odom is not None else 0.0
        reach = max(self.p.distance, stopping_distance(speed, self.p.decel, self.p.latency) + self.p.margin)
        # While triggered, keep the reach the trigger had: braking shrinks the stopping distance, and
        # a corridor that shrank with it would release the car towards the obstacle in small creeps.
        reach = max(reach, self.held_reach) if now < self.blocked_until else reach
        angles = scan.angles
        x = corridor_returns(scan.ranges, angles, self.p.half_width, scan.range_min, self.p.lidar_x,
                             self.directions.of(angles))
        hits = int(np.count_nonzero(x <= reach))
        if hits >= self.p.min_points:
            if now >= self.blocked_until:
                self.held_reach = reach
            self.blocked_until = now + self.p.clear_s
            self.feedback_message = f"{hits} returns within {reach:.2f} m (nearest {x.min():.2f} m)"
            return Status.SUCCESS
        if now < self.blocked_until:
            self.feedback_message = f"clearing ({self.blocked_until - now:.1f} s)"
            return Status.SUCCESS
        self.feedback_message = f"clear to {reach:.2f} m"
        return Status.FAILURE
