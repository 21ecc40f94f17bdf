"""Recovery: what the car does when the safety stop has held it in front of something that stays.

Nav2's recovery subtree is the anchor (clear the costmap, spin, back up, wait, then navigate
again). An Ackermann car cannot spin, so here it is: notice the car is stuck (:class:`Stuck`),
back up a short way with the LiDAR watching what it can of behind (:class:`BackUp`), ask the
mission for a new route from where the car is (:class:`RequestReplan`), and go on; after
``max_tries`` recoveries in one leg :class:`Stuck` gives up with ``mission_failed``.

The arrangement (trees/city_driving.yaml) is a branch of its own just before Safety:

    Selector(memory false)[Sequence(Recovery, memory true)[Stuck, BackUp, RequestReplan],
                           Safety, Traffic, Mission, Idle]

Stuck is a cheap FAILURE on every tick until the safety stop (``/safety/obstacle``) has held the
car long enough; from then on the sequence's memory keeps the back-up going even though backing
out of the corridor's reach clears it (inside the Safety branch, that would halt the back-up
half way and send the car forward into the same spot on the same route).
"""

from __future__ import annotations

import math

from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register
from skills.pure_pursuit import PurePursuit
from skills.safety import WHEELBASE, rear_intrusions
from skills.trajectory import is_degenerate


