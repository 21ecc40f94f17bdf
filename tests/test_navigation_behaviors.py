"""The city navigation leaves on small hand-made maps, with a real blackboard, arbiter and clock.

No Zenoh: the service's tick is reproduced by writing the blackboard and ticking the leaves (or the
loaded tree) directly; the car is the simulator's kinematic bicycle on the same map.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.common import Wait
from behaviors.navigation import (
    SIM_GOAL_TOLERANCE,
    FollowPath,
    MarkGoalDone,
    PlanPath,
    SelectGoal,
)
from behaviors.proposals import Priority
from bridges.types import Odometry
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from racetree.loader import check, load
from skills.maps import MapError, OccupancyMap, save_centerline, save_map
from skills.trajectory import nearest_point

ROOT = Path(__file__).resolve().parents[1]
CITY_TREE = ROOT / "trees" / "city_driving.yaml"
RES = 0.05
LANE = 0.3175


# --- a hand-made world: a 2 m wide corridor loop around a 6 x 4 m block, plus a sealed room -------
# Free floor: the ring between the outer rectangle [0, 10] x [0, 8] and the block [2, 8] x [2, 6];
# the centerline runs counter-clockwise through the corridors' middles (x, y = 1 and 9 / 7).
# A sealed 1 x 1 m room at [3.5, 4.5] x [3.5, 4.5] inside the block has free floor no path reaches.
LOOP = np.array([[1, 1], [9, 1], [9, 7], [1, 7], [1, 1]], dtype=float)
SEALED = (4.0, 4.0)


def _world(tmp: Path) -> tuple[Path, Path]:
    rows, cols = int(8 / RES) + 20, int(10 / RES) + 20  # a 0.5 m wall all round
    occupied = np.ones((rows, cols), dtype=bool)
    origin = (-0.5, -0.5, 0.0)

    def free(x0, x1, y0, y1, value=False):
        occupied[int(round((y0 + 0.5) / RES)):int(round((y1 + 0.5) / RES)),
                 int(round((x0 + 0.5) / RES)):int(round((x1 + 0.5) / RES))] = value

    free(0, 10, 0, 8)
    free(2, 8, 2, 6, True)
    free(3.5, 4.5, 3.5, 4.5)
    yaml_path = save_map(OccupancyMap.from_grid(occupied, RES, origin), tmp / "loop.yaml")
    lane_path = save_centerline(LOOP, tmp / "loop_lane.json")
    return yaml_path, lane_path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return _world(tmp_path_factory.mktemp("loop"))


class Rig:
    """A real blackboard, clock, arbiter and event log around one or more leaves."""

    def __init__(self, *leaves):
        self.clock = SimClock()
        self.clock.set(0.0)
        self.arbiter = Arbiter(self.clock)
        self.events = Events(None, self.clock)
        self.bb = py_trees.blackboard.Client(name="rig")
        for key in ("/sensors/pose", "/sensors/pose_received", "/mission/goals", "/mission/goals_version",
                    "/mission/goal", "/mission/leg", "/mission/leg_version", "/mission/path", "/mission/reached"):
            self.bb.register_key(key=key, access=Access.WRITE)
        self.bb.set("/mission/goals", [])
        self.bb.set("/mission/goals_version", 0)
        self.leaves = leaves
        for leaf in leaves:
            leaf.setup(clock=self.clock, arbiter=self.arbiter, events=self.events, profile=None)

    def pose(self, x, y, yaw=0.0, speed=0.0, t=None):
        t = self.clock.now() if t is None else t
        self.bb.set("/sensors/pose", Odometry(t, x, y, yaw, speed, 0.0, "map"))
        self.bb.set("/sensors/pose_received", t)

    def goals(self, goals, version):
        self.bb.set("/mission/goals", list(goals))
        self.bb.set("/mission/goals_version", version)

    def tick(self, leaf):
        leaf.tick_once()
        return leaf.status

    def event_types(self):
        return [e["type"] for e in self.events.recent]


@pytest.fixture(autouse=True)
def clean_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


def _signed_right(line: np.ndarray, p) -> float:
    """Distance of p right of the polyline (negative when left)."""
    n = nearest_point(line, p)
    seg = line[n.segment + 1] - line[n.segment]
    cross = seg[0] * (p[1] - n.point[1]) - seg[1] * (p[0] - n.point[0])
    return -n.distance if cross > 0 else n.distance


# --- SelectGoal ------------------------------------------------------------------------------------
def test_select_goal_walks_the_legs_and_fails_when_done():
    sel, done = SelectGoal("select"), MarkGoalDone("done")
    rig = Rig(sel, done)
    assert rig.tick(sel) == Status.FAILURE
    assert rig.bb.get("/mission/goal") is None and "no goals" in sel.feedback_message

    rig.goals([(1.0, 2.0), (3.0, 4.0)], 1)
    assert rig.tick(sel) == Status.SUCCESS
    assert rig.bb.get("/mission/goal") == (1.0, 2.0)
    state = py_trees.blackboard.Blackboard.get("/mission/state")
    assert state == "leg 1/2"

    for expected in ((3.0, 4.0), None):
        rig.bb.set("/mission/reached", (1, rig.bb.get("/mission/leg")))
        assert rig.tick(done) == Status.SUCCESS
        status = rig.tick(sel)
        assert rig.bb.get("/mission/goal") == expected
    assert status == Status.FAILURE
    assert py_trees.blackboard.Blackboard.get("/mission/state") == "mission complete (2 legs)"
    rig.tick(sel)
    assert rig.event_types().count("goal_reached") == 2
    assert rig.event_types().count("mission_complete") == 1  # once per goals version, not per tick
    reached = [e for e in rig.events.recent if e["type"] == "goal_reached"]
    assert [e["leg"] for e in reached] == [1, 2] and reached[0]["goal"] == [1.0, 2.0]


def test_new_goals_restart_the_legs_but_appended_goals_keep_progress():
    sel, done = SelectGoal("select"), MarkGoalDone("done")
    rig = Rig(sel, done)
    rig.goals([(1.0, 1.0), (2.0, 2.0)], 1)
    rig.tick(sel)
    rig.bb.set("/mission/reached", (1, 0))
    rig.tick(done)
    rig.tick(sel)
    assert rig.bb.get("/mission/leg") == 1
    # append: the old goals are a prefix of the new list, so goal 1 stays done
    rig.goals([(1.0, 1.0), (2.0, 2.0), (5.0, 5.0)], 2)
    rig.tick(sel)
    assert rig.bb.get("/mission/leg") == 1 and rig.bb.get("/mission/goal") == (2.0, 2.0)
    # replace with other goals: start again at the first
    rig.goals([(7.0, 7.0), (8.0, 8.0)], 3)
    rig.tick(sel)
    assert rig.bb.get("/mission/leg") == 0 and rig.bb.get("/mission/goal") == (7.0, 7.0)
    assert rig.bb.get("/mission/leg_version") == 3
    # the same goals sent again (a new version) start over too: the sender asked for it
    rig.goals([(7.0, 7.0)], 4)
    rig.tick(sel)
    assert rig.bb.get("/mission/leg") == 0


def test_mark_done_refuses_a_leg_that_was_not_reached():
    sel, done = SelectGoal("select"), MarkGoalDone("done")
    rig = Rig(sel, done)
    rig.goals([(1.0, 1.0), (2.0, 2.0)], 1)
    rig.tick(sel)
    rig.bb.set("/mission/reached", (1, 0))
    rig.goals([(9.0, 9.0), (8.0, 8.0)], 2)  # replaced while waiting at goal 1
    rig.tick(sel)
    assert rig.tick(done) == Status.FAILURE
    assert rig.bb.get("/mission/leg") == 0 and "goal_reached" not in rig.event_types()


# --- PlanPath --------------------------------------------------------------------------------------
def _planner(world, **params):
    yaml_path, lane_path = world
    return PlanPath("plan", map=str(yaml_path), centerline=str(lane_path), **params)


def _set_leg(rig, goal, version=1, leg=0):
    rig.bb.set("/mission/goal", goal)
    rig.bb.set("/mission/leg", leg)
    rig.bb.set("/mission/goals_version", version)


def test_plan_follows_the_lane_right_of_the_centerline_and_keeps_off_walls(world):
    plan = _planner(world)
    rig = Rig(plan)
    rig.pose(2.0, 1.0 - LANE, 0.0)
    goal = (9.0 + LANE, 5.0)  # round the first (left) corner, on the lane's side
    _set_leg(rig, goal)
    assert rig.tick(plan) == Status.SUCCESS
    path = rig.bb.get("/mission/path")
    assert path.ndim == 2 and path.shape[1] == 2
    assert np.allclose(path[0], (2.0, 1.0 - LANE)) and np.allclose(path[-1], goal)
    assert rig.event_types() == ["path_planned"]
    # densely sampled, the route stays right of the centerline: on the straights by the lane offset,
    # round the corner with the car's half width plus the margin to spare
    t = np.linspace(0, 1, 20)[:, None]
    dense = np.vstack([a + t * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)])
    right = np.array([_signed_right(LOOP, p) for p in dense])
    keep = plan.p.half_width + plan.p.corner_margin
    assert keep == pytest.approx(0.3)
    sagitta = 0.1**2 / (8 * plan.p.corner_radius)  # the arc is drawn with 0.1 m chords
    assert right.min() >= keep - sagitta - 1e-6
    straight = (dense[:, 0] > 3.0) & (dense[:, 0] < 6.0)
    assert np.allclose(right[straight], LANE, atol=1e-6)
    corner = np.hypot(dense[:, 0] - 9.0, dense[:, 1] - 1.0)
    assert corner.min() >= keep - sagitta - 1e-6
    # and every sample is on a free cell of the map inflated by the car's radius
    r, c = plan.planner.map.world_to_cell(dense[:, 0], dense[:, 1])
    assert plan.planner.free[r, c].all()


def test_plan_is_made_once_per_leg_and_again_when_the_goals_change(world):
    plan = _planner(world)
    rig = Rig(plan)
    rig.pose(2.0, 1.0 - LANE, 0.0)
    _set_leg(rig, (9.0 + LANE, 5.0))
    rig.tick(plan)
    first = rig.bb.get("/mission/path")
    for _ in range(5):
        rig.pose(2.5, 1.0 - LANE, 0.0)
        assert rig.tick(plan) == Status.SUCCESS
    assert rig.bb.get("/mission/path") is first and plan.plans == 1
    _set_leg(rig, (9.0 + LANE, 5.0), version=2)  # same goal, new goals message: plan afresh from here
    rig.tick(plan)
    second = rig.bb.get("/mission/path")
    assert second is not first and plan.plans == 2 and np.allclose(second[0], (2.5, 1.0 - LANE))
    _set_leg(rig, (5.0, 7.0 + LANE), version=2, leg=1)
    rig.tick(plan)
    assert plan.plans == 3 and np.allclose(rig.bb.get("/mission/path")[-1], (5.0, 7.0 + LANE))


def test_a_closed_loop_is_driven_forwards_across_its_seam(world):
    plan = _planner(world)
    rig = Rig(plan)
    # on the last side (going down x = 1, lane at x = 1 - LANE), the goal just past the seam
    rig.pose(1.0 - LANE, 3.0, -math.pi / 2)
    goal = (3.0, 1.0 - LANE)
    _set_leg(rig, goal)
    assert rig.tick(plan) == Status.SUCCESS
    path = rig.bb.get("/mission/path")
    length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    assert length < 6.0  # 2 m down, round the corner, 2 m along; not 22 m the other way round
    assert all(_signed_right(LOOP, p) > 0.2 for p in path)
    assert np.allclose(path[0], (1.0 - LANE, 3.0)) and np.allclose(path[-1], goal)


def test_no_route_fails_with_the_reason_and_retries_later(world):
    plan = _planner(world, retry_s=1.0)
    rig = Rig(plan)
    rig.pose(2.0, 1.0 - LANE, 0.0)
    _set_leg(rig, SEALED)
    assert rig.tick(plan) == Status.FAILURE
    assert "no route" in plan.feedback_message and "no collision-free path" in plan.feedback_message
    assert rig.bb.get("/mission/path") is None
    assert py_trees.blackboard.Blackboard.get("/mission/state").startswith("no route to (4.00, 4.00)")
    assert rig.event_types() == ["no_path"] and rig.events.recent[0]["goal"] == [4.0, 4.0]
    rig.tick(plan)
    assert plan.failed_at == 0.0 and rig.event_types() == ["no_path"]  # not planned again yet
    rig.clock.set(1.5)
    rig.pose(2.0, 1.0 - LANE, 0.0)
    rig.tick(plan)
    assert rig.event_types() == ["no_path", "no_path"]
    _set_leg(rig, (5.0, 5.0))  # inside the block
    assert rig.tick(plan) == Status.FAILURE and "in an obstacle" in plan.feedback_message


def test_plan_needs_a_goal_and_a_pose(world):
    plan = _planner(world)
    rig = Rig(plan)
    assert rig.tick(plan) == Status.FAILURE and plan.feedback_message == "no goal"
    _set_leg(rig, (5.0, 1.0 - LANE))
    assert rig.tick(plan) == Status.FAILURE and "no localized pose" in plan.feedback_message
    rig.bb.set("/sensors/pose", Odometry(0.0, math.nan, 1.0, 0.0))
    assert rig.tick(plan) == Status.FAILURE and rig.event_types() == []


def test_a_start_next_to_a_wall_plans_from_the_nearest_free_point(world):
    plan = _planner(world)
    rig = Rig(plan)
    rig.pose(2.0, 0.1, 0.0)  # 0.1 m from the outer wall, inside the 0.3 m margin
    _set_leg(rig, (6.0, 1.0 - LANE))
    assert rig.tick(plan) == Status.SUCCESS
    path = rig.bb.get("/mission/path")
    assert np.allclose(path[0], (2.0, 0.1))
    r, c = plan.planner.map.world_to_cell(path[1:, 0], path[1:, 1])
    assert plan.planner.free[r, c].all() and path[1][1] > 0.25


def test_a_leg_without_lane_keeps_to_the_lane_side_and_a_car_on_its_goal_is_there(world):
    plan = _planner(world, min_lane_length=5.0)
    follow = FollowPath("follow")
    rig = Rig(plan, follow)
    rig.bb.set("/mission/leg_version", 1)
    rig.pose(2.0, 1.0 - LANE, 0.0)
    _set_leg(rig, (4.0, 1.0 - LANE))  # 2 m of lane: below min_lane_length
    assert rig.tick(plan) == Status.SUCCESS
    path = rig.bb.get("/mission/path")
    # not via the centerline: the one lane point it passes is offset like the lane
    assert min(nearest_point(LOOP, p).distance for p in path) == pytest.approx(LANE)
    assert all(_signed_right(LOOP, p) > 0.3 for p in path)
    _set_leg(rig, (2.1, 1.0 - LANE), version=2)
    assert rig.tick(plan) == Status.SUCCESS
    assert rig.tick(follow) == Status.SUCCESS  # 0.1 m away: arrived
    assert rig.bb.get("/mission/reached") == (1, 0)


def test_a_route_of_single_point_pieces_never_fails_the_leg(world):
    """A car on the lane, a goal on the lane point where the car joins it, a lane of a few
    micrometres: pieces that are single points or joints of two equal points must make a route
    (the basement's leg 4 once failed with 'a polyline needs at least 2 distinct points')."""
    plan = _planner(world)
    plan.setup()
    on_lane = (2.0, 1.0 - LANE)
    cases = [(on_lane, 0.0, on_lane), (on_lane, 0.0, (2.0 + 1e-7, 1.0 - LANE)), (on_lane, 0.0, (2.0, 1.0 - LANE + 1e-7)),
             (on_lane, math.pi, on_lane), ((9.0 + LANE, 4.0), math.pi / 2, (9.0 + LANE, 4.0 + 1e-6))]
    rng = np.random.default_rng(3)
    cases += [(on_lane, float(rng.uniform(-0.5, 0.5)), (2.0 + float(d), 1.0 - LANE)) for d in rng.uniform(0, 1e-3, 20)]
    for start, yaw, goal in cases:
        route, reverse = plan.route(start, yaw, goal)
        assert route.ndim == 2 and len(route) >= 2 and np.isfinite(route).all(), (start, yaw, goal)
        assert np.allclose(route[-1], goal, atol=1e-6) and reverse >= 0.0


def test_setup_names_a_broken_map(tmp_path, world):
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: missing.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    leaf = PlanPath("plan", map=str(bad), centerline=str(world[1]))
    with pytest.raises(MapError, match="plan: .*bad.yaml"):
        leaf.setup(clock=SimClock(), arbiter=None, events=None, profile=None)


# --- FollowPath ------------------------------------------------------------------------------------
def test_follow_proposes_at_mission_priority_and_holds_without_a_fresh_pose():
    follow = FollowPath("follow", speed=2.0)
    rig = Rig(follow)
    assert rig.tick(follow) == Status.FAILURE and follow.feedback_message == "no path"
    rig.bb.set("/mission/path", np.array([[0.0, 0.0], [10.0, 0.0]]))
    assert rig.tick(follow) == Status.RUNNING
    d = rig.arbiter.decide()
    assert d.speed == 0.0 and d.reason == "no fresh pose"
    rig.pose(1.0, 0.0, 0.0)
    assert rig.tick(follow) == Status.RUNNING
    d = rig.arbiter.decide()
    assert d.priority == Priority.MISSION and d.source == "follow" and 0.0 < d.speed <= 2.0
    assert abs(d.steering_angle) < 1e-9
    rig.pose(1.0, 0.2, 0.0)  # left of the path: steer right
    rig.tick(follow)
    assert rig.arbiter.decide().steering_angle < 0.0
    rig.clock.set(2.0)  # the pose is now 2 s old
    rig.tick(follow)
    assert rig.arbiter.decide().speed == 0.0


def test_read_takes_the_remapped_key_and_logs_through_the_client_when_asked():
    """RaceBehaviour.read goes to the blackboard storage directly; it must see what the client would."""
    leaf = SelectGoal("select", remap={"/mission/goals": "/plan_b/goals"})
    writer = py_trees.blackboard.Client(name="writer")
    for key in ("/plan_b/goals", "/mission/goals", "/mission/leg"):
        writer.register_key(key=key, access=Access.WRITE)
    assert leaf.read("goals", "unset") == "unset" and leaf.read("leg", 7) == 7  # nothing written yet
    writer.set("/mission/goals", [(9.0, 9.0)])
    writer.set("/plan_b/goals", [(1.0, 2.0)])
    writer.set("/mission/leg", None)
    assert leaf.read("goals") == [(1.0, 2.0)] == leaf.bb.goals  # the remapped key, as the client reads it
    assert leaf.read("leg", 7) is None  # written None is a value, not "unset"
    with pytest.raises(AttributeError, match="does not have read/write access"):
        leaf.read("scan")  # not declared: the client's own error
    py_trees.blackboard.Blackboard.enable_activity_stream(100)
    try:
        assert leaf.read("goals") == [(1.0, 2.0)]
        reads = [a for a in py_trees.blackboard.Blackboard.activity_stream.data if a.client_name == "select"]
        assert reads and {(a.key, a.activity_type) for a in reads} == {("/plan_b/goals", "READ")}
    finally:
        py_trees.blackboard.Blackboard.disable_activity_stream()
    py_trees.blackboard.Blackboard.storage.clear()  # what Blackboard.clear() does to the values
    assert leaf.read("goals", "gone") == "gone"


def test_write_sets_the_remapped_key_and_only_a_writable_one():
    leaf = SelectGoal("select", remap={"/mission/state": "/status/text"})
    leaf.write("state", "leg 1/2")
    assert py_trees.blackboard.Blackboard.storage["/status/text"] == "leg 1/2" == leaf.bb.state
    with pytest.raises(AttributeError, match="does not have write access"):
        leaf.write("goals", [])  # declared read-only
    py_trees.blackboard.Blackboard.enable_activity_stream(100)
    try:
        leaf.write("state", "leg 2/2")
        writes = [(a.key, a.activity_type) for a in py_trees.blackboard.Blackboard.activity_stream.data
                  if a.client_name == "select"]
        assert writes == [("/status/text", "WRITE")]
    finally:
        py_trees.blackboard.Blackboard.disable_activity_stream()
    assert leaf.read("state") == "leg 2/2"


def _drive(follow, rig, path, start, tmax=30.0, occ=None):
    """Close the loop with the simulator's car: returns the trace (t, x, y, commanded speed, yaw)."""
    car_mod = pytest.importorskip("sim.car")
    car = car_mod.Car(car_mod.CarParams(), *start, occ)
    rig.bb.set("/mission/path", path)
    trace = []
    t = 0.0
    while t < tmax:
        rig.clock.set(t)
        s = car.state
        rig.pose(s.x, s.y, s.yaw, s.speed, t)
        status = rig.tick(follow)
        if status != Status.RUNNING:
            return status, trace
        d = rig.arbiter.decide()
        trace.append((t, s.x, s.y, d.speed, s.yaw))
        car.command(t, d.speed, d.steering_angle)
        for _ in range(4):
            car.step(t, 0.005)
            t = round(t + 0.005, 6)
    return Status.RUNNING, trace


def test_follow_drives_a_corner_slowing_for_it_and_for_the_goal(world):
    plan = _planner(world)
    follow = FollowPath("follow", speed=3.0, corner_speed=1.5)  # the city tree's speeds
    rig = Rig(plan, follow)
    rig.bb.set("/mission/leg", 0)
    rig.bb.set("/mission/leg_version", 1)
    start = (1.5, 1.0 - LANE, 0.0)
    rig.pose(*start)
    goal = (9.0 + LANE, 5.0)
    _set_leg(rig, goal)
    assert rig.tick(plan) == Status.SUCCESS
    path = rig.bb.get("/mission/path")
    status, trace = _drive(follow, rig, path, start, occ=plan.planner.map)
    assert status == Status.SUCCESS, follow.feedback_message
    tr = np.array(trace)
    end = tr[-1]
    assert math.hypot(end[1] - goal[0], end[2] - goal[1]) <= follow.p.goal_tolerance + 0.05
    assert follow.p.goal_tolerance < SIM_GOAL_TOLERANCE
    assert rig.bb.get("/mission/reached") == (1, 0)
    straight = tr[(tr[:, 1] > 4.0) & (tr[:, 1] < 6.0)]
    closest = int(np.argmin(np.hypot(tr[:, 1] - 9.0, tr[:, 2] - 1.0)))  # the middle of the corner
    assert straight[:, 3].max() > 2.0
    assert tr[closest, 3] <= 1.5 + 1e-9
    # arriving on the braking curve: slow enough to stop on the goal at the planned deceleration
    assert tr[-1, 3] <= math.sqrt(2 * follow.p.decel * (follow.p.goal_tolerance + 0.1))
    # every corner of the body stayed clear of the centerline (it starts right of it, so it never
    # crossed) by most of the 0.15 m margin; following the sharp lane corner at this speed leaves
    # about 0.05 m
    body = pytest.importorskip("sim.car").CarParams()
    corners = [(-body.rear_overhang, -body.width / 2), (-body.rear_overhang, body.width / 2),
               (body.front, -body.width / 2), (body.front, body.width / 2)]
    clear = min(nearest_point(LOOP, (x + math.cos(yaw) * bx - math.sin(yaw) * by,
                                     y + math.sin(yaw) * bx + math.cos(yaw) * by)).distance
                for _, x, y, _, yaw in trace for bx, by in corners)
    assert clear > 0.1


def test_follow_tracks_progress_on_a_route_that_crosses_itself():
    """Where the route crosses itself the nearest point is ambiguous; the car keeps to its own leg."""
    follow = FollowPath("follow", speed=1.5, lookahead=0.4, speed_gain=0.3)
    rig = Rig(follow)
    rig.bb.set("/mission/leg", 0)
    rig.bb.set("/mission/leg_version", 0)
    path = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 4.0], [4.0, 4.0], [4.0, -3.0]])  # crosses at (4, 0)
    status, trace = _drive(follow, rig, path, (0.0, 0.0, 0.0), tmax=40.0)
    assert status == Status.SUCCESS, follow.feedback_message
    tr = np.array(trace)
    assert tr[:, 1].max() > 7.0 and tr[:, 2].min() < -2.5
    # after the crossing on the way down it did not turn back onto the first leg
    down = tr[(tr[:, 2] < -0.5)]
    assert np.all(np.abs(down[:, 1] - 4.0) < 0.3)


