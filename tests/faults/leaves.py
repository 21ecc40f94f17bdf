"""A test-only leaf, registered when the fault suite's service imports this module."""

from __future__ import annotations

from py_trees.common import Status

from behaviors.base import Param, RaceBehaviour
from behaviors.registry import register


@register
class RaiseDuring(RaceBehaviour):
    """A crashing leaf: raises RuntimeError while the clock is in [at_s, at_s + for_s); FAILURE
    otherwise, so a selector holding it goes on to its next child.

    Reads nothing, proposes nothing."""

    PARAMS = {"at_s": Param(float, 0.0, "s", minimum=0.0), "for_s": Param(float, 1.0, "s", minimum=0.0)}

    def update(self) -> Status:
        if self.p.at_s <= self.now() < self.p.at_s + self.p.for_s:
            raise RuntimeError(f"{self.name}: injected crash at t = {self.now():.2f} s")
        return Status.FAILURE
