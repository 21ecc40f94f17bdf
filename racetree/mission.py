"""Mission switching: a put of a mission name on ``racetree/mission`` (``racetree mission NAME``)
swaps the running tree for another one from an allowed list.

The list is what ``racetree run --mission NAME=FILE`` (repeatable) names, plus the running tree
under its own name; each file is checked at start and loaded again at the switch (an edit since
is taken). Anything else is refused with a ``mission_rejected`` event saying why (unknown name,
the allowed ones; or the file's ``FILE:LINE:COL`` errors), and the running tree goes on.

A switch, between two ticks on the runner's thread (``Service.replace_tree``): the new tree is
built (a constructor error refuses the switch with nothing changed), the old tree is halted
(running leaves terminate and withdraw their proposals, the arbiter forgets the rest), that tick's
command is a stop on the drive and safety keys, the old tree's blackboard clients are unregistered
(the service's input writer and the goals stay), and the new tree is set up; it ticks from the next
tick on. ``mission_switched`` says from what to what and how long the switch took. What survives a
switch is what survives a reload (racetree/reload.py).
"""

from __future__ import annotations

import re
import time

from racetree.diagnostics import InputError
from racetree.reload import TreeSource

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def parse_missions(items: list[str]) -> dict[str, str]:
    """``["city=trees/city.yaml", ...]`` (``--mission NAME=FILE``) as ``{name: file}``; raises
    ValueError with a message for the user."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        name = name.strip()
        if not sep or not path.strip():
            raise ValueError(f"--mission takes NAME=FILE, got {item!r}")
        if not NAME.match(name):
            raise ValueError(f"mission name {name!r}: letters, digits, '_', '-' and '.' only (up to 64)")
        if name in out:
            raise ValueError(f"mission {name!r} given twice")
        out[name] = path.strip()
    return out


class Missions:
    """The allowed missions of a running service, switched by name on the ``mission`` channel."""

    def __init__(self, service, allowed: dict[str, TreeSource], current: str):
        if current not in allowed:
            raise ValueError(f"the running mission {current!r} is not among the allowed ones")
        self.service = service
        self.allowed = dict(allowed)
        self.current = current
        self.switches = 0
        self.rejected = 0
        service.bus.subscribe_raw("mission", self._on_message)

    def current_source(self) -> TreeSource:
        return self.allowed[self.current]

    # --- Zenoh thread: check the name, queue the switch ------------------------------------------
    def _on_message(self, payload: bytes) -> None:
        try:
            name = payload.decode("utf-8").strip()
        except UnicodeDecodeError:
            self._reject(repr(payload[:64]), "a mission name must be UTF-8 text")
            return
        if name not in self.allowed:
            self._reject(name[:64], f"unknown mission {name[:64]!r}; allowed: {', '.join(sorted(self.allowed))} "
                                    "(racetree run --mission NAME=FILE)")
            return
        self.service.call_between_ticks(lambda: self._switch(name, time.monotonic()))

    # --- runner thread ------------------------------------------------------------------------
    def _switch(self, name: str, asked_at: float) -> bool:
        source = self.allowed[name]
        try:
            spec = source.load()
        except InputError as exc:
            self._reject(name, f"{source.path} does not load", errors=[str(d) for d in exc.diagnostics])
            return False
        previous = self.current
        try:
            self.service.replace_tree(spec, stop_reason=f"switching mission {previous} -> {name}")
        except InputError as exc:  # the build refused it: nothing changed, no stop was sent
            self._reject(name, f"{source.path} does not build", errors=[str(d) for d in exc.diagnostics])
            return False
        except Exception as exc:  # its setup failed: the previous mission was set up again
            self.rejected += 1
            self.service.events.emit("mission_failed", mission=name, running=previous,
                                     error=f"{type(exc).__name__}: {exc}")
            return True
        self.current = name
        self.switches += 1
        self.service.events.emit("mission_switched", mission=name, previous=previous, tree=spec.name,
                                 file=str(source.path), took_ms=round((time.monotonic() - asked_at) * 1000, 1))
        return True

    def _reject(self, name: str, reason: str, **fields) -> None:
        self.rejected += 1
        self.service.events.emit("mission_rejected", mission=name, reason=reason, running=self.current, **fields)
