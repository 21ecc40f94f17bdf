"""Recovery leaves: Stuck counts a stop that lasts, BackUp reverses watching behind, RequestReplan."""

import math

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.proposals import Priority
from behaviors.recovery import BackUp, RequestReplan, Stuck
from bridges.types import Odometry, Scan
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from skills.safety import rear_intrusions

ANGLES = np.linspace(-3 * math.pi / 4, 3 * math.pi / 4, 1081)


@pytest.fixture
def rig():
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    arbiter = Arbiter(clock)
    w = py_trees.blackboard.Client(name="writer")
    for key in ("/safety/obstacle", "/sensors/odom", "/sensors/scan", "/sensors/pose", "/mission/path",
                "/mission/leg", "/mission/goals_version"):
        w.register_key(key, access=Access.WRITE)
        w.set(key, None)
    w.set("/mission/leg", 0)
    w.set("/mission/goals_version", 1)
    return clock, arbiter, w


def test_stuck_waits_for_a_lasting_stop_then_gives_up_after_max_tries(rig):
    clock, arbiter, w = rig
    node = Stuck(name="stuck", after_s=2.0, max_tries=2)
    node.setup(clock=clock, arbiter=arbiter, events=Events(None, clock))
    w.set("/sensors/odom", Odometry(0, 0, 0, 0, 0.0))

    def at(t, distance=0.6, blocked=True):
        clock.set(t)
        w.set("/safety/obstacle", (distance, 0.0, blocked))
        node.tick_once()
        return node.status

    assert at(0.0) == Status.FAILURE
    assert at(1.0, 0.3) == Status.FAILURE  # the obstacle moved 0.3 m: a new stop
    assert at(2.9, 0.3) == Status.FAILURE
    assert at(3.0, 0.3) == Status.SUCCESS  # 2 s against the same obstacle
    assert at(3.5, blocked=False) == Status.FAILURE
    assert at(4.0) == Status.FAILURE and at(6.0) == Status.SUCCESS
    assert at(7.0) == Status.FAILURE and at(9.0) == Status.FAILURE  # a third time: it gives up
    assert node.read("failed").startswith("stuck 0.60 m from an obstacle after 2 recoveries")
    assert node.read("state").startswith("mission failed: ")
    assert [e["type"] for e in node.events.recent] == ["recovery", "recovery", "mission_failed"]
    assert at(20.0) == Status.FAILURE  # and stays given up in that leg
    w.set("/mission/leg", 1)  # the next leg starts afresh
    assert at(21.0) == Status.FAILURE and at(23.0) == Status.SUCCESS and node.read("failed") is None
    assert at(24.0) == Status.FAILURE and at(26.0) == Status.SUCCESS  # its second try here
    w.set("/sensors/odom", Odometry(0, 5.0, 0, 0, 0.0))  # the car got on 5 m, and is stuck again
    assert at(27.0) == Status.FAILURE and at(29.0) == Status.SUCCESS
    assert at(30.0) == Status.FAILURE and at(32.0) == Status.SUCCESS  # a full budget of two at the new place
    assert at(33.0) == Status.FAILURE and at(35.0) == Status.FAILURE and node.read("failed")


def test_stuck_does_not_count_while_the_car_moves(rig):
    clock, arbiter, w = rig
    node = Stuck(name="stuck", after_s=1.0)
    node.setup(clock=clock, arbiter=arbiter)
    w.set("/safety/obstacle", (0.6, 0.0, True))
    for k in range(30):
        clock.set(0.1 * k)
        w.set("/sensors/odom", Odometry(0, 0, 0, 0, 0.3 if k % 5 == 0 else 0.0))
        node.tick_once()
        assert node.status == Status.FAILURE


def scan_with(ranges):
    return Scan(0.0, float(ANGLES[0]), float(ANGLES[1] - ANGLES[0]), 0.02, 30.0, ranges.astype(np.float32))


def side_wall(y=-0.35):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = y / np.sin(ANGLES)
    return np.where(t > 0, t, np.inf)


