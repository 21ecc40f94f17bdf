"""City navigation leaves: pick the next goal, plan the three-part route to it, drive it, mark it done.

They share the mission's progress through the blackboard, not through themselves, so a safety
preemption (which stops and later restarts the mission branch) loses nothing:

* ``/mission/leg`` (int) is the index of the goal being driven to, and ``/mission/leg_version`` the
  ``/mission/goals_version`` it counts in. ``SelectGoal`` resets it when the goals change;
  ``MarkGoalDone`` advances it.
* ``/mission/goal`` is that goal, ``/mission/path`` the route to it (N x 2 array, metres, map frame).
* ``/mission/reached`` is the ``(version, leg)`` that ``FollowPath`` last arrived at, so a goal is
  marked done only if it is still the goal when the wait at it ends.
* ``/mission/start`` is the pose the mission started from (``RecordStart``); ``SelectGoal`` adds
  the return to it as the last leg, so ``/mission/legs`` is the goals and then the start.
* ``/mission/replan`` is a count: each increment asks ``PlanPath`` for a new route from where the
  car is (behaviors.recovery.RequestReplan after backing up, ``FollowPath`` resuming away from it).
* ``/mission/failed`` is why the current leg cannot be driven (``no_path: ...``), or None;
  ``MissionFailed`` holds the car and says so.

A preempted leg resumes, it never restarts: the route stays on the blackboard, ``FollowPath``
keeps its place on it, and only a car that left the route gets a new one.

The usual arrangement (trees/city_driving.yaml) is a reactive ``Sequence[SelectGoal, PlanPath,
Leg]`` with ``Leg = Sequence(memory)[FollowPath, Wait, MarkGoalDone]`` (after ``RecordStart``), and
``MissionComplete`` / ``MissionFailed`` in the Idle branch: goal selection and planning
are checked every tick (planning only runs when the goal changed), so new goals take effect on the
next tick, mid-leg or not.
"""

from __future__ import annotations

import math

import numpy as np
from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register
from skills.cornering import round_corners
from skills.departure import Body, drivable, plan_departure
from skills.lane_clearance import clearance_lookup, give_way_to_walls
from skills.maps import MapError, load_centerline, load_map
from skills.planning import Planner, PlanningError
from skills.pure_pursuit import PurePursuit, follow_step
from skills.safety import rear_intrusions
from skills.three_part import is_closed, three_part_path
from skills.trajectory import (
    _unwrapped_range,
    arc_lengths,
    clean_polyline,
    heading_range,
    is_degenerate,
    nearest_point,
    slice_by_arc,
)

LANE_OFFSET = 0.3175  # m right of the centerline, the original team's city lane (1/2 ft + tape)
CORNER_BEHIND = 1.0  # m of path behind the car that still counts as "in the corner" (hold the corner speed)
SIM_GOAL_TOLERANCE = 0.5  # sim/scoring.py: a leg counts when base_link is within 0.5 m of its goal


def _fmt(p) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f})"


@register
class RecordStart(RaceBehaviour):
    """Remember where the mission started, so the tree itself can drive back there; SUCCESS.

    The start is the localized pose at the first tick that has goals; it is kept while goals are
    replaced or appended (the mission goes on) and forgotten when the goals are cancelled, so the
    next mission records its own. FAILURE while the mission needs a start and there is no pose.

    Reads ``/mission/goals`` and ``/sensors/pose``; writes ``/mission/start`` (``(x, y, yaw)`` or
    None). Emits ``start_recorded``.
    """

    KEYS = {
        "goals": Key("/mission/goals"),
        "pose": Key("/sensors/pose"),
        "start": Key("/mission/start", Access.WRITE, "(x, y, yaw) the mission started from, or None"),
    }

    def update(self) -> Status:
        if not self.read("goals"):
            self.write("start", None)
            self.feedback_message = "no mission"
            return Status.SUCCESS
        start = self.read("start")
        if start is None:
            pose = self.read("pose")
            if pose is None or not (math.isfinite(pose.x) and math.isfinite(pose.y)):
                self.feedback_message = "no pose to record the start from"
                return Status.FAILURE
            start = (float(pose.x), float(pose.y), float(pose.yaw))
            self.write("start", start)
            self.emit("start_recorded", start=[round(v, 4) for v in start])
        self.feedback_message = f"start {_fmt(start)}"
        return Status.SUCCESS


