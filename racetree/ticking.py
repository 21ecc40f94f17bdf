"""py_trees' tick of a whole tree without a generator per node (issue 12's realtime factor).

py_trees ticks a tree through nested generators: every node's ``tick()`` is a generator that
re-yields each node its children yield, so a leaf four levels down is passed up through four
generator frames, and every tick builds a fresh generator per ticked node. In the city tree that
machinery (with ``itertools.islice``, ``list(Status)`` per decorator, the debug lines' f-strings)
cost about 11 ms of CPU per simulated second, more than most leaves (docs/benchmarks.md,
"The every-frame service's CPU, part by part").

:func:`tick` re-states, as plain recursive calls, the ticks of exactly these py_trees 2.6
classes: ``Behaviour`` (a leaf), ``Decorator`` (its ``tick``, whatever the subclass's
``update``: Inverter, Timeout, ...), ``Selector`` and ``Sequence`` (with and without memory), and
racetree's ``RaceBehaviour`` leaf (its :meth:`~behaviors.base.RaceBehaviour.tick_now`). Each does
what py_trees' generator does, in the same order: ``initialise`` when not RUNNING, the children
ticked, ``update``, ``stop()`` of the node and of its preempted children (which calls their
``terminate``), ``current_child``, ``status``, ``feedback_message`` (a decorator's ``update`` sets it),
``iterator`` (reset by ``stop`` as in py_trees). The stops these make (of the node, of the
children it preempts, and the stops those cascade into) are py_trees' ``stop`` of these classes
re-stated too, without the debug line each formats (two enums) before it looks at the log level.
Instead of yielding, each appends the node
to ``visited`` where py_trees' root generator would yield it (post-order: a node after its ticked
children), so visitors can be run over that list after the tick.

That last point is the one difference: a visitor sees the nodes after the whole tick, not
between them. It is exact for a visitor that only records which nodes were ticked (racetree's
:class:`~racetree.snapshot.TreeSnapshots`), so :class:`racetree.service.Tree` uses this only with
no visitor or such visitors, and only when every node of the tree is of a class re-stated here
(:func:`known`); otherwise it ticks py_trees' way. With py_trees logging at debug level it ticks
py_trees' way too (its debug lines are then wanted).

On a py_trees upgrade: compare ``Behaviour.tick``/``stop``, ``Decorator.tick``/``stop``,
``Selector.tick``/``stop``, ``Sequence.tick``/``stop`` and ``Composite.stop`` with the functions below (they follow 2.6.0 line by
line) and update both; :data:`PY_TREES_TICKS` pins the functions this was written against, and
tests/test_ticking.py fails if they change, and ticks trees both ways over scripted leaf
statuses comparing every node's state each tick.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Callable

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.common import Status
from py_trees.composites import Selector, Sequence
from py_trees.decorators import Decorator

from behaviors.base import RaceBehaviour

RUNNING, SUCCESS, FAILURE, INVALID = Status.RUNNING, Status.SUCCESS, Status.FAILURE, Status.INVALID
_STATUSES = tuple(Status)  # py_trees checks ``new_status not in list(common.Status)``

Visited = list  # the ticked nodes, in the order py_trees' root generator yields them


# --- stops: py_trees' ``stop`` of these classes without their debug lines ----------------------
# (Selector.stop, Sequence.stop, Decorator.stop and Behaviour.stop each format a debug line with
# two enums before anything else, whether py_trees logs it or not: in the city tree most of a
# stop's cost. The state they leave is the same; the fast tick only runs when debug is off.)
def _leaf_stop(node: Behaviour, new_status: Status) -> None:
    """``Behaviour.stop``."""
    node.terminate(new_status)
    node.status = new_status
    node.iterator = node.tick()


def _composite_stop(node: Selector | Sequence, new_status: Status) -> None:
    """``Selector.stop`` / ``Sequence.stop``, i.e. ``Composite.stop``: on INVALID forget the
    current child and stop every child not INVALID, then terminate."""
    if new_status == INVALID:
        node.current_child = None
        for child in node.children:
            if child.status != INVALID:
                _stop(child, new_status)
    node.terminate(new_status)
    node.status = new_status
    node.iterator = node.tick()


def _decorator_stop(node: Decorator, new_status: Status) -> None:
    """``Decorator.stop`` (which, unlike the others, does not reset ``iterator``)."""
    node.terminate(new_status)
    child = node.decorated
    if new_status == INVALID:
        _stop(child, new_status)
    if child.status == RUNNING:
        _stop(child, INVALID)
    node.status = new_status


def _method_stop(node: Behaviour, new_status: Status) -> None:
    node.stop(new_status)


def _stop(node: Behaviour, new_status: Status) -> None:
    """``node.stop(new_status)``: re-stated for the classes known, the node's own otherwise."""
    _STOPS.get(type(node), _method_stop)(node, new_status)


