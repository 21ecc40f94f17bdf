"""CPU of the real service's tick (``Service._tick``) on the every-frame city tree, camera frames and all.

    .venv/bin/python bench/service_loop.py [--seconds 40] [--recording /tmp/svc-loop.pkl] [--parts] [--leaves]

bench/service_tick.py replays the default city tree (no camera) through a stand-in of the tick
(py_trees' own BehaviourTree, the inputs set through a blackboard client). This one runs what the
service process runs each tick, in-process and without a network:

1. Record (or load ``--recording``, so that two trees replay the same stream): a city run in
   lockstep (sim.engine.Simulation, seed 0, the camera on) driven by the tree with the camera
   leaves on every frame (bench/sim.py's ``traffic_trees()``), every sample through its CDR codec
   as the service decodes it, each tick's inputs and decision kept.
2. Replay: a real ``racetree.service.Service`` on that tree (profile ``sim``, a Zenoh peer session
   that connects nowhere and scouts no one, so its puts reach no one), each tick's samples handed to its
   receive callback's checks (``_on_sensor``: the scan and frame checks, the inbox), its clock
   sample received, then ``Runner._timed_tick`` (inputs onto the blackboard, the tree, the input
   watchdog, the arbiter, the drive encoded and put, latency and tick statistics, status and
   snapshot). Every decision must be the recording's (float bits), or the bench stops.

Prints the tick's thread CPU per simulated second; ``--parts`` adds the service's parts around the
tree, ``--leaves`` each leaf's ``update`` (each timer costs a little itself). What it leaves out:
Zenoh's receive threads (the copy of each payload, ``decode``), which bench/sim.py's run counts in
the service process. To compare two trees, run it from each (PYTHONPATH and cwd at an exported
tree, the same ``--recording``), alternating.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path.cwd() if (Path.cwd() / "racetree").is_dir() else Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridges.cdr import IMAGE, ODOMETRY, SCAN  # noqa: E402

TICK_S = 0.02  # the sim profile's 50 Hz
CODECS = {"scan": SCAN, "odom": ODOMETRY, "pose": ODOMETRY, "image": IMAGE}


def every_frame_tree(directory: Path) -> Path:
    """bench/sim.py's every-frame variant of trees/city_driving.yaml (its module is loaded by path:
    the name ``sim`` is the simulator's package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_sim", ROOT / "bench" / "sim.py")
    bench_sim = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_sim)
    return bench_sim.traffic_trees(directory)["traffic, every frame"]


def decision_key(d) -> tuple:
    return (d.speed.hex(), d.steering_angle.hex(), d.priority, d.reason, d.source)


def record(tree: Path, seconds: float) -> list[dict]:
    """Each tick: its time, the decoded samples the service's inbox hands it, the goals, the decision."""
    import py_trees

    from bench.service_tick import lockstep_inputs
    from racetree.arbiter import Arbiter
    from racetree.clock import SimClock
    from racetree.loader import load
    from racetree.service import Tree, input_writer
    from sim.cli import mission_goals
    from sim.engine import SimConfig, Simulation
    from sim.world import load_world, resolve_world

    world = load_world(resolve_world("city"))
    goals = mission_goals(world, list(world.goals), SimConfig.goal_tolerance)
    sim = Simulation(world, SimConfig(seed=0, camera_enabled=True, goals=tuple(goals)))
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    arbiter = Arbiter(clock)
    bt = Tree(load(tree).build())
    writer = input_writer()
    bt.setup(timeout=300.0, clock=clock, arbiter=arbiter, events=None, profile=None)
    ticks = []
    for k, t, inputs in lockstep_inputs(sim, seconds, CODECS):
        clock.set(t)
        for channel, value in inputs.items():
            writer.set(f"/sensors/{channel}", value)
            writer.set(f"/sensors/{channel}_received", t)
        if k == 0:
            writer.set("/mission/goals", list(goals))
            writer.set("/mission/goals_version", 1)
        bt.tick()
        d = arbiter.decide()
        sim.command(d.speed, d.steering_angle, at=t)
        ticks.append({"t": t, "inputs": inputs, "goals": goals if k == 0 else None, "decision": decision_key(d)})
    bt.shutdown()
    py_trees.blackboard.Blackboard.clear()
    rep = sim.report(0.0)
    print(f"recorded {len(ticks)} ticks ({seconds:g} s, seed 0, camera on): legs {rep['legs_completed']}/"
          f"{rep['legs_total']}", flush=True)
    return ticks


def _timer(acc: dict, label: str, fn):
    def timed(*a, **kw):
        t0 = time.thread_time()
        try:
            return fn(*a, **kw)
        finally:
            acc[label] = acc.get(label, 0.0) + time.thread_time() - t0
    return timed


