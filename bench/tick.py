"""Per-tick cost of a loader-built tree vs the same tree built by hand, and goal latency over Zenoh.

    .venv/bin/python bench/tick.py [--ticks 20000] [--repeats 7]

1. The same 31-node mission-shaped tree (a reactive root over safety, traffic and mission branches
   with decorators) built twice: by racetree's YAML loader and by hand with py_trees. Both are
   ticked in the same run, interleaved over several repeats; the median per-tick time and the
   ratio loaded/hand are printed (target <= 1.05). The loaded tree is also ticked through the
   service's Runner (timing and stats per tick) to show the runner's own overhead.
2. Goal-to-blackboard latency: a real service on a loopback Zenoh router, goals put by a separate
   client session; latency is from the put to the tick that applied it (wall clock, same machine).
3. Snapshot cost (``--snapshot-seconds``, 0 skips it): the city tree (trees/city_driving.yaml) on the
   inputs of an in-process city run (bench/service_tick.py's recording: the simulator's samples
   through their CDR codecs, in lockstep), ticked twice per input, interleaved: as the service
   ticks it without snapshots, and with racetree.snapshot.TreeSnapshots attached as the service
   attaches it - the visitor on every ticked node, the change check after the tick, and on a change
   the snapshot built, JSON-encoded and put on a Zenoh publisher. Both trees must decide alike.
   Prints the mean and median tick (CPU of the tick's thread) and the ratio with/without.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import py_trees
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from behaviors.common import ConstantDrive, HaveGoals, Stop  # noqa: E402
from behaviors.decorators import Timeout  # noqa: E402
from racetree.arbiter import Arbiter  # noqa: E402
from racetree.clock import SimClock  # noqa: E402
from racetree.loader import load  # noqa: E402
from racetree.runner import Runner  # noqa: E402

BRANCHES = 6


def tree_yaml() -> str:
    """The benchmark tree as a tree file (what a user would write)."""
    branches = [{
        "type": "Sequence", "name": f"Branch {i}", "memory": False, "children": [
            {"type": "Inverter", "name": f"Not goals {i}", "child": {"type": "HaveGoals", "name": f"Goals {i}"}},
            {"type": "Timeout", "name": f"Limit {i}", "duration": 100.0,
             "child": {"type": "ConstantDrive", "name": f"Drive {i}", "speed": 1.0}},
            {"type": "Failure", "name": f"Fail {i}"},
        ]} for i in range(BRANCHES)]
    root = {"type": "Selector", "name": "Root", "memory": False,
            "children": [*branches, {"type": "Stop", "name": "Idle", "priority": "idle"}]}
    return yaml.safe_dump({"name": "bench", "root": root}, sort_keys=False)


def hand_built() -> py_trees.behaviour.Behaviour:
    root = py_trees.composites.Selector(name="Root", memory=False)
    for i in range(BRANCHES):
        seq = py_trees.composites.Sequence(name=f"Branch {i}", memory=False)
        seq.add_children([
            py_trees.decorators.Inverter(name=f"Not goals {i}", child=HaveGoals(name=f"Goals {i}")),
            Timeout(name=f"Limit {i}", child=ConstantDrive(name=f"Drive {i}", speed=1.0), duration=100.0),
            py_trees.behaviours.Failure(name=f"Fail {i}"),
        ])
        root.add_child(seq)
    root.add_child(Stop(name="Idle", priority="idle"))
    return root


def setup_tree(root):
    clock = SimClock()
    clock.set(0.0)
    tree = py_trees.trees.BehaviourTree(root)
    tree.setup(clock=clock, arbiter=Arbiter(clock))
    return tree


def time_ticks(tick, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        tick()
    return (time.perf_counter() - t0) / n


def bench_ticks(ticks: int, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.yaml"
        path.write_text(tree_yaml())
        loaded = setup_tree(load(path).build())
    hand = setup_tree(hand_built())
    n_loaded = sum(1 for _ in loaded.root.iterate())
    n_hand = sum(1 for _ in hand.root.iterate())
    assert n_loaded == n_hand, (n_loaded, n_hand)
    runner = Runner(loaded.tick, SimClock(), period=0.02)
    res = {"hand": [], "loaded": [], "runner": []}
    for _ in range(repeats):  # interleave so machine noise hits all three alike
        res["hand"].append(time_ticks(hand.tick, ticks))
        res["loaded"].append(time_ticks(loaded.tick, ticks))
        res["runner"].append(time_ticks(runner._timed_tick, ticks))
    med = {k: statistics.median(v) * 1e6 for k, v in res.items()}
    return {"nodes": n_loaded, **{f"{k}_us": round(v, 2) for k, v in med.items()},
            "loaded_over_hand": round(med["loaded"] / med["hand"], 3),
            "runner_over_hand": round(med["runner"] / med["hand"], 3)}


def bench_goal_latency(samples: int) -> dict:
    from racetree.profile import Profile
    from racetree.service import Service
    from tests.conftest import free_port, zenoh_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_session("router", listen=[endpoint])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.yaml"
        path.write_text(tree_yaml())
        spec = load(path)
    profile = Profile(name="bench", clock="wall", tick_hz=50.0)
    service = Service(spec, profile, name="bench", connect=[endpoint])
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    client = zenoh_session("client", connect=[endpoint])
    applied: dict[float, float] = {}
    done = threading.Event()

    def on_event(sample):
        event = json.loads(sample.payload.to_bytes())
        if event["type"] == "goal_accepted":
            applied[event["goals"][0][0]] = event["wall"]
            done.set()

    sub = client.declare_subscriber("racetree/events", on_event)
    time.sleep(0.5)
    lat = []
    for i in range(samples):
        done.clear()
        t0 = time.time()
        client.put("racetree/goals", json.dumps({"goals": [[float(i), 0.0]]}))
        if done.wait(2.0):
            lat.append((applied[float(i)] - t0) * 1000)
        time.sleep(random.uniform(0.0, 0.02))  # land at a random phase of the 20 ms tick
    sub.undeclare()
    client.close()
    service.stop()
    thread.join(5)
    router.close()
    lat.sort()
    return {"samples": len(lat), "tick_hz": 50, "median_ms": round(statistics.median(lat), 2),
            "p99_ms": round(lat[int(0.99 * (len(lat) - 1))], 2), "max_ms": round(lat[-1], 2)}


def bench_snapshots(seconds: float, seed: int = 0) -> dict:
    import zenoh

    from bench.service_tick import Rig, _decision_key
    from bench.service_tick import record as record_city
    from racetree.snapshot import TreeSnapshots

    recording = record_city(None, seconds, seed)
    plain, snapped = Rig(None), Rig(None)
    snaps = TreeSnapshots(snapped.tree, "bench", "city_driving")
    snapped.tree.visitors.append(snaps)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    pub = session.declare_publisher("racetree/tree", encoding=zenoh.Encoding.APPLICATION_JSON)
    times: dict[str, list[float]] = {"plain": [], "snapshots": []}
    sizes: list[int] = []

    def tick_plain(k, tick):
        t0 = time.thread_time()
        decision, _ = plain.tick(tick.t, tick.inputs, tick.goals)
        times["plain"].append(time.thread_time() - t0)
        return decision

    def tick_snapped(k, tick):  # what racetree.service.Service._tick adds: after_tick, then publish
        t0 = time.thread_time()
        decision, _ = snapped.tick(tick.t, tick.inputs, tick.goals)
        snap = snaps.after_tick(k + 1, tick.t, decision)
        if snap is not None:  # JSON text, as the service puts it
            pub.put(snap)
            sizes.append(len(snap))
        times["snapshots"].append(time.thread_time() - t0)
        return decision

    for k, tick in enumerate(recording):
        order = (tick_plain, tick_snapped) if k % 2 == 0 else (tick_snapped, tick_plain)
        out = [f(k, tick) for f in order]
        if _decision_key(out[0]) != _decision_key(out[1]):
            raise SystemExit(f"tick {k}: the tree with snapshots decided otherwise")
    pub.undeclare()
    session.close()
    mean = {k: statistics.fmean(v) * 1e6 for k, v in times.items()}
    med = {k: statistics.median(v) * 1e6 for k, v in times.items()}
    return {"ticks": len(recording), "snapshots": snaps.count, "mean_bytes": round(statistics.fmean(sizes)),
            "nodes": len(snaps.nodes), **{f"{k}_mean_us": round(v, 2) for k, v in mean.items()},
            **{f"{k}_median_us": round(v, 2) for k, v in med.items()},
            "mean_ratio": round(mean["snapshots"] / mean["plain"], 3),
            "median_ratio": round(med["snapshots"] / med["plain"], 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--goals", type=int, default=200)
    parser.add_argument("--snapshot-seconds", type=float, default=80.0,
                        help="simulated seconds of the city run for the snapshot cost (0: skip)")
    parser.add_argument("--only-snapshots", action="store_true", help="run part 3 alone")
    args = parser.parse_args()
    if args.snapshot_seconds > 0:
        s = bench_snapshots(args.snapshot_seconds)
        print(f"snapshots of the city tree ({s['nodes']} nodes), {s['ticks']} ticks, {s['snapshots']} snapshots "
              f"published (mean {s['mean_bytes']} B), CPU per tick:")
        print(f"  without snapshots       mean {s['plain_mean_us']:8.2f} us   median {s['plain_median_us']:8.2f} us")
        print(f"  with snapshots          mean {s['snapshots_mean_us']:8.2f} us   median {s['snapshots_median_us']:8.2f} us")
        print(f"  ratio                   mean {s['mean_ratio']:.3f}   median {s['median_ratio']:.3f}   (target < 1.10)")
    if args.only_snapshots:
        return
    t = bench_ticks(args.ticks, args.repeats)
    print(f"tree of {t['nodes']} nodes, median per tick over {args.repeats} x {args.ticks} ticks:")
    print(f"  hand-built py_trees     {t['hand_us']:8.2f} us")
    print(f"  loader-built            {t['loaded_us']:8.2f} us   ratio {t['loaded_over_hand']:.3f} (target <= 1.05)")
    print(f"  loader-built + Runner   {t['runner_us']:8.2f} us   ratio {t['runner_over_hand']:.3f}")
    g = bench_goal_latency(args.goals)
    print(f"goal put -> applied on the blackboard, {g['samples']} goals, service ticking at {g['tick_hz']} Hz:")
    print(f"  median {g['median_ms']:.2f} ms   p99 {g['p99_ms']:.2f} ms   max {g['max_ms']:.2f} ms")


if __name__ == "__main__":
    main()
