"""CPU per service tick of the city mission tree: the current behaviours and skills against a frozen baseline.

    .venv/bin/python bench/service_tick.py [--seconds 80] [--repeats 3] [--baseline-rev a9545e3] [--leaves]

The service shares the machine's two cores with the simulator, so its tick is on the critical path
of the simulator's real-time factor. This measures that tick without Zenoh:

1. Record: a city run in-process (sim.engine.Simulation on the city world, camera off: the city
   tree reads no image) in lockstep with the service's tick, exactly as sim/node.py feeds it: the
   samples due up to t, then a tick at t whose drive command reaches the car at t. Every sample goes
   through its CDR codec, so the tree sees what the service decodes (float32 ranges, read-only views).
   The tree driving the recording is the baseline.
2. Replay the recorded inputs into two trees built by racetree.loader.load from
   trees/city_driving.yaml: ``baseline`` (behaviors.base/common/navigation/safety and
   skills.trajectory/pure_pursuit/safety, and skills.pedestrians, behaviors.pedestrians and
   behaviors.recovery where the revision has them, as of git revision ``--baseline-rev``, loaded
   from git into modules of their own, their sources written under /tmp/racetree-frozen/<commit>
   so numba can compile and cache their kernels) and ``current`` (the working tree). Each tick, both are fed, ticked
   and decided, interleaved, each on a blackboard of its own; ``baseline`` ticks through py_trees' own
   BehaviourTree, ``current`` through racetree.service.Tree (its generator-free tick, racetree.ticking). A tick's time is what the service's
   ``_tick`` spends on it: the blackboard writes of the inputs, ``tree.tick()`` and
   ``arbiter.decide()``.
3. Proof: every tick, both trees' drive decisions (float bits via ``float.hex``), the arbiter's live
   proposals, every node's status, feedback message and current child and the whole blackboard must be identical;
   the baseline must also reproduce the recording's decisions. Any difference stops the bench.

Prints the median tick (over all ticks, and over the ticks each leaf's proposal won), per variant,
and the ratio current/baseline; with ``--leaves`` also each leaf's ``update`` in thread CPU ms per
simulated second (the median over the replays).
"""

from __future__ import annotations

import argparse
import gc
import statistics
import subprocess
import sys
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import py_trees

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridges.cdr import ODOMETRY, SCAN  # noqa: E402
from racetree.arbiter import Arbiter, Decision  # noqa: E402
from racetree.clock import SimClock  # noqa: E402
from racetree.loader import load  # noqa: E402
from racetree.service import Tree, input_writer  # noqa: E402
from sim.cli import mission_goals  # noqa: E402
from sim.engine import SimConfig, Simulation  # noqa: E402
from sim.world import load_world, resolve_world  # noqa: E402

TREE = ROOT / "trees" / "city_driving.yaml"
TICK_S = 0.02  # the sim profile's 50 Hz
CODECS = {"scan": SCAN, "odom": ODOMETRY, "pose": ODOMETRY}
#: the modules the tick's CPU goes through that this bench compares, in import order
FROZEN = ("skills.trajectory", "skills.pure_pursuit", "skills.safety", "skills.pedestrians", "behaviors.base",
          "behaviors.registry", "behaviors.common", "behaviors.navigation", "behaviors.safety",
          "behaviors.pedestrians", "behaviors.recovery")
#: frozen when the revision has them (older baselines ran the current ones)
OPTIONAL = ("skills.pedestrians", "behaviors.pedestrians", "behaviors.recovery")
BASELINE_REV = "a9545e3"
FROZEN_DIR = Path("/tmp/racetree-frozen")  # the baseline's sources, one directory per commit  # the last commit before the tick was made cheaper


# --- the baseline, loaded from git ---------------------------------------------------------------
def frozen_registry(rev: str) -> dict[str, type]:
    """The leaf registry with the FROZEN modules as of ``rev``: each module's source from ``git show``,
    executed into a fresh module while ``sys.modules`` points its imports at the other frozen ones;
    the real modules are put back afterwards. Modules outside FROZEN are shared."""
    from behaviors.registry import default_registry

    registry = default_registry()
    saved = {name: sys.modules.get(name) for name in FROZEN}
    frozen: dict[str, types.ModuleType] = {}
    try:
        sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True,
                             text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"no git revision {rev}: {exc}") from None
    try:
        for name in FROZEN:
            path = name.replace(".", "/") + ".py"
            try:
                src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True, capture_output=True,
                                     text=True).stdout
            except (OSError, subprocess.CalledProcessError) as exc:
                if name in OPTIONAL:  # not yet a module of its own at that revision: shared
                    continue
                raise SystemExit(f"cannot read {path} at git revision {rev}: {exc}") from None
            mod = types.ModuleType(name)
            # a real file, so numba can cache the revision's kernels (keyed on the commit)
            file = FROZEN_DIR / sha / path
            file.parent.mkdir(parents=True, exist_ok=True)
            if not file.exists() or file.read_text() != src:
                file.write_text(src)
            mod.__file__ = str(file)
            sys.modules[name] = mod
            exec(compile(src, mod.__file__, "exec"), mod.__dict__)  # noqa: S102 - our own source, from git
            frozen[name] = mod
    finally:
        for name, mod in saved.items():
            if mod is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = mod
    old = frozen["behaviors.registry"]._LEAVES
    return {**registry, **old}