def replay(tree: Path, ticks: list[dict], parts: bool, leaves: bool,
           snapshots: list | None = None) -> tuple[float, dict, dict]:
    """(thread CPU s of the ticks, the parts' CPU s, the leaves' CPU s); each snapshot the service
    publishes on racetree/tree appended to ``snapshots`` (with its tick) if given."""
    from racetree.loader import load
    from racetree.profile import load_profile
    from racetree.service import Service

    svc = Service(load(tree), load_profile("sim"), connect=[], listen=[], mode="peer")
    svc.state = "running"
    if snapshots is not None:
        publish = svc._publish_tree
        svc._publish_tree = lambda text: (snapshots.append((svc.runner.stats.count, text)), publish(text))
    part_cpu: dict[str, float] = {}
    leaf_cpu: dict[str, float] = {}
    if parts:
        for name in ("_apply_inputs", "_guard_inputs", "_send", "_summary"):
            setattr(svc, name, _timer(part_cpu, name, getattr(svc, name)))
        svc.tree.tick = _timer(part_cpu, "tree.tick", svc.tree.tick)
        svc.arbiter.decide = _timer(part_cpu, "arbiter.decide", svc.arbiter.decide)
        svc.snapshots.after_tick = _timer(part_cpu, "snapshots.after_tick", svc.snapshots.after_tick)
        svc.latency.used = _timer(part_cpu, "latency.used", svc.latency.used)
    if leaves:
        for node in svc.tree.root.iterate():
            if not node.children:
                node.update = _timer(leaf_cpu, node.name, node.update)
    gc.collect()
    cpu = 0.0
    try:
        for k, tick in enumerate(ticks):
            if tick["goals"] is not None:
                svc._on_goal_message(json.dumps({"goals": [list(g) for g in tick["goals"]], "mode": "replace"}).encode())
            for channel, value in tick["inputs"].items():
                svc._on_sensor(channel, value)
            svc.clock.receive(tick["t"])
            svc.clock.advance(float("-inf"), timeout=1.0)
            t0 = time.thread_time()
            svc.runner._timed_tick()
            cpu += time.thread_time() - t0
            if decision_key(svc.decision) != tick["decision"]:
                raise SystemExit(f"tick {k} (t={tick['t']:.2f}): the service decided {decision_key(svc.decision)}, "
                                 f"the recording {tick['decision']}")
    finally:
        svc.shutdown()
    return cpu, part_cpu, leaf_cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="simulated seconds recorded (0.9 GB of frames at 40)")
    ap.add_argument("--recording", type=Path, help="load this recording, or save the new one there")
    ap.add_argument("--parts", action="store_true", help="the service's parts around the tree")
    ap.add_argument("--leaves", action="store_true", help="each leaf's update")
    ap.add_argument("--snapshots", type=Path, help="write the tree snapshots the service published (racetree/tree), "
                    "one a line with its tick, to compare two trees' streams")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT, prefix=".service-loop-") as tmp:  # the tree's ../maps resolve
        tree = every_frame_tree(Path(tmp))
        if args.recording is not None and args.recording.exists():
            ticks = pickle.loads(args.recording.read_bytes())
        else:
            ticks = record(tree, args.seconds)
            if args.recording is not None:
                args.recording.write_bytes(pickle.dumps(ticks))
        load0 = os.getloadavg()[0]
        snaps: list | None = [] if args.snapshots is not None else None
        cpu, part_cpu, leaf_cpu = replay(tree, ticks, args.parts, args.leaves, snaps)
    if snaps is not None:
        args.snapshots.write_text("".join(f"{k} {text}\n" for k, text in snaps))
        print(f"{len(snaps)} snapshots written to {args.snapshots}")
    sim_s = len(ticks) * TICK_S
    print(f"{len(ticks)} ticks, every decision the recording's; load {load0:.1f}-{os.getloadavg()[0]:.1f}, "
          f"{time.strftime('%H:%M', time.gmtime())} UTC")
    print(f"service tick (Runner._timed_tick), thread CPU: {1e3 * cpu / sim_s:.1f} ms per simulated second")
    for title, acc in (("parts", part_cpu), ("leaves' updates", leaf_cpu)):
        if acc:
            print(f"  {title}, ms per simulated second:")
            for name, s in sorted(acc.items(), key=lambda kv: -kv[1]):
                print(f"    {name:<28}{1e3 * s / sim_s:8.2f}")
            if title != "parts":
                print(f"    {'(sum)':<28}{1e3 * sum(acc.values()) / sim_s:8.2f}")


if __name__ == "__main__":
    main()
