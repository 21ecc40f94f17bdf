"""The traffic leaves on hand-made inputs: the traffic map, the light/sign line, the crosswalk stop.

A real blackboard, clock and arbiter; scans and poses written by hand. (The camera leaves are run
end to end in tests/test_city_traffic_e2e.py, on the simulator's frames.)
"""

from __future__ import annotations

import math

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.proposals import Priority, Proposal
from behaviors.traffic import OnCrosswalk, StopForCrosswalk, line_distance, load_world_traffic
from bridges.types import Odometry, Scan
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from skills.maps import MapError
from skills.stoplight import MappedLight

WORLD = """
map: m.yaml
traffic_lights: [{x: 8.0, y: 0.8, yaw: 3.1416, red_s: 5, green_s: 5}]
stop_signs: [{x: 15.0, y: 0.8, yaw: 3.1416}]
crosswalks: [{x: 10.0, y: 2.0, yaw: 1.5708, length: 3.0, width: 1.2}]
"""


@pytest.fixture(autouse=True)
def clean_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


def test_the_traffic_map_reads_a_world_file_or_stop_lights_json(tmp_path):
    world = tmp_path / "world.yaml"
    world.write_text(WORLD)
    lights, signs, crosswalks = load_world_traffic(world)
    assert [(lt.x, lt.y) for lt in lights] == [(8.0, 0.8)] and signs[0].x == 15.0
    assert crosswalks[0].length == 3.0 and crosswalks[0].width == 1.2
    lights_json = tmp_path / "stop_lights.json"
    lights_json.write_text('{"traffic_lights": [{"x": -10.8, "y": 16.7}]}')
    lights, signs, crosswalks = load_world_traffic(lights_json)
    assert lights[0].yaw is None and signs == [] and crosswalks == []
    bad = tmp_path / "bad.yaml"
    bad.write_text("stop_signs: [{x: 1}]\n")
    with pytest.raises(MapError, match=r"stop_signs\[0\]"):
        load_world_traffic(bad)


def test_the_line_is_across_the_objects_facing_or_the_cars_heading():
    car = Odometry(0.0, 5.0, 1.7, 0.0)
    assert line_distance(car, MappedLight(8.0, 0.8, math.pi)) == pytest.approx(3.0)  # faces the car
    assert line_distance(car, MappedLight(8.0, 0.8, None)) == pytest.approx(3.0)  # no yaw: along the heading
    assert line_distance(Odometry(0.0, 9.0, 1.7, 0.0), MappedLight(8.0, 0.8, math.pi)) == pytest.approx(-1.0)


class Rig:
    def __init__(self, leaf, tmp_path, keys=("/sensors/scan", "/sensors/scan_received")):
        self.clock = SimClock()
        self.clock.set(0.0)
        self.arbiter = Arbiter(self.clock)
        self.events = Events(None, self.clock)
        self.bb = py_trees.blackboard.Client(name="rig")
        for key in ("/sensors/pose", "/sensors/pose_received", "/sensors/odom", *keys):
            self.bb.register_key(key=key, access=Access.WRITE)
        self.leaf = leaf
        leaf.setup(clock=self.clock, arbiter=self.arbiter, events=self.events, profile=None)

    def tick(self, t, x, speed=2.0, person=None):
        """The car at (x, 1.7) heading +x; ``person`` (x, y) puts a few LiDAR returns there."""
        self.clock.set(t)
        pose = Odometry(t, x, 1.7, 0.0, speed)
        self.bb.set("/sensors/pose", pose)
        self.bb.set("/sensors/pose_received", t)
        self.bb.set("/sensors/odom", pose)
        ranges = np.full(1081, np.inf, np.float32)
        angles = -math.radians(135) + np.arange(1081) * math.radians(270) / 1080
        if person is not None:
            dx, dy = person[0] - (x + 0.27), person[1] - 1.7
            k = int(np.argmin(np.abs(angles - math.atan2(dy, dx))))
            ranges[k - 2:k + 3] = math.hypot(dx, dy)
        self.bb.set("/sensors/scan", Scan(t, -math.radians(135), math.radians(270) / 1080, 0.06, 10.0, ranges))
        self.bb.set("/sensors/scan_received", t)
        self.leaf.tick_once()
        return self.leaf.status, self.arbiter.decide()