# --- the city tree ---------------------------------------------------------------------------------
def test_city_tree_checks_and_has_recovery_and_safety_first_and_idle_last():
    assert check(CITY_TREE) == []
    spec = load(CITY_TREE)
    root = spec.root
    assert root.kind.name == "Selector" and root.params.get("memory") is False
    names = [c.name for c in root.children]
    # Localize first (it never decides: the car's pose, or the service's own without one)
    assert names[:3] == ["Localize", "Recovery", "Safety"] and names[-1] == "Idle" and "Mission" in names
    kinds = {n.kind.name: n for n in root.iterate()}
    for leaf in ("ObstacleAhead", "SelectGoal", "PlanPath", "FollowPath", "Wait", "MarkGoalDone"):
        assert leaf in kinds
    assert kinds["Wait"].params["duration"] == 5.0 and kinds["Wait"].params["resume"] is True
    assert Path(kinds["PlanPath"].params["map"]).name == "city.yaml"
    assert kinds["PlanPath"].params["lane_offset"] == pytest.approx(LANE)


# --- the leaves together in a tree on the hand-made loop ---------------------------------------------
TREE = """
name: loop_driving
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Safety
      memory: false
      children:
        - {{type: ObstacleAhead, half_width: 0.4, distance: 0.5}}
        - {{type: Stop, priority: safety, reason: obstacle ahead}}
    - type: Sequence
      name: Mission
      memory: false
      children:
        - {{type: SelectGoal}}
        - {{type: PlanPath, map: {map}, centerline: {lane}}}
        - type: Sequence
          name: Leg
          memory: true
          children:
            - {{type: FollowPath, speed: 2.0, lookahead: 0.4, speed_gain: 0.3}}
            - {{type: Wait, duration: 5.0}}
            - {{type: MarkGoalDone}}
    - {{type: Stop, name: Idle, priority: idle, reason: mission complete}}
"""


