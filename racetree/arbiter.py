"""One drive command per tick from many proposals: the highest fresh priority wins, else stop.

Behaviours propose during a tick; :meth:`Arbiter.decide` runs after it. A proposal is fresh while it
is younger than ``timeout`` clock seconds, so a branch that stopped ticking (preempted, halted,
crashed) loses its say within one timeout instead of steering the car forever. Ties go to the most
recent proposal, so within one priority the last behaviour ticked has the final word.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from behaviors.proposals import Priority, Proposal

STOP_REASON = "no fresh proposal"


@dataclass(frozen=True, slots=True)
class Decision:
    speed: float
    steering_angle: float
    priority: int
    reason: str
    source: str

    @property
    def is_safety(self) -> bool:
        return self.priority >= Priority.SAFETY


class Arbiter:
    def __init__(self, clock, timeout: float = 0.25, max_speed: float = 4.0, max_steering: float = 0.34):
        self.clock = clock
        self.timeout = timeout
        self.max_speed = max_speed
        self.max_steering = max_steering
        self._latest: dict[str, Proposal] = {}  # by source: one live proposal per behaviour

    def propose(self, proposal: Proposal) -> None:
        self._latest[proposal.source] = replace(proposal, stamp=self.clock.now())

    def withdraw(self, source: str) -> None:
        self._latest.pop(source, None)

    def decide(self) -> Decision:
        now = self.clock.now()
        best: Proposal | None = None
        for source, p in list(self._latest.items()):
            if now - p.stamp > self.timeout:
                del self._latest[source]
                continue
            if best is None or (p.priority, p.stamp) >= (best.priority, best.stamp):
                best = p
        if best is None:
            return Decision(0.0, 0.0, int(Priority.IDLE), STOP_REASON, "arbiter")
        speed = min(max(best.speed, -self.max_speed), self.max_speed)
        steer = min(max(best.steering_angle, -self.max_steering), self.max_steering)
        return Decision(speed, steer, best.priority, best.reason, best.source)

    def clear(self) -> None:
        self._latest.clear()
