"""Snapshots of a ticking tree for viewers and recordings, published when the tree's state changes.

A snapshot is the py_trees_js shape (``behaviours`` by id, each with ``id``, ``name``, ``status``,
``colour``, ``children`` and ``data``; ``visited_path``; ``blackboard``), so a py_trees_js page can
draw one as is, plus what racetree's viewer needs to answer "what is the car doing, and why":

* ``decision``: the arbiter's winning command (speed, steering, priority, source, reason);
* ``tick`` and ``time`` (the service clock: simulated seconds in the simulator);
* ``blackboard.changed``: the keys whose value changed since the previous snapshot, summarised
  for JSON (``blackboard.data`` holds every key in a full snapshot);
* each behaviour's ``data`` carries its type, feedback, parameters and blackboard keys.

Cost is what decides the design (docs/benchmarks.md, "Snapshots"): the static part of every
behaviour (name, type, parameters, keys, children) is computed once; per tick the visitor only
collects the visited nodes, and :meth:`TreeSnapshots.after_tick` compares statuses and the
decision with the last snapshot's. A change of status, visited path or winning command publishes at
once; a change of a feedback message or of a blackboard value alone at most every
``detail_period`` clock seconds (a timer's "1.2/5.0 s" would otherwise publish every tick).
Sensor keys (``/sensors/*``) change every tick and are never a reason to publish.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
import py_trees
from py_trees.blackboard import Blackboard
from py_trees.common import Status

#: py_trees_js colours by node category (its own defaults)
COLOURS = {"Sequence": "#FFA500", "Selector": "#00FFFF", "Parallel": "#FFFF00", "decorator": "#DDDDDD",
           "leaf": "#555555"}
SENSOR_PREFIX = "/sensors/"
MAX_LIST = 64  # list items kept in a summarised value
MAX_PATH = 400  # rows kept of an N x 2 array (a planned path), evenly spaced
MAX_TEXT = 200


def summarise(value: Any, depth: int = 0) -> Any:
    """A JSON-safe, bounded picture of a blackboard value: numbers rounded, long lists cut, a
    path array thinned to ``MAX_PATH`` points, anything else its short repr. A viewer needs to see
    the value, not to reconstruct it, and a snapshot must stay small for a 200-node tree."""
    if value is None or isinstance(value, bool | int | str):
        return value if not isinstance(value, str) or len(value) <= MAX_TEXT else value[:MAX_TEXT] + "..."
    if isinstance(value, float | np.floating):
        return round(float(value), 4) if math.isfinite(value) else str(float(value))
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    if isinstance(value, Status):
        return value.value
    if isinstance(value, np.ndarray):
        if value.ndim == 2 and value.shape[1] == 2 and value.dtype.kind == "f":
            step = max(1, math.ceil(len(value) / MAX_PATH))
            rows = value[::step] if step == 1 or (len(value) - 1) % step == 0 else np.vstack([value[::step], value[-1:]])
            return np.round(rows, 3).tolist()
        if value.size <= MAX_LIST and value.dtype.kind in "fiub":
            return np.round(value, 4).tolist() if value.dtype.kind == "f" else value.tolist()
        return {"shape": list(value.shape), "dtype": str(value.dtype)}
    if depth >= 3:
        return _short_repr(value)
    if isinstance(value, list | tuple):
        items = [summarise(v, depth + 1) for v in value[:MAX_LIST]]
        return items + [f"... {len(value) - MAX_LIST} more"] if len(value) > MAX_LIST else items
    if isinstance(value, dict):
        return {str(k): summarise(v, depth + 1) for k, v in list(value.items())[:MAX_LIST]}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"type": type(value).__name__,
                **{f.name: summarise(getattr(value, f.name), depth + 1) for f in dataclasses.fields(value)}}
    return _short_repr(value)


def _short_repr(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= MAX_TEXT else text[:MAX_TEXT] + "..."


def _same(a: Any, b: Any) -> bool:
    if a is b:
        return True
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b))
    try:
        return bool(a == b)
    except (ValueError, TypeError):  # a dataclass holding arrays: equality is ambiguous
        return False


def children_of(node: py_trees.behaviour.Behaviour) -> list[py_trees.behaviour.Behaviour]:
    """A node's children as drawn: an EternalGuard's condition subtree first, then its child."""
    guard = getattr(node, "condition_tree", None)
    return ([guard] if guard is not None else []) + list(node.children)


def _category(node: py_trees.behaviour.Behaviour) -> str:
    if isinstance(node, py_trees.composites.Composite):
        return "composite"
    if isinstance(node, py_trees.decorators.Decorator):
        return "decorator"
    return "leaf"


def _parameters(node: py_trees.behaviour.Behaviour) -> dict[str, Any]:
    p = getattr(node, "p", None)  # a RaceBehaviour's resolved parameters
    if p is not None:
        return {k: summarise(v) for k, v in vars(p).items()}
    out = {}
    for attr in ("memory", "duration", "num_failures", "num_success", "variable_name"):
        if hasattr(node, attr):
            out[attr] = summarise(getattr(node, attr))
    policy = getattr(node, "policy", None)
    if policy is not None:
        out["policy"] = type(policy).__name__ if not isinstance(policy, str | int) else str(policy)
    return out


def _keys(node: py_trees.behaviour.Behaviour) -> dict[str, list[str]]:
    """Storage keys (remaps applied) the node's blackboard clients read and write."""
    read: set[str] = set()
    write: set[str] = set()
    for client in node.blackboards:
        remap = client.remappings
        for key in client.read:
            read.add(remap.get(key, key))
        for key in client.write | client.exclusive:
            write.add(remap.get(key, key))
    return {"read": sorted(read), "write": sorted(write)}