class TreeRig(Rig):
    """The loaded tree, the simulator's car on the map, a LiDAR that sees nothing or a wall ahead."""

    def __init__(self, tree_file: Path, occ, start):
        car_mod = pytest.importorskip("sim.car")
        spec = load(tree_file)
        self.tree = py_trees.trees.BehaviourTree(spec.build())
        super().__init__()
        self.tree.setup(timeout=5.0, clock=self.clock, arbiter=self.arbiter, events=self.events, profile=None)
        for key in ("/sensors/scan", "/sensors/scan_received", "/sensors/odom"):
            self.bb.register_key(key=key, access=Access.WRITE)
        self.car = car_mod.Car(car_mod.CarParams(), *start, occ)
        self.t = 0.0
        self.decisions = []

    def step(self, obstacle: bool = False):
        from bridges.types import Scan

        s = self.car.state
        self.clock.set(self.t)
        self.pose(s.x, s.y, s.yaw, s.speed, self.t)
        self.bb.set("/sensors/scan", Scan(self.t, -math.radians(135), math.radians(270) / 1080, 0.06, 10.0,
                                          self.ranges(s, obstacle)))
        self.bb.set("/sensors/scan_received", self.t)
        self.bb.set("/sensors/odom", Odometry(self.t, 0.0, 0.0, 0.0, s.speed))
        self.tree.tick()
        d = self.arbiter.decide()
        self.decisions.append((self.t, d))
        self.car.command(self.t, d.speed, d.steering_angle)
        for _ in range(4):
            self.car.step(self.t, 0.005)
            self.t = round(self.t + 0.005, 6)
        return d

    def ranges(self, s, obstacle: bool) -> np.ndarray:
        """The LiDAR's 1081 ranges: nothing, or a wall 0.4 m straight ahead."""
        ranges = np.full(1081, np.inf, np.float32)
        if obstacle:
            ranges[530:550] = 0.4
        return ranges

    def run_until(self, cond, tmax, **kw):
        while self.t < tmax:
            d = self.step(**kw)
            if cond(d):
                return d
        raise AssertionError(f"not reached by t = {tmax}: {self.tree.tip().name} {self.tree.tip().feedback_message}")


