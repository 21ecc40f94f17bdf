"""``racetree view --tty``: the live tree as unicode in a terminal, redrawn in place (an ssh session on the car)."""

from __future__ import annotations

import sys
import threading

MARK = {"SUCCESS": "\u2714", "FAILURE": "\u2718", "RUNNING": "\u25b6", "INVALID": "\u00b7"}
ANSI = {"SUCCESS": "\x1b[32m", "FAILURE": "\x1b[31m", "RUNNING": "\x1b[34;1m", "INVALID": "\x1b[90m"}
RESET = "\x1b[0m"


def render_text(frame: dict, colour: bool = False, width: int = 120) -> str:
    """The tree of a hub frame, one node a line, with the tip and the winning command above it."""
    snap = frame.get("snapshot")
    status = frame.get("status") or {}
    if status.get("waiting_for"):
        head = f"{frame.get('service', '')}: waiting for {status['waiting_for']}: {status.get('hint', '')}"
    else:
        head = f"{frame.get('service', '')}"
    if not snap:
        return head + "\nno snapshot yet (waiting for racetree/tree)\n"
    d = snap.get("decision") or {}
    behaviours = snap["behaviours"]
    visited = set(snap.get("visited_path", []))
    tip = next((behaviours[i]["name"] for i in reversed(snap.get("visited_path", []))
                if not behaviours[i]["children"]), "-")
    lines = [f"{head}  tree {snap.get('tree', '')}  t {snap.get('time', 0):.2f} s  tick {snap.get('tick', 0)}",
             f"drive {d.get('speed', 0):+.2f} m/s {d.get('steering_angle', 0):+.3f} rad <- {d.get('source', '-')}: "
             f"{d.get('reason', '-')} (priority {d.get('priority', '-')})   tip: {tip}"]
    if status.get("stopped_for"):
        lines.append(f"stopped for: {status['stopped_for']}")
    lines.append("")

    def walk(nid: str, prefix: str, last: bool, top: bool) -> None:
        b = behaviours[nid]
        st = b["status"]
        mark = MARK.get(st, "?")
        fb = (b.get("data") or {}).get("Feedback") or ""
        branch = "" if top else ("\u2514\u2500 " if last else "\u251c\u2500 ")
        text = f"{mark} {b['name']}" + (f"  - {fb}" if fb else "")
        if colour:
            text = f"{ANSI.get(st, '')}{text}{RESET}" if nid in visited else f"\x1b[90m{text}{RESET}"
        lines.append((prefix + branch + text)[: width + (20 if colour else 0)])
        kids = [k for k in b["children"] if k in behaviours]
        for i, k in enumerate(kids):
            walk(k, prefix + ("" if top else ("   " if last else "\u2502  ")), i == len(kids) - 1, False)

    walk(snap.get("root", "1"), "", True, True)
    return "\n".join(lines) + "\n"


def run_tty(hub, service: str | None, every: float, stop: threading.Event, out=sys.stdout) -> None:
    colour = out.isatty()
    while not stop.is_set():
        services = [s["id"] for s in hub.service_list()]
        sid = service if service else (services[0] if services else None)
        frame = hub.frame(sid) if sid else {"service": "", "snapshot": None}
        text = render_text(frame, colour) if sid else "looking for a racetree service on Zenoh...\n"
        out.write(("\x1b[H\x1b[J" if colour else "") + text + ("" if colour else "\n"))
        out.flush()
        stop.wait(every)