def test_a_person_on_the_crosswalk_in_the_cars_way_stops_it_before_the_stripes(tmp_path):
    world = tmp_path / "world.yaml"
    world.write_text(WORLD)
    from sim.testing import box_world

    room = box_world(tmp_path / "room", size=(20.0, 3.0))  # free floor x 0.5-20.5, y 0.5-3.5
    rig = Rig(StopForCrosswalk("Stop for crosswalk", traffic=str(world), map=str(room.parent / "room.yaml")),
              tmp_path)
    # clear: nothing proposed, no limit
    status, d = rig.tick(0.0, 6.0)
    assert status == Status.FAILURE and d.reason == "no fresh proposal"
    # someone walking across, in the car's way: a limit slows the car first, then a stop before the stripes
    status, d = rig.tick(0.1, 6.0, person=(10.0, 2.0))
    assert status == Status.FAILURE and "slowing for pedestrian on crosswalk" in rig.arbiter._limits[
        "Stop for crosswalk (approach)"].reason
    status, d = rig.tick(0.2, 10.0 - 0.6 - 0.4125 - 0.4, speed=0.0, person=(10.0, 2.2))
    assert status == Status.RUNNING and d.priority == Priority.TRAFFIC and d.speed == 0.0
    assert d.reason == "stopped_for pedestrian on crosswalk at (10.00, 2.00)"
    assert [e["what"] for e in rig.events.recent if e["type"] == "stopped_for"] == ["pedestrian on crosswalk"]
    # a return on the wall at the crosswalk's end is not a person; one on its floor is
    wide = StopForCrosswalk("wide", traffic=str(world), map=str(room.parent / "room.yaml"), block_lateral=2.5)
    wide.setup(clock=rig.clock, arbiter=rig.arbiter, events=rig.events, profile=None)
    car = Odometry(0.0, 8.0, 1.7, 0.0)
    cw = wide.crosswalks[0]
    for person, seen in (((10.0, 3.52), 0), ((10.0, 3.1), 5)):
        rig.tick(1.2, 8.0, speed=0.0, person=person)
        assert len(wide._on_it(rig.bb.get("/sensors/scan"), car, cw, -0.3)[0]) == seen
    # someone standing at the far end, out of the car's way, does not hold it (after clear_s)
    status, _ = rig.tick(1.5, 8.6, speed=0.0, person=(10.0, 3.4))
    assert status == Status.FAILURE and "crosswalk_clear" in [e["type"] for e in rig.events.recent]


def test_on_a_crosswalk_is_the_body_on_the_stripes(tmp_path):
    world = tmp_path / "world.yaml"
    world.write_text(WORLD)
    rig = Rig(OnCrosswalk("On a crosswalk", traffic=str(world)), tmp_path)
    assert rig.tick(0.0, 8.0)[0] == Status.FAILURE  # front 0.99 m short of the stripes
    assert rig.tick(0.1, 9.3)[0] == Status.SUCCESS  # front over them
    assert rig.tick(0.2, 10.5)[0] == Status.SUCCESS  # body astride them
    assert rig.tick(0.3, 11.2)[0] == Status.FAILURE  # rear past them (and the margin)


def test_a_person_standing_aside_lets_a_waiting_car_go_and_one_walking_towards_it_does_not(tmp_path):
    world = tmp_path / "world.yaml"
    world.write_text(WORLD)
    from sim.testing import box_world

    room = box_world(tmp_path / "room", size=(20.0, 3.0))
    rig = Rig(StopForCrosswalk("Stop for crosswalk", traffic=str(world), map=str(room.parent / "room.yaml")),
              tmp_path)
    at_line = 10.0 - 0.6 - 0.4125 - 0.4
    # walking towards the car's line, from 1.3 to 0.7 m across: held, though already stopped
    t = 0.0
    for k in range(30):
        t = 0.05 * k
        status, d = rig.tick(t, at_line, speed=0.0, person=(10.0, 1.7 + 1.3 - 0.4 * t))
    assert status == Status.RUNNING and d.speed == 0.0
    # they stop 0.72 m from the car's line (the car's side 0.57 m off): after standing still, the car goes
    released = None
    for k in range(1, 60):
        status, _ = rig.tick(t + 0.05 * k, at_line, speed=0.0, person=(10.0, 1.7 + 1.3 - 0.4 * t))
        if status == Status.FAILURE:
            released = 0.05 * k
            break
    assert released is not None and 0.8 <= released <= 1.5  # clear_s after the last blocking scan
    for k in range(1, 40):  # and it stays free to go, and drives off, while they stand there
        assert rig.tick(t + released + 0.05 * k, at_line + 0.01 * k * k, speed=0.1 * k,
                        person=(10.0, 1.7 + 1.3 - 0.4 * t))[0] == Status.FAILURE
    # the same person standing aside holds a car that is still rolling towards the line
    rig2 = Rig(StopForCrosswalk("moving", traffic=str(world), map=str(room.parent / "room.yaml")), tmp_path)
    for k in range(40):
        status, _ = rig2.tick(0.05 * k, 6.0, speed=1.0, person=(10.0, 2.42))
    assert status == Status.FAILURE and "slowing for pedestrian on crosswalk" in rig2.arbiter._limits[
        "moving (approach)"].reason
    # and one standing within body_lateral of the car's line holds a waiting car for good
    for k in range(40):
        status, _ = rig2.tick(2.0 + 0.05 * k, at_line, speed=0.0, person=(10.0, 2.1))
    assert status == Status.RUNNING
    # one already standing aside when the car came (never seen walking) may set off as the car does:
    # the waiting car stays; once they have walked and stopped again, it goes
    rig3 = Rig(StopForCrosswalk("late", traffic=str(world), map=str(room.parent / "room.yaml")), tmp_path)
    for k in range(80):
        status, _ = rig3.tick(0.05 * k, at_line, speed=0.0, person=(10.0, 1.7 + 0.9))
    assert status == Status.RUNNING
    statuses = [rig3.tick(4.0 + 0.05 * k, at_line, speed=0.0, person=(10.0, 1.7 + 0.9 - 0.015 * min(k, 10)))[0]
                for k in range(60)]
    assert statuses[10] == Status.RUNNING and statuses[-1] == Status.FAILURE


