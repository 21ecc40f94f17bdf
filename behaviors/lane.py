"""Track racing leaves: follow the lane from the camera, count laps.

``FollowLane`` runs the lane detector on each new camera frame and feeds the lane follower
(skills.lane, skills.lane_follow); between frames and through short dropouts the follower's
tracker carries on. ``CountLaps`` keeps the lap count on the blackboard, not in itself, so a
safety preemption (which stops and later restarts the mission branch) does not lose laps.
The safety branch of trees/track_racing.yaml uses behaviors.safety.ObstacleAhead.
"""

from __future__ import annotations

import dataclasses
import math

from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.common import PRIORITY_PARAM, priority_value
from behaviors.registry import register
from skills.lane import DEFAULT_PARAMS, detect_lane
from skills.lane_follow import FollowParams, LaneFollower, LineObservation


@register
class FollowLane(RaceBehaviour):
    """Follow the left (or ``side: right``) line of the own lane at ``offset`` and ``speed``; RUNNING.

    Reads ``/sensors/image`` and ``/sensors/odom``; writes ``/lane/estimate`` (the latest
    LaneEstimate) and ``/lane/state``. Proposes the follower's command at ``priority``: it slows
    and then stops by itself when the line is lost, and resumes when it is seen again.

    With ``compensate`` each frame is taken at its capture stamp and the command is aimed at when
    it acts, the car profile's ``car.actuation_latency_s`` later (skills.lane_follow). The right
    line is followed as the left one in a mirrored world: lines, yaw rate and steering change sign.
    """

    PARAMS = {
        "speed": Param(float, 4.0, "set speed, m/s", minimum=0.0, maximum=4.0),
        "offset": Param(float, 0.5, "distance kept from the left line, m", minimum=0.1, maximum=1.0),
        "hold": Param(float, 0.3, "seconds a lost line is held at full speed", minimum=0.0),
        "stop_after": Param(float, 1.0, "seconds after which a lost line stops the car", minimum=0.0),
        "curve_slowdown": Param(float, 0.0, "speed reduction per radian of steering (fraction)", minimum=0.0, maximum=2.9),
        "side": Param(str, "left", "which line of the own lane to follow: the inner one of the "
                      "direction of travel (left counter-clockwise)", choices=("left", "right")),
        "compensate": Param(bool, True, "predict each frame from its capture stamp to when the command acts"),
        "horizon": Param(str, "camera", "vanishing-point horizon: the real camera's measured row, or "
                         "the homography's line (a camera rendered through it)", choices=("camera", "homography")),
        "priority": PRIORITY_PARAM,
    }
    KEYS = {
        "image": Key("/sensors/image", doc="bridges.types.Image"),
        "odom": Key("/sensors/odom", doc="bridges.types.Odometry"),
        "estimate": Key("/lane/estimate", Access.WRITE, "skills.lane.LaneEstimate of the last frame"),
        "state": Key("/lane/state", Access.WRITE, "follower state: tracking, holding, slowing, stopped, waiting"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.lane_params = DEFAULT_PARAMS if self.p.horizon == "camera" else dataclasses.replace(DEFAULT_PARAMS, horizon_v=None)
        self.follow_params = FollowParams(
            target_offset_m=self.p.offset, speed=self.p.speed, hold_s=self.p.hold,
            stop_after_s=max(self.p.stop_after, self.p.hold), curve_slowdown=self.p.curve_slowdown,
            lookahead_m=self.lane_params.check_x_m, compensate=self.p.compensate,
            actuation_latency_s=getattr(self.profile, "actuation_latency_s", 0.0),
        )
        self.mirror = -1.0 if self.p.side == "right" else 1.0
        self.follower = LaneFollower(self.follow_params)
        self.last_frame = None
        self.frames = 0
        self.bad_frames = 0

    def update(self) -> Status:
        obs = None
        dropped = ""
        image = self.read("image")
        if image is not None and image.stamp != self.last_frame:
            self.last_frame = image.stamp
            try:
                est = detect_lane(image.pixels, self.lane_params)
            except ValueError as exc:  # wrong size or type: drop the frame, count it, carry on
                self.bad_frames += 1
                dropped = f" (frame dropped: {exc}; {self.bad_frames} so far)"
            else:
                self.frames += 1
                self.bb.estimate = est
                obs = self._observation(est)
        odom = self.read("odom")
        speed = None if odom is None else odom.speed
        yaw_rate = None if odom is None else self.mirror * odom.yaw_rate
        stamp = None if obs is None else image.stamp
        now = self.now()
        try:
            cmd = self.follower.update(now, obs, speed, yaw_rate, stamp)
        except ValueError:  # the clock went backwards (a restarted simulation): start afresh
            self.follower.reset()
            cmd = self.follower.update(now, obs, speed, yaw_rate, stamp)
        self.bb.state = cmd.state
        steering = self.mirror * cmd.steering
        err = "-" if cmd.offset_error is None else f"{cmd.offset_error:+.2f} m"
        self.feedback_message = f"{cmd.state} {cmd.speed:.1f} m/s steer {steering:+.2f} err {err}{dropped}"
        self.propose(cmd.speed, steering, priority_value(self.p.priority), f"lane {cmd.state}")
        return Status.RUNNING

    def clock_jumped(self, step: float) -> None:
        self.follower.shift(step)

    def _observation(self, est) -> LineObservation:
        obs = LineObservation.from_estimate(est, self.lane_params.check_x_m)
        if self.mirror > 0:
            return obs

        def flip(line):
            return None if line is None else (-line[0], -line[1])

        return LineObservation(flip(obs.right), flip(obs.left), obs.x_m, obs.confidence)


@register
class CountLaps(RaceBehaviour):
    """FAILURE while laps remain, SUCCESS once ``laps`` laps are done; counts on every tick.

    Put it first in a sequence with a stop, ahead of the driving leaf in a selector, so it is
    ticked every tick and the stop takes over when the race is done.

    A lap is a forward crossing of the start gate: the line through the first pose seen,
    perpendicular to its heading, within ``gate_half_width`` of it, after at least ``min_lap``
    metres of driving. Reads ``/sensors/odom`` (or ``/sensors/pose``); writes ``/mission/laps``,
    ``/mission/lap_times`` and ``/mission/state``.
    """

    PARAMS = {
        "laps": Param(int, 3, "laps to drive", minimum=1),
        "source": Param(str, "odom", "pose source", choices=("odom", "pose")),
        "gate_half_width": Param(float, 4.0, "m either side of the start point", minimum=0.1),
        "min_lap": Param(float, 50.0, "m driven before a crossing counts", minimum=0.0),
    }
    KEYS = {
        "odom": Key("/sensors/odom"),
        "pose": Key("/sensors/pose"),
        "count": Key("/mission/laps", Access.WRITE),
        "lap_times": Key("/mission/lap_times", Access.WRITE),
        "mission_state": Key("/mission/state", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.gate = None  # (x, y, cos, sin) of the start pose
        self.prev = None  # last (x, y)
        self.since_gate = 0.0  # metres driven since the last crossing
        self.lap_started = None
        self.bb.count = 0
        self.bb.lap_times = []

    def update(self) -> Status:
        count = self.read("count", 0)
        if count >= self.p.laps:
            self.feedback_message = f"{count}/{self.p.laps} laps done"
            return Status.SUCCESS
        pose = self.read(self.p.source)
        if pose is None:
            self.feedback_message = f"no {self.p.source} yet"
            return Status.FAILURE
        x, y = float(pose.x), float(pose.y)
        if not (math.isfinite(x) and math.isfinite(y)):
            return Status.FAILURE
        now = self.now()
        if self.gate is None:
            self.gate = (x, y, math.cos(pose.yaw), math.sin(pose.yaw))
            self.lap_started = now
        elif self.prev is not None:
            gx, gy, c, s = self.gate
            before = (self.prev[0] - gx) * c + (self.prev[1] - gy) * s
            after = (x - gx) * c + (y - gy) * s
            lateral = abs(-(x - gx) * s + (y - gy) * c)
            self.since_gate += math.hypot(x - self.prev[0], y - self.prev[1])
            if before < 0.0 <= after and lateral <= self.p.gate_half_width and self.since_gate >= self.p.min_lap:
                count += 1
                self.bb.count = count
                self.bb.lap_times = [*self.read("lap_times", []), now - self.lap_started]
                self.lap_started = now
                self.since_gate = 0.0
                self.emit("lap", lap=count, time_s=self.bb.lap_times[-1])
        self.prev = (x, y)
        self.bb.mission_state = f"lap {min(count + 1, self.p.laps)}/{self.p.laps}"
        self.feedback_message = f"{count}/{self.p.laps} laps, {self.since_gate:.0f} m into this one"
        return Status.SUCCESS if count >= self.p.laps else Status.FAILURE
