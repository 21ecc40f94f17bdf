"""Goal messages on ``racetree/goals``: parse strictly, explain every rejection.

Goals come from any Zenoh client (a user's CLI, a script, RViz via ``shell_points``), so the service
treats them as untrusted: a message is accepted whole or rejected with a reason for the events key,
and a rejected message never disturbs the running mission.

Accepted forms (JSON object):
  {"goals": [[x, y], ...], "mode": "replace" | "append"}   (mode defaults to replace)
  {"cancel": true}

and geometry_msgs/PoseArray on ``shell_points`` (:func:`pose_array_command`), with the same three
meanings: poses replace the goals, ``header.frame_id`` ``map:append`` (or ``append``) appends them,
and an empty PoseArray cancels.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

MAX_PAYLOAD_BYTES = 65536
MAX_ABS_COORD_M = 10_000.0


class GoalError(ValueError):
    """Why a goal message was rejected (the text goes to ``racetree/events``)."""


@dataclass(frozen=True)
class GoalCommand:
    mode: str  # "replace", "append" or "cancel"
    goals: tuple[tuple[float, float], ...] = ()


def parse_goal_message(payload: bytes, max_goals: int = 100) -> GoalCommand:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise GoalError(f"message is {len(payload)} bytes; the limit is {MAX_PAYLOAD_BYTES}")
    try:
        data = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise GoalError("message is not UTF-8 text") from None
    except GoalError:
        raise
    except ValueError as exc:
        raise GoalError(f"not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise GoalError(f"expected a JSON object like {{\"goals\": [[x, y]]}}, got {type(data).__name__}")
    unknown = set(data) - {"goals", "mode", "cancel"}
    if unknown:
        raise GoalError(f"unknown field(s) {sorted(unknown)}; expected goals, mode, cancel")
    if "cancel" in data:
        if data["cancel"] is not True or len(data) != 1:
            raise GoalError('cancel must be sent alone as {"cancel": true}')
        return GoalCommand("cancel")
    if "goals" not in data:
        raise GoalError('missing "goals": a list of [x, y] points in the map frame')
    mode = data.get("mode", "replace")
    if mode not in ("replace", "append"):
        raise GoalError(f"mode must be replace or append, got {mode!r}")
    goals = data["goals"]
    if not isinstance(goals, list):
        raise GoalError(f'"goals" must be a list of [x, y], got {type(goals).__name__}')
    if not goals:
        raise GoalError('"goals" is empty; send {"cancel": true} to clear the goals')
    for i, g in enumerate(goals):
        if not (isinstance(g, list) and len(g) == 2 and all(_is_number(c) for c in g)):
            raise GoalError(f"goal {i} must be [x, y] with two numbers, got {_excerpt(g)}")
    return GoalCommand(mode, _checked_points([(float(g[0]), float(g[1])) for g in goals], max_goals))


#: ``header.frame_id`` values of a PoseArray and what they do with its poses
POSE_ARRAY_MODES = {"": "replace", "map": "replace", "append": "append", "map:append": "append"}


def pose_array_command(frame_id: str, points: list[tuple[float, float]], max_goals: int = 100) -> GoalCommand:
    """What a geometry_msgs/PoseArray on ``shell_points`` asks for (RViz, a course script).

    A PoseArray has no mode field, so its frame says it: ``map`` (or empty) replaces the goals,
    ``map:append`` appends, and no poses cancel. Any other frame is refused: goals are map points,
    and the service does not transform them."""
    mode = POSE_ARRAY_MODES.get(frame_id)
    if mode is None:
        raise GoalError(f"PoseArray frame_id {frame_id!r}: goals must be in the map frame "
                        f"(frame_id one of {', '.join(repr(k) for k in POSE_ARRAY_MODES)})")
    if not points:
        return GoalCommand("cancel")
    return GoalCommand(mode, _checked_points(points, max_goals))


def _checked_points(points: list[tuple[float, float]], max_goals: int) -> tuple[tuple[float, float], ...]:
    if len(points) > max_goals:
        raise GoalError(f"too many goals: {len(points)} (at most {max_goals})")
    for i, (x, y) in enumerate(points):
        if not (math.isfinite(x) and math.isfinite(y)):
            raise GoalError(f"goal {i} is not finite: {[x, y]}")
        if abs(x) > MAX_ABS_COORD_M or abs(y) > MAX_ABS_COORD_M:
            raise GoalError(f"goal {i} is {max(abs(x), abs(y)):.3g} m from the map origin (limit {MAX_ABS_COORD_M:.0f} m)")
    return tuple(points)


def goal_message(goals: list[tuple[float, float]], mode: str = "replace") -> bytes:
    return json.dumps({"goals": [[float(x), float(y)] for x, y in goals], "mode": mode}).encode()


def _excerpt(value, limit: int = 60) -> str:
    """A value as JSON, cut to ``limit`` characters: a rejection is read by a person."""
    text = json.dumps(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _reject_constant(name: str):
    raise GoalError(f"{name} is not a valid coordinate")