@register
class Stuck(RaceBehaviour):
    """SUCCESS once the car has stood still for ``after_s`` in front of an obstacle that stays put.

    The obstacle is ObstacleAhead's ``/safety/obstacle`` (distance, curvature, blocked). The count
    starts again whenever it does not block, moves (its distance along the corridor changes by
    ``moved`` m: a person walking by is waited for, not backed away from), or the car moves.
    FAILURE while counting.

    Counts its successes per leg (``/mission/leg`` and ``/mission/goals_version``), from zero
    again once the car is ``progress`` m (odometry) from where the last recovery began: as Nav2's
    recovery node resets its retries when navigation succeeds, a car that got on after a
    recovery starts with the full budget at the next place. After ``max_tries`` at one place it
    gives up: ``mission_failed`` event, ``/mission/failed`` and
    ``/mission/state`` set to the reason, and FAILURE from then on in that leg (the safety stop
    holds the car; new goals start afresh).
    """

    PARAMS = {
        "after_s": Param(float, 3.0, "s stopped before recovering", minimum=0.0),
        "max_tries": Param(int, 3, "recoveries per leg before the mission fails", minimum=0),
        "moved": Param(float, 0.2, "m the obstacle may move and still count as the same", minimum=0.0),
        "progress": Param(float, 2.0, "m from the last recovery that reset the count", minimum=0.0),
        "still": Param(float, 0.05, "m/s below which the car counts as stopped", minimum=0.0),
    }
    KEYS = {
        "obstacle": Key("/safety/obstacle"),
        "odom": Key("/sensors/odom"),
        "leg": Key("/mission/leg"),
        "goals_version": Key("/mission/goals_version"),
        "failed": Key("/mission/failed", Access.WRITE, "why the mission gave up, or None"),
        "state": Key("/mission/state", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.since = None  # when this stop began
        self.distance = math.inf  # the obstacle's distance when the stop began
        self.leg = None
        self.tries = 0
        self.gave_up = False
        self.last_at = None  # odometry position where the last recovery began
        self.write("failed", None)

    def update(self) -> Status:
        now = self.now()
        leg = (self.read("goals_version", 0), self.read("leg", 0))
        if leg != self.leg:
            self.leg, self.tries, self.gave_up = leg, 0, False
            self.write("failed", None)
        if self.gave_up:
            self.feedback_message = f"gave up after {self.tries} recoveries"
            return Status.FAILURE
        distance, _, blocked = self.read("obstacle") or (math.inf, 0.0, False)
        odom = self.read("odom")
        moving = odom is not None and abs(odom.speed) > self.p.still
        if not blocked or moving or not math.isfinite(distance):
            self.since = None
            self.feedback_message = "not stopped by an obstacle"
            return Status.FAILURE
        if self.since is None or abs(distance - self.distance) > self.p.moved:
            self.since, self.distance = now, distance
        held = now - self.since
        if held < self.p.after_s:
            self.feedback_message = f"stopped {held:.1f}/{self.p.after_s:.1f} s"
            return Status.FAILURE
        self.since = None
        if odom is not None:
            if self.last_at is not None and math.dist((odom.x, odom.y), self.last_at) > self.p.progress:
                self.tries = 0  # the car got on since the last recovery: a new place
            self.last_at = (odom.x, odom.y)
        if self.tries >= self.p.max_tries:
            return self._give_up(distance)
        self.tries += 1
        self.feedback_message = f"stuck {held:.1f} s, {distance:.2f} m from an obstacle: recovery {self.tries}"
        self.emit("recovery", attempt=self.tries, max_tries=self.p.max_tries, obstacle_m=round(distance, 2))
        return Status.SUCCESS

    def _give_up(self, distance: float) -> Status:
        reason = f"stuck {distance:.2f} m from an obstacle after {self.tries} recoveries (leg {self.leg[1] + 1})"
        self.gave_up = True
        self.write("failed", reason)
        self.write("state", f"mission failed: {reason}")
        self.emit("mission_failed", reason=reason)
        self.feedback_message = reason
        return Status.FAILURE


@register
class BackUp(RaceBehaviour):
    """Reverse ``distance`` m at ``speed``, at SAFETY priority; RUNNING, then SUCCESS.

    The 270 degree LiDAR (``lidar_x`` ahead of the origin, the car's back ``rear_x`` behind it)
    sees nothing straight behind the car: a beam at 135 degrees passes the back only ``lidar_x -
    rear_x`` (0.36 m) to the side. So the back-up is short and slow, and the rear quarters the
    beams do see, ``watch_width`` either side and ``rear_clearance`` behind the back, are
    watched for whoever steps in behind the car from a side (they pass through them): a return
    there that came closer than reversing explains (skills.safety.rear_intrusions; a wall beside
    the car does not count) ends the back-up with FAILURE (and ``backup_blocked``), and the safety
    stop holds the car. FAILURE too after ``timeout_s``. With ``turn`` it reverses with the steering opposite to the one pure pursuit
    wants towards ``/mission/path`` from ``/sensors/pose``, which swings the nose towards the
    route: a three-point turn, one point per recovery.

    Reads ``/sensors/odom``, ``/sensors/scan`` and, with ``turn``, ``/mission/path`` and
    ``/sensors/pose``.
    """

    PARAMS = {
        "distance": Param(float, 0.5, "m to reverse", minimum=0.05, maximum=2.0),
        "speed": Param(float, 0.4, "m/s reversing", minimum=0.05, maximum=1.0),
        "turn": Param(bool, True, "steer so the nose swings towards the route"),
        "watch_width": Param(float, 0.5, "m either side of the car's axis watched behind", minimum=0.05),
        "rear_clearance": Param(float, 0.8, "m behind the car's back that must be clear", minimum=0.0),
        "rear_x": Param(float, -0.0875, "m from the car's origin to its back (negative: behind)"),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
        "timeout_s": Param(float, 5.0, "s before giving up", minimum=0.1),
        "wheelbase": Param(float, WHEELBASE, "m", minimum=0.05),
        "max_steering": Param(float, 0.34, "rad", minimum=0.01, maximum=1.0),
    }
    KEYS = {
        "odom": Key("/sensors/odom"),
        "scan": Key("/sensors/scan"),
        "path": Key("/mission/path"),
        "pose": Key("/sensors/pose"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.pursuit = PurePursuit(self.p.wheelbase, 1.0, max_steering=self.p.max_steering)
        self.start = None

    def initialise(self) -> None:
        odom = self.read("odom")
        self.start = (self.now(), odom.x if odom else 0.0, odom.y if odom else 0.0)
        self.steer = self._steering()
        scan = self.read("scan")
        self.before = scan.ranges.copy() if scan is not None else None

    def _steering(self) -> float:
        if not self.p.turn:
            return 0.0
        path, pose = self.read("path"), self.read("pose")
        if path is None or pose is None or len(path) < 2 or is_degenerate(path):
            return 0.0
        return -self.pursuit.step(path, pose.x, pose.y, pose.yaw).steering

    def update(self) -> Status:
        now = self.now()
        odom = self.read("odom")
        if odom is None:
            self.feedback_message = "no odometry"
            return Status.FAILURE
        done = math.hypot(odom.x - self.start[1], odom.y - self.start[2])
        if done >= self.p.distance:
            self.feedback_message = f"backed up {done:.2f} m"
            return Status.SUCCESS
        if now - self.start[0] > self.p.timeout_s:
            self.feedback_message = f"backed up only {done:.2f} m in {self.p.timeout_s:g} s"
            return Status.FAILURE
        scan = self.read("scan")
        if scan is not None and self.before is not None and self.before.shape == scan.ranges.shape:
            behind = rear_intrusions(scan.ranges, self.before, scan.angles, self.p.watch_width,
                                     self.p.rear_clearance, self.p.lidar_x - self.p.rear_x, done,
                                     range_min=scan.range_min)
            if len(behind) >= 3:
                self.feedback_message = f"something behind the car ({behind.min():.2f} m)"
                self.emit("backup_blocked", distance_m=round(float(behind.min()), 2))
                return Status.FAILURE
        self.propose(-self.p.speed, self.steer, Priority.SAFETY, "backing up")
        self.feedback_message = f"backing up {done:.2f}/{self.p.distance:.2f} m, steering {self.steer:+.2f}"
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        if self.arbiter is not None:
            self.arbiter.withdraw(self.name)  # a reverse command must not outlive the back-up


@register
class RequestReplan(RaceBehaviour):
    """Ask the mission for a new route from where the car is now; SUCCESS.

    Increments ``/mission/replan`` (PlanPath plans again when it changes) and sets
    ``/mission/replan_reason``; emits ``replan_requested``.
    """

    PARAMS = {"reason": Param(str, "recovery", "why, for the events")}
    KEYS = {
        "replan": Key("/mission/replan", Access.WRITE, "count of replan requests; PlanPath replans on a change"),
        "replan_reason": Key("/mission/replan_reason", Access.WRITE),
    }

    def update(self) -> Status:
        count = self.read("replan", 0) + 1
        self.write("replan", count)
        self.write("replan_reason", self.p.reason)
        self.emit("replan_requested", reason=self.p.reason, count=count)
        self.feedback_message = f"replan {count} requested"
        return Status.SUCCESS
