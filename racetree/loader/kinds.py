"""The node types a tree file may use: py_trees composites and decorators, and registered leaves.

Each kind says which fields it takes (typed like leaf parameters) and how to build the py_trees
object from validated values, so validation and building share one table and cannot drift apart.
The objects built are plain py_trees classes: a loaded tree ticks exactly like a hand-built one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import py_trees
from py_trees.common import OneShotPolicy, ParallelPolicy, Status

from behaviors import decorators as rt_decorators
from behaviors.base import Param, RaceBehaviour

COMPOSITE, DECORATOR, LEAF = "composite", "decorator", "leaf"


@dataclass(frozen=True)
class Kind:
    name: str
    category: str
    params: dict[str, Param] = field(default_factory=dict)
    doc: str = ""
    #: build(name, params, children) -> Behaviour; children is a list (composite), or
    #: (child,) / (child, condition) for decorators, or () for leaves
    build: Callable[..., py_trees.behaviour.Behaviour] | None = None
    leaf_class: type[RaceBehaviour] | None = None


def _parallel(name: str, p: dict[str, Any], children: list) -> py_trees.composites.Parallel:
    sync = p["synchronise"]
    if p["policy"] == "SuccessOnAll":
        policy = ParallelPolicy.SuccessOnAll(synchronise=sync)
    elif p["policy"] == "SuccessOnOne":
        policy = ParallelPolicy.SuccessOnOne()
    else:
        chosen = [c for c in children if c.name in p["selected"]]
        policy = ParallelPolicy.SuccessOnSelected(children=chosen, synchronise=sync)
    return py_trees.composites.Parallel(name=name, policy=policy, children=children)


_MEMORY = {"memory": Param(bool, doc="resume at the running child (true) or re-check every child each tick (false)")}

_STATUS = ("SUCCESS", "FAILURE", "RUNNING")


def _simple(cls) -> Callable[..., py_trees.behaviour.Behaviour]:
    return lambda name, p, kids: cls(name=name, child=kids[0])


BUILTIN_KINDS: dict[str, Kind] = {k.name: k for k in [
    Kind("Sequence", COMPOSITE, _MEMORY, "tick children in order until one fails",
         lambda name, p, kids: py_trees.composites.Sequence(name=name, memory=p["memory"], children=kids)),
    Kind("Selector", COMPOSITE, _MEMORY, "tick children in order until one succeeds or runs (a priority fallback)",
         lambda name, p, kids: py_trees.composites.Selector(name=name, memory=p["memory"], children=kids)),
    Kind("Parallel", COMPOSITE, {
        "policy": Param(str, doc="when the parallel succeeds", choices=("SuccessOnAll", "SuccessOnOne", "SuccessOnSelected")),
        "synchronise": Param(bool, True, "skip children that already succeeded (SuccessOnAll / SuccessOnSelected)"),
        "selected": Param("names", (), "child names for SuccessOnSelected"),
    }, "tick every child every tick", _parallel),
    Kind("Inverter", DECORATOR, {}, "swap SUCCESS and FAILURE", _simple(py_trees.decorators.Inverter)),
    Kind("Timeout", DECORATOR, {"duration": Param(float, doc="seconds on the service clock", minimum=0.0)},
         "FAILURE if the child runs too long (on the service clock, simulated or wall)",
         lambda name, p, kids: rt_decorators.Timeout(name=name, child=kids[0], duration=p["duration"])),
    Kind("Retry", DECORATOR, {"num_failures": Param(int, doc="failures tolerated before FAILURE", minimum=1)},
         "re-run a failing child", lambda name, p, kids: py_trees.decorators.Retry(name=name, child=kids[0], num_failures=p["num_failures"])),
    Kind("Repeat", DECORATOR, {"num_success": Param(int, doc="successes needed; -1 repeats forever", minimum=-1)},
         "re-run a succeeding child", lambda name, p, kids: py_trees.decorators.Repeat(name=name, child=kids[0], num_success=p["num_success"])),
    Kind("OneShot", DECORATOR, {"policy": Param(str, "on_successful_completion", choices=("on_completion", "on_successful_completion"))},
         "run the child to completion once, then return that result forever",
         lambda name, p, kids: py_trees.decorators.OneShot(
             name=name, child=kids[0],
             policy=OneShotPolicy.ON_COMPLETION if p["policy"] == "on_completion" else OneShotPolicy.ON_SUCCESSFUL_COMPLETION)),
    Kind("EternalGuard", DECORATOR, {}, "run the child only while the condition subtree succeeds, checked every tick",
         lambda name, p, kids: rt_decorators.EternalGuard(name=name, child=kids[0], condition=kids[1])),
    Kind("Condition", DECORATOR, {"status": Param(str, doc="status to wait for", choices=_STATUS)},
         "RUNNING until the child returns the status, then SUCCESS",
         lambda name, p, kids: py_trees.decorators.Condition(name=name, child=kids[0], status=Status[p["status"]])),
    Kind("StatusToBlackboard", DECORATOR, {"variable_name": Param(str, doc="blackboard key to write the child's status to")},
         "write the child's status to the blackboard",
         lambda name, p, kids: py_trees.decorators.StatusToBlackboard(name=name, child=kids[0], variable_name=p["variable_name"])),
    Kind("SuccessIsRunning", DECORATOR, {}, "SUCCESS becomes RUNNING", _simple(py_trees.decorators.SuccessIsRunning)),
    Kind("SuccessIsFailure", DECORATOR, {}, "SUCCESS becomes FAILURE", _simple(py_trees.decorators.SuccessIsFailure)),
    Kind("FailureIsSuccess", DECORATOR, {}, "FAILURE becomes SUCCESS", _simple(py_trees.decorators.FailureIsSuccess)),
    Kind("FailureIsRunning", DECORATOR, {}, "FAILURE becomes RUNNING", _simple(py_trees.decorators.FailureIsRunning)),
    Kind("RunningIsFailure", DECORATOR, {}, "RUNNING becomes FAILURE", _simple(py_trees.decorators.RunningIsFailure)),
    Kind("RunningIsSuccess", DECORATOR, {}, "RUNNING becomes SUCCESS", _simple(py_trees.decorators.RunningIsSuccess)),
    Kind("PassThrough", DECORATOR, {}, "the child's status, unchanged", _simple(py_trees.decorators.PassThrough)),
    Kind("Success", LEAF, {}, "always SUCCESS", lambda name, p, kids: py_trees.behaviours.Success(name=name)),
    Kind("Failure", LEAF, {}, "always FAILURE", lambda name, p, kids: py_trees.behaviours.Failure(name=name)),
    Kind("Running", LEAF, {}, "always RUNNING", lambda name, p, kids: py_trees.behaviours.Running(name=name)),
]}


def leaf_kind(cls: type[RaceBehaviour]) -> Kind:
    doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
    return Kind(cls.__name__, LEAF, dict(cls.PARAMS), doc, None, cls)


def all_kinds(registry: dict[str, type[RaceBehaviour]]) -> dict[str, Kind]:
    kinds = dict(BUILTIN_KINDS)
    for name, cls in registry.items():
        if name in kinds:
            raise ValueError(f"behaviour {name!r} shadows the built-in node type of the same name")
        kinds[name] = leaf_kind(cls)
    return kinds
