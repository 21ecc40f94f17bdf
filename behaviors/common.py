"""General-purpose leaves: hold still, wait, drive a fixed command, check the blackboard.

These are the building blocks every mission tree uses around its skill leaves.
"""

from __future__ import annotations

from py_trees.common import Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.proposals import Priority
from behaviors.registry import register

SENSORS = ("scan", "image", "odom", "pose")
PRIORITY_NAMES = tuple(p.name.lower() for p in Priority)


def priority_value(name: str) -> int:
    """The arbiter priority a tree names (idle, mission, traffic, safety)."""
    return int(Priority[name.upper()])


#: the ``priority`` parameter every proposing leaf takes
PRIORITY_PARAM = Param(str, "mission", "arbiter priority of the proposal", choices=PRIORITY_NAMES)


@register
class Stop(RaceBehaviour):
    """Propose a stop every tick; RUNNING, so the branch holding it keeps the car still.

    Reads nothing. Proposes speed 0 at ``priority`` with ``reason``.
    """

    PARAMS = {"priority": PRIORITY_PARAM, "reason": Param(str, "stop", "why, for status and events")}

    def update(self) -> Status:
        self.propose(0.0, 0.0, priority_value(self.p.priority), self.p.reason)
        self.feedback_message = self.p.reason
        return Status.RUNNING


@register
class ConstantDrive(RaceBehaviour):
    """Propose a fixed speed and steering angle every tick; RUNNING. For bring-up and bridge tests."""

    PARAMS = {
        "speed": Param(float, 0.5, "m/s", minimum=-4.0, maximum=4.0),
        "steering_angle": Param(float, 0.0, "rad, left positive", minimum=-0.5, maximum=0.5),
        "priority": PRIORITY_PARAM,
        "reason": Param(str, "constant drive"),
    }

    def update(self) -> Status:
        self.propose(self.p.speed, self.p.steering_angle, priority_value(self.p.priority), self.p.reason)
        return Status.RUNNING


@register
class Wait(RaceBehaviour):
    """RUNNING for ``duration`` seconds on the service clock, then SUCCESS.

    With ``hold`` it proposes a stop at mission priority while waiting (the course requires the car
    to stand still at a goal).
    """

    PARAMS = {
        "duration": Param(float, doc="seconds", minimum=0.0),
        "hold": Param(bool, True, "propose a stop while waiting"),
    }

    def initialise(self) -> None:
        self.started = self.now()

    def update(self) -> Status:
        elapsed = self.now() - self.started
        if elapsed >= self.p.duration:
            self.feedback_message = "done"
            return Status.SUCCESS
        if self.p.hold:
            self.propose(0.0, 0.0, Priority.MISSION, "waiting")
        self.feedback_message = f"{elapsed:.1f}/{self.p.duration:.1f} s"
        return Status.RUNNING


@register
class HaveGoals(RaceBehaviour):
    """SUCCESS while the goal list is non-empty, else FAILURE. Reads ``/mission/goals``."""

    KEYS = {"goals": Key("/mission/goals")}

    def update(self) -> Status:
        goals = self.read("goals") or []
        self.feedback_message = f"{len(goals)} goal(s)"
        return Status.SUCCESS if goals else Status.FAILURE


@register
class SensorFresh(RaceBehaviour):
    """SUCCESS while a sensor's latest sample is younger than ``max_age`` clock seconds.

    Reads ``/sensors/<sensor>_received``. Use it to guard a branch that needs live data.
    """

    PARAMS = {
        "sensor": Param(str, "scan", choices=SENSORS),
        "max_age": Param(float, 0.5, "seconds", minimum=0.0),
    }
    KEYS = {f"{s}_received": Key(f"/sensors/{s}_received") for s in SENSORS}

    def keys_used(self) -> dict[str, Key]:
        name = f"{self.p.sensor}_received"
        return {name: self.KEYS[name]}

    def tolerates_stale(self) -> tuple[str, ...]:
        return (self.p.sensor,)  # it is the guard: its branch decides what a stale sensor means

    def update(self) -> Status:
        received = self.read(f"{self.p.sensor}_received")
        if received is None:
            self.feedback_message = f"no {self.p.sensor} yet"
            return Status.FAILURE
        age = self.now() - received
        self.feedback_message = f"{self.p.sensor} {age * 1000:.0f} ms old"
        return Status.SUCCESS if age <= self.p.max_age else Status.FAILURE