# --- one service-like tick without Zenoh -------------------------------------------------------------
class Rig:
    """A loaded tree with the service's clock, arbiter and input writer, on a blackboard of its own.

    py_trees' blackboard is one class-level dict; each rig keeps its own and puts it in place while
    it ticks, so two trees can run side by side in one process."""

    def __init__(self, registry: dict[str, type] | None, leaves: bool = False,
                 tree_class: type = py_trees.trees.BehaviourTree):
        self.storage: dict = {}
        py_trees.blackboard.Blackboard.storage = self.storage
        self.clock = SimClock()
        self.clock.set(0.0)
        self.arbiter = Arbiter(self.clock)  # the sim profile's limits are the defaults
        self.tree = tree_class(load(TREE, registry).build())
        self.writer = input_writer()
        self.tree.setup(timeout=300.0, clock=self.clock, arbiter=self.arbiter, events=None, profile=None)
        self.goals_version = 0
        self.leaf_cpu: dict[str, float] = {}  # leaf name -> thread CPU s in its update, with ``leaves``
        if leaves:
            for node in self.tree.root.iterate():
                if not node.children:
                    node.update = self._timed(node.update, node.name)

    def _timed(self, update, name: str):
        def timed():
            t0 = time.thread_time()
            try:
                return update()
            finally:
                self.leaf_cpu[name] = self.leaf_cpu.get(name, 0.0) + time.thread_time() - t0
        return timed

    def tick(self, t: float, inputs: dict, goals: list | None) -> tuple[Decision, float]:
        """One tick at time t: (the decision, seconds of CPU the service's tick spent)."""
        py_trees.blackboard.Blackboard.storage = self.storage
        self.clock.set(t)
        t0 = time.perf_counter()
        for channel, value in inputs.items():  # racetree.service.Service._apply_inputs
            self.writer.set(f"/sensors/{channel}", value)
            self.writer.set(f"/sensors/{channel}_received", t)
        if goals is not None:
            self.goals_version += 1
            self.writer.set("/mission/goals", list(goals))
            self.writer.set("/mission/goals_version", self.goals_version)
        self.tree.tick()
        decision = self.arbiter.decide()
        return decision, time.perf_counter() - t0

    def fingerprint(self) -> tuple:
        """Everything a tick leaves behind that the next tick or the service reads."""
        board = tuple((k, _value_key(v)) for k, v in sorted(self.storage.items()))
        nodes = tuple((n.name, n.status.value, n.feedback_message, getattr(getattr(n, "current_child", None), "name", None))
                      for n in self.tree.root.iterate())
        props = tuple(sorted((p.source, p.speed.hex(), p.steering_angle.hex(), p.priority, p.reason, p.stamp.hex())
                             for p in self.arbiter._latest.values()))
        return board, nodes, props


def _value_key(v):
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, float):
        return ("float", v.hex())
    return ("value", repr(v))


def _decision_key(d: Decision) -> tuple:
    return (d.speed.hex(), d.steering_angle.hex(), d.priority, d.reason, d.source)


# --- recording ------------------------------------------------------------------------------------
def lockstep_inputs(sim, seconds: float, codecs: dict = CODECS):
    """``(k, t, inputs)`` for each 50 Hz tick of a new ``sim`` (started here): the newest sample of
    each channel since the last tick, decoded from its CDR bytes as the service's inbox hands it.
    The caller commands the car before asking for the next tick."""
    samples = sim.start()
    for k in range(int(round(seconds / TICK_S))):
        t = round(k * TICK_S, 9)
        if k:
            samples = sim.advance(t)
        inputs = {}
        for smp in samples:  # the newest of each channel wins, as in the inbox
            codec = codecs.get(smp.channel)
            inputs[smp.channel] = codec.decode(codec.encode(smp.value)) if codec else smp.value
        yield k, t, inputs


@dataclass
class Tick:
    t: float
    inputs: dict  # channel -> decoded value, what the service's inbox hands this tick
    goals: list | None  # a goal message taken at this tick
    decision: tuple  # what the recording's tree decided (_decision_key)


def record(registry: dict[str, type], seconds: float, seed: int) -> list[Tick]:
    world = load_world(resolve_world("city"))
    goals = mission_goals(world, list(world.goals), SimConfig.goal_tolerance)
    sim = Simulation(world, SimConfig(seed=seed, camera_enabled=False, goals=tuple(goals)))
    rig = Rig(registry)
    ticks: list[Tick] = []
    n = int(round(seconds / TICK_S))
    for k, t, inputs in lockstep_inputs(sim, seconds):
        decision, _ = rig.tick(t, inputs, goals if k == 0 else None)
        sim.command(decision.speed, decision.steering_angle, at=t)
        ticks.append(Tick(t, inputs, goals if k == 0 else None, _decision_key(decision)))
    rep = sim.report(0.0)
    print(f"recorded {n} ticks ({seconds:g} s simulated, seed {seed}): legs {rep['legs_completed']}/"
          f"{rep['legs_total']}, collisions {rep['infractions']['collisions']}", flush=True)
    return ticks


