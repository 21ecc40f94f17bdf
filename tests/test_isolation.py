"""A leaf's exception fails that leaf alone and holds the car; an overrun is counted and reported."""

from __future__ import annotations

import time

import py_trees
import pytest
from py_trees.common import Status

from behaviors.base import FAULT_PRIORITY, RaceBehaviour
from behaviors.common import Stop
from behaviors.proposals import Priority
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from racetree.profile import Profile


class Boom(RaceBehaviour):
    """Proposes to drive; raises in ``update`` (or ``initialise``) while told to."""

    def __init__(self, name: str):
        super().__init__(name)
        self.raise_in: str | None = None
        self.sleep_s = 0.0

    def initialise(self) -> None:
        if self.raise_in == "initialise":
            raise KeyError("no such map")

    def update(self) -> Status:
        self.propose(1.0, 0.1, Priority.MISSION, "boom drives")
        time.sleep(self.sleep_s)
        if self.raise_in == "update":
            raise ZeroDivisionError("division by zero")
        return Status.RUNNING


@pytest.fixture
def rig():
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    arbiter = Arbiter(clock, timeout=0.25)
    events = Events(None, clock)
    boom = Boom("Boom")
    root = py_trees.composites.Selector("Root", memory=False, children=[boom, Stop("Idle", priority="idle")])
    tree = py_trees.trees.BehaviourTree(root)
    profile = Profile(tick_hz=50.0)
    profile.limits.leaf_budget_s = 0.01
    tree.setup(clock=clock, arbiter=arbiter, events=events, profile=profile)

    def tick(t: float):
        clock.set(t)
        tree.tick()
        return arbiter.decide()

    yield boom, tick, events
    py_trees.blackboard.Blackboard.clear()


def test_an_exception_fails_the_leaf_holds_the_car_and_the_tree_ticks_on(rig):
    boom, tick, events = rig
    assert tick(0.0).source == "Boom"
    boom.raise_in = "update"
    for k in range(1, 4):
        d = tick(0.02 * k)
        assert boom.status == Status.FAILURE and boom.feedback_message == "ZeroDivisionError: division by zero"
        # its own proposal is gone, the tree fell through to Idle, and the fault stop outranks both
        assert (d.speed, d.priority, d.source) == (0.0, FAULT_PRIORITY, "Boom (fault)")
        assert d.reason == "fault in Boom: ZeroDivisionError: division by zero" and d.is_safety
    reported = [e for e in events.recent if e["type"] == "leaf_fault"]
    assert boom.faults == 3 and len(reported) == 1  # counted each time, said once
    assert reported[0]["source"] == "Boom" and reported[0]["error"] == "ZeroDivisionError: division by zero"
    assert "in update" in reported[0]["where"][-1]
    boom.raise_in = None
    assert tick(0.1).source == "Boom"  # working again: the stop is lifted at once


def test_an_exception_in_initialise_is_caught_too(rig):
    boom, tick, _ = rig
    boom.raise_in = "initialise"
    d = tick(0.0)
    assert boom.status == Status.FAILURE and boom.feedback_message == "KeyError: 'no such map'"
    assert d.source == "Boom (fault)"


def test_a_fault_stop_goes_when_the_leaf_is_halted_or_no_longer_ticked(rig):
    boom, tick, _ = rig
    boom.raise_in = "update"
    tick(0.0)
    boom.stop(Status.INVALID)  # its branch preempted
    assert boom.arbiter.decide().source == "Idle"
    tick(0.02)
    assert boom.arbiter.decide().source == "Boom (fault)"
    boom.clock.set(0.3)  # nothing ticked for longer than the arbiter's timeout
    assert boom.arbiter.decide().source == "arbiter"


def test_an_update_over_budget_is_counted_each_time_and_reported_once_in_a_while(rig):
    boom, tick, events = rig
    boom.sleep_s = 0.02
    for k in range(3):
        tick(0.02 * k)
    assert boom.overruns == 3 and boom.worst_s >= 0.02
    reported = [e for e in events.recent if e["type"] == "leaf_overrun"]
    assert len(reported) == 1 and reported[0]["source"] == "Boom" and reported[0]["budget_ms"] == 10.0
    assert reported[0]["took_ms"] >= 20.0


def test_the_budget_defaults_to_half_a_tick():
    leaf = Boom("b")
    leaf.setup(profile=Profile(tick_hz=40.0))
    assert leaf.budget == pytest.approx(0.0125)
