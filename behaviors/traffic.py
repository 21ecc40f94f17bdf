"""Traffic rules from the camera: stop for a red light, stop at a stop sign.

Both leaves follow the traffic branch's pattern (see also behaviors.pedestrians): while the car
must slow for something ahead they put a speed limit at TRAFFIC priority and return FAILURE, so
the mission keeps steering as the car slows smoothly; once the car is where it must stand they
propose a stop at TRAFFIC priority and return RUNNING (the mission is preempted, and resumes where
the car is when they let go). Every stop says why: the reason names what the car stopped for and
where, a ``stopped_for`` event carries its position, and the service's status shows it.

Camera frames are read once each (a tick without a new frame reuses the last verdict), and only
while the traffic map puts a light or a sign where the camera could see it: the map gate, which
also stops a red blob elsewhere (a red box, a stop sign) from stopping the car.

The traffic map is the ``traffic`` file (a tree argument; ``racetree sim`` binds it to the world
file): a world YAML's ``traffic_lights`` and ``stop_signs``, or the original team's
``stop_lights.json`` (lights only, no yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from py_trees.common import Access, Status

from behaviors.base import SCAN_IN_MAP_KEYS, Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register
from skills import stoplight
from skills.colour import ColourTable, FrameColours
from skills.homography import Homography
from skills.maps import MapError, load_map
from skills.pedestrians import scan_points
from skills.safety import BeamDirections
from skills.stoplight import (
    AMBER,
    GREEN,
    NONE,
    RED,
    LightState,
    MappedLight,
    light_ahead,
    light_bands,
    parse_traffic_map,
    read_light,
)
from skills.stopsign import detect_stop_signs, sign_band, sign_ground_point

FRONT_OVERHANG = 0.4125  # m from base_link to the front bumper (sim.car.CarParams)
FOV_DEG = 100.0  # the course camera's horizontal field of view (fitted pinhole: f 269 px over 672 px)


@dataclass(frozen=True)
class MappedCrosswalk:
    """A painted crosswalk: centre, walking direction ``yaw``, ``length`` along it, ``width`` along the road."""

    x: float
    y: float
    yaw: float
    length: float
    width: float


def load_world_traffic(path: str | Path) -> tuple[list[MappedLight], list[MappedLight], list[MappedCrosswalk]]:
    """(lights, signs, crosswalks) of a world YAML or a ``stop_lights.json``; MapError names the file
    and entry."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())  # JSON is YAML
    except OSError as exc:
        raise MapError(f"{path}: cannot read the traffic map ({exc.strerror or exc})") from exc
    except yaml.YAMLError as exc:
        raise MapError(f"{path}: not YAML or JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise MapError(f"{path}: a traffic map is a mapping with 'traffic_lights' and/or 'stop_signs'")
    lights = parse_traffic_map(doc, str(path)) if "traffic_lights" in doc else []
    signs = parse_traffic_map(doc, str(path), key="stop_signs") if "stop_signs" in doc else []
    crosswalks = []
    for i, c in enumerate(doc.get("crosswalks") or []):
        try:
            crosswalks.append(MappedCrosswalk(*(float(c[k]) for k in ("x", "y", "yaw", "length")),
                                              float(c.get("width", 1.0))))
        except (TypeError, KeyError, ValueError, AttributeError):
            raise MapError(f"{path}: crosswalks[{i}] needs numbers x, y, yaw, length (and width), got {c!r}") from None
    return lights, signs, crosswalks


def crosswalk_ahead(pose, crosswalks: list[MappedCrosswalk], reach: float):
    """(crosswalk, metres from base_link to its near stripes, the car's position along its walking
    direction from its centre) of the nearest crosswalk the car is driving across, or None."""
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    best = None
    for cw in crosswalks:
        dx, dy = cw.x - pose.x, cw.y - pose.y
        along = dx * c + dy * s - cw.width / 2.0  # to the near edge, along the car's heading
        wc, ws = math.cos(cw.yaw), math.sin(cw.yaw)
        offset = -(dx * wc + dy * ws)
        across = abs(c * wc + s * ws) < 0.7  # driving across the stripes, not along them
        if (across and -cw.width - 1.0 < along <= reach and abs(offset) <= cw.length / 2.0 + 0.5
                and (best is None or along < best[1])):
            best = (cw, along, offset)
    return best


def line_distance(pose, obj: MappedLight) -> float:
    """How far base_link is before the line through ``obj`` across the car's way (negative: past it).

    The line is perpendicular to the object's facing (its yaw, towards the cars it controls), as
    the course scores it; without a yaw, perpendicular to the car's heading."""
    dx, dy = obj.x - pose.x, obj.y - pose.y
    if obj.yaw is None:
        return dx * math.cos(pose.yaw) + dy * math.sin(pose.yaw)
    return -(dx * math.cos(obj.yaw) + dy * math.sin(obj.yaw))


def _fmt(obj) -> str:
    return f"({obj.x:.2f}, {obj.y:.2f})"


class SharedColours:
    """The colour work of the latest camera frame, shared by the camera leaves of a process.

    StopForLight and StopForSign read the same frames: one colour pass a frame serves both, and
    each reads only the bands with pixels (skills.colour; the verdicts are the same as each
    detector alone). The ColourTable is built and checked once, at the first leaf's setup, not in
    a tick."""

    def __init__(self):
        self.table: ColourTable | None = None
        self._image = None
        self._colours: FrameColours | None = None

    def prepare(self) -> None:
        if self.table is None:
            self.table = ColourTable([*light_bands(), sign_band()])
            self.table.warm()  # its kernels loaded (or compiled) now
            stoplight.warm()  # and read_light's judging kernels

    def of(self, image) -> FrameColours:
        """The FrameColours of ``image`` (a bridges.types.Image), made at its first reader."""
        if image is not self._image:
            self.prepare()
            self._image, self._colours = image, FrameColours(image.pixels, self.table)
        return self._colours


COLOURS = SharedColours()


class _TrafficStop(RaceBehaviour):
    """What both traffic stops share: the traffic map, fresh pose and frames, the approach."""

    COMMON_PARAMS = {
        "traffic": Param("path", doc="traffic map: a world YAML (traffic_lights, stop_signs) or stop_lights.json"),
        "reach": Param(float, 8.0, "m ahead within which the map gate lets the camera look", minimum=0.5),
        "fov_deg": Param(float, FOV_DEG, "camera's horizontal field of view, degrees", minimum=10.0, maximum=180.0),
        "decel": Param(float, 1.5, "m/s^2 of the smooth braking towards the stop", minimum=0.1, maximum=6.0),
        "max_age": Param(float, 0.5, "s after which the pose or a frame is stale", minimum=0.0),
        "every_frame": Param(bool, False, "run the detector on every frame, not only where the map gate "
                             "opens (what it costs: bench/sim.py)"),
    }
    KEYS = {
        "image": Key("/sensors/image", doc="bridges.types.Image"),
        "image_received": Key("/sensors/image_received"),
        "pose": Key("/sensors/pose"),
        "pose_received": Key("/sensors/pose_received"),
        "odom": Key("/sensors/odom"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        try:
            self.lights, self.signs, self.crosswalks = load_world_traffic(self.p.traffic)
        except MapError as exc:
            raise MapError(f"{self.name}: {exc}") from exc
        self.fov = math.radians(self.p.fov_deg) if "fov_deg" in self.PARAMS else None  # the camera leaves
        if self.fov is not None:
            COLOURS.prepare()
        self.frame_stamp = None
        self.limit_source = f"{self.name} (approach)"
        self.stopped_for = None  # what a stopped_for event went out for

    def fresh(self):
        """(pose, speed) when the pose is fresh, else (None, 0)."""
        pose, received = self.read("pose"), self.read("pose_received")
        if pose is None or received is None or self.now() - received > self.p.max_age:
            return None, 0.0
        odom = self.read("odom")
        return pose, (odom.speed if odom is not None else pose.speed)

    def new_frame(self):
        """The camera frame if it is fresh and not yet read, else None."""
        image, received = self.read("image"), self.read("image_received")
        if image is None or received is None or self.now() - received > self.p.max_age:
            return None
        if image.stamp == self.frame_stamp:
            return None
        self.frame_stamp = image.stamp
        return image

    def approach(self, room: float, speed: float, what: str, obj, creep: float = 0.3, **fields) -> Status:
        """Slow towards a stop ``room`` metres ahead (FAILURE), or stand there (RUNNING).

        A car already standing short of the stop creeps on only when more than ``creep`` is left."""
        if room > 0.05 and (abs(speed) > 0.05 or room > creep):
            cap = math.sqrt(2.0 * self.p.decel * room)
            self.arbiter.limit(self.limit_source, cap, Priority.TRAFFIC, f"slowing for {what} at {_fmt(obj)}")
            self.feedback_message = f"slowing to {cap:.2f} m/s for {what} at {_fmt(obj)}, {room:.2f} m to the stop"
            return Status.FAILURE
        self.arbiter.withdraw_limit(self.limit_source)
        reason = f"stopped_for {what} at {_fmt(obj)}"
        self.propose(0.0, 0.0, Priority.TRAFFIC, reason)
        last = self.stopped_for
        if last is None or last[0] != what or math.hypot(last[1].x - obj.x, last[1].y - obj.y) > 1.0:
            self.stopped_for = (what, obj)  # (a re-measured sign is still the same sign)
            self.emit("stopped_for", what=what, position=[round(obj.x, 2), round(obj.y, 2)], **fields)
        self.feedback_message = reason
        return Status.RUNNING

    def release(self, message: str) -> Status:
        self.arbiter.withdraw_limit(self.limit_source)
        self.arbiter.withdraw(self.name)
        self.stopped_for = None
        self.feedback_message = message
        return Status.FAILURE


@register
class StopForLight(_TrafficStop):
    """Stop before a red or amber light's line, smoothly, and go on green.

    The map gate (skills.stoplight.light_ahead) picks the mapped light in front of the car, within
    ``reach`` and the camera's field of view and facing the car; only then is each new frame read
    (skills.stoplight.read_light) and its verdict fed to the hysteresis (``frames`` frames in a row
    change the state). Held red or amber, when the car can still stop before the line (``latency``
    plus braking at ``max_decel``): slow with a speed limit sqrt(2 ``decel`` room) to a stop with
    the front bumper ``stop_gap`` before the light's line, then stand (RUNNING) until the light is
    seen green (or the lamp has been out of sight ``max_red_s``). An amber it cannot stop for is
    driven on through (``amber_passed``), as amber means; so is a red (``light_too_late``: seen
    late, or a light without amber), but a red after an amber passed is judged again. A green
    light is passed at no more than ``pass_speed`` over the last ``pass_zone`` metres.

    Reads ``/sensors/image`` and ``/sensors/image_received``, ``/sensors/pose`` and
    ``/sensors/pose_received``, ``/sensors/odom``; writes ``/traffic/light``: ``{"x", "y",
    "state", "distance"}`` of the light ahead, or None. Emits ``stopped_for`` (what: red light,
    position) once per stop (what: red light or amber light), ``light_green`` when it lets the car
    go, ``amber_passed``, ``light_too_late`` and ``light_lost`` for the exceptions.
    """

    PARAMS = {
        **_TrafficStop.COMMON_PARAMS,
        "frames": Param(int, 2, "frames in a row that change the light's state", minimum=1),
        "stop_gap": Param(float, 0.6, "m between the front bumper and the light's line when stopped", minimum=0.0),
        "front": Param(float, FRONT_OVERHANG, "m from the car's origin to its front bumper", minimum=0.0),
        "max_decel": Param(float, 5.5, "m/s^2; a red light that needs harder braking is driven through",
                           minimum=0.5),
        "pass_speed": Param(float, 2.0, "m/s the car passes a green light at (it may turn amber as the car "
                            "arrives: a slower car can still stop later)", minimum=0.1),
        "pass_zone": Param(float, 2.5, "m before the light's line where pass_speed holds", minimum=0.0),
        "latency": Param(float, 0.15, "s from a lamp turning red to the wheels braking (frames, delivery, "
                         "actuation)", minimum=0.0),
        "max_red_s": Param(float, 30.0, "s a stop for red lasts with the lamp out of sight before the car goes",
                           minimum=1.0),
    }
    KEYS = {**_TrafficStop.KEYS, "light": Key("/traffic/light", Access.WRITE, "the light ahead, or None")}

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.state = LightState(self.p.frames)
        self.light = None  # the mapped light the state belongs to
        self.holding = False  # "red light" / "amber light" while stopped (or stopping) for it, else False
        self.through = None  # (light, state) it was too late to stop for: driven through
        self.unseen_since = None  # clock time since the held light's lamp has not been seen
        self.write("light", None)

    def update(self) -> Status:
        pose, speed = self.fresh()
        if pose is None:
            self.write("light", None)
            return self.release("no fresh pose")
        ahead = light_ahead((pose.x, pose.y, pose.yaw), speed, self.lights, self.fov, self.p.reach)
        light = ahead[0] if ahead else (self.light if self.holding else None)
        if light is not self.light:
            self.light, self.holding, self.through = light, False, None
            self.state.reset()
        frame = self.new_frame() if light is not None or self.p.every_frame else None
        reading = read_light(frame.pixels, colours=COLOURS.of(frame)).state if frame is not None else None
        if light is None:  # (with every_frame the frame was read, and its verdict counts for nothing)
            self.write("light", None)
            return self.release("no light ahead")
        if reading is not None:
            self.state.update(reading)
            self.unseen_since = None if self.state.state != NONE else (self.unseen_since or self.now())
        d = line_distance(pose, light)
        to_line = d - self.p.front
        self.write("light", {"x": light.x, "y": light.y, "state": self.state.state, "distance": round(d, 3)})
        where = f"light at {_fmt(light)}"
        state = self.state.state
        if self.holding:
            if state == GREEN:
                self.holding = False
                self.emit("light_green", position=[round(light.x, 2), round(light.y, 2)])
            elif to_line < 0.0:
                self.holding = False  # it could not stop before the line after all
            elif self.unseen_since is not None and self.now() - self.unseen_since > self.p.max_red_s:
                self.holding = False  # stopped where the camera cannot see the lamp: do not wait forever
                self.emit("light_lost", position=[round(light.x, 2), round(light.y, 2)], waited_s=self.p.max_red_s)
            else:
                return self.approach(to_line - self.p.stop_gap, speed, self.holding, light, distance=round(d, 2))
        elif state in (RED, AMBER) and self.through != (light, state) and to_line > 0.0:
            stopping = abs(speed) * self.p.latency + speed * speed / (2.0 * self.p.max_decel)
            if stopping > to_line - 0.05:
                # Too late to stop before the line: on amber that is what amber is for, go on; on
                # red (a light seen late, or that skipped its amber) drive through, and say so.
                self.through = (light, state)
                self.emit("light_too_late" if state == RED else "amber_passed",
                          position=[round(light.x, 2), round(light.y, 2)], distance=round(to_line, 2),
                          speed=round(speed, 2))
            else:
                self.holding = f"{state} light"
                return self.approach(to_line - self.p.stop_gap, speed, self.holding, light, distance=round(d, 2))
        status = self.release(f"{where} {self.state.state}, {to_line:.1f} m to its line")
        if 0.0 < to_line < self.p.pass_zone:
            self.arbiter.limit(self.limit_source, self.p.pass_speed, Priority.TRAFFIC, f"passing {where}")
        return status


@register
class StopForSign(_TrafficStop):
    """Come to a full stop ``stop_at`` metres before a stop sign's line, hold ``hold_s``, go on.

    Each new frame, while the traffic map has a sign ahead within ``reach`` (or always, when it
    maps none), is searched for stop signs (skills.stopsign.detect_stop_signs); the best one's
    base is put on the ground through the course homography (sign_ground_point) and into the map
    frame with the pose, and matched to the mapped sign within ``match_m`` (whose yaw gives the
    line's direction). The distance to the line is measured from that position, so the car stops
    where the camera says the sign is, also once the sign has left the frame up close. It slows
    with a speed limit sqrt(2 ``decel`` room), stands still ``hold_s`` clock seconds (speed under
    0.05 m/s), then ignores that sign until it is behind the car.

    Reads ``/sensors/image`` and ``/sensors/image_received``, ``/sensors/pose`` and
    ``/sensors/pose_received``, ``/sensors/odom``; writes ``/traffic/sign``: ``{"x", "y",
    "distance", "held_s"}`` of the sign ahead, or None. Emits ``stopped_for`` (what: stop sign,
    position, distance) once per sign and ``sign_done`` when the hold is over.
    """

    PARAMS = {
        **_TrafficStop.COMMON_PARAMS,
        "stop_at": Param(float, 0.75, "m from the car's origin to the sign's line when stopped (course: "
                         "0.5-1)", minimum=0.1),
        "window": Param(float, 0.2, "m either side of stop_at where a stop counts as at the sign", minimum=0.02),
        "hold_s": Param(float, 3.0, "s to stand still at the sign", minimum=0.0),
        "match_m": Param(float, 1.5, "m between a seen and a mapped sign that are the same", minimum=0.1),
    }
    KEYS = {**_TrafficStop.KEYS, "sign": Key("/traffic/sign", Access.WRITE, "the sign ahead, or None")}

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.homography = Homography.course()
        self.sign = None  # MappedLight: the sign as measured (map frame), with the mapped yaw
        self.still_since = None
        self.done = []  # signs held at, ignored until behind the car
        self.write("sign", None)

    def _mapped_ahead(self, pose) -> bool:
        if not self.signs:
            return True
        return light_ahead((pose.x, pose.y, pose.yaw), 0.0, self.signs, self.fov, self.p.reach) is not None

    def _match(self, x: float, y: float) -> MappedLight | None:
        near = [s for s in self.signs if math.hypot(s.x - x, s.y - y) <= self.p.match_m]
        return min(near, key=lambda s: math.hypot(s.x - x, s.y - y)) if near else None

    def _measure(self, frame, pose) -> None:
        """Update ``self.sign`` from the best sign in the frame, unless it is one already held at."""
        for det in detect_stop_signs(frame.pixels, colours=COLOURS.of(frame)):
            ground = sign_ground_point(det.box, self.homography)
            if ground is None:
                continue
            c, s = math.cos(pose.yaw), math.sin(pose.yaw)
            x, y = pose.x + c * ground[0] - s * ground[1], pose.y + s * ground[0] + c * ground[1]
            if any(math.hypot(x - d.x, y - d.y) <= self.p.match_m for d in self.done):
                continue
            mapped = self._match(x, y)
            if self.signs and mapped is None:
                continue  # a red octagon where the map has no sign
            yaw = mapped.yaw if mapped is not None else None
            if self.sign is not None and math.hypot(self.sign.x - x, self.sign.y - y) <= self.p.match_m:
                x, y = 0.5 * (self.sign.x + x), 0.5 * (self.sign.y + y)  # smooth the measurement
            self.sign = MappedLight(x, y, yaw)
            return

    def update(self) -> Status:
        pose, speed = self.fresh()
        if pose is None:
            return self.release("no fresh pose")
        self.done = [d for d in self.done if line_distance(pose, d) > -1.0]  # forget signs behind the car
        frame = self.new_frame()
        if frame is not None and self.still_since is None and (self.p.every_frame or self._mapped_ahead(pose)):
            self._measure(frame, pose)
        if self.sign is None:
            self.write("sign", None)
            return self.release("no stop sign ahead")
        d = line_distance(pose, self.sign)
        if d < 0.0:  # past the line without holding (seen too late, or pushed on)
            self.sign, self.still_since = None, None
            self.write("sign", None)
            return self.release(f"passed the sign at {d:.2f} m")
        held = 0.0
        close = d <= self.p.stop_at + self.p.window
        if close and abs(speed) <= 0.05:
            self.still_since = self.now() if self.still_since is None else self.still_since
            held = self.now() - self.still_since
        elif self.still_since is not None and abs(speed) > 0.05:
            self.still_since = None  # pushed on before the hold was over: start it again
        self.write("sign", {"x": round(self.sign.x, 3), "y": round(self.sign.y, 3), "distance": round(d, 3),
                            "held_s": round(held, 2)})
        if held >= self.p.hold_s:
            self.emit("sign_done", position=[round(self.sign.x, 2), round(self.sign.y, 2)], held_s=round(held, 2),
                      distance=round(d, 2))
            self.done.append(self.sign)
            self.sign, self.still_since = None, None
            self.write("sign", None)
            return self.release("stop sign done")
        room = d - self.p.stop_at if not close or abs(speed) > 0.05 else 0.0
        return self.approach(room, speed, "stop sign", self.sign, creep=self.p.window, distance=round(d, 2))


@register
class StopForCrosswalk(_TrafficStop):
    """Stop before a mapped crosswalk while someone is on it in the car's way; pass it when clear.

    A person already walking across is seen late by a tracker that must first see them move, and
    a car that stops for them on the stripes is walked into. The crosswalk is known (the traffic
    map's ``crosswalks``) and its floor is free, so LiDAR returns on it are people: while
    ``min_points`` returns lie on the crosswalk (``margin`` beyond its stripes along the road)
    within ``block_lateral`` of where the car crosses it, the car slows with a speed limit and
    stops ``stop_gap`` before the stripes (RUNNING), until the way has been clear ``clear_s``. A
    person standing at the far end of the crosswalk, out of the car's way, does not hold it. Once
    the car's front is on the stripes it drives on (the safety branch guards what is in front).
    Returns within ``wall_clearance`` of the map's walls are the walls at the crosswalk's ends.

    In a narrow corridor the person waiting at the near kerb is within ``block_lateral`` of the
    car's line (the basement's crosswalk spans a 2.6 m corridor: both ends are), and would hold
    the car for ever. So once the car is standing at the line, a person who has just crossed
    (seen walking up to ``arrived_s`` before) and stands still (their returns' centre moving less
    than ``still_speed`` over ``still_s``) with no return within ``body_lateral`` of the car's
    line lets it go, and on across while they stand there. One already standing at the kerb when
    the car came is waited for: they may set off any moment, as the car does.

    Reads ``/sensors/scan``, ``/sensors/scan_received``, ``/sensors/pose``,
    ``/sensors/pose_received`` and ``/sensors/odom``. Emits ``stopped_for`` (what: pedestrian on
    crosswalk, position of the nearest return) and ``crosswalk_clear``.
    """

    PARAMS = {
        "traffic": _TrafficStop.COMMON_PARAMS["traffic"],
        "map": Param("path", doc="ROS map_server YAML: returns next to its walls are not people"),
        "wall_clearance": Param(float, 0.15, "m from a wall within which a return is the wall", minimum=0.0),
        "reach": Param(float, 6.0, "m ahead within which a crosswalk is watched", minimum=0.5),
        "decel": _TrafficStop.COMMON_PARAMS["decel"],
        "max_age": _TrafficStop.COMMON_PARAMS["max_age"],
        "stop_gap": Param(float, 0.4, "m between the front bumper and the stripes when stopped", minimum=0.0),
        "front": Param(float, FRONT_OVERHANG, "m from the car's origin to its front bumper", minimum=0.0),
        "margin": Param(float, 0.3, "m beyond the stripes, along the road, that still count", minimum=0.0),
        "block_lateral": Param(float, 1.0, "m across the road from the car's line within which a person "
                               "is in its way", minimum=0.1),
        "min_points": Param(int, 3, "returns that make a person", minimum=1),
        "body_lateral": Param(float, 0.5, "m across the road from the car's line within which a person "
                              "always holds the car", minimum=0.0),
        "still_s": Param(float, 0.5, "s a person aside must have stood still to let a stopped car go",
                         minimum=0.0),
        "still_speed": Param(float, 0.15, "m/s of the returns' centre below which a person stands still",
                             minimum=0.0),
        "arrived_s": Param(float, 1.0, "s since a person aside was last seen walking within which their "
                           "standing still lets a stopped car go (they have just crossed)", minimum=0.0),
        "clear_s": Param(float, 0.8, "s the crosswalk must be clear before the car goes", minimum=0.0),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
    }
    KEYS = {
        **SCAN_IN_MAP_KEYS,
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        try:
            self.floor = load_map(self.p.map)
        except MapError as exc:
            raise MapError(f"{self.name}: {exc}") from exc
        self.open_floor = self.floor.inflated_free(self.p.wall_clearance)  # where a return can only be a person
        self.directions = BeamDirections()  # the beams' cos and sin, kept between scans
        self.blocked_until = -math.inf
        self.scan_stamp = None
        self.people = None  # the returns on the crosswalk ahead, last scan
        self.seen = []  # (t, mean offset across the road from the car's line) of those returns, last still_s
        self.waved = False  # the car stood at the line and the person aside stands still: it may go
        self.moved_at = None  # when the returns on the crosswalk were last seen moving

    def _ahead(self, pose):
        """(crosswalk, metres from base_link to its near stripes, the car's offset along it) or None."""
        return crosswalk_ahead(pose, self.crosswalks, self.p.reach)

    def _on_it(self, scan, pose, cw: MappedCrosswalk, offset: float):
        """The returns on ``cw`` in the car's way (map frame, N x 2) and their offsets across the
        road from the car's line (N)."""
        pts = scan_points(scan.ranges, scan.angles, scan.range_min, self.p.reach + 4.0, self.p.lidar_x,
                          self.directions.of(scan.angles))
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        mx, my = pose.x + c * pts[:, 0] - s * pts[:, 1], pose.y + s * pts[:, 0] + c * pts[:, 1]
        wc, ws = math.cos(cw.yaw), math.sin(cw.yaw)
        u = (mx - cw.x) * wc + (my - cw.y) * ws  # along the walking direction
        v = -(mx - cw.x) * ws + (my - cw.y) * wc  # along the road
        hit = (np.abs(v) <= cw.width / 2.0 + self.p.margin) & (np.abs(u) <= cw.length / 2.0) & \
              (np.abs(u - offset) <= self.p.block_lateral)
        mx, my = mx[hit], my[hit]
        person = self.floor.lookup(self.open_floor, mx, my)
        return np.column_stack([mx[person], my[person]]), u[hit][person] - offset

    def update(self) -> Status:
        pose, speed = self.fresh()
        scan, received = self.read("scan"), self.read("scan_received")
        if pose is None or scan is None or received is None or self.now() - received > self.p.max_age:
            return self.release("no fresh pose and scan")  # blind is the safety branch's business
        ahead = self._ahead(pose)
        if ahead is None:
            return self._clear("no crosswalk ahead")
        cw, along, offset = ahead
        room = along - self.p.front - self.p.stop_gap
        if along - self.p.front < 0.0:
            return self._clear("on the crosswalk: driving on")
        if scan.stamp != self.scan_stamp:
            self.scan_stamp = scan.stamp
            on, across = self._on_it(scan, pose, cw, offset)
            if len(on) >= self.p.min_points:
                self.people = on
                if not self._standing_aside(across, speed):
                    self.blocked_until = self.now() + self.p.clear_s
            else:
                self.seen, self.moved_at = [], None
        if self.now() >= self.blocked_until or self.people is None:
            return self._clear(f"crosswalk at {_fmt(cw)} clear, {along:.1f} m")
        near = self.people[np.argmin(np.hypot(self.people[:, 0] - pose.x, self.people[:, 1] - pose.y))]
        return self.approach(room, speed, "pedestrian on crosswalk", cw, person=[round(float(near[0]), 2),
                                                                               round(float(near[1]), 2)])

    def _standing_aside(self, across: np.ndarray, speed: float) -> bool:
        """Whether the person on the crosswalk stands still out of the car's way while it waits."""
        now = self.now()
        self.seen = [(t, a) for t, a in self.seen if now - t <= self.p.still_s] + [(now, float(across.mean()))]
        if (abs(speed) > 0.05 and not self.waved) or np.abs(across).min() <= self.p.body_lateral:
            self.waved = False
            return False
        (t0, a0), (t1, a1) = self.seen[0], self.seen[-1]
        long_enough = t1 - t0 >= 0.8 * self.p.still_s
        still = long_enough and abs(a1 - a0) <= self.p.still_speed * (t1 - t0)
        if long_enough and not still:
            self.moved_at = now
        # Only someone seen to have just arrived at the kerb: one who has stood there for who knows
        # how long may set off any moment, e.g. as the car does (bench/crosswalk_gap.py measured
        # 0.03 m from a person who set off 0.6 s after such a release).
        if not self.waved:
            still = still and self.moved_at is not None and now - self.moved_at <= self.p.arrived_s
        self.waved = still
        return self.waved

    def _clear(self, message: str) -> Status:
        if self.stopped_for is not None:
            self.emit("crosswalk_clear")
        self.people = None
        return self.release(message)


@register
class OnCrosswalk(_TrafficStop):
    """SUCCESS while the car's body is on a mapped crosswalk's stripes (``margin`` around them), else
    FAILURE. Guard a yield with its inverse: a car that stops on the stripes is walked into; it
    clears them instead (the safety branch still stops it for anything in front).

    Reads ``/sensors/pose`` and ``/sensors/pose_received``.
    """

    PARAMS = {
        "traffic": _TrafficStop.COMMON_PARAMS["traffic"],
        "max_age": _TrafficStop.COMMON_PARAMS["max_age"],
        "front": Param(float, FRONT_OVERHANG, "m from the car's origin to its front bumper", minimum=0.0),
        "rear": Param(float, 0.0875, "m from the car's origin to its rear bumper", minimum=0.0),
        "margin": Param(float, 0.2, "m around the stripes that count as on them", minimum=0.0),
    }
    KEYS = {"pose": Key("/sensors/pose"), "pose_received": Key("/sensors/pose_received"),
            "odom": Key("/sensors/odom")}

    def update(self) -> Status:
        pose, _ = self.fresh()
        ahead = crosswalk_ahead(pose, self.crosswalks, self.p.front + self.p.margin) if pose is not None else None
        if ahead is not None:
            cw, along, _ = ahead
            if along - self.p.margin < self.p.front and along + cw.width + self.p.margin > -self.p.rear:
                self.feedback_message = f"on the crosswalk at {_fmt(cw)}"
                return Status.SUCCESS
        self.feedback_message = "not on a crosswalk"
        return Status.FAILURE
