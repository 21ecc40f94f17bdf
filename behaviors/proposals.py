"""Drive proposals: how behaviours ask for motion without owning the actuators.

Behaviours never publish commands. Each proposes a speed and steering angle with a priority and a
reason; the service's arbiter picks one per tick (see ``racetree.arbiter``). Priorities are spaced
so that a car profile or a tree can slot levels in between without renumbering.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Priority(IntEnum):
    IDLE = 0
    MISSION = 100
    TRAFFIC = 200
    SAFETY = 300


@dataclass(frozen=True, slots=True)
class Proposal:
    speed: float  # m/s, forward positive
    steering_angle: float  # rad, left positive
    priority: int
    reason: str
    source: str  # the proposing behaviour's name
    stamp: float = 0.0  # clock time of the proposal; set by the arbiter when proposed

    @property
    def is_stop(self) -> bool:
        return self.speed == 0.0