def test_the_tree_drives_the_legs_replans_on_new_goals_and_yields_to_safety(world, tmp_path):
    tree_file = tmp_path / "loop_driving.yaml"
    tree_file.write_text(TREE.format(map=world[0], lane=world[1]))
    plan_map = PlanPath("probe", map=str(world[0]), centerline=str(world[1]))
    plan_map.setup()
    rig = TreeRig(tree_file, plan_map.planner.map, (1.5, 1.0 - LANE, 0.0))
    rig.goals([(6.0, 1.0 - LANE)], 1)
    state = lambda: py_trees.blackboard.Blackboard.get("/mission/state")  # noqa: E731
    rig.step()
    assert state() == "leg 1/1" and rig.event_types() == ["path_planned"]

    # an obstacle ahead: a safety stop outranks the mission; when it clears the leg resumes
    rig.run_until(lambda d: d.speed > 1.0, 5.0)
    d = rig.step(obstacle=True)
    assert d.priority == Priority.SAFETY and d.speed == 0.0
    # the preempted branch lost its say at once (Arbiter.withdraw on halt): without the safety stop
    # nothing is fresh, the mission's last proposal included
    rig.arbiter.withdraw("Stop")
    assert rig.arbiter.decide().reason == "no fresh proposal"
    for _ in range(20):
        rig.step(obstacle=True)
    assert rig.car.state.speed == 0.0
    rig.run_until(lambda d: d.priority == Priority.MISSION and d.speed > 0.0, rig.t + 2.0)
    assert rig.event_types().count("path_planned") == 1  # resumed on the same route, not replanned

    # new goals mid-leg: planned afresh at once, from where the car is, and driven
    t_new = rig.t
    new_goal = (9.0 + LANE, 4.0)
    rig.goals([new_goal, (5.0, 7.0 + LANE)], 2)
    rig.step()
    planned = [e for e in rig.events.recent if e["type"] == "path_planned"]
    assert len(planned) == 2 and planned[-1]["goal"] == list(new_goal) and planned[-1]["t"] <= t_new + 0.021
    assert state() == "leg 1/2"
    rig.run_until(lambda d: d.reason == "waiting", 20.0)
    s = rig.car.state
    assert math.hypot(s.x - new_goal[0], s.y - new_goal[1]) < SIM_GOAL_TOLERANCE
    t_wait = rig.t
    rig.run_until(lambda d: d.reason == "following route", 30.0)
    assert rig.t - t_wait == pytest.approx(5.0, abs=0.05)  # the course's stand at the goal
    assert [e["leg"] for e in rig.events.recent if e["type"] == "goal_reached"] == [1]
    assert state() == "leg 2/2"

    # the last goal done: the Idle branch holds the car
    rig.run_until(lambda d: d.reason == "mission complete", 60.0)
    assert state() == "mission complete (2 legs)"
    assert rig.event_types().count("goal_reached") == 2 and "mission_complete" in rig.event_types()
    for _ in range(20):
        rig.step()
    assert rig.car.state.speed == 0.0