# --- StopForLight and the amber phase, on the simulator's own frames --------------------------------
LIGHT = (10.0, 2.2, math.pi)  # in a 14 x 4 m room, facing a car that drives along y = 3 towards +x


class LightRig(Rig):
    """StopForLight with a light in a room the simulator's camera renders, the car driven by hand."""

    def __init__(self, tmp_path):
        from behaviors.traffic import StopForLight
        from sim.camera import Camera, CameraParams
        from sim.testing import box_world
        from sim.world import load_world

        light = {"x": LIGHT[0], "y": LIGHT[1], "yaw": LIGHT[2], "red_s": 5.0, "green_s": 5.0}
        path = box_world(tmp_path, size=(14.0, 4.0), start=(1.0, 3.0, 0.0), extra={"traffic_lights": [light]})
        self.camera = Camera(load_world(path), CameraParams(noise_std=0.0, gain_std=0.0, bias_std=0.0))
        super().__init__(StopForLight("light", traffic=str(path)), tmp_path, ("/sensors/image", "/sensors/image_received"))
        self.t = 0.0

    def tick(self, x, speed, lamp):
        from bridges.types import Image
        from sim.camera import Billboard

        self.t = round(self.t + 1 / 30, 6)
        self.clock.set(self.t)
        pose = Odometry(self.t, x, 3.0, 0.0, speed)
        for key in ("/sensors/pose", "/sensors/odom"):
            self.bb.set(key, pose)
        self.bb.set("/sensors/pose_received", self.t)
        frame = self.camera.render(x, 3.0, 0.0, [Billboard(f"light_{lamp}", *LIGHT)])
        self.bb.set("/sensors/image", Image(self.t, frame))
        self.bb.set("/sensors/image_received", self.t)
        self.arbiter.propose(Proposal(speed, 0.0, Priority.MISSION, "following route", "mission"))
        self.leaf.tick_once()
        return self.leaf.status, self.arbiter.decide()

    def kinds(self):
        return [e["type"] for e in self.events.recent]


def test_amber_stops_a_car_that_can_stop_before_the_line_and_it_waits_through_red_for_green(tmp_path):
    rig = LightRig(tmp_path)
    line = LIGHT[0] - rig.leaf.p.front  # base_link where the bumper is on the line
    for _ in range(3):
        status, d = rig.tick(line - 1.8, 2.0, "amber")  # 1.8 m to go at 2 m/s: it can stop (0.66 m)
    assert status == Status.FAILURE and rig.leaf.holding == "amber light"
    assert d.speed < 2.0 and "slowing for amber light" in d.reason
    for lamp in ("amber", "red", "red"):  # stood at the stop: amber turns red, the car waits
        status, d = rig.tick(line - rig.leaf.p.stop_gap, 0.0, lamp)
        assert status == Status.RUNNING and d.speed == 0.0 and d.priority == Priority.TRAFFIC
    assert [e["what"] for e in rig.events.recent if e["type"] == "stopped_for"] == ["amber light"]
    for _ in range(3):
        status, d = rig.tick(line - rig.leaf.p.stop_gap, 0.0, "green")
    assert status == Status.FAILURE and "light_green" in rig.kinds()


def test_an_amber_too_close_to_stop_for_is_driven_through_and_a_red_seen_late_is_too(tmp_path):
    rig = LightRig(tmp_path)
    line = LIGHT[0] - rig.leaf.p.front
    for k in range(3):  # 0.45 m short of the line at 2 m/s: stopping needs about 0.66 m
        status, d = rig.tick(line - 0.45 + 0.01 * k, 2.0, "amber")
    assert status == Status.FAILURE and not rig.leaf.holding and d.speed > 0.0
    passed = [e for e in rig.events.recent if e["type"] == "amber_passed"]
    assert len(passed) == 1 and passed[0]["distance"] < 0.66
    status, d = rig.tick(line - 0.41, 2.0, "red")  # it turns red before the bumper is over: still too late
    status, d = rig.tick(line - 0.40, 2.0, "red")
    assert status == Status.FAILURE and "light_too_late" in rig.kinds() and not rig.leaf.holding