# --- replay ---------------------------------------------------------------------------------------
def replay(recording: list[Tick], baseline: dict[str, type], current: dict[str, type] | None,
           leaves: bool = False) -> dict:
    rigs = {"baseline": Rig(baseline, leaves), "current": Rig(current, leaves, Tree)}
    times: dict[str, list[float]] = {name: [] for name in rigs}
    winners: list[str] = []
    gc.collect()
    for k, tick in enumerate(recording):
        order = ("baseline", "current") if k % 2 == 0 else ("current", "baseline")
        out = {}
        for name in order:
            decision, dt = rigs[name].tick(tick.t, tick.inputs, tick.goals)
            times[name].append(dt)
            out[name] = (_decision_key(decision), rigs[name].fingerprint())
        if out["baseline"][0] != tick.decision:
            raise SystemExit(f"tick {k} (t={tick.t:.2f}): the baseline does not reproduce the recording: "
                             f"{out['baseline'][0]} != {tick.decision}")
        if out["current"] != out["baseline"]:
            b, c = out["baseline"], out["current"]
            what = "decision" if b[0] != c[0] else ("blackboard", "node states", "proposals")[
                next(i for i in range(3) if b[1][i] != c[1][i])]
            raise SystemExit(f"tick {k} (t={tick.t:.2f}): current differs from baseline in its {what}:\n"
                             f"  baseline {b[0]}\n  current  {c[0]}")
        winners.append(tick.decision[4])
    return {"times": times, "winners": winners, "leaves": {name: rig.leaf_cpu for name, rig in rigs.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=80.0, help="simulated seconds (the mission takes ~77)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="replays of the recording (fresh trees each)")
    parser.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision of the baseline modules")
    parser.add_argument("--leaves", action="store_true",
                        help="also time each leaf's update (thread CPU), per simulated second")
    args = parser.parse_args()
    baseline = frozen_registry(args.baseline_rev)
    recording = record(baseline, args.seconds, args.seed)
    per_tick: dict[str, list[list[float]]] = {"baseline": [], "current": []}
    winners: list[str] = []
    leaf_runs: dict[str, list[dict[str, float]]] = {"baseline": [], "current": []}
    for _ in range(args.repeats):
        res = replay(recording, baseline, None, args.leaves)
        for name, cpu in res["leaves"].items():
            leaf_runs[name].append(cpu)
        for name, ts in res["times"].items():
            per_tick[name].append(ts)
        winners = res["winners"]
    # per tick, the median over the repeats (machine noise), then medians over ticks
    med = {name: [statistics.median(col) * 1e6 for col in zip(*runs, strict=True)] for name, runs in per_tick.items()}
    n = len(recording)
    print(f"identical: {args.repeats} x {n} ticks, every decision (float bits), proposal, node status and "
          f"feedback, and the whole blackboard, baseline {args.baseline_rev} vs current")
    print(f"median service tick (input writes + tree.tick + arbiter.decide), us, median of {args.repeats} "
          f"replays per tick:")
    print(f"  {'ticks':<28}{'n':>6}{'baseline':>11}{'current':>11}{'ratio':>8}")
    groups = {"all": list(range(n))}
    for source in sorted(set(winners)):
        groups[f"won by {source}"] = [i for i, w in enumerate(winners) if w == source]
    for label, idx in groups.items():
        b = statistics.median(med["baseline"][i] for i in idx)
        c = statistics.median(med["current"][i] for i in idx)
        print(f"  {label:<28}{len(idx):>6}{b:>11.1f}{c:>11.1f}{c / b:>8.3f}")
    tb, tc = sum(med["baseline"]), sum(med["current"])
    print(f"  total CPU over the run: baseline {tb / 1e6:.3f} s, current {tc / 1e6:.3f} s, ratio {tc / tb:.3f}")
    if args.leaves:
        sim_s = n * TICK_S
        print(f"each leaf's update, thread CPU ms per simulated second, median of {args.repeats} replays:")
        print(f"  {'leaf':<28}{'baseline':>11}{'current':>11}{'ratio':>8}")
        names = sorted(leaf_runs["baseline"][0], key=lambda k: -leaf_runs["baseline"][0][k])
        for leaf in names:
            b = statistics.median(r.get(leaf, 0.0) for r in leaf_runs["baseline"]) * 1e3 / sim_s
            c = statistics.median(r.get(leaf, 0.0) for r in leaf_runs["current"]) * 1e3 / sim_s
            print(f"  {leaf:<28}{b:>11.2f}{c:>11.2f}{c / b if b else float('nan'):>8.3f}")


if __name__ == "__main__":
    main()