def _settle(node: Behaviour, new_status: Status, visited: Visited) -> None:
    """The end of ``Behaviour.tick`` and ``Decorator.tick`` once ``update`` has answered: an
    invalid answer logged and made INVALID, the node stopped unless RUNNING, then listed."""
    if new_status not in _STATUSES:
        node.logger.error(f"A behaviour returned an invalid status, setting to INVALID [{new_status}][{node.name}]")
        new_status = INVALID
    if new_status != RUNNING:
        _STOPS[type(node)](node, new_status)
    node.status = new_status
    visited.append(node)


def _leaf(node: Behaviour, visited: Visited) -> None:
    """``Behaviour.tick``."""
    if node.status != RUNNING:
        node.initialise()
    _settle(node, node.update(), visited)


def _race_leaf(node: Behaviour, visited: Visited) -> None:
    """``RaceBehaviour.tick``: its body is ``tick_now`` then ``yield self``."""
    node.tick_now()
    visited.append(node)


def _decorator(node: Decorator, visited: Visited) -> None:
    """``Decorator.tick``."""
    if node.status != RUNNING:
        node.initialise()
    child = node.decorated
    _TICKS.get(type(child), _generic)(child, visited)
    _settle(node, node.update(), visited)


def _selector(node: Selector, visited: Visited) -> None:
    """``Selector.tick``: the first child not FAILURE decides; a child that takes over from
    another (``previous``) stops every child after it that is not INVALID."""
    children = node.children
    if node.status != RUNNING:
        node.current_child = children[0] if children else None
        node.initialise()
    if not children:
        node.current_child = None
        _STOPS[type(node)](node, FAILURE)
        visited.append(node)
        return
    if node.memory:
        index = children.index(node.current_child)
        for child in children[:index]:  # clear out preceding statuses
            if child.status != INVALID:
                _stop(child, INVALID)
    else:
        index = 0
    previous = node.current_child
    ticks = _TICKS
    for child in children[index:] if index else children:
        ticks.get(type(child), _generic)(child, visited)
        status = child.status
        if status in (RUNNING, SUCCESS):
            node.current_child = child
            if previous is None or previous != child:
                # interrupted: invalidate everything at a lower priority
                passed = False
                for other in children:
                    if passed and other.status != INVALID:
                        _stop(other, INVALID)
                    passed = True if other == child else passed
            if status == SUCCESS:
                _STOPS[type(node)](node, status)
            else:
                node.status = status
            visited.append(node)
            return
    # all children failed: FAILURE, the current child the last one
    _STOPS[type(node)](node, FAILURE)
    node.current_child = children[-1]
    visited.append(node)