@register
class SelectGoal(RaceBehaviour):
    """Choose the goal of the current leg; SUCCESS while one remains, FAILURE when all are done.

    The legs are the goals in order and then, when ``/mission/start`` is set (``RecordStart``), the
    return to the start, unless the last goal already is within ``start_tolerance`` of it: the
    course's mission ends back at the start, and the tree drives it, not whoever sent the goals.

    Reads ``/mission/goals``, ``/mission/goals_version`` and ``/mission/start``; reads and writes
    ``/mission/leg`` and ``/mission/leg_version``; writes ``/mission/legs`` (every leg's goal),
    ``/mission/goal`` (the ``(x, y)``, or None), ``/mission/state`` (``leg 2/4``, ``leg 4/4 (return
    to start)``, ``mission complete (4 legs)``, ``no goals``) and, on new goals, clears
    ``/mission/failed``.

    A new goals version restarts at the first goal, except when the old goals are a prefix of the
    new ones (an ``append``): then the goals already reached stay done. Emits
    ``mission_complete`` once per goals version. FAILURE without goals or after the last leg lets
    the tree's Idle branch hold the car.
    """

    PARAMS = {
        "start_tolerance": Param(float, SIM_GOAL_TOLERANCE, "m; a last goal this close to the start is the "
                                 "return to start", minimum=0.0),
    }
    KEYS = {
        "goals": Key("/mission/goals"),
        "goals_version": Key("/mission/goals_version"),
        "start": Key("/mission/start"),
        "leg": Key("/mission/leg", Access.WRITE, "index of the goal being driven to"),
        "leg_version": Key("/mission/leg_version", Access.WRITE, "goals version the leg index counts in"),
        "legs": Key("/mission/legs", Access.WRITE, "every leg's goal, the return to start last"),
        "goal": Key("/mission/goal", Access.WRITE, "(x, y) of the current leg, or None"),
        "state": Key("/mission/state", Access.WRITE),
        "failed": Key("/mission/failed", Access.WRITE, "why the current leg cannot be driven, or None"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.known_goals: list = []
        self.completed_version = None
        self.write("failed", None)

    def legs(self, goals: list) -> list[tuple[float, float]]:
        legs = [(float(g[0]), float(g[1])) for g in goals]
        start = self.read("start")
        if legs and start is not None:
            sx, sy = float(start[0]), float(start[1])
            if math.hypot(legs[-1][0] - sx, legs[-1][1] - sy) > self.p.start_tolerance:
                legs.append((sx, sy))
        return legs

    def update(self) -> Status:
        goals = list(self.read("goals") or [])
        version = self.read("goals_version", 0)
        leg = self.read("leg", 0)
        if self.read("leg_version") != version:
            old = self.known_goals
            keep = 0 < len(old) <= len(goals) and [tuple(g) for g in goals[: len(old)]] == [tuple(g) for g in old]
            leg = min(leg, len(old)) if keep else 0
            self.write("leg_version", version)
            self.write("failed", None)
        self.known_goals = goals
        legs = self.legs(goals)
        self.write("leg", leg)
        self.write("legs", legs)
        if not legs:
            self.write("goal", None)
            self.feedback_message = "no goals"
            self.write("state", self.feedback_message)
            return Status.FAILURE
        if leg >= len(legs):
            self.write("goal", None)
            self.feedback_message = f"mission complete ({len(legs)} legs)"
            self.write("state", self.feedback_message)
            if self.completed_version != version:
                self.completed_version = version
                self.emit("mission_complete", legs=len(legs), goals=len(goals), version=version)
            return Status.FAILURE
        goal = legs[leg]
        home = " (return to start)" if leg >= len(goals) else ""
        self.write("goal", goal)
        self.write("state", f"leg {leg + 1}/{len(legs)}{home}")
        self.feedback_message = f"leg {leg + 1}/{len(legs)} to {_fmt(goal)}{home}"
        return Status.SUCCESS


@register
class MissionComplete(RaceBehaviour):
    """SUCCESS when every leg of the current goals (the return to start included) is done, else FAILURE.

    Reads ``/mission/legs``, ``/mission/leg``, ``/mission/leg_version`` and ``/mission/goals_version``:
    a mission whose leg failed, or that has not started, is not complete.
    """

    KEYS = {
        "legs": Key("/mission/legs"),
        "leg": Key("/mission/leg"),
        "leg_version": Key("/mission/leg_version"),
        "goals_version": Key("/mission/goals_version"),
    }

    def update(self) -> Status:
        legs = self.read("legs") or []
        done = (bool(legs) and self.read("leg", 0) >= len(legs)
                and self.read("leg_version") == self.read("goals_version", 0))
        self.feedback_message = f"{len(legs)} legs done" if done else "not done"
        return Status.SUCCESS if done else Status.FAILURE


@register
class MissionFailed(RaceBehaviour):
    """While the current leg has failed (``/mission/failed`` set), hold the car and say why; RUNNING.

    FAILURE when nothing has failed. Writes ``/mission/state`` = ``mission_failed: <why>`` (so the
    status says it), proposes a stop at ``priority`` with the same reason, and emits
    ``mission_failed`` once per failure. A leg that can be driven again (new goals, a route found
    on a retry) clears the failure and the mission goes on.
    """

    PARAMS = {"priority": Param(str, "idle", "arbiter priority of the stop", choices=("idle", "mission"))}
    KEYS = {
        "failed": Key("/mission/failed"),
        "leg": Key("/mission/leg"),
        "legs": Key("/mission/legs"),
        "state": Key("/mission/state", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.reported = None

    def update(self) -> Status:
        failure = self.read("failed")
        if not failure:
            self.reported = None
            return Status.FAILURE
        leg, legs = self.read("leg", 0), len(self.read("legs") or [])
        text = f"mission_failed: leg {leg + 1}/{legs}: {failure}"
        self.write("state", text)
        self.feedback_message = text
        self.propose(0.0, 0.0, Priority.MISSION if self.p.priority == "mission" else Priority.IDLE, text)
        if self.reported != failure:
            self.reported = failure
            self.emit("mission_failed", leg=leg + 1, legs=legs, reason=str(failure))
        return Status.RUNNING


@register
class PlanPath(RaceBehaviour):
    """Plan the original team's three-part route to ``/mission/goal``; SUCCESS once a route exists.

    Part A is an any-angle grid plan (skills.planning.Planner, the map inflated by ``car_radius``)
    from the localized pose to the lane, part B follows the centerline ``lane_offset`` metres to the
    right of travel, part C plans from the lane to the goal (skills.three_part). The lane's left
    corners become arcs of ``corner_radius`` that keep the car's body right of the centerline
    (skills.cornering; a sharp corner cannot be driven without cutting across it), and its right
    corners fillets of ``right_corner_radius`` (a car swings out of a sharp one across the
    centerline). Where the lane runs nearer than ``wall_clearance`` to a wall it moves towards the
    centerline, never nearer than ``min_lane_offset`` (skills.lane_clearance). A closed
    centerline is driven the way it is drawn, across its seam; an open one either way.

    A goal behind the car is reached without turning across the centerline where it can be: on an
    open centerline, by driving on along the lane past its end (``run_out``) and planning from
    there, when that is at most ``turn_penalty`` m longer. A route the car cannot drive forwards
    from where it stands (a full-lock turn would meet a wall) begins with a planned reverse arc
    (skills.departure, at most ``max_reverse`` m) after which the route planned from the arc's
    end can be driven, and ``/mission/path_reverse_m`` says how much of the route that is
    (FollowPath drives it backwards).

    The map is loaded, inflated and prepared for search in ``setup()``; a tick plans only when the
    goal, its leg or the goals version changed since the last route, and is otherwise a look-up.

    A change of ``/mission/replan`` (a count: a recovery backed the car up, or ``FollowPath``
    resumed away from its route) plans the same leg again from where the car is.

    Reads ``/sensors/pose`` (bridges.types.Odometry), ``/mission/goal``, ``/mission/leg``,
    ``/mission/goals_version`` and ``/mission/replan``; writes ``/mission/path`` (N x 2 float array,
    metres, map frame; None when planning failed), ``/mission/path_reverse_m`` (and
    ``/mission/reversing`` True with it, so the forward safety corridor lets the car back out),
    ``/mission/failed`` (``no_path: <why>`` while no
    route exists; cleared when one is found) and, on failure, ``/mission/state``. FAILURE, with the planner's
    reason as feedback and a ``no_path`` event, when no route exists (retried every ``retry_s``)
    or there is no goal or no pose yet. Emits ``path_planned`` with the route's length and
    ``departure_planned`` for a reverse arc.
    """

    PARAMS = {
        "map": Param("path", doc="ROS map_server YAML of the map to plan on"),
        "centerline": Param("path", doc="LineTrajectory JSON of the centerline"),
        "lane_offset": Param(float, LANE_OFFSET, "m right of the centerline the lane runs", minimum=0.0, maximum=2.0),
        "car_radius": Param(float, 0.3, "m of clearance kept from walls by the grid plans", minimum=0.0, maximum=2.0),
        "min_lane_length": Param(float, 0.0, "m of lane below which the route does not follow it, only "
                                 "passes one lane point", minimum=0.0),
        "corner_radius": Param(float, 1.2, "m; left corners of the lane become arcs this wide (0: keep them "
                               "sharp). Above the car's 0.92 m turning radius", minimum=0.0, maximum=10.0),
        "right_corner_radius": Param(float, 1.2, "m; right corners of the lane become fillets this wide (0: keep "
                                     "them sharp: a car swings out of one across the centerline)", minimum=0.0,
                                     maximum=10.0),
        "half_width": Param(float, 0.15, "half the car's width, m (kept right of the centerline)", minimum=0.0),
        "corner_margin": Param(float, 0.15, "m kept between the car and the centerline corner", minimum=0.0),
        "retry_s": Param(float, 1.0, "s between attempts when no route exists", minimum=0.0),
        "run_out": Param(float, 1.5, "m a route that leaves the lane at the centerline's end drives on past it",
                         minimum=0.0),
        "turn_penalty": Param(float, 30.0, "m longer a route may be to reach a goal behind the car by driving "
                              "round the centerline's end instead of turning across it", minimum=0.0),
        "max_reverse": Param(float, 2.5, "m the car may back out on an arc to leave a goal whose route starts "
                             "behind it (0: never)", minimum=0.0, maximum=5.0),
        "wheelbase": Param(float, 0.325, "m", minimum=0.05),
        "max_steering": Param(float, 0.34, "rad", minimum=0.01, maximum=1.0),
        "wall_clearance": Param(float, 0.32, "m the lane keeps from walls, moving towards the centerline "
                                "where it cannot (0: a fixed offset)", minimum=0.0),
        "min_lane_offset": Param(float, 0.2, "m right of the centerline the lane never moves nearer than",
                                 minimum=0.0),
    }
    KEYS = {
        "pose": Key("/sensors/pose", doc="bridges.types.Odometry in the map frame"),
        "goal": Key("/mission/goal"),
        "leg": Key("/mission/leg"),
        "goals_version": Key("/mission/goals_version"),
        "replan": Key("/mission/replan", doc="count of replan requests (behaviors.recovery.RequestReplan)"),
        "path": Key("/mission/path", Access.WRITE, "route to the goal, N x 2 array (m, map frame)"),
        "reverse_m": Key("/mission/path_reverse_m", Access.WRITE, "m of the route, from its start, driven in reverse"),
        "reversing": Key("/mission/reversing", Access.WRITE, "whether the car is backing out along its route"),
        "state": Key("/mission/state", Access.WRITE),
        "failed": Key("/mission/failed", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        try:
            occ = load_map(self.p.map)
            self.centerline = clean_polyline(load_centerline(self.p.centerline))
        except MapError as exc:
            raise MapError(f"{self.name}: {exc}") from exc
        self.planner = Planner(occ, self.p.car_radius)
        self.clearance = clearance_lookup(occ)
        self.planned_for = None  # (version, leg, goal) of the route on the blackboard
        self.failed_for = None
        self.failed_at = -math.inf
        self.failure = ""
        self.plans = 0
        self.write("path", None)
        self.write("reverse_m", 0.0)

    def _free(self, xy) -> bool:
        m = self.planner.map
        r, c = m.world_to_cell(float(xy[0]), float(xy[1]))
        return bool(m.in_bounds(r, c) and self.planner.free[r, c])

    def route(self, start, yaw: float, goal) -> tuple[np.ndarray, float]:
        """The three-part route from ``start`` (heading ``yaw``) to ``goal`` and how many metres
        of it, from its start, are driven in reverse (0: none); raises PlanningError.

        A start inside the inflated margin (after a stop close to a wall) is planned from the
        nearest free point, with the car's own position kept as the first vertex. A route the car
        cannot drive forwards from where it stands (skills.departure.drivable: a goal behind a car
        facing a dead end) begins with a planned reverse arc (skills.departure) when one clears
        the walls and the route planned from the arc's end is drivable.
        """
        start = (float(start[0]), float(start[1]))
        lead = None
        if not self._free(start):
            try:
                self.planner.plan(start, start)  # raises for the start, naming its nearest free point
            except PlanningError as exc:
                if exc.nearest_free is None:
                    raise
                lead, start = start, (float(exc.nearest_free[0]), float(exc.nearest_free[1]))
        route = self._assemble(self._parts(start, yaw, goal))
        if _starts_behind(route, yaw) and not is_closed(self.centerline):
            # The route turns back across the lane (a goal behind the car): a turn there crosses
            # the centerline. Driving on along the lane past its end, where there is no centerline
            # to cross, and planning from there is the clean way when it is not much longer.
            ahead = _lane_direction(self.centerline, start) @ (math.cos(yaw), math.sin(yaw)) >= 0
            try:
                around = self._assemble(self._parts(start, yaw, goal, exit_arc=math.inf if ahead else 0.0,
                                                     run_out=self.p.run_out))
            except (PlanningError, ValueError):
                around = None
            if (around is not None and not _starts_behind(around, yaw)
                    and arc_lengths(around)[-1] <= arc_lengths(route)[-1] + self.p.turn_penalty):
                route = around
        reverse = 0.0
        if self.p.max_reverse > 0 and lead is None and not drivable(route, (start[0], start[1], yaw),
                                                                    self.clearance, self._body()):
            route, reverse = self._depart(route, start, yaw, goal)
        if lead is not None:
            route = np.vstack([lead, route])
        if is_degenerate(route):  # already on the goal
            return np.array([start, goal], dtype=float), 0.0
        return clean_polyline(route), reverse

    def _depart(self, route: np.ndarray, start, yaw: float, goal) -> tuple[np.ndarray, float]:
        """``route`` led by a reverse arc that turns the car towards it, or as it is with 0.0."""
        body = self._body()
        out = plan_departure((start[0], start[1], yaw), route, self.clearance, body, self.p.max_reverse)
        if out is None:
            return route, 0.0
        x, y, heading = out.end
        try:
            onward = self._assemble(self._parts((x, y), heading, goal))
        except (PlanningError, ValueError):
            return route, 0.0
        if not drivable(onward, out.end, self.clearance, body):
            return route, 0.0
        self.emit("departure_planned", reverse_m=round(out.length, 2), curvature=round(out.curvature, 3),
                  to=[round(x, 2), round(y, 2), round(heading, 3)])
        return np.vstack([out.path, onward[1:]]), out.length

    def _body(self) -> Body:
        return Body(self.p.wheelbase, self.p.max_steering, half_width=self.p.half_width)

    def _parts(self, start, yaw: float, goal, **kwargs):
        return three_part_path(self.centerline, start, goal, self.planner.plan, offset=self.p.lane_offset,
                               start_heading=yaw, min_lane_length=self.p.min_lane_length, **kwargs)

    def _assemble(self, parts) -> np.ndarray:
        """The route of three parts: the lane with its corners rounded and given way to walls."""
        lane = parts.part_b
        if self.p.corner_radius > 0 and len(lane) >= 3:
            lane = round_corners(lane, self.p.lane_offset, self.p.corner_radius, self.p.half_width,
                                 self.p.corner_margin, right_radius=self.p.right_corner_radius)
        part_a, part_c = parts.part_a, parts.part_c
        if self.p.wall_clearance > 0 and not is_degenerate(lane):
            lane = give_way_to_walls(lane, self.centerline, self.clearance, self.p.wall_clearance,
                                     min(self.p.min_lane_offset, self.p.lane_offset))
            # the grid plans end where the lane moved to (they are plans to and from its ends)
            part_a, part_c = _ends_at(part_a, lane[0], -1), _ends_at(part_c, lane[-1], 0)
        # A piece may be a single point or a joint of two equal ones (the car on the lane, a goal
        # on it): stack only the steps that go somewhere, and never fail a leg for an empty piece.
        route = np.vstack([p for p in (part_a, lane, part_c) if len(p)])
        keep = np.concatenate([[True], np.hypot(*np.diff(route, axis=0).T) > 1e-9])
        return route[keep] if keep.sum() >= 2 else route[[0, -1]]

    def update(self) -> Status:
        goal = self.read("goal")
        if goal is None:
            self.feedback_message = "no goal"
            return Status.FAILURE
        token = (self.read("goals_version", 0), self.read("leg", 0), tuple(goal), self.read("replan", 0))
        replan = self.planned_for is not None and token[:3] == self.planned_for[:3] and token[3] != self.planned_for[3]
        if token == self.planned_for and self.read("path") is not None:
            self.feedback_message = f"route {self.length:.1f} m to {_fmt(goal)}"
            return Status.SUCCESS
        now = self.now()
        if token == self.failed_for and now - self.failed_at < self.p.retry_s:
            self.write("state", f"no route to {_fmt(goal)}")
            self.feedback_message = self.failure
            return Status.FAILURE
        pose = self.read("pose")
        if pose is None or not (math.isfinite(pose.x) and math.isfinite(pose.y) and math.isfinite(pose.yaw)):
            self.feedback_message = "no localized pose yet"
            return Status.FAILURE
        try:
            route, reverse = self.route((pose.x, pose.y), pose.yaw, goal)
        except (PlanningError, ValueError) as exc:
            self.write("path", None)
            self.planned_for = None
            self.failed_for, self.failed_at = token, now
            self.failure = f"no route from {_fmt((pose.x, pose.y))} to {_fmt(goal)}: {exc}"
            self.write("state", f"no route to {_fmt(goal)}")
            self.write("failed", f"no_path: {self.failure}")
            self.feedback_message = self.failure
            self.emit("no_path", goal=list(goal), start=[pose.x, pose.y], reason=str(exc))
            return Status.FAILURE
        self.plans += 1
        self.length = float(arc_lengths(route)[-1])
        self.write("path", route)
        self.write("reverse_m", reverse)
        self.write("reversing", reverse > 0)  # from the next tick on, before FollowPath has begun
        if str(self.read("failed") or "").startswith("no_path"):
            self.write("failed", None)  # (a recovery's give-up is not this leaf's to clear)
        self.planned_for, self.failed_for = token, None
        self.feedback_message = f"route {self.length:.1f} m to {_fmt(goal)}"
        self.emit("path_planned", goal=list(goal), length_m=round(self.length, 2), vertices=len(route),
                  replan=replan, reverse_m=round(reverse, 2))
        return Status.SUCCESS


def _starts_behind(route: np.ndarray, yaw: float, probe: float = 1.0) -> bool:
    """Whether the first ``probe`` m of the route head 90 degrees or more away from ``yaw``."""
    cum = arc_lengths(route)
    way = slice_by_arc(route, 0.0, min(probe, float(cum[-1])), cum)[-1] - route[0]
    norm = float(np.hypot(*way))
    return norm > 0 and bool(way @ (math.cos(yaw), math.sin(yaw)) <= 1e-9 * norm)


def _lane_direction(line: np.ndarray, p) -> np.ndarray:
    """Unit direction, in point order, of the centerline segment nearest to ``p``."""
    near = nearest_point(line, p)
    seg = line[near.segment + 1] - line[near.segment]
    return seg / np.hypot(*seg)


def _ends_at(piece: np.ndarray, point: np.ndarray, index: int) -> np.ndarray:
    """``piece`` with its first (``index`` 0) or last (-1) point replaced by ``point``."""
    out = np.array(piece, dtype=float, copy=True)
    if len(out):
        out[index] = point
    return out


@register
class FollowPath(RaceBehaviour):
    """Drive ``/mission/path`` with pure pursuit; RUNNING while driving, SUCCESS at its end.

    Speed is the least of ``speed``; a corner limit that falls from ``speed`` to
    ``corner_speed`` as the path near the car (from 1 m behind to ``preview`` m plus a second of
    travel ahead) turns by up to 90 degrees, so the car has slowed before it steers and holds the
    corner speed until it is out of the corner; and a braking limit
    sqrt(2 ``decel`` d) on the distance d left, so it arrives slowly enough to stop on the goal.

    The goal is reached when the localized pose is within ``goal_tolerance`` of the path's end,
    measured both straight and along the path. It must stay below the simulator's 0.5 m
    (sim/scoring.py) by more than the pose noise, so the car never thinks it arrived where the
    scorer does not: 0.3 m by default.

    The lookahead is shorter than the original team's 0.9 m: a long lookahead turns early and cuts
    left corners across the centerline (0.4 m + 0.3 s x speed keeps straights steady and corners
    on the arcs PlanPath draws).

    Progress along the path is tracked (the car's arc position only moves within a few metres of
    where it was), and pure pursuit sees only the stretch just ahead, so a route that passes near
    itself (a full loop) is never short-cut.

    After a preemption it resumes where the car is on the same route; only a car farther than
    ``rejoin_distance`` from the route (it backed up, or was pushed off) asks for a new one
    (increments ``/mission/replan``) and holds until it comes.

    The first ``/mission/path_reverse_m`` metres of a route (PlanPath's departure from a goal
    whose route starts behind the car) are driven backwards first, at up to ``reverse_speed``:
    pure pursuit on the mirrored car (heading + pi, steering negated), the original team's
    bidirectional follower. Meanwhile ``/mission/reversing`` is True (ObstacleAhead's forward
    corridor does not hold a car backing away from what is ahead), and the quarters behind the
    car that the LiDAR sees are watched as BackUp watches them: someone stepping in holds the
    car. Within ``cusp_tolerance`` of the arc's end it drives the rest forwards.

    Reads ``/mission/path``, ``/mission/path_reverse_m``, ``/sensors/pose`` and
    ``/sensors/pose_received``, ``/sensors/scan``, ``/mission/leg`` and
    ``/mission/leg_version``; writes ``/mission/reached`` = (version, leg) on arrival,
    ``/mission/reversing`` and ``/mission/replan`` when resuming off the route. Proposes at
    MISSION priority: the pursuit command, or a stop while the pose is missing or older than
    ``max_age`` (then RUNNING: the route is still valid). FAILURE without a path.
    """

    PARAMS = {
        "speed": Param(float, 2.0, "top speed on straights, m/s", minimum=0.0, maximum=4.0),
        "corner_speed": Param(float, 1.0, "speed through a 90 degree corner, m/s", minimum=0.1, maximum=4.0),
        "min_speed": Param(float, 0.3, "slowest speed while still short of the goal, m/s", minimum=0.05, maximum=2.0),
        "decel": Param(float, 1.5, "m/s^2 the approach to the goal is planned with", minimum=0.1, maximum=6.0),
        "preview": Param(float, 1.0, "m of path ahead checked for corners (plus 1 s of travel)", minimum=0.0),
        "lookahead": Param(float, 0.4, "pure pursuit lookahead at standstill, m", minimum=0.1),
        "speed_gain": Param(float, 0.3, "extra lookahead per m/s, s", minimum=0.0),
        "max_lookahead": Param(float, 1.5, "m", minimum=0.1),
        "goal_tolerance": Param(float, 0.3, "m; below the scorer's 0.5 m", minimum=0.05, maximum=SIM_GOAL_TOLERANCE),
        "wheelbase": Param(float, 0.325, "m", minimum=0.05),
        "max_steering": Param(float, 0.34, "rad", minimum=0.01, maximum=1.0),
        "max_age": Param(float, 0.5, "s after which the pose is stale", minimum=0.0),
        "rejoin_distance": Param(float, 0.6, "m from the route beyond which a resumed leg is planned again",
                                 minimum=0.05),
        "reverse_speed": Param(float, 0.4, "m/s backing out along a departure arc", minimum=0.05, maximum=1.0),
        "cusp_tolerance": Param(float, 0.08, "m from a departure arc's end where the car drives on forwards",
                                minimum=0.01),
        "watch_width": Param(float, 0.5, "m either side of the car's axis watched behind while reversing",
                             minimum=0.05),
        "rear_clearance": Param(float, 0.8, "m behind the car's back that must be clear while reversing",
                                minimum=0.0),
        "rear_x": Param(float, -0.0875, "m from the car's origin to its back (negative: behind)"),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
    }
    KEYS = {
        "path": Key("/mission/path"),
        "reverse_m": Key("/mission/path_reverse_m"),
        "reversing": Key("/mission/reversing", Access.WRITE, "whether the car is backing out along its route"),
        "scan": Key("/sensors/scan"),
        "replan": Key("/mission/replan", Access.WRITE),
        "pose": Key("/sensors/pose"),
        "pose_received": Key("/sensors/pose_received"),
        "leg": Key("/mission/leg"),
        "leg_version": Key("/mission/leg_version"),
        "reached": Key("/mission/reached", Access.WRITE, "(goals version, leg) of the last arrival"),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.pursuit = PurePursuit(self.p.wheelbase, self.p.lookahead, self.p.speed_gain, self.p.max_lookahead,
                                   self.p.max_steering, self.p.goal_tolerance)
        self.path = None
        self.cum = None
        self.progress = 0.0
        self.speed_cmd = 0.0
        self.resumed = False
        self.source = None  # the blackboard route the pieces below were cut from
        self.backwards = None  # its reverse piece while still to be driven
        self.forwards = None  # the rest
        self.before = None  # the scan when reversing began
        self.reverse_pursuit = PurePursuit(self.p.wheelbase, self.p.lookahead, 0.0, self.p.lookahead,
                                           self.p.max_steering, self.p.cusp_tolerance)
        self.write("reversing", False)
        # Load (or compile) the numba kernels now, not in the first tick: a lockstep simulator waits
        # for that tick's drive command only so long.
        warm = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
        self.pursuit.step(slice_by_arc(warm, 0.5, 2.0, arc_lengths(warm)), 0.0, 0.1, 0.0)
        heading_range(warm)
        is_degenerate(warm)
        follow_step(warm, arc_lengths(warm), 0.0, 0.0, 0.1, 1.0, 0.5, 1.0, 1.0)

    def initialise(self) -> None:
        self.resumed = True  # first tick after a start or a preemption: check the car is still on the route

    def _off_route(self, path: np.ndarray, x: float, y: float) -> float:
        """Distance from the car to the route (0 for a route it has not started on)."""
        if path is not self.source or self.path is None:
            return 0.0
        piece = self.backwards if self.backwards is not None else self.path
        return float(nearest_point(clean_polyline(piece), (x, y)).distance)

    def _cut(self, path: np.ndarray) -> None:
        """Split a new route into the piece driven backwards (if any) and the rest."""
        self.source = path
        cum = arc_lengths(path)
        reverse = float(self.read("reverse_m", 0.0) or 0.0)
        if 0.0 < reverse < float(cum[-1]) - 1e-6:
            self.backwards = clean_polyline(slice_by_arc(path, 0.0, reverse, cum))
            self.forwards = clean_polyline(slice_by_arc(path, reverse, float(cum[-1]), cum))
        else:
            self.backwards, self.forwards = None, path
        self.before = None

    def _reverse(self, pose) -> Status | None:
        """Drive the reverse piece: RUNNING while on it, None once at its end (drive on forwards)."""
        piece = self.backwards
        remaining = float(arc_lengths(piece)[-1]) - nearest_point(piece, (pose.x, pose.y)).arc_length
        to_end = math.hypot(piece[-1][0] - pose.x, piece[-1][1] - pose.y)
        if min(remaining, to_end) <= self.p.cusp_tolerance:
            self.backwards = None
            self.write("reversing", False)
            self.emit("departure_done", at=[round(pose.x, 2), round(pose.y, 2)])
            return None
        self.write("reversing", True)
        scan = self.read("scan")
        if scan is not None:
            if self.before is None or self.before[1].shape != scan.ranges.shape:
                self.before = ((pose.x, pose.y), scan.ranges.copy())
            done = math.dist((pose.x, pose.y), self.before[0])
            behind = rear_intrusions(scan.ranges, self.before[1], scan.angles, self.p.watch_width,
                                     self.p.rear_clearance, self.p.lidar_x - self.p.rear_x, done,
                                     range_min=scan.range_min)
            if len(behind) >= 3:
                self.feedback_message = f"something behind the car ({behind.min():.2f} m): holding"
                self.propose(0.0, 0.0, Priority.MISSION, "holding: something behind the car")
                return Status.RUNNING
        cmd = self.reverse_pursuit.step(piece, pose.x, pose.y, pose.yaw + math.pi, abs(pose.speed))
        speed = max(min(self.p.reverse_speed, math.sqrt(2.0 * self.p.decel * remaining)), 0.1)
        self.feedback_message = f"backing out: {remaining:.2f} m to go, steer {-cmd.steering:+.2f}"
        self.propose(-speed, -cmd.steering, Priority.MISSION, "backing out of the goal")
        return Status.RUNNING

    def _on_route(self, path: np.ndarray) -> None:
        """Start over on a new route: its arc lengths, no progress and no speed along it yet."""
        if path is not self.path:
            self.path = path
            self.cum = arc_lengths(path)
            self.progress = 0.0
            self.speed_cmd = 0.0

    def _track(self, path: np.ndarray, x: float, y: float) -> float:
        """Arc position of the car on ``path``, searched near the last one."""
        self._on_route(path)
        lo = max(0.0, self.progress - 1.0)
        window = slice_by_arc(path, lo, min(float(self.cum[-1]), self.progress + 3.0), self.cum)
        if is_degenerate(window):
            return self.progress
        self.progress = lo + nearest_point(clean_polyline(window), (x, y)).arc_length
        return self.progress

    def _turn_near(self, s: float, reach: float) -> float:
        """The largest heading change (rad) on the path from ``CORNER_BEHIND`` before ``s`` to ``reach`` after."""
        ahead = slice_by_arc(self.path, max(0.0, s - CORNER_BEHIND), min(self.cum[-1], s + reach), self.cum)
        return heading_range(ahead, 1e-6)

    def speed_for(self, s: float, remaining: float) -> float:
        return self._speed(self._turn_near(s, self.p.preview + self.speed_cmd * 1.0), remaining)

    def _speed(self, turn: float, remaining: float) -> float:
        """The speed for a path that turns by ``turn`` rad near the car, ``remaining`` m from its end."""
        p = self.p
        v = p.speed - (p.speed - min(p.corner_speed, p.speed)) * min(1.0, turn / (math.pi / 2))
        v = min(v, math.sqrt(2.0 * p.decel * max(0.0, remaining)))
        return max(v, min(p.min_speed, p.speed))

    def update(self) -> Status:
        path = self.read("path")
        if path is None or len(path) < 2:
            self.feedback_message = "no path"
            return Status.FAILURE
        if path is not self.source:
            self._cut(path)
        pose = self.read("pose")
        received = self.read("pose_received")
        if pose is None or received is None or self.now() - received > self.p.max_age:
            self.feedback_message = "no fresh pose: holding"
            self.propose(0.0, 0.0, Priority.MISSION, "no fresh pose")
            return Status.RUNNING
        if self.resumed:
            self.resumed = False
            off = self._off_route(path, pose.x, pose.y)
            if off > self.p.rejoin_distance:
                self.write("replan", self.read("replan", 0) + 1)
                self.feedback_message = f"{off:.2f} m off the route: replanning"
                self.emit("rejoin", off_route_m=round(off, 2))
                self.propose(0.0, 0.0, Priority.MISSION, "replanning")
                self.path = None  # the new route starts afresh
                return Status.RUNNING
        if self.backwards is not None:
            status = self._reverse(pose)
            if status is not None:
                return status
        path = self.forwards
        status = self._drive(path, pose)
        if status is not None:
            return status
        s = self._track(path, pose.x, pose.y)
        remaining = float(self.cum[-1]) - s
        to_end = float(np.hypot(path[-1][0] - pose.x, path[-1][1] - pose.y))
        if self._reached(to_end, remaining):
            return Status.SUCCESS
        window = slice_by_arc(path, max(0.0, s - 0.5), min(float(self.cum[-1]), s + self.p.max_lookahead + 2.0),
                              self.cum)
        if is_degenerate(window):
            window = clean_polyline(path)[-2:]
        cmd = self.pursuit.step(clean_polyline(window), pose.x, pose.y, pose.yaw, pose.speed, cleaned=True)
        self.speed_cmd = self.speed_for(s, remaining)
        return self._command(cmd.steering, cmd.cross_track_error, remaining)

    def _reached(self, to_end: float, remaining: float) -> bool:
        """Whether the car is at the route's end (writes ``reached`` when it is)."""
        if to_end <= self.p.goal_tolerance and remaining <= self.p.goal_tolerance:
            self.write("reached", (self.read("leg_version"), self.read("leg", 0)))
            self.feedback_message = f"goal reached ({to_end:.2f} m)"
            return True
        return False

    def _command(self, steering: float, cte: float, remaining: float) -> Status:
        """Propose :attr:`speed_cmd` and ``steering`` along the route; RUNNING."""
        self.feedback_message = (f"{self.speed_cmd:.1f} m/s steer {steering:+.2f} cte {cte:+.2f} m, "
                                 f"{remaining:.1f} m to go")
        self.propose(self.speed_cmd, steering, Priority.MISSION, "following route")
        return Status.RUNNING

    def _drive(self, path: np.ndarray, pose) -> Status | None:
        """The rest of :meth:`update` with the route geometry of the tick in one kernel call
        (skills.pure_pursuit.follow_step: the same kernels as :meth:`_track`, the pursuit and
        :meth:`speed_for`, in their order, so the same command to the bit); None where that call
        cannot stand in for them (a path that is not a float64 array, a degenerate or non-finite
        slice), and update takes them one by one."""
        if (type(path) is not np.ndarray or path.dtype != np.float64 or path.ndim != 2 or path.shape[1] != 2
                or path.shape[0] < 2 or self.pursuit.bidirectional):
            return None
        self._on_route(path)
        p = self.p
        x, y = float(pose.x), float(pose.y)
        ok, s, remaining, to_end, d, cross, tx, ty, steps = follow_step(
            path, self.cum, self.progress, x, y, p.max_lookahead, float(self.pursuit.lookahead_for(pose.speed)),
            CORNER_BEHIND, p.preview + self.speed_cmd * 1.0)
        if not ok:
            return None
        self.progress = s
        if self._reached(to_end, remaining):
            return Status.SUCCESS
        cte = math.copysign(d, cross) if d > 0 else 0.0
        steering = self.pursuit._steer(tx - x, ty - y, pose.yaw)
        # heading_range of the corner's steps: numpy's arctan2, then the kernel's unwrapped range
        turn = float(_unwrapped_range(np.arctan2(steps[:, 1], steps[:, 0]))) if len(steps) >= 2 else 0.0
        self.speed_cmd = self._speed(turn, remaining)
        return self._command(steering, cte, remaining)


@register
class MarkGoalDone(RaceBehaviour):
    """Count the current leg as done and emit ``goal_reached``; SUCCESS.

    Put it after the wait at the goal. FAILURE (nothing marked) when ``FollowPath`` did not arrive
    at this very leg, e.g. the goals were replaced during the wait: the next tick starts the new
    leg instead of skipping it.

    Reads ``/mission/reached``, ``/mission/leg_version``, ``/mission/goal`` and ``/mission/legs``;
    writes ``/mission/leg``.
    """

    KEYS = {
        "reached": Key("/mission/reached"),
        "leg_version": Key("/mission/leg_version"),
        "leg": Key("/mission/leg", Access.WRITE),
        "goal": Key("/mission/goal"),
        "legs": Key("/mission/legs"),
    }

    def update(self) -> Status:
        leg = self.read("leg", 0)
        if self.read("reached") != (self.read("leg_version"), leg):
            self.feedback_message = "goals changed before the leg was done"
            return Status.FAILURE
        goal = self.read("goal")
        self.write("leg", leg + 1)
        total = len(self.read("legs") or [])
        self.feedback_message = f"goal {leg + 1}/{total} done"
        self.emit("goal_reached", leg=leg + 1, legs=total, goal=None if goal is None else list(goal))
        return Status.SUCCESS
