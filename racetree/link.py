"""The service's link to its Zenoh router: say when it is lost and when it is back.

What Zenoh 1.x (eclipse-zenoh 1.10.2) does on its own, checked with zenohd killed and restarted
under a running session, in client and in peer mode (docs/reliability.md):

* the session retries its ``connect`` endpoints for as long as it lives (``connect/retry``; the
  profile's sessions retry after 0.1 s, then at least every 0.5 s: ``profile.RECONNECT_RETRY``);
* on the new link it declares again every subscriber, publisher, queryable and liveliness token
  it holds, so ``racetree/alive/<name>`` reappears and commands flow again with nothing declared
  twice by the service;
* while no link is up, puts go nowhere (they are dropped, not queued: a stale drive command must
  never arrive late).

What it does not do is tell anyone. :class:`LinkMonitor` listens to the session's transport events
and turns "the last router or peer went away" into a ``router_lost`` event and its return into
``reconnected`` (with how long it was down). ``router_lost`` cannot leave the service while the
link is down: it is kept in the status' recent events and written to stderr (journald keeps it),
and ``reconnected`` says when the link was lost. ``reconnected`` waits (up to a second) until
the router has told the new link about the subscribers of the events key: a put made the moment
the transport opens goes nowhere, the router's declarations are not in yet.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

#: Transports to these count as the link; clients (a `racetree goal` connecting to a service that
#: is itself a router) come and go and say nothing about the service's own link.
UPSTREAM = ("router", "peer")


class LinkMonitor:
    """Counts the routers and peers the session is connected to; emits on the edges."""

    def __init__(self, session: zenoh.Session, events, heard: Callable[[], bool] = lambda: True,
                 log=sys.stderr):
        self._events = events
        self._heard = heard  # whether an event put now reaches a subscriber
        self._log = log
        self._lock = threading.Lock()
        self._up: dict[str, str] = {}  # zid -> whatami of each open upstream transport
        self.was_up = False
        self.lost_at: float | None = None  # wall time the link went down, while it is down
        self.losses = 0
        self._closed = False
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)

    def _on_event(self, event: zenoh.TransportEvent) -> None:
        whatami = str(event.transport.whatami).lower().rsplit(".", 1)[-1]
        if whatami not in UPSTREAM:
            return
        zid = str(event.transport.zid)
        opened = event.kind == zenoh.SampleKind.PUT
        with self._lock:
            if self._closed:
                return
            before = bool(self._up)
            if opened:
                self._up[zid] = whatami
            else:
                self._up.pop(zid, None)
            after = bool(self._up)
            lost = before and not after
            back = after and not before and self.was_up
            self.was_up = self.was_up or after
            down_s = None
            if lost:
                self.losses += 1
                self.lost_at = time.time()
            elif back and self.lost_at is not None:
                down_s = round(time.time() - self.lost_at, 3)
                self.lost_at = None
        if lost:
            self._say("router_lost", remote=zid, whatami=whatami, losses=self.losses,
                      reason=f"the link to {whatami} {zid} closed and no other router or peer is connected; "
                             "Zenoh retries the connect endpoints, commands go nowhere until it is back")
        elif back:
            threading.Thread(target=self._say_back, name="racetree-link", daemon=True,
                             args=({"remote": zid, "whatami": whatami, "down_s": down_s, "losses": self.losses},)).start()

    def _say_back(self, fields: dict[str, Any], wait_s: float = 1.0) -> None:
        end = time.monotonic() + wait_s
        while not self._heard() and time.monotonic() < end:
            time.sleep(0.01)
        self._say("reconnected", **fields)

    def _say(self, kind: str, **fields: Any) -> None:
        event = self._events.emit(kind, **fields)
        print(json.dumps(event, separators=(",", ":")), file=self._log, flush=True)

    @property
    def up(self) -> bool:
        with self._lock:
            return bool(self._up)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            return {"up": bool(self._up), "connected": sorted(f"{w} {z}" for z, w in self._up.items()),
                    "losses": self.losses, **({"lost_since": round(self.lost_at, 3)} if self.lost_at else {})}

    def close(self) -> None:
        """Stop listening (before the session closes, which would look like a lost link)."""
        with self._lock:
            self._closed = True
        with contextlib.suppress(Exception):  # a session already closing took it with it
            self._listener.undeclare()
