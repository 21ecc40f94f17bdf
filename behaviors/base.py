"""The base class of racetree leaves: declared parameters, declared blackboard keys, injected services.

A leaf declares what it needs as class attributes, so the YAML loader can validate a tree before it
builds a single node (unknown or mistyped parameters, keys to remap) and the docs can list them:

    class ObstacleAhead(RaceBehaviour):
        '''SUCCESS while something is in the corridor ahead.'''
        PARAMS = {"distance": Param(float, 1.0, "how far ahead to look, m")}
        KEYS = {"scan": Key("/sensors/scan")}

Infrastructure (clock, arbiter, event sink, car profile) arrives through py_trees' own
``setup(**kwargs)``, so a behaviour has no globals and a test can set it up with fakes of its own.

Every leaf is isolated (:meth:`RaceBehaviour.tick`): an exception in its ``initialise`` or
``update`` (or a skill they call) fails that node alone, with the error as its feedback message,
and holds the car (a stop above every tree priority) while it keeps failing; the tree and the
service go on ticking. An update longer than the leaf's time budget is counted and reported.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, ClassVar

import py_trees
from py_trees.blackboard import Blackboard
from py_trees.common import Access

from behaviors.proposals import Priority, Proposal

REQUIRED = object()
#: a leaf's fault holds the car above every tree priority (with the service's input watchdog)
FAULT_PRIORITY = int(Priority.SAFETY) + 50
#: a leaf's budget when the profile names none: this share of the tick period
BUDGET_SHARE = 0.5
#: py_trees' statuses, listed once: the tick checks each leaf's against them (a fresh list(Status) a
#: leaf tick cost more than the check)
_STATUSES = list(py_trees.common.Status)
#: looked up once: a leaf's tick and stop compare with them a few times each, a dozen leaves a tick
_Status = py_trees.common.Status
_RUNNING = py_trees.common.Status.RUNNING
_INVALID = py_trees.common.Status.INVALID
_INFO = py_trees.logging.Level.INFO
_pt_logging = py_trees.logging
_perf_counter = time.perf_counter
#: reported faults: the first, then every this many; overruns: at most one report per this many wall s
FAULT_REPORT_EVERY = 100
OVERRUN_REPORT_S = 5.0


@dataclass(frozen=True)
class Param:
    """A typed leaf parameter. ``kind`` is float, int, bool, str, or "point" / "points" / "names" / "path".

    A "path" is resolved against the directory of the tree file that sets it, and must exist, so a
    tree and the maps it names move together and a typo is caught by ``racetree check``."""

    kind: Any
    default: Any = REQUIRED
    doc: str = ""
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] | None = None

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def type_name(self) -> str:
        names = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
                 "point": "a point [x, y]", "points": "a list of points [[x, y], ...]", "names": "a list of names",
                 "path": "a file path (relative to the tree file)"}
        if self.choices:
            return "one of " + ", ".join(self.choices)
        return names[self.kind]

    def check(self, value: Any) -> str | None:
        """None if ``value`` fits, else why not (for the loader's message)."""
        if not _is_kind(value, self.kind):
            return f"must be {self.type_name}, got {value!r}"
        if self.choices and value not in self.choices:
            return f"must be {self.type_name}, got {value!r}"
        if self.kind in (float, int):
            if not math.isfinite(value):
                return f"must be finite, got {value!r}"
            if self.minimum is not None and value < self.minimum:
                return f"must be >= {self.minimum}, got {value!r}"
            if self.maximum is not None and value > self.maximum:
                return f"must be <= {self.maximum}, got {value!r}"
        return None

    def convert(self, value: Any) -> Any:
        if self.kind is float:
            return float(value)
        if self.kind == "point":
            return (float(value[0]), float(value[1]))
        if self.kind == "points":
            return [(float(p[0]), float(p[1])) for p in value]
        return value


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_kind(value: Any, kind: Any) -> bool:
    if kind is float:
        return _is_number(value)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is bool:
        return isinstance(value, bool)
    if kind is str:
        return isinstance(value, str)
    if kind == "point":
        return isinstance(value, list | tuple) and len(value) == 2 and all(_is_number(c) for c in value)
    if kind == "points":
        return isinstance(value, list | tuple) and all(_is_kind(p, "point") for p in value)
    if kind == "names":
        return isinstance(value, list | tuple) and all(isinstance(n, str) for n in value)
    if kind == "path":
        return isinstance(value, str) and bool(value)
    raise TypeError(f"unknown parameter kind {kind!r}")


@dataclass(frozen=True)
class Key:
    """A blackboard key a leaf uses, by its default absolute name; trees may remap it."""

    default: str
    access: Access = Access.READ
    doc: str = ""


#: The keys of a leaf that puts LiDAR returns in the map: the scan and the pose, each with its
#: receive time (both must be fresh), and the odometry that moves the pose to the scan's stamp.
SCAN_IN_MAP_KEYS = {
    "scan": Key("/sensors/scan"),
    "scan_received": Key("/sensors/scan_received"),
    "pose": Key("/sensors/pose"),
    "pose_received": Key("/sensors/pose_received"),
    "odom": Key("/sensors/odom"),
}


class RaceBehaviour(py_trees.behaviour.Behaviour):
    """A leaf with declared ``PARAMS`` and ``KEYS`` and the service's infrastructure from setup().

    ``self.p`` holds the parameters (defaults applied); ``self.bb`` is the blackboard client with
    every declared key registered under its short name (``self.bb.scan``), remapped as the tree says.

    :meth:`read` is on every tick's path (a city tick reads ~28 keys), and a py_trees client read
    resolves the key's names and checks access each time. The client still holds the registration
    (py_trees' key metadata, access declarations, displays), but a declared key's storage name is
    resolved once, here, and read straight from the blackboard's storage: the same value, without
    the per-read name resolution. :meth:`write` does the same for the keys declared writable. While
    py_trees' activity stream is on, both go through the client so they are logged.
    """

    PARAMS: ClassVar[dict[str, Param]] = {}
    KEYS: ClassVar[dict[str, Key]] = {}

    def __init__(self, name: str, remap: dict[str, str] | None = None, **params: Any):
        super().__init__(name=name)
        self.p = SimpleNamespace(**self.resolve_params(params))
        remap = remap or {}
        self.bb = self.attach_blackboard_client(name=name)
        keys = self.keys_used()
        for short, key in keys.items():
            self.bb.register_key(key=short, access=key.access, remap_to=remap.get(key.default, key.default))
        remappings = self.bb.remappings  # the client's own record: absolute short name -> storage key
        self._storage_key = {short: remappings[Blackboard.absolute_name(self.bb.namespace, short)]
                             for short in keys}
        self._writable_key = {short: name for short, name in self._storage_key.items()
                              if keys[short].access in (Access.WRITE, Access.EXCLUSIVE_WRITE)}
        self.clock = None
        self.arbiter = None
        self.events = None
        self.profile = None
        self.faults = 0  # exceptions caught in this leaf
        self.last_fault = ""
        self.overruns = 0  # updates longer than self.budget
        self.worst_s = 0.0
        self.budget: float | None = None  # wall seconds; None: not checked (no profile)
        self._overrun_said = -math.inf
        self._fault_source = f"{name} (fault)"
        self._ticked: list | None = None  # the service's record of the leaves ticked this tick (racetree.watchdog)

    def keys_used(self) -> dict[str, Key]:
        """The declared keys this instance registers: all of ``KEYS``, unless its parameters pick
        some (the service subscribes to the sensors whose keys some leaf reads)."""
        return self.KEYS

    def tolerates_stale(self) -> tuple[str, ...]:
        """Sensor channels this leaf reads in order to cope with them going stale (a freshness
        guard): the service's input watchdog (racetree.watchdog) does not stop the car for those
        on its account. Every other sensor a ticked leaf reads must be fresh for the car to move."""
        return ()

    @classmethod
    def resolve_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        unknown = set(params) - set(cls.PARAMS)
        if unknown:
            raise TypeError(f"{cls.__name__} has no parameter(s) {sorted(unknown)}")
        out = {}
        for pname, spec in cls.PARAMS.items():
            if pname in params and params[pname] is None and spec.default is None:  # an optional one, unset
                out[pname] = None
            elif pname in params:
                problem = spec.check(params[pname])
                if problem:
                    raise TypeError(f"{cls.__name__}.{pname} {problem}")
                out[pname] = spec.convert(params[pname])
            elif spec.required:
                raise TypeError(f"{cls.__name__} needs parameter '{pname}'")
            else:
                out[pname] = spec.default
        return out

    def setup(self, **kwargs: Any) -> None:
        self.clock = kwargs.get("clock")
        self.arbiter = kwargs.get("arbiter")
        self.events = kwargs.get("events")
        self.profile = kwargs.get("profile")
        self._ticked = kwargs.get("ticked")
        limits, tick_hz = getattr(self.profile, "limits", None), getattr(self.profile, "tick_hz", None)
        if tick_hz:  # a test may hand a bare stand-in for the profile: then no budget is checked
            self.budget = getattr(limits, "leaf_budget_s", None) or BUDGET_SHARE / tick_hz

    # --- isolation ---------------------------------------------------------------------------------
    def tick(self):
        """py_trees' ``Behaviour.tick`` with ``initialise`` and ``update`` guarded and timed.

        The same steps as py_trees 2.x (initialise unless RUNNING, update, stop unless RUNNING,
        yield); an exception becomes FAILURE through :meth:`fault` instead of leaving the tree's
        tick half done. Without this one leaf's bug aborted the whole tick and the car stopped
        for every branch at once, with nothing in the tree saying which node it was."""
        self.tick_now()
        yield self

    def tick_now(self) -> None:
        """:meth:`tick`'s work without the generator: racetree.ticking's tick of a whole tree calls
        this (and a generator per leaf per tick is what it saves)."""
        ticked = self._ticked
        if ticked is not None:
            ticked.append(self)
        t0 = _perf_counter()
        try:
            if self.status != _RUNNING:
                self.initialise()
            new_status = self.update()
        except Exception as exc:  # noqa: BLE001 - any bug in a leaf or a skill it calls
            new_status = self.fault(exc)
        else:
            if self.faults and self.arbiter is not None:
                self.arbiter.withdraw(self._fault_source)  # it works again: its stop is lifted
        took = _perf_counter() - t0
        budget = self.budget
        if budget is not None and took > budget:
            self._overrun(took)
        if type(new_status) is not _Status and new_status not in _STATUSES:
            self.logger.error(f"A behaviour returned an invalid status, setting to INVALID [{new_status}][{self.name}]")
            new_status = _INVALID
        if new_status != _RUNNING:
            self.stop(new_status)
        self.status = new_status

    def stop(self, new_status: py_trees.common.Status) -> None:
        """py_trees' ``Behaviour.stop`` (terminate, set the status, reset the iterator) without
        formatting its debug line when py_trees does not log at debug level: the city tree stops
        a few hundred leaves a second, and the line's two enum formats were most of the cost."""
        if _pt_logging.level < _INFO:
            super().stop(new_status)
            return
        self.terminate(new_status)
        self.status = new_status
        self._iterator = None  # self.tick(), made when read (see iterator)

    @property
    def iterator(self):
        """py_trees' ``iterator`` (``self.tick()``, reset by every stop), made when it is read.

        py_trees 2.6 sets it in ``__init__`` and each ``stop`` and never reads it; the city tree
        stops a dozen leaves a tick, and a generator made per stop was a microsecond or more of
        each. A generator's body runs only once it is iterated, so one made at the read is the one
        the stop would have made; it is kept until the next stop, as the stop's was."""
        it = self._iterator
        if it is None:
            it = self._iterator = self.tick()
        return it

    @iterator.setter
    def iterator(self, value) -> None:
        self._iterator = value

    def fault(self, exc: Exception) -> py_trees.common.Status:
        """FAILURE, with the error as the feedback message; the leaf's proposals and speed limit
        are withdrawn and a stop at :data:`FAULT_PRIORITY` holds the car (until the leaf updates
        cleanly, is halted, or is not ticked for the arbiter's timeout). Counted; reported on the
        events (``leaf_fault``), the first and every :data:`FAULT_REPORT_EVERY`-th time."""
        self.faults += 1
        self.last_fault = f"{type(exc).__name__}: {exc}"
        self.feedback_message = self.last_fault
        if self.arbiter is not None:
            self.arbiter.withdraw(self.name)
            limit = getattr(self, "limit_source", None)
            if limit is not None:
                self.arbiter.withdraw_limit(limit)
            self.arbiter.propose(Proposal(0.0, 0.0, FAULT_PRIORITY, f"fault in {self.name}: {self.last_fault}",
                                          self._fault_source))
        if self.faults == 1 or self.faults % FAULT_REPORT_EVERY == 0:
            where = [f"{f.filename}:{f.lineno} in {f.name}" for f in traceback.extract_tb(exc.__traceback__)[-2:]]
            self.emit("leaf_fault", error=self.last_fault, count=self.faults, where=where)
        return py_trees.common.Status.FAILURE

    def _overrun(self, took: float) -> None:
        self.overruns += 1
        self.worst_s = max(self.worst_s, took)
        wall = time.monotonic()
        if wall - self._overrun_said >= OVERRUN_REPORT_S:
            self._overrun_said = wall
            self.emit("leaf_overrun", took_ms=round(took * 1000, 2), budget_ms=round(self.budget * 1000, 2),
                      count=self.overruns, worst_ms=round(self.worst_s * 1000, 2))

    def terminate(self, new_status: py_trees.common.Status) -> None:
        """A halted leaf (its branch preempted or stopped: ``INVALID``) loses its say at once.

        Its last proposal would otherwise stay fresh for the arbiter's timeout and could still
        steer the car after a higher branch took over (or, at a lower priority, once it let go).
        Subclasses that override this call ``super().terminate(new_status)``."""
        if new_status == _INVALID and self.arbiter is not None:
            self.arbiter.withdraw(self.name)
            self.arbiter.withdraw(self._fault_source)
            limit = getattr(self, "limit_source", None)  # a leaf that slows the car names its speed limit so
            if limit is not None:
                self.arbiter.withdraw_limit(limit)

    def now(self) -> float:
        return self.clock.now()

    def clock_jumped(self, step: float) -> None:
        """The service's clock jumped by ``step`` s (a simulator reset, an NTP step): a leaf that
        keeps times of its own moves them by ``step`` here, so a jump is not time passing."""

    def read(self, short: str, default: Any = None) -> Any:
        """A key's value, or ``default`` while nothing has written it yet."""
        key = self._storage_key.get(short)
        if key is None or Blackboard.activity_stream is not None:  # undeclared (the client raises), or logged
            return self.bb.get(short) if self.bb.exists(short) else default
        # Blackboard.storage is looked up on each read: Blackboard.clear() empties it, a test may swap it
        return Blackboard.storage.get(key, default)

    def write(self, short: str, value: Any) -> None:
        """Set a key declared writable (``self.bb.<short> = value``, without the per-write name resolution)."""
        key = self._writable_key.get(short)
        if key is None or Blackboard.activity_stream is not None:  # not writable (the client raises), or logged
            setattr(self.bb, short, value)
        else:
            Blackboard.storage[key] = value

    def propose(self, speed: float, steering_angle: float, priority: int, reason: str) -> None:
        propose_values = getattr(self.arbiter, "propose_values", None)  # racetree.arbiter.Arbiter's
        if propose_values is not None:
            propose_values(float(speed), float(steering_angle), int(priority), reason, self.name)
        else:  # an arbiter with only propose (a test's stand-in)
            self.arbiter.propose(Proposal(float(speed), float(steering_angle), int(priority), reason, self.name))

    def emit(self, kind: str, **fields: Any) -> None:
        if self.events is not None:
            self.events.emit(kind, source=self.name, **fields)
