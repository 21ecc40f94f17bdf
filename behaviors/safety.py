"""Safety leaves: conditions that preempt everything else through the arbiter's SAFETY priority."""

from __future__ import annotations

import math

import numpy as np
from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register
from skills.pure_pursuit import PurePursuit
from skills.safety import (
    WHEELBASE,
    BeamDirections,
    arc_corridor_returns,
    arc_curvature,
    corridor_stats,
    slow_speed,
    stopping_distance,
)
from skills.trajectory import RouteCache

SLOW_REASON = "slowing: obstacle on the arc ahead"


@register
class ObstacleAhead(RaceBehaviour):
    """SUCCESS while LiDAR returns are in the corridor the car sweeps before it could stop.

    The corridor is ``half_width`` either side of the arc the car will drive and reaches the larger
    of ``distance`` and the stopping distance at the odometry speed plus ``margin``. Once triggered
    it stays SUCCESS until the corridor has been clear for ``clear_s`` (a flickering return must not
    start and stop the car). A stale or missing scan counts as an obstacle when ``fail_safe``: no
    data, no driving. FAILURE when clear, so ``Sequence[ObstacleAhead, Stop]`` under a reactive
    selector stops the car and resumes by itself.

    ``arc: straight`` is a straight corridor along the car's axis. ``arc: path`` bends it along
    the arc of radius L / tan(steering) that pure pursuit would steer to reach ``/mission/path``
    at the corridor's end from ``/sensors/pose`` (straight while there is no path or pose). The
    path, not the last command, because the command is what the arbiter sent: zero steering
    while this very leaf holds the car, so a corridor bent by it would stay straight, see the
    wall of the corner the route turns away from, and never release the car; the path is the
    intent that survives a preemption, and what the car will steer as soon as it is released.

    With ``slow_zone`` > 0, returns up to that many metres beyond the stop zone (not in it) put a
    speed limit at SAFETY priority (``Arbiter.limit``) of sqrt(2 ``slow_decel`` d), d the room left
    before the stop zone, but at least ``slow_speed``: the car brakes gently and arrives at the
    stop zone slowly, rather than braking hard at its edge. The leaf still returns FAILURE there,
    so the mission keeps steering. The limit is held ``clear_s`` after the last such return.

    With ``arc: path``, while ``/mission/reversing`` (the car backing out of a goal along a
    planned arc, behaviors.navigation.FollowPath) it is clear: the corridor is ahead and the car
    moves away from it.

    Reads ``/sensors/scan``, ``/sensors/scan_received`` and ``/sensors/odom`` (speed); with
    ``arc: path`` also ``/mission/path``, ``/sensors/pose`` and ``/mission/reversing``. Writes ``/safety/obstacle``:
    (the nearest return's distance along the corridor, inf when clear; the corridor's curvature;
    whether this leaf holds the car), for behaviors.recovery.Stuck.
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
        "arc": Param(str, "straight", "corridor shape: straight ahead, or along the arc to the path",
                     choices=("straight", "path")),
        "wheelbase": Param(float, WHEELBASE, "m", minimum=0.05),
        "max_steering": Param(float, 0.34, "rad; the tightest arc the car can drive", minimum=0.01, maximum=1.0),
        "slow_zone": Param(float, 0.0, "m beyond the stop zone where the speed is limited (0: off)", minimum=0.0),
        "slow_decel": Param(float, 1.0, "m/s^2 of the gentle braking in the slow zone", minimum=0.1),
        "slow_speed": Param(float, 0.5, "m/s the slow zone never limits below", minimum=0.0),
    }
    KEYS = {
        "scan": Key("/sensors/scan"),
        "scan_received": Key("/sensors/scan_received"),
        "odom": Key("/sensors/odom"),
        "path": Key("/mission/path"),
        "pose": Key("/sensors/pose"),
        "reversing": Key("/mission/reversing", doc="the car is backing out along its route (FollowPath)"),
        "obstacle": Key("/safety/obstacle", Access.WRITE, "(distance along the corridor, curvature, blocked)"),
    }

    def keys_used(self) -> dict[str, Key]:
        if self.p.arc == "path":
            return self.KEYS
        return {k: v for k, v in self.KEYS.items() if k not in ("path", "pose", "reversing")}

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        # Load (or compile) the corridor kernels now, not in the first tick (a lockstep simulator
        # waits for that tick's drive command only so long).
        decoded = np.ones(3, dtype=np.float32)  # a decoded scan's ranges: float32, read-only
        decoded.flags.writeable = False
        for k in (0.0, 1.0):
            for ranges in (np.ones(3), decoded):
                s = arc_corridor_returns(ranges, np.zeros(3), 0.1, k, 0.0, 0.0, BeamDirections().of(np.zeros(3)))
            corridor_stats(s, 1.0, 1.0, self.p.min_points)
        self.pursuit = PurePursuit(self.p.wheelbase, 1.0, max_steering=self.p.max_steering)
        self.slow_source = f"{self.name} (slow zone)"
        self.routes = RouteCache()  # the route's cleaned form, once per route rather than per tick

    def initialise(self) -> None:
        if not hasattr(self, "blocked_until"):
            self.blocked_until = -math.inf
            self.held_reach = 0.0
            self.slow_until, self.slow_cap = -math.inf, 0.0
            self.directions = BeamDirections()  # the LiDAR's beam cos/sin, kept between scans

    def curvature(self, reach: float) -> float:
        """Of the arc the car will drive next (1/m, left positive); 0 for the straight corridor."""
        if self.p.arc != "path":
            return 0.0
        path, pose = self.read("path"), self.read("pose")
        if path is None or pose is None or len(path) < 2:
            return 0.0
        route = self.routes.of(path)
        if route.degenerate:
            return 0.0
        self.pursuit.lookahead = self.pursuit.max_lookahead = reach
        return arc_curvature(self.pursuit.steering(route.clean, pose.x, pose.y, pose.yaw), self.p.wheelbase)

    def update(self) -> Status:
        now = self.now()
        if self.p.arc == "path" and self.read("reversing", False):
            # backing out along the route (a planned departure): the car moves away from what is
            # ahead, and FollowPath watches what the LiDAR sees behind
            self.blocked_until = -math.inf
            self.write("obstacle", (math.inf, 0.0, False))
            if self.p.slow_zone > 0:
                self.arbiter.withdraw_limit(self.slow_source)
            self.feedback_message = "backing out: the corridor ahead does not apply"
            return Status.FAILURE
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
        k = self.curvature(reach + self.p.slow_zone)
        angles = scan.angles
        s = arc_corridor_returns(scan.ranges, angles, self.p.half_width, k, scan.range_min, self.p.lidar_x,
                                 self.directions.of(angles))
        # the returns within reach, the nearest, and the slow zone's: one pass over s
        hits, nearest, slow_n, slow_kth = corridor_stats(s, reach, reach + self.p.slow_zone, self.p.min_points)
        if hits >= self.p.min_points:
            if now >= self.blocked_until:
                self.held_reach = reach
            self.blocked_until = now + self.p.clear_s
            self.write("obstacle", (nearest, k, True))
            self.feedback_message = f"{hits} returns within {reach:.2f} m (nearest {nearest:.2f} m, arc radius {_radius(k)})"
            return Status.SUCCESS
        self.write("obstacle", (nearest, k, now < self.blocked_until))
        if now < self.blocked_until:
            self.feedback_message = f"clearing ({self.blocked_until - now:.1f} s)"
            return Status.SUCCESS
        if self.p.slow_zone > 0:
            if slow_n >= self.p.min_points:
                self.slow_cap = slow_speed(slow_kth, reach, self.p.slow_decel, self.p.slow_speed)
                self.slow_until = now + self.p.clear_s
            if now < self.slow_until:  # held like the stop, so a flickering return does not flicker the limit
                self.arbiter.limit(self.slow_source, self.slow_cap, Priority.SAFETY, SLOW_REASON)
                self.feedback_message = f"slowing to {self.slow_cap:.2f} m/s: return on the arc ahead"
                return Status.FAILURE
            self.arbiter.withdraw_limit(self.slow_source)
        self.feedback_message = f"clear to {reach:.2f} m"
        return Status.FAILURE


def _radius(k: float) -> str:
    return "inf" if k == 0.0 else f"{1.0 / k:+.2f} m"
