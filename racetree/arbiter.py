"""One drive command per tick from many proposals: the highest fresh priority wins, else stop.

Behaviours propose during a tick; :meth:`Arbiter.decide` runs after it. A proposal is fresh while it
is younger than ``timeout`` clock seconds, so a branch that stopped ticking (preempted, halted,
crashed) loses its say within one timeout instead of steering the car forever. Ties go to the most
recent proposal, so within one priority the last behaviour ticked has the final word.

A behaviour may also put a *speed limit* (:meth:`Arbiter.limit`): not a command of its own but a
cap on the forward speed of any winner at or below the limit's priority, e.g. the safety corridor
slowing the car towards an obstacle still beyond its stop zone while the mission keeps steering.
Limits go stale like proposals; the decision then names the limit in its reason.

A proposal stamped after now (the clock went back and nobody said so) is stale too: it would
otherwise stay fresh for as long as the clock took to catch up. A jump the service detects is
moved out of the stamps instead (:meth:`Arbiter.shift`), so freshness is what it was.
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
        self._limits: dict[str, Proposal] = {}  # by source: speed limits (their steering unused)

    def propose(self, proposal: Proposal) -> None:
        p = proposal  # stamped now (dataclasses.replace looked its fields up each call)
        self.propose_values(p.speed, p.steering_angle, p.priority, p.reason, p.source)

    def propose_values(self, speed: float, steering_angle: float, priority: int, reason: str, source: str) -> None:
        """``propose(Proposal(speed, steering_angle, priority, reason, source))`` with one
        Proposal made, not two (a frozen dataclass's construction is a few microseconds, and
        the leaves propose about once a tick)."""
        self._latest[source] = Proposal(speed, steering_angle, priority, reason, source, self.clock.now())

    def withdraw(self, source: str) -> None:
        self._latest.pop(source, None)

    def limit(self, source: str, speed: float, priority: int, reason: str) -> None:
        """Cap the forward speed of winners at or below ``priority`` to ``speed`` while fresh.

        Reversing is not capped (a limit from the forward corridor says nothing about behind)."""
        self._limits[source] = Proposal(max(0.0, float(speed)), 0.0, int(priority), reason, source, self.clock.now())

    def withdraw_limit(self, source: str) -> None:
        self._limits.pop(source, None)

    def decide(self) -> Decision:
        now = self.clock.now()
        best: Proposal | None = None
        for source, p in list(self._latest.items()):
            if not 0.0 <= now - p.stamp <= self.timeout:
                del self._latest[source]
                continue
            if best is None or (p.priority, p.stamp) >= (best.priority, best.stamp):
                best = p
        if best is None:
            return Decision(0.0, 0.0, int(Priority.IDLE), STOP_REASON, "arbiter")
        speed = min(max(best.speed, -self.max_speed), self.max_speed)
        steer = min(max(best.steering_angle, -self.max_steering), self.max_steering)
        reason = best.reason
        cap = self._cap(now, best.priority)
        if cap is not None and speed > cap.speed:
            speed, reason = cap.speed, f"{best.reason}, {cap.reason}"
        return Decision(speed, steer, best.priority, reason, best.source)

    def _cap(self, now: float, priority: int) -> Proposal | None:
        """The lowest fresh limit that applies to a winner of ``priority``."""
        low = None
        for source, lim in list(self._limits.items()):
            if not 0.0 <= now - lim.stamp <= self.timeout:
                del self._limits[source]
            elif lim.priority >= priority and (low is None or lim.speed < low.speed):
                low = lim
        return low

    def shift(self, step: float) -> None:
        """Move every stamp by a clock jump of ``step`` seconds (ages stay what they were)."""
        self._latest = {s: replace(p, stamp=p.stamp + step) for s, p in self._latest.items()}
        self._limits = {s: replace(p, stamp=p.stamp + step) for s, p in self._limits.items()}

    def clear(self) -> None:
        self._latest.clear()
        self._limits.clear()