def _sequence(node: Sequence, visited: Visited) -> None:
    """``Sequence.tick``: children in order while they succeed; the first that does not decides
    (without memory, the children after it are stopped)."""
    children = node.children
    index = 0
    if node.status != RUNNING:
        node.current_child = children[0] if children else None
        for child in children:
            if child.status != INVALID:
                _stop(child, INVALID)
        node.initialise()
    elif node.memory and node.current_child is not None:
        index = children.index(node.current_child)
    else:
        node.current_child = children[0] if children else None
    if not children:
        node.current_child = None
        _STOPS[type(node)](node, SUCCESS)
        visited.append(node)
        return
    ticks = _TICKS
    last = len(children) - 1
    for child in children[index:] if index else children:
        ticks.get(type(child), _generic)(child, visited)
        status = child.status
        if status != SUCCESS:
            if not node.memory:  # kill dangling runners after it
                for other in children[index + 1:]:
                    if other.status != INVALID:
                        _stop(other, INVALID)
            if status != RUNNING:
                _STOPS[type(node)](node, status)
            else:
                node.status = status
            visited.append(node)
            return
        if index < last:  # advance to the next sibling
            node.current_child = children[index + 1]
            index += 1
    _STOPS[type(node)](node, SUCCESS)
    visited.append(node)


def _generic(node: Behaviour, visited: Visited) -> None:
    """Any other node (only reached if a tree's structure changed after :func:`known` was
    asked): its own generator, drained."""
    visited.extend(node.tick())


#: the tick and the stop of each class re-stated here, by exact class (filled by :func:`known`)
_TICKS: dict[type, Callable[[Behaviour, Visited], None]] = {}
_STOPS: dict[type, Callable[[Behaviour, Status], None]] = {}


def _stop_of(cls: type) -> Callable[[Behaviour, Status], None]:
    """The function re-stating ``cls``'s stop, or its own ``stop`` (called as py_trees calls it)."""
    stop = cls.stop
    if stop is Behaviour.stop:
        return _leaf_stop
    if stop is Decorator.stop:
        return _decorator_stop
    if stop is Selector.stop or stop is Sequence.stop:
        return _composite_stop
    return stop


def _fast_tick_of(cls: type) -> Callable[[Behaviour, Visited], None] | None:
    """The function re-stating ``cls``'s tick, or None: the class must use exactly the tick
    (and for composites the stop) written above, not an override."""
    tick_fn = getattr(cls, "tick", None)
    if tick_fn is Behaviour.tick:
        return _leaf
    if tick_fn is RaceBehaviour.tick:
        return _race_leaf
    if tick_fn is Decorator.tick and issubclass(cls, Decorator) and cls.stop is Decorator.stop:
        return _decorator
    if tick_fn is Selector.tick and cls.stop is Selector.stop:
        return _selector
    if tick_fn is Sequence.tick and cls.stop is Sequence.stop:
        return _sequence
    return None


def known(root: Behaviour) -> bool:
    """Whether every node under ``root`` is of a class :func:`tick` re-states (and none has a
    ``tick`` of its own set on the instance)."""
    for node in root.iterate():
        cls = type(node)
        if "tick" in vars(node) or "stop" in vars(node):
            return False
        if cls not in _TICKS:
            fast = _fast_tick_of(cls)
            if fast is None:
                return False
            _TICKS[cls] = fast
            _STOPS[cls] = _stop_of(cls)
    return True


def tick(root: Behaviour, visited: Visited) -> None:
    """Tick ``root`` as ``for node in root.tick(): ...`` does, appending to ``visited`` each node
    that loop would see. Only for a tree :func:`known` said yes to."""
    _TICKS.get(type(root), _generic)(root, visited)


def debug_logging() -> bool:
    """py_trees logs its debug lines (each tick's, each stop's): tick py_trees' way then."""
    return py_trees.logging.level == py_trees.logging.Level.DEBUG


def _source_hash(*fns: Callable) -> str:
    return hashlib.sha256("".join(inspect.getsource(f) for f in fns).encode()).hexdigest()[:16]


#: the py_trees functions re-stated here, as this module was written against (py_trees 2.6.0)
PY_TREES_TICKS = (Behaviour.tick, Behaviour.stop, Decorator.tick, Decorator.stop, Selector.tick,
                  Selector.stop, Sequence.tick, Sequence.stop, py_trees.composites.Composite.stop)


def py_trees_ticks_hash() -> str:
    """A hash of :data:`PY_TREES_TICKS`' source: a test pins it, so a py_trees upgrade that
    changes one of them fails until this module is compared with it again."""
    return _source_hash(*PY_TREES_TICKS)