def test_rear_intrusions_ignore_a_wall_beside_the_car_and_see_someone_stepping_in():
    wall = side_wall(-0.35)  # a wall 0.35 m to the right, all along
    assert len(rear_intrusions(wall, wall, ANGLES, 0.5, 0.8, 0.36, reversed_m=0.3)) == 0
    person = wall.copy()
    back = np.abs(ANGLES) > 2.2  # the rearmost beams on both sides
    person[back & (ANGLES > 0)] = 0.55  # someone now 0.55 m away behind the left side
    got = rear_intrusions(person, wall, ANGLES, 0.5, 0.8, 0.36, reversed_m=0.1)
    assert len(got) >= 3 and got.max() < 0.8


def test_backup_reverses_its_distance_with_the_nose_swinging_towards_the_route(rig):
    clock, arbiter, w = rig
    node = BackUp(name="back", distance=0.5, speed=0.4)
    node.setup(clock=clock, arbiter=arbiter, events=Events(None, clock))
    w.set("/sensors/scan", scan_with(side_wall()))
    w.set("/sensors/odom", Odometry(0, 0.0, 0.0, 0.0, 0.0))
    w.set("/sensors/pose", Odometry(0, 0.0, 0.0, 0.0, 0.0))
    w.set("/mission/path", np.array([[0.0, 0.0], [-0.5, 3.0], [-3.0, 3.0]]))  # the route turns back left
    x = 0.0
    for k in range(40):
        clock.set(0.05 * k)
        node.tick_once()
        if node.status != Status.RUNNING:
            break
        d = arbiter.decide()
        assert d.speed == -0.4 and d.priority == Priority.SAFETY and d.steering_angle < 0  # right, reversing
        x -= 0.4 * 0.05
        w.set("/sensors/odom", Odometry(0, x, 0.0, 0.0, -0.4))
    assert node.status == Status.SUCCESS and x == pytest.approx(-0.5, abs=0.03)
    assert arbiter.decide().reason == "no fresh proposal"  # the reverse command was withdrawn


def test_backup_stops_when_someone_steps_in_behind(rig):
    clock, arbiter, w = rig
    node = BackUp(name="back", distance=0.5, speed=0.4)
    node.setup(clock=clock, arbiter=arbiter, events=Events(None, clock))
    w.set("/sensors/scan", scan_with(side_wall()))
    w.set("/sensors/odom", Odometry(0, 0.0, 0.0, 0.0, 0.0))
    node.tick_once()
    assert node.status == Status.RUNNING
    person = side_wall()
    person[(np.abs(ANGLES) > 2.2) & (ANGLES > 0)] = 0.55
    w.set("/sensors/scan", scan_with(person))
    clock.set(0.1)
    node.tick_once()
    assert node.status == Status.FAILURE and node.events.recent[0]["type"] == "backup_blocked"


def test_request_replan_makes_plan_path_plan_again(rig, tmp_path):
    from behaviors.navigation import PlanPath
    from skills.maps import OccupancyMap, save_centerline, save_map
    clock, arbiter, w = rig
    grid = np.zeros((60, 100), dtype=np.int8)
    save_map(OccupancyMap(grid, 0.1, (0.0, 0.0, 0.0)), tmp_path / "m.yaml")
    save_centerline(np.array([[1.0, 3.0], [9.0, 3.0]]), tmp_path / "c.json")
    plan = PlanPath(name="plan", map=str(tmp_path / "m.yaml"), centerline=str(tmp_path / "c.json"))
    plan.setup(clock=clock, arbiter=arbiter, events=Events(None, clock))
    replan = RequestReplan(name="replan")
    replan.setup(clock=clock, arbiter=arbiter, events=Events(None, clock))
    w.register_key("/mission/goal", access=Access.WRITE)
    w.set("/mission/goal", (8.0, 2.5))
    w.set("/sensors/pose", Odometry(0, 2.0, 2.5, 0.0))
    plan.tick_once()
    assert plan.status == Status.SUCCESS and plan.plans == 1
    plan.tick_once()
    assert plan.plans == 1  # same goal: a look-up
    w.set("/sensors/pose", Odometry(0, 3.0, 2.0, 0.3))
    replan.tick_once()
    assert replan.status == Status.SUCCESS and replan.read("replan") == 1
    plan.tick_once()
    assert plan.plans == 2 and tuple(plan.read("path")[0]) == (3.0, 2.0)
