"""Hot reload: ``racetree run --watch`` loads the tree again when its files change.

The watcher polls the running tree's files (its own and every file it includes, ``TreeSpec.files``)
every 0.1 s by size, mtime and inode: the standard library, no inotify binding, and it sees an
editor's save-by-rename as well as a write in place. A change is loaded once the files held still
for one poll (a half-written file is not worth an error). The load runs on the watcher's thread;
only the swap runs on the runner's, between two ticks (``Service.replace_tree``).

* An edit the loader or a behaviour's constructor refuses changes nothing: the running tree goes
  on and a ``reload_rejected`` event carries the ``FILE:LINE:COL: message`` errors. The files an
  error names are watched too, so fixing a newly included file is seen.
* A good edit replaces the tree at the next tick (``tree_reloaded``, with ``took_ms`` from the
  change seen to the new tree set up). No stop is commanded in between: an edit is the same mission.
* A tree whose setup raises (a map file that does not load) is refused the same way
  (``reload_failed``); the previous tree is set up again from its last good load.

What survives a reload (and a mission switch, racetree/mission.py): the Zenoh session and its
declarations, the sensor inputs, the goals and their version (held by the service), the tick
count and statistics, and the value of every blackboard key the new tree also uses (mission
progress such as ``/mission/leg``, ``/mission/start``, ``/mission/reached``). What restarts: every
behaviour (new objects: their timers, filters and counters), proposals (withdrawn), keys only the
old tree used (removed with their blackboard clients), the tree snapshots (a new series).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from racetree.diagnostics import InputError
from racetree.loader import TreeSpec, load

POLL_S = 0.1


@dataclass(frozen=True)
class TreeSource:
    """Where a tree comes from, so it can be loaded again: its file and its ``--set`` bindings
    (relative paths among them resolved against ``args_base``, as when it was first loaded)."""

    path: Path
    args: dict[str, Any] = field(default_factory=dict)
    args_base: Path = field(default_factory=Path.cwd)

    def load(self) -> TreeSpec:
        return load(self.path, args=self.args, args_base=self.args_base)


def signature(files: Iterable[str]) -> tuple:
    """What the watcher compares: (path, size, mtime, inode) per file; None for one that is gone."""
    out = []
    for name in sorted(files):
        try:
            st = os.stat(name)
        except OSError:
            out.append((name, None))
            continue
        out.append((name, st.st_size, st.st_mtime_ns, st.st_ino))
    return tuple(out)


class Reloader:
    """Watches the running tree's files and has ``service`` swap in the tree they now describe."""

    def __init__(self, service, source: Callable[[], TreeSource], period: float = POLL_S):
        self.service = service
        self.source = source  # the running tree's source (it changes with a mission switch)
        self.period = period
        self.reloads = 0
        self.rejected = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="racetree-reload", daemon=True)

    def start(self) -> Reloader:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        spec = self.service.spec
        watched = set(spec.files)
        seen = signature(watched)
        settling: tuple | None = None
        queued: list[TreeSpec] = []  # reloads queued since the last swap seen
        latest: tuple = ()  # the files of the newest one, as loaded
        while not self._stop.wait(self.period):
            if self.service.spec is not spec:  # a reload or a mission switch went in: watch its files
                spec = self.service.spec
                watched, settling = set(spec.files), None
                # as loaded (the newest queued applies after it), so an edit made while the swap
                # waited for its tick is not taken for the baseline
                ours = next((i for i, q in enumerate(queued) if q is spec), None)
                if ours is None:  # a mission switch: what was queued is dropped at its swap
                    seen, queued = signature(watched), []
                else:
                    seen, queued = latest, queued[ours + 1:]
                continue
            now = signature(watched)
            if now == seen:
                settling = None
            elif now != settling:
                settling = now  # changed: load once it held still for one poll
            else:
                seen, settling = now, None
                loaded, more = self._reload(time.monotonic() - self.period)
                if loaded is not None:
                    queued.append(loaded[0])
                    latest = loaded[1]
                watched |= more
                seen = signature(watched) if more else seen

    def _reload(self, changed_at: float) -> tuple[tuple[TreeSpec, tuple] | None, set[str]]:
        """Load the edited tree and queue the swap: (the spec queued with its files' signature as
        loaded, or None; files an error named, to watch too)."""
        source = self.source()
        try:
            spec = source.load()
        except InputError as exc:
            self._reject("reload_rejected", source, exc)
            return None, {d.file for d in exc.diagnostics if os.path.exists(d.file)}
        loaded = signature(spec.files)
        self.service.call_between_ticks(lambda: self._swap(spec, source, changed_at))
        return (spec, loaded), set()

    def _swap(self, spec: TreeSpec, source: TreeSource, changed_at: float) -> bool:
        """Runner thread: put the new tree in, unless a mission switch came first."""
        if source is not self.source():  # this edit is of a tree that is gone
            return False
        try:
            self.service.replace_tree(spec)
        except InputError as exc:  # a behaviour's constructor refused a parameter
            self._reject("reload_rejected", source, exc)
            return False
        except Exception as exc:  # setup failed: the previous tree was set up again
            self.rejected += 1
            self.service.events.emit("reload_failed", file=str(source.path), error=f"{type(exc).__name__}: {exc}",
                                     running=self.service.spec.name)
            return False
        self.reloads += 1
        self.service.events.emit("tree_reloaded", tree=spec.name, file=str(source.path), files=spec.files,
                                 nodes=spec.node_count(), took_ms=round((time.monotonic() - changed_at) * 1000, 1))
        return False

    def _reject(self, kind: str, source: TreeSource, exc: InputError) -> None:
        self.rejected += 1
        self.service.events.emit(kind, file=str(source.path), errors=[str(d) for d in exc.diagnostics],
                                 running=self.service.spec.name)
