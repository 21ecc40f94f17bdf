"""The simulator process's CPU by thread and by part, in the every-frame city run.

    .venv/bin/python bench/sim_threads.py [--seconds 20] [--parts] [--out runs.jsonl] [--label NAME]

Runs ``bench/sim.py``'s ``breakdown_rtf`` with the traffic leaves on every camera frame (the real
service in its own process, the node in this one) and reads, between the end of the first tick
and the last, each thread's CPU time and context switches from /proc (Linux): the main thread
(physics, LiDAR, the lockstep, most puts), the camera worker (render, frame encode, the puts it
flushes), Zenoh's threads (rx, tx, acc, net, the shared-memory watchdogs). With ``--parts`` it
also times, with ``time.thread_time`` on the thread that runs them, the render, ``advance``,
``commit``, the encodes, each channel's puts and the waits (a wrapper costs ~1 us a call). Run it
from main's tree and a branch's alternately (PYTHONPATH and cwd there) and compare medians.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bench.sim as bench_sim  # noqa: E402
import sim.node as sim_node  # noqa: E402

TICK_S = 0.02
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def thread_stats() -> dict[int, tuple[str, float, int]]:
    """Native thread id -> (name, CPU seconds, context switches) for this process's threads."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        task = Path("/proc/self/task") / tid
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            switches = sum(int(line.split()[1]) for line in (task / "status").read_text().splitlines()
                           if "ctxt_switches" in line)
        except FileNotFoundError:  # the thread ended meanwhile
            continue
        out[int(tid)] = (name, (int(fields[11]) + int(fields[12])) / _CLK_TCK, switches)
    return out


def run(seconds: float, parts: bool) -> dict:
    state: dict = {}
    timings: dict[tuple[str, str], float] = {}

    def timed(name, fn):
        def wrapper(*a, **kw):
            c0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                where = "main" if threading.current_thread() is threading.main_thread() else "worker"
                timings[name, where] = timings.get((name, where), 0.0) + time.thread_time() - c0
        return wrapper

    class TimedPublisher:
        def __init__(self, pub, channel):
            self._pub = pub
            self.put = timed(f"put {channel}", pub.put)

        def __getattr__(self, attr):
            return getattr(self._pub, attr)

    original_init, original_tick = sim_node.SimNode.__init__, sim_node.SimNode.tick

    def init(node, sim, *a, **kw):
        original_init(node, sim, *a, **kw)
        if parts:
            node._pubs = {ch: TimedPublisher(p, ch) for ch, p in node._pubs.items()}
            sim.camera.render = timed("render", sim.camera.render)
            sim.advance = timed("advance", sim.advance)
            sim.commit = timed("commit", sim.commit)
            node._encode = timed("encode", node._encode)
            node._cond.wait = timed("wait", node._cond.wait)

    def tick(node):
        original_tick(node)
        if "t0" not in state:  # after the first tick, as breakdown_rtf counts
            state["camera"] = node._worker.submit(threading.get_native_id).result()
            state["t0"], state["sim0"] = thread_stats(), node.t
            timings.clear()
        elif node.t >= seconds - 1e-9:
            state["t1"], state["sim1"] = thread_stats(), node.t

    sim_node.SimNode.__init__, sim_node.SimNode.tick = init, tick
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tree = bench_sim.traffic_trees(Path(tmp))["traffic, every frame"]
            load = os.getloadavg()[0]
            out = bench_sim.breakdown_rtf(seconds, tree=tree)
    finally:
        sim_node.SimNode.__init__, sim_node.SimNode.tick = original_init, original_tick
    sim_s = state["sim1"] - state["sim0"]
    cpu: dict[str, float] = {}
    switches: dict[str, float] = {}
    for tid, (name, c1, s1) in state["t1"].items():
        _, c0, s0 = state["t0"].get(tid, (name, 0.0, 0))
        key = "main" if tid == os.getpid() else "camera" if tid == state["camera"] else name.rstrip("0123456789-_")
        cpu[key] = cpu.get(key, 0.0) + 1000 * (c1 - c0) / sim_s
        switches[key] = switches.get(key, 0.0) + (s1 - s0) * TICK_S / sim_s
    out["threads_cpu_ms_per_sim_s"] = {k: round(v, 1) for k, v in sorted(cpu.items(), key=lambda kv: -kv[1]) if v}
    out["context_switches_per_tick"] = {k: round(v, 2) for k, v in switches.items() if v >= 0.01}
    if parts:
        out["parts_cpu_ms_per_sim_s"] = {f"{name} ({where})": round(1000 * v / sim_s, 2)
                                         for (name, where), v in sorted(timings.items())}
    out["load"] = load
    out["utc"] = time.strftime("%H:%M:%S", time.gmtime())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--parts", action="store_true", help="also time the node's and the engine's parts")
    ap.add_argument("--out", type=Path, help="append the run as one JSON line")
    ap.add_argument("--label", default=str(ROOT))
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)  # as the simulator's process runs (sim/cli.py)
    out = run(args.seconds, args.parts)
    out["label"] = args.label
    if args.out:
        with args.out.open("a") as f:
            f.write(json.dumps(out) + "\n")
    print(f"{args.label}: x{out['rtf']:.2f}, simulator {out['sim_cpu_ms_per_sim_s']:.0f} + service "
          f"{out['service_cpu_ms_per_sim_s']:.0f} ms CPU per sim s, load {out['load']:.1f}, {out['utc']} UTC")
    print("  threads, ms per sim s:", out["threads_cpu_ms_per_sim_s"])
    print("  context switches per tick:", out["context_switches_per_tick"])
    if args.parts:
        print("  parts, ms per sim s:", out["parts_cpu_ms_per_sim_s"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