class TreeSnapshots(py_trees.visitors.VisitorBase):
    """Add to ``tree.visitors``; call :meth:`after_tick` once per tick for a snapshot or None."""

    def __init__(self, tree: py_trees.trees.BehaviourTree, service: str = "racetree", tree_name: str = "",
                 detail_period: float = 0.5):
        super().__init__(full=False)
        self.service = service
        self.tree_name = tree_name
        self.detail_period = detail_period
        self.nodes: list[py_trees.behaviour.Behaviour] = []
        self._id: dict[int, str] = {}  # by id(node): py_trees' uuid ids hash and compare in Python, 10x slower
        self._guards: list[py_trees.behaviour.Behaviour] = []

        def walk(node):
            self._id[id(node)] = str(len(self.nodes) + 1)  # pre-order: the same ids for the same tree
            self.nodes.append(node)
            if getattr(node, "condition_tree", None) is not None:
                self._guards.append(node)
            for kid in children_of(node):
                walk(kid)

        walk(tree.root)
        # The static part of each behaviour as JSON text, with the two places the dynamic part goes
        # (status, feedback): a snapshot is then joined from strings, not encoded from dicts.
        self._static: list[tuple[str, str]] = []
        for node in self.nodes:
            category = _category(node)
            kind = type(node).__name__
            head = {"id": self._id[id(node)], "name": node.name,
                    "colour": COLOURS.get(kind, COLOURS.get(category, "#555555")),
                    "children": [self._id[id(k)] for k in children_of(node)]}
            data = {"Type": f"{type(node).__module__}.{kind}", "Kind": category,
                    "Parameters": _parameters(node), "Keys": _keys(node)}
            self._static.append((f'{_dumps(head["id"])}:{_dumps(head)[:-1]},"status":"',
                                 f'","data":{_dumps(data)[:-1]},"Feedback":'))
        self.visited: list[str] = []
        self.count = 0  # snapshots made
        self._last_trigger: Any = None
        self._last_details: Any = None
        self._last_detail_time = -math.inf
        self._board: dict[str, Any] = {}  # the values the last snapshot saw, by storage key
        self._last: str | None = None

    # --- the visitor: runs on every ticked node -------------------------------------------------
    def initialise(self) -> None:
        self.visited = []

    def run(self, behaviour: py_trees.behaviour.Behaviour) -> None:
        self.visited.append(id(behaviour))

    # --- per tick ---------------------------------------------------------------------------------
    def _visited_path(self) -> list[str]:
        ids = self._id
        path = [ids[u] for u in self.visited if u in ids]
        for guard in self._guards:  # a guard ticks its condition itself, unseen by the visitor
            if ids[id(guard)] in path:
                path += [ids[id(n)] for n in guard.condition_tree.iterate() if n.status != Status.INVALID]
        return sorted(set(path), key=int)  # in the tree's pre-order, root first

    def after_tick(self, tick: int, time: float, decision) -> str | None:
        """The snapshot of this tick (JSON text) if the tree's state changed since the last one, else None."""
        statuses = tuple([n.status for n in self.nodes])
        path = tuple(self.visited)
        trigger = (statuses, path, decision.source, decision.reason, decision.priority)
        if trigger == self._last_trigger:
            if time - self._last_detail_time < self.detail_period:
                return None
            details = (tuple([n.feedback_message for n in self.nodes]), self._board_changed())
            if details == self._last_details:
                return None
        return self._make(tick, time, decision, trigger)

    def _board_changed(self) -> bool:
        storage = Blackboard.storage
        last = self._board
        for key, value in storage.items():
            if not key.startswith(SENSOR_PREFIX) and not _same(value, last.get(key, _MISSING)):
                return True
        return False

    def _make(self, tick: int, time: float, decision, trigger) -> str:
        storage = Blackboard.storage
        changed = {}
        for key, value in storage.items():
            if key.startswith(SENSOR_PREFIX):
                continue
            if not _same(value, self._board.get(key, _MISSING)):
                changed[key] = summarise(value)
                self._board[key] = value
        self._last_trigger = trigger
        self._last_details = (tuple([n.feedback_message for n in self.nodes]), False)
        self._last_detail_time = time
        self.count += 1
        snap = self._snapshot(tick, time, decision, changed)
        self._last = snap
        return snap

    def _snapshot(self, tick: int, time: float, decision, changed: dict) -> str:
        quote = json.encoder.encode_basestring_ascii  # C; a feedback message is a str
        behaviours = ",".join(f"{head}{node.status.value}{data}{quote(str(node.feedback_message))}}}}}"
                              for node, (head, data) in zip(self.nodes, self._static, strict=True))
        decision = {"speed": round(decision.speed, 4), "steering_angle": round(decision.steering_angle, 4),
                    "priority": decision.priority, "source": decision.source, "reason": decision.reason}
        return (f'{{"changed":true,"service":{_dumps(self.service)},"tree":{_dumps(self.tree_name)},'
                f'"tick":{int(tick)},"time":{_dumps(round(time, 4))},"root":"1",'
                f'"visited_path":{_dumps(self._visited_path())},"behaviours":{{{behaviours}}},'
                f'"decision":{_dumps(decision)},"blackboard":{{"changed":{_dumps(changed)}}}}}')

    def full_snapshot(self) -> dict:
        """The latest snapshot with every blackboard key (sensors summarised too), for a late joiner."""
        snap = json.loads(self._last) if self._last is not None else None
        if snap is None:
            return {"changed": False, "service": self.service, "tree": self.tree_name, "tick": 0, "time": 0.0,
                    "root": "1", "visited_path": [], "behaviours": {}, "decision": None,
                    "blackboard": {"changed": {}, "data": {}}}
        snap["changed"] = False
        snap["blackboard"] = {"changed": snap["blackboard"]["changed"],
                              "data": {k: summarise(v) for k, v in list(Blackboard.storage.items())}}
        return snap


_MISSING = object()


_dumps = json.JSONEncoder(separators=(",", ":")).encode  # one encoder: json.dumps(separators=) makes one a call