CITY_LIKE = """
name: loop_city
args:
  map: {map}
  centerline: {lane}
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Safety
      memory: false
      children:
        - {{type: ObstacleAhead, half_width: 0.4, distance: 0.5}}
        - {{type: Stop, name: Safety stop, priority: safety, reason: obstacle ahead}}
    - type: Sequence
      name: Mission
      memory: false
      children:
        - {{type: RecordStart}}
        - {{type: SelectGoal}}
        - {{type: PlanPath, map: $map, centerline: $centerline}}
        - type: Sequence
          name: Leg
          memory: true
          children:
            - {{type: FollowPath, speed: 2.0, lookahead: 0.4, speed_gain: 0.3}}
            - {{type: Wait, duration: 1.0}}
            - {{type: MarkGoalDone}}
    - type: Selector
      name: Idle
      memory: false
      children:
        - {{type: MissionFailed}}
        - type: Sequence
          name: Done
          memory: false
          children:
            - {{type: MissionComplete}}
            - {{type: Stop, name: Mission complete, priority: idle, reason: mission complete}}
        - {{type: Stop, name: Waiting, priority: idle, reason: waiting for goals}}
"""


def test_the_tree_drives_back_to_its_start_and_a_resumed_leg_off_its_route_replans(world, tmp_path):
    tree_file = tmp_path / "loop_city.yaml"
    tree_file.write_text(CITY_LIKE.format(map=world[0], lane=world[1]))
    plan_map = PlanPath("probe", map=str(world[0]), centerline=str(world[1]))
    plan_map.setup()
    start = (1.5, 1.0 - LANE, 0.0)
    rig = TreeRig(tree_file, plan_map.planner.map, start)
    state = lambda: py_trees.blackboard.Blackboard.get("/mission/state")  # noqa: E731
    rig.goals([(9.0 + LANE, 4.0)], 1)  # one goal: the tree adds the return to start
    rig.step()
    assert state() == "leg 1/2" and rig.event_types()[:2] == ["start_recorded", "path_planned"]
    rig.run_until(lambda d: d.speed > 1.0, 5.0)

    # a preemption during which the car is pushed 1 m off its route: the leg resumes with a new
    # route from where the car is, the same leg
    for _ in range(30):
        rig.step(obstacle=True)
    assert rig.car.state.speed == 0.0
    s = rig.car.state
    rig.car.state = dataclasses.replace(s, y=s.y + 1.0)
    rig.run_until(lambda d: d.priority == Priority.MISSION and d.speed > 0.0, rig.t + 3.0)
    planned = [e for e in rig.events.recent if e["type"] == "path_planned"]
    assert [e["replan"] for e in planned] == [False, True] and "rejoin" in rig.event_types()
    assert planned[-1]["goal"] == [9.0 + LANE, 4.0]

    rig.run_until(lambda d: d.reason == "mission complete", 80.0)
    s = rig.car.state
    assert math.hypot(s.x - start[0], s.y - start[1]) < SIM_GOAL_TOLERANCE  # back at the start
    assert [e["leg"] for e in rig.events.recent if e["type"] == "goal_reached"] == [1, 2]
    assert state() == "mission complete (2 legs)"


