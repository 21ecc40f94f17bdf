"""Leaving a goal that faces a dead end: skills.departure plans the reverse arc, PlanPath puts it
at the head of the route, FollowPath backs out along it and ObstacleAhead lets it; no safety stop
and no recovery are needed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from skills.departure import Body, drivable, plan_departure, reverse_arc, swept_clearance
from skills.lane_clearance import clearance_lookup
from skills.maps import OccupancyMap, save_centerline, save_map

RES = 0.05
LANE = 0.3175
START = (5.0, -LANE, 0.0)  # on the eastbound lane, its LiDAR 0.73 m from the end wall
GOAL = (1.0, LANE)  # behind the car, on the westbound lane


def _dead_end() -> OccupancyMap:
    """A 3 m wide corridor x in [0, 6], y in [-1.5, 1.5], closed at both ends (0.5 m walls)."""
    xs = (np.arange(int(7 / RES)) + 0.5) * RES - 0.5
    ys = (np.arange(int(4 / RES)) + 0.5) * RES - 2.0
    X, Y = np.meshgrid(xs, ys)
    occupied = (X < 0.0) | (X > 6.0) | (np.abs(Y) > 1.5)
    return OccupancyMap.from_grid(occupied, RES, (-0.5, -2.0, 0.0))


def test_the_reverse_arc_turns_the_car_towards_a_route_behind_it_and_clears_the_walls():
    occ = _dead_end()
    clearance = clearance_lookup(occ)
    route = np.array([[START[0], START[1]], [4.0, LANE], [GOAL[0], GOAL[1]]])
    body = Body()
    out = plan_departure(START, route, clearance, body)
    assert out is not None
    assert 0.3 < out.length <= 2.5
    assert np.allclose(out.poses[0], START)
    assert swept_clearance(out.poses, body, clearance) >= 0.05
    # backing out to the right swings the nose left, towards the lane behind, by 45 degrees or more,
    # and from there pure pursuit drives the route forwards with the body clear of the walls
    x, y, heading = out.end
    assert x < START[0] and y < START[1] and heading > math.radians(45)
    assert drivable(route, out.end, clearance, body)
    assert not drivable(route, START, clearance, body)  # where it stood, a full-lock turn met the wall
    # the arc is one the car can drive, and the pose follows the rear axle's kinematics
    assert abs(out.curvature) <= body.max_curvature
    d = np.diff(out.poses, axis=0)
    assert np.allclose(np.hypot(d[:, 0], d[:, 1]), out.length / (len(out.poses) - 1), atol=1e-3)


def test_no_departure_where_no_reverse_arc_clears_the_walls():
    occ = _dead_end()
    boxed = reverse_arc((0.6, 0.0, 0.0), 0.0, 1.0)  # backing into the far wall
    assert swept_clearance(boxed, Body(), clearance_lookup(occ)) == 0.0
    route = np.array([[0.6, 0.0], [0.6, 1.0], [3.0, 1.0]])
    assert plan_departure((0.2 + 0.1, 0.0, math.pi), route, clearance_lookup(occ)) is None


DEAD_END_TREE = """
name: dead_end
args:
  map: {map}
  centerline: {lane}
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Recovery
      memory: true
      children:
        - {{type: Stuck, after_s: 3.0, max_tries: 4}}
        - {{type: BackUp, distance: 0.6, speed: 0.4}}
        - {{type: RequestReplan}}
    - type: Sequence
      name: Safety
      memory: false
      children:
        - {{type: ObstacleAhead, distance: 0.75, half_width: 0.2, margin: 0.4, lidar_x: 0.27, arc: path,
            slow_zone: 1.0}}
        - {{type: Stop, name: Safety stop, priority: safety, reason: obstacle ahead}}
    - type: Sequence
      name: Mission
      memory: false
      children:
        - {{type: SelectGoal}}
        - {{type: PlanPath, map: $map, centerline: $centerline}}
        - type: Sequence
          name: Leg
          memory: true
          children:
            - {{type: FollowPath, speed: 2.0, corner_speed: 1.0}}
            - {{type: Wait, duration: 0.5}}
            - {{type: MarkGoalDone}}
    - {{type: Stop, name: Idle, priority: idle, reason: idle}}
"""


def test_the_tree_backs_out_of_a_dead_end_and_drives_to_a_goal_behind_it(tmp_path: Path):
    import py_trees

    from tests.test_navigation_behaviors import TreeRig

    lidar_mod = pytest.importorskip("sim.lidar")

    class LidarRig(TreeRig):
        """The simulator's car and LiDAR on the dead-end map."""

        def __init__(self, *args):
            super().__init__(*args)
            self.lidar, self.hit = lidar_mod.Lidar(args[1]), False

        def ranges(self, s, obstacle):
            return self.lidar.scan(s.x, s.y, s.yaw)

        def step(self, obstacle=False):
            d = super().step(obstacle)
            self.hit |= self.car.colliding
            return d

    occ = _dead_end()
    map_file = save_map(occ, tmp_path / "dead_end.yaml")
    lane_file = save_centerline(np.array([[0.5, 0.0], [5.5, 0.0]]), tmp_path / "lane.json")
    tree_file = tmp_path / "tree.yaml"
    tree_file.write_text(DEAD_END_TREE.format(map=map_file, lane=lane_file))
    py_trees.blackboard.Blackboard.clear()
    rig = LidarRig(tree_file, occ, START)
    rig.goals([GOAL], 1)
    rig.run_until(lambda d: "goal_reached" in rig.event_types(), 30.0)
    kinds = rig.event_types()
    py_trees.blackboard.Blackboard.clear()
    assert "departure_planned" in kinds and "departure_done" in kinds
    assert kinds.index("departure_planned") < kinds.index("departure_done") < kinds.index("goal_reached")
    assert "recovery" not in kinds and not rig.hit  # planned, not patched by a safety stop and a back-up
    assert min(d.speed for _, d in rig.decisions) < -0.2  # it did reverse
    assert math.hypot(rig.car.state.x - GOAL[0], rig.car.state.y - GOAL[1]) < 0.5
