"""Where the every-frame city run's wall time stalls: a timeline of both processes.

    .venv/bin/python bench/sim_timeline.py [--seconds 20] [--out DIR]
    .venv/bin/python bench/sim_timeline.py --analyse DIR

Runs bench/sim.py's ``breakdown_rtf`` with the traffic leaves on every frame and stamps, with
``time.perf_counter`` (CLOCK_MONOTONIC: one clock for both processes), in the node: each clock
queued and actually put, each drive's arrival, each tick, each frame's render and encode, every
put; in the service: each clock received, each tick's start and end, its drive put. The stamps go
to DIR/node.txt and DIR/svc.txt (``event arg time`` lines). Then every interval the service sat
idle between two ticks is laid over the path of the clock it waited for, segment by segment: what
kept the service waiting, in ms per tick; and the service's receive callbacks, timed by kind
(DIR/svc.txt.rx). Instrumented from outside (wrappers), so the code
measured is the tree's own.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
pc = time.perf_counter


def service_main(argv: list[str]) -> int:
    """``racetree`` with its runner, clock and drive put stamped into $RT_TRACE_SVC."""
    import racetree.clock as clock
    import racetree.runner as runner
    import racetree.service as service
    from racetree.cli import main

    lines: list[str] = []  # list.append is atomic: the clock stamps come on Zenoh's thread

    def stamp(name, inner, key):
        def wrapper(self, *a):
            lines.append(f"{name}0 {key(self, *a)} {pc()}")
            r = inner(self, *a)
            lines.append(f"{name}1 {key(self, *a)} {pc()}")
            return r
        return wrapper

    tick_of = lambda self, *a: round(self.clock.now() * 50)  # noqa: E731
    clock.SimClock.receive = stamp("recv", clock.SimClock.receive, lambda self, t: round(t * 50))
    runner.Runner._timed_tick = stamp("tick", runner.Runner._timed_tick, tick_of)
    service.Service._send = stamp("send", service.Service._send, tick_of)
    import bridges.keystyle as keystyle
    in_order = keystyle.in_order
    rx: list[str] = []

    def stamped_in_order(on_payload):
        def timed(payload):
            t0 = pc()
            on_payload(payload)
            rx.append(f"{len(payload)} {t0} {pc()}")
        return in_order(timed)
    keystyle.in_order = stamped_in_order
    sys.argv = ["racetree", *argv]
    try:
        return main()
    finally:
        Path(os.environ["RT_TRACE_SVC"]).write_text("\n".join(lines[:]) + "\n")
        Path(os.environ["RT_TRACE_SVC"] + ".rx").write_text("\n".join(rx[:]) + "\n")


def traced_run(seconds: float, out: Path) -> dict:
    import sim.node as node_mod
    from bridges.cdr import DRIVE

    spec = importlib.util.spec_from_file_location("bench_sim", ROOT / "bench" / "sim.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    events: list[tuple] = []
    node = node_mod.SimNode
    put_clock, on_drive, encode, tick, init = node._put_clock, node._on_drive, node._encode, node.tick, node.__init__

    def _put_clock(self, k, t_k):
        events.append(("clock_q", k, pc()))
        put_clock(self, k, t_k)

    def _on_drive(self, payload):
        events.append(("drive_in", payload, pc()))
        on_drive(self, payload)

    def _encode(self, smp, d=None):
        events.append(("enc0", smp.channel, pc()))
        r = encode(self, smp, d)
        events.append(("enc1", smp.channel, pc()))
        return r

    def _tick(self):
        events.append(("ntick0", self.stats.ticks, pc()))
        tick(self)

    class Stamped:
        def __init__(self, pub, channel):
            self.pub, self.channel = pub, channel

        def put(self, payload, **kw):
            events.append(("put0", self.channel, pc()))
            self.pub.put(payload, **kw)
            events.append(("put1", self.channel, pc()))

        def __getattr__(self, name):
            return getattr(self.pub, name)

    def _init(self, sim, *a, **kw):
        init(self, sim, *a, **kw)
        render = sim.camera.render

        def stamped_render(*a, **kw):
            events.append(("rend0", "-", pc()))
            r = render(*a, **kw)
            events.append(("rend1", "-", pc()))
            return r
        sim.camera.render = stamped_render
        self._pubs = {ch: Stamped(p, ch) for ch, p in self._pubs.items()}

    node._put_clock, node._on_drive, node._encode, node.tick, node.__init__ = \
        _put_clock, _on_drive, _encode, _tick, _init
    popen = subprocess.Popen

    class Popen(popen):  # the service through service_main
        def __init__(self, cmd, *a, **kw):
            if cmd[1:3] == ["-m", "racetree"]:
                cmd = [cmd[0], __file__, "--service", *cmd[3:]]
                kw["env"] = dict(os.environ, RT_TRACE_SVC=str(out / "svc.txt"))
            super().__init__(cmd, *a, **kw)
    subprocess.Popen = Popen
    try:
        with tempfile.TemporaryDirectory() as tmp:
            r = bench.breakdown_rtf(seconds, tree=bench.traffic_trees(Path(tmp))["traffic, every frame"])
    finally:
        subprocess.Popen = popen
        node._put_clock, node._on_drive, node._encode, node.tick, node.__init__ = \
            put_clock, on_drive, encode, tick, init
    with open(out / "node.txt", "w") as f:
        for name, arg, t in events:
            if name == "drive_in":
                arg = round(DRIVE.decode(arg).stamp * 50)
            f.write(f"{name} {arg} {t}\n")
    return r


def analyse(out: Path) -> dict[str, float]:
    """The service's idle time between ticks, laid over its clock's path: ms per tick by segment."""
    node, svc = defaultdict(dict), defaultdict(dict)
    puts = 0
    for line in (out / "node.txt").read_text().splitlines():
        name, arg, t = line.split()
        t = float(t)
        if name == "clock_q":
            node[int(arg)]["queued"] = t
        elif name == "put1" and arg == "clock":
            node[puts]["put"] = t  # no faults: the k-th clock put is tick k's
            puts += 1
        elif name == "drive_in":
            node[int(arg)].setdefault("drive", t)
    for line in (out / "svc.txt").read_text().splitlines():
        name, arg, t = line.split()
        svc[int(arg)].setdefault(name, float(t))
    ticks = [n for n in range(30, max(svc) - 5) if {"recv0", "tick0"} <= svc[n].keys() and "tick1" in svc[n - 1]
             and {"queued", "put"} <= node[n].keys() and "drive" in node[n - 3] and "send1" in svc[n - 3]]
    share: dict[str, float] = defaultdict(float)
    for n in ticks:
        free, start = svc[n - 1]["tick1"], svc[n]["tick0"]
        share["idle"] += max(0.0, start - free)
        path = [("drive n-3 in transit", svc[n - 3]["send1"], node[n - 3]["drive"]),
                ("node: drive n-3 -> clock n queued", node[n - 3]["drive"], node[n]["queued"]),
                ("clock n held behind a frame", node[n]["queued"], node[n]["put"]),
                ("clock put -> received", node[n]["put"], svc[n]["recv0"]),
                ("received -> tick", svc[n]["recv0"], start)]
        for name, a, b in path:
            share[name] += max(0.0, min(b, start) - max(a, free))
    return {k: round(1000 * v / len(ticks), 3) for k, v in share.items()}


def rx_callbacks(out: Path) -> dict[str, list[float]]:
    """The service's receive callbacks (decode and store, after ``to_bytes``), by kind: count and
    the median and 90th percentile in ms. They run one after another on the thread that then
    hands the service its clock, so a tick's samples delay its clock."""
    by: dict[str, list[float]] = defaultdict(list)
    path = out / "svc.txt.rx"
    if not path.exists():
        return {}
    for line in path.read_text().split("\n"):
        if line:
            n, t0, t1 = line.split()
            kind = "frame" if int(n) > 100_000 else "scan" if int(n) > 2000 else f"{n} B"
            by[kind].append(float(t1) - float(t0))
    return {k: [len(v), round(1000 * sorted(v)[len(v) // 2], 3), round(1000 * sorted(v)[len(v) * 9 // 10], 3)]
            for k, v in sorted(by.items())}


def main() -> int:
    if sys.argv[1:2] == ["--service"]:
        return service_main(sys.argv[2:])
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=ROOT / ".sim_timeline")
    ap.add_argument("--analyse", type=Path, metavar="DIR", help="only analyse a timeline written before")
    args = ap.parse_args()
    if args.analyse is None:
        sys.path.insert(0, str(ROOT))
        import cv2

        cv2.setNumThreads(1)  # as the simulator's process runs (sim/cli.py)
        args.out.mkdir(parents=True, exist_ok=True)
        load = os.getloadavg()[0]
        r = traced_run(args.seconds, args.out)
        print(json.dumps({"utc": time.strftime("%H:%M:%S", time.gmtime()), "load": [load, os.getloadavg()[0]],
                          **{k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}}))
    print("service idle per tick, ms, by what its clock was doing:",
          json.dumps(analyse(args.analyse or args.out)))
    print("service receive callbacks [count, median ms, p90 ms]:", json.dumps(rx_callbacks(args.analyse or args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