def test_an_unplannable_leg_fails_the_mission_with_its_reason_never_completes_it(world, tmp_path):
    tree_file = tmp_path / "loop_city.yaml"
    tree_file.write_text(CITY_LIKE.format(map=world[0], lane=world[1]))
    plan_map = PlanPath("probe", map=str(world[0]), centerline=str(world[1]))
    plan_map.setup()
    rig = TreeRig(tree_file, plan_map.planner.map, (1.5, 1.0 - LANE, 0.0))
    rig.goals([SEALED], 1)
    for _ in range(10):
        d = rig.step()
    assert d.speed == 0.0 and d.reason.startswith("mission_failed: leg 1/2: no_path: no route")
    assert py_trees.blackboard.Blackboard.get("/mission/state").startswith("mission_failed: leg 1/2: no_path")
    assert "mission_complete" not in rig.event_types()
    failed = [e for e in rig.events.recent if e["type"] == "mission_failed"]
    assert len(failed) == 1 and "no_path" in failed[0]["reason"]
    # new goals clear the failure and the mission goes on
    rig.goals([(6.0, 1.0 - LANE)], 2)
    rig.run_until(lambda d: d.reason == "following route", rig.t + 2.0)


def test_a_preemption_in_the_goal_wait_resumes_it_with_the_time_already_waited(world, tmp_path):
    """Issue 12: interrupts resume, never restart. A safety stop 1 s into a 2 s wait at the goal:
    the wait ends about 1 s after the car is released, not 2 s."""
    tree_file = tmp_path / "loop_city.yaml"
    tree_file.write_text(CITY_LIKE.replace("{{type: Wait, duration: 1.0}}", "{{type: Wait, duration: 2.0, resume: true}}")
                         .format(map=world[0], lane=world[1]))
    plan_map = PlanPath("probe", map=str(world[0]), centerline=str(world[1]))
    plan_map.setup()
    rig = TreeRig(tree_file, plan_map.planner.map, (1.5, 1.0 - LANE, 0.0))
    rig.goals([(9.0 + LANE, 4.0)], 1)
    rig.run_until(lambda d: d.reason == "waiting", 40.0)
    waiting_from = rig.t
    while rig.t < waiting_from + 1.0:
        assert rig.step().reason == "waiting"
    for _ in range(25):
        assert rig.step(obstacle=True).priority == Priority.SAFETY
    released = rig.run_until(lambda d: d.priority != Priority.SAFETY, rig.t + 3.0) and rig.t
    rig.run_until(lambda d: "goal_reached" in rig.event_types(), released + 3.0)
    assert 0.85 <= rig.t - released <= 1.2, rig.t - released  # the 1 s left, not the whole 2 s again


def test_a_resumed_wait_starts_afresh_for_another_arrival():
    wait = Wait("wait", duration=2.0, resume=True)
    rig = Rig(wait)
    rig.bb.set("/mission/reached", (1, 0))
    for k in range(50):  # 1 s of 2
        rig.clock.set(0.02 * k)
        assert rig.tick(wait) == Status.RUNNING
    wait.stop(Status.INVALID)  # preempted
    rig.clock.set(3.0)
    rig.tick(wait)
    assert wait.feedback_message == "1.0/2.0 s"  # the preemption's 2 s do not count, the 1 s waited does
    wait.stop(Status.INVALID)
    rig.bb.set("/mission/reached", (1, 1))  # the next goal
    rig.clock.set(5.0)
    rig.tick(wait)
    assert wait.feedback_message == "0.0/2.0 s"
