"""Decorators whose py_trees originals do not fit a service that may run on simulated time.

py_trees' ``Timeout`` reads ``time.monotonic()``, which is wrong when the service ticks in lockstep
with a simulator running 10x faster than real time; ours reads the clock given to ``setup()``.
py_trees' ``EternalGuard`` takes a Python callable; trees written in YAML express the condition as
a subtree, which ours ticks before every tick of the child.
"""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.common import Status


class Timeout(py_trees.decorators.Decorator):
    """FAILURE (and the child stopped) when the child runs longer than ``duration`` clock seconds."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, duration: float):
        super().__init__(name=name, child=child)
        self.duration = duration
        self.clock = None
        self.started = 0.0

    def setup(self, **kwargs: Any) -> None:
        self.clock = kwargs["clock"]

    def initialise(self) -> None:
        self.started = self.clock.now()
        self.feedback_message = ""

    def update(self) -> Status:
        elapsed = self.clock.now() - self.started
        if self.decorated.status == Status.RUNNING and elapsed > self.duration:
            self.feedback_message = f"timed out after {elapsed:.2f} s"
            self.decorated.stop(Status.INVALID)
            return Status.FAILURE
        self.feedback_message = f"{elapsed:.2f}/{self.duration:.2f} s"
        return self.decorated.status


class EternalGuard(py_trees.decorators.EternalGuard):
    """Ticks ``condition`` (a subtree) before every tick of the child; the child runs only while the
    condition returns SUCCESS, and is stopped the moment it does not."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour,
                 condition: py_trees.behaviour.Behaviour):
        self.condition_tree = condition
        super().__init__(name=name, child=child, condition=self._check)

    def _check(self) -> bool:
        for _ in self.condition_tree.tick():
            pass
        return self.condition_tree.status == Status.SUCCESS

    def setup(self, **kwargs: Any) -> None:
        for node in self.condition_tree.iterate():
            node.setup(**kwargs)

    def terminate(self, new_status: Status) -> None:
        if self.condition_tree.status == Status.RUNNING:
            self.condition_tree.stop(Status.INVALID)
