"""racetree.ticking's generator-free tick against py_trees' own, node by node and call by call.

Random trees of Selectors and Sequences (with and without memory), Inverters and other
decorators, over leaves whose statuses are scripted per tick, are built twice; one copy is ticked
py_trees' way (``for node in root.tick()``), the other by racetree.ticking. After every tick both
must agree on every node's status, feedback message, current child and iterator's presence, the
tip, the nodes the tick visited (in order), and the sequence of initialise/update/terminate
calls (with their statuses).
"""

from __future__ import annotations

import random

import py_trees
import pytest
from py_trees.common import Status

from racetree import ticking
from racetree.service import Tree
from racetree.snapshot import TreeSnapshots

STATUSES = (Status.SUCCESS, Status.FAILURE, Status.RUNNING)


class Scripted(py_trees.behaviour.Behaviour):
    """A leaf returning the next status of its script, logging every call py_trees makes."""

    def __init__(self, name: str, script: list[Status], log: list):
        super().__init__(name)
        self.script, self.log, self.k = script, log, 0

    def initialise(self) -> None:
        self.log.append(("initialise", self.name, self.status))

    def update(self) -> Status:
        status = self.script[self.k % len(self.script)]
        self.k += 1
        self.log.append(("update", self.name, status))
        self.feedback_message = f"{self.name}:{self.k}"
        return status

    def terminate(self, new_status: Status) -> None:
        self.log.append(("terminate", self.name, self.status, new_status))


def _logged(cls):
    """A py_trees composite/decorator class whose initialise/terminate are logged, not overriding tick or stop."""

    class Logged(cls):
        def __init__(self, *args, log, **kwargs):
            super().__init__(*args, **kwargs)
            self.log = log

        def initialise(self) -> None:
            self.log.append(("initialise", self.name, self.status))

        def terminate(self, new_status: Status) -> None:
            self.log.append(("terminate", self.name, self.status, new_status))

    Logged.__name__ = cls.__name__
    return Logged


SELECTOR, SEQUENCE = _logged(py_trees.composites.Selector), _logged(py_trees.composites.Sequence)
DECORATORS = [_logged(c) for c in (py_trees.decorators.Inverter, py_trees.decorators.SuccessIsRunning,
                                   py_trees.decorators.FailureIsRunning, py_trees.decorators.RunningIsFailure,
                                   py_trees.decorators.PassThrough)]


def build(seed: int, log: list, ticks: int) -> py_trees.behaviour.Behaviour:
    rng = random.Random(seed)
    count = [0]

    def node(depth: int):
        count[0] += 1
        name = f"n{count[0]}"
        kind = rng.random()
        if depth >= 4 or kind < 0.35:
            return Scripted(name, [rng.choice(STATUSES) for _ in range(rng.randint(1, ticks))], log)
        if kind < 0.5:
            return rng.choice(DECORATORS)(name=name, child=node(depth + 1), log=log)
        cls = SELECTOR if kind < 0.75 else SEQUENCE
        kids = [node(depth + 1) for _ in range(rng.randint(0, 4))]
        return cls(name=name, memory=rng.random() < 0.5, children=kids, log=log)

    root = node(0)
    while isinstance(root, Scripted):  # a composite at the root
        root = SELECTOR(name="root", memory=False, children=[root, node(1)], log=log)
    return root


def state(root: py_trees.behaviour.Behaviour) -> list:
    out = []
    for n in root.iterate():
        cur = getattr(n, "current_child", None)
        out.append((n.name, n.status, n.feedback_message, cur.name if cur is not None else None,
                    getattr(n, "iterator", None) is not None))
    tip = root.tip()
    out.append(("tip", tip.name if tip is not None else None))
    return out


@pytest.mark.parametrize("seed", range(60))
def test_fast_tick_is_py_trees_tick(seed: int) -> None:
    ticks = 40
    log_a, log_b = [], []
    a, b = build(seed, log_a, ticks), build(seed, log_b, ticks)
    assert ticking.known(b)
    for k in range(ticks):
        visited_a = [n.name for n in a.tick()]
        got: list = []
        ticking.tick(b, got)
        assert [n.name for n in got] == visited_a, f"tick {k}"
        assert log_b == log_a, f"tick {k}"
        assert state(b) == state(a), f"tick {k}"
    a.stop(Status.INVALID)
    b.stop(Status.INVALID)
    assert log_b == log_a and state(b) == state(a)


def test_service_tree_fast_and_py_trees_ways_agree() -> None:
    """racetree.service.Tree with its snapshot visitor: the same visited ids, statuses and calls
    as py_trees' own BehaviourTree with the same visitor."""
    for seed in range(10):
        log_a, log_b = [], []
        a = py_trees.trees.BehaviourTree(build(seed, log_a, 30))
        b = Tree(build(seed, log_b, 30))
        snaps_a, snaps_b = TreeSnapshots(a), TreeSnapshots(b)
        a.visitors.append(snaps_a)
        b.visitors.append(snaps_b)
        assert b._fast()
        for _ in range(30):
            a.tick()
            b.tick()
            assert [snaps_a._id[i] for i in snaps_a.visited] == [snaps_b._id[i] for i in snaps_b.visited]
            assert log_b == log_a and state(b.root) == state(a.root) and a.count == b.count


def test_unknown_node_ticks_py_trees_way() -> None:
    class OwnTick(py_trees.behaviours.Success):
        def tick(self):
            yield from super().tick()

    root = py_trees.composites.Selector("root", memory=False, children=[OwnTick("own")])
    assert not ticking.known(root)
    assert not Tree(root)._fast()
    other = py_trees.composites.Sequence("s", memory=False, children=[py_trees.behaviours.Success("ok")])
    assert ticking.known(other)
    tree = Tree(other)
    assert tree._fast()
    tree.visitors.append(py_trees.visitors.SnapshotVisitor())  # records statuses mid-tick: not ours
    assert not tree._fast()


def test_py_trees_ticks_unchanged() -> None:
    """The py_trees functions racetree.ticking re-states are the ones it was written against
    (py_trees 2.6.0): after an upgrade, compare them with racetree/ticking.py, then update this hash."""
    assert ticking.py_trees_ticks_hash() == "006ea91d116471a3"
