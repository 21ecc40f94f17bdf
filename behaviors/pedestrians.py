"""YieldToPedestrian: wait at traffic priority while a person is in, or walking into, the lane ahead."""

from __future__ import annotations

import math

import numpy as np
from py_trees.common import Access, Status

from behaviors.base import SCAN_IN_MAP_KEYS, Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register
from skills.maps import MapError, load_map
from skills.pedestrians import Tracker, clusters, in_the_way, pose_at, scan_in_map
from skills.safety import BeamDirections
from skills.trajectory import RouteCache, arc_lengths, is_degenerate, nearest_point, slice_by_arc

REASON = "yielding to pedestrian"


@register
class YieldToPedestrian(RaceBehaviour):
    """RUNNING, holding the car at TRAFFIC priority, while a person is in the lane ahead or walking
    into it; FAILURE otherwise, so the mission drives on.

    Every new scan is clustered and its person-sized clusters tracked in the map frame
    (skills.pedestrians); a track is a person once it has moved ``min_travel`` m (a pillar or a
    parked box never does: those are the safety corridor's business). The lane is
    ``/mission/path`` from the car's nearest point for ``look_ahead`` m (straight ahead when
    there is no route), ``half_width`` either side. A person standing in it, or moving and
    predicted to enter it within ``horizon`` s, blocks the way at distance d along it.

    With a ``map``, returns within ``wall_clearance`` of its walls are dropped before clustering:
    they are the walls and pillars the map already holds. Their LiDAR outline slides along them as
    the car drives (the part of a pillar in view changes), which a tracker in the map frame takes
    for motion; in the basement's corridors that made 10-26 "people" a run. A person beside a wall
    keeps the returns on the open floor, and is split off the wall by the same cut. The scan is
    put in the map from the pose moved on (or back) to the scan's stamp with the odometry's twist.

    While blocked, and for ``clear_s`` after the way is clear, the car stops ``standoff`` m short
    of d: first a speed limit at TRAFFIC priority of sqrt(2 ``decel`` (d - standoff)) (FAILURE, so
    the mission keeps steering as it slows), then, once there (or already closer), a stop
    proposal (RUNNING). Emits ``stopped_for`` once per yield with the person's position and
    ``yield_clear`` when it lets the car go.

    Reads ``/sensors/scan``, ``/sensors/scan_received``, ``/sensors/pose``, ``/sensors/odom`` and
    ``/mission/path``; writes ``/traffic/pedestrian``: ``{"x", "y", "speed", "distance",
    "standing"}`` of the person the car waits for, or None.
    """

    PARAMS = {
        "look_ahead": Param(float, 5.0, "m of lane ahead that is watched", minimum=0.5),
        "half_width": Param(float, 0.6, "m either side of the lane that count as in it", minimum=0.1),
        "horizon": Param(float, 2.0, "s a walking person's path is predicted for", minimum=0.0),
        "min_speed": Param(float, 0.25, "m/s below which a person counts as standing", minimum=0.0),
        "min_travel": Param(float, 0.4, "m a cluster must have moved to count as a person", minimum=0.0),
        "standoff": Param(float, 1.3, "m from the car's origin to the person where the car stops", minimum=0.0),
        "decel": Param(float, 1.5, "m/s^2 of the braking towards the stop", minimum=0.1),
        "clear_s": Param(float, 1.0, "s the way must be clear before the car goes", minimum=0.0),
        "gap": Param(float, 0.2, "m between returns that splits clusters", minimum=0.01),
        "max_width": Param(float, 0.9, "m; wider clusters are walls", minimum=0.1),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
        "map": Param("path", None, "ROS map_server YAML: returns next to its walls are not people"),
        "wall_clearance": Param(float, 0.15, "m from a mapped wall within which a return is the wall",
                                minimum=0.0),
        "max_age": Param(float, 0.5, "s after which the scan or pose is stale", minimum=0.0),
    }
    KEYS = {
        **SCAN_IN_MAP_KEYS,
        "path": Key("/mission/path"),
        "pedestrian": Key("/traffic/pedestrian", Access.WRITE, "the person the car waits for, or None"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.tracker = Tracker(min_travel=self.p.min_travel)
        self.directions = BeamDirections()  # the beams' cos and sin, kept between scans
        self.floor = self.open_floor = None
        if self.p.map is not None:
            try:
                self.floor = load_map(self.p.map)
            except MapError as exc:
                raise MapError(f"{self.name}: {exc}") from exc
            self.open_floor = self.floor.inflated_free(self.p.wall_clearance)
        self.scan_stamp = None
        self.blocked_until = -math.inf
        self.waiting_for = None  # skills.pedestrians.InTheWay, while yielding
        self.yielding = False  # a stopped_for event went out for this yield
        self.limit_source = f"{self.name} (approach)"
        self.routes = RouteCache()  # the route's arc lengths, once per route rather than per tick
        warm = np.array([[0.0, 0.0], [1.0, 0.0]])
        nearest_point(warm, (0.5, 0.5))
        slice_by_arc(warm, 0.1, 0.9, arc_lengths(warm))
        beams = np.zeros(3)  # the scan kernel, for the types a scan brings (float64 ranges and directions)
        scan_in_map(beams, beams, 0.0, 1.0, 0.0, (0.0, 0.0, 0.0), self.directions.of(beams), self.floor,
                    self.open_floor)
        decoded = np.zeros(3, dtype=np.float32)  # and a decoded scan's read-only float32 ranges
        decoded.flags.writeable = False
        scan_in_map(decoded, beams, 0.0, 1.0, 0.0, (0.0, 0.0, 0.0), self.directions.of(beams), self.floor,
                    self.open_floor)
        self.directions = BeamDirections()
        clusters(np.zeros((1, 2)), self.p.gap, 3, self.p.max_width)
        self.write("pedestrian", None)

    def lane(self, pose) -> np.ndarray:
        """The lane ahead of the car, map frame, starting at the car's nearest point on the route."""
        path = self.read("path")
        route = self.routes.of(path) if path is not None and len(path) >= 2 else None
        if route is not None and not route.degenerate:
            cum = route.arc_lengths
            s = nearest_point(path, (pose.x, pose.y)).arc_length
            ahead = slice_by_arc(path, s, min(float(cum[-1]), s + self.p.look_ahead), cum)
            if not is_degenerate(ahead):
                return ahead
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        return np.array([[pose.x, pose.y], [pose.x + self.p.look_ahead * c, pose.y + self.p.look_ahead * s]])

    def _observe(self, scan, pose) -> None:
        if scan.stamp == self.scan_stamp:
            return  # one tracker step per scan, not per tick
        self.scan_stamp = scan.stamp
        odom = self.read("odom") or pose
        skew = min(max(scan.stamp - pose.stamp, -self.p.max_age), self.p.max_age)
        # the returns in the map, those next to its walls dropped: one pass over the beams
        angles = scan.angles
        pts = scan_in_map(scan.ranges, angles, scan.range_min, self.p.look_ahead + 3.0, self.p.lidar_x,
                          pose_at(pose.x, pose.y, pose.yaw, odom.speed, odom.yaw_rate, skew),
                          self.directions.of(angles), self.floor, self.open_floor)
        found = clusters(pts, self.p.gap, 3, self.p.max_width)
        self.tracker.update(scan.stamp, np.array([(c.x, c.y) for c in found]))

    def update(self) -> Status:
        now = self.now()
        scan, pose = self.read("scan"), self.read("pose")
        scan_received, pose_received = self.read("scan_received"), self.read("pose_received")
        fresh = (scan_received is not None and now - scan_received <= self.p.max_age
                 and pose_received is not None and now - pose_received <= self.p.max_age)
        if scan is None or pose is None or not fresh:
            self.feedback_message = "no fresh scan and pose"
            return self._release()  # blind is the safety branch's business
        self._observe(scan, pose)
        people = [tr for tr in self.tracker.tracks if self.tracker.is_person(tr)]
        # the lane only matters to a person: with nobody tracked, in_the_way finds nobody anyway
        way = in_the_way(people, self.lane(pose), self.p.half_width, self.p.horizon, self.p.min_speed) if people else []
        if way:
            self.waiting_for = way[0]
            self.blocked_until = now + self.p.clear_s
        if now >= self.blocked_until or self.waiting_for is None:
            self.feedback_message = f"way clear ({len(people)} people tracked)"
            return self._release()
        w = self.waiting_for
        self.write("pedestrian", {"x": round(w.x, 3), "y": round(w.y, 3), "speed": round(w.speed, 3),
                                  "distance": round(w.distance, 3), "standing": w.standing})
        if not self.yielding:
            self.yielding = True
            self.emit("stopped_for", what="pedestrian", position=[round(w.x, 2), round(w.y, 2)],
                      distance=round(w.distance, 2), standing=w.standing)
        room = w.distance - self.p.standoff if way else 0.0  # once clear, hold where the car is
        odom = self.read("odom")
        moving = odom is not None and abs(odom.speed) > 0.05
        if room > 0.05 and (moving or room > 0.3):
            cap = math.sqrt(2.0 * self.p.decel * room)
            self.arbiter.limit(self.limit_source, cap, Priority.TRAFFIC, REASON)
            self.feedback_message = f"slowing to {cap:.2f} m/s for pedestrian at {w.distance:.1f} m"
            return Status.FAILURE
        self.propose(0.0, 0.0, Priority.TRAFFIC, REASON)
        self.feedback_message = (f"waiting for pedestrian at ({w.x:.1f}, {w.y:.1f})" if way else
                                 f"way clear, going in {self.blocked_until - now:.1f} s")
        return Status.RUNNING

    def _release(self) -> Status:
        self.arbiter.withdraw_limit(self.limit_source)
        if self.yielding:
            self.yielding = False
            self.emit("yield_clear", what="pedestrian")
        if self.waiting_for is not None:
            self.waiting_for = None
            self.write("pedestrian", None)
        return Status.FAILURE
