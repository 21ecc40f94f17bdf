"""py_trees' per-node overhead in the city tree: its generator tick against racetree.ticking's.

    .venv/bin/python bench/tick_fast.py [--ticks 20000] [--repeats 5]

The every-frame city tree (bench/sim.py's ``traffic_trees()``), its leaves set up as the service
sets them up, but each leaf's ``initialise`` and ``update`` replaced by a scripted status, so what
is timed is the tree's machinery alone: py_trees' composites and decorators, ``RaceBehaviour``'s
tick around ``update``, stops of preempted nodes, the snapshot visitor. The script cycles through
a driving tick (the Mission branch RUNNING on Drive to goal), a stop for a light (Traffic
preempts the Mission) and a safety stop (Safety preempts both), 50 ticks each. Three copies of
the tree: one ticked by py_trees' ``BehaviourTree.tick`` (its generators, and the walk of every node after
the tick), one by ``racetree.service.Tree`` ticking py_trees' generators (as of 04300c3: no walk),
one by ``racetree.service.Tree`` (racetree.ticking); all with a TreeSnapshots visitor, as in the
service. They are ticked in alternating blocks; every node's status must agree after every
tick. Prints the thread CPU per tick (median of the blocks), ms per simulated second at 50 Hz and
the ratio to the generator Tree.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import py_trees
from py_trees.common import Status

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.sim import traffic_trees  # noqa: E402
from racetree.arbiter import Arbiter  # noqa: E402
from racetree.clock import SimClock  # noqa: E402
from racetree.loader import load  # noqa: E402
from racetree.service import Tree, input_writer  # noqa: E402
from racetree.snapshot import TreeSnapshots  # noqa: E402

S, F, R = Status.SUCCESS, Status.FAILURE, Status.RUNNING
DRIVING = {"Localize": F, "Stuck": F, "Obstacle ahead": F, "Stop for crosswalk": F, "On a crosswalk": F,
           "Yield to pedestrian": F, "Stop for light": F, "Stop for sign": F, "Record start": S,
           "Next goal": S, "Plan route": S, "Drive to goal": R, "Wait at goal": R, "Goal done": S,
           "Mission failed": F, "All legs done": F}
SCENES = [DRIVING, {**DRIVING, "Stop for light": R}, {**DRIVING, "Obstacle ahead": S, "Safety stop": R}]


class GeneratorTree(Tree):
    """racetree.service.Tree as of 04300c3: no walk after the tick, py_trees' generators."""

    def _fast(self) -> bool:
        return False


def build(tree_path: Path, cls: type, scene: list) -> py_trees.trees.BehaviourTree:
    clock = SimClock()
    clock.set(0.0)
    bt = cls(load(tree_path).build())
    bt.setup(timeout=300.0, clock=clock, arbiter=Arbiter(clock), events=None, profile=None)
    for node in bt.root.iterate():
        if not node.children:
            node.initialise = lambda: None
            node.update = lambda name=node.name: scene[0].get(name, F)
    bt.visitors.append(TreeSnapshots(bt))
    return bt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT, prefix=".tick-fast-") as tmp:
        path = traffic_trees(Path(tmp))["traffic, every frame"]
        py_trees.blackboard.Blackboard.clear()
        input_writer()
        scene = [DRIVING]
        trees = {"py_trees": build(path, py_trees.trees.BehaviourTree, scene),
                 "Tree, generators": build(path, GeneratorTree, scene), "racetree.ticking": build(path, Tree, scene)}
    assert trees["racetree.ticking"]._fast()
    load0 = os.getloadavg()[0]
    per_tick: dict[str, list[float]] = {k: [] for k in trees}
    block = 500
    for r in range(args.repeats):
        for start in range(0, args.ticks, block):
            order = list(trees.items()) if (start // block + r) % 2 == 0 else list(trees.items())[::-1]
            for name, bt in order:
                t0 = time.thread_time()
                for k in range(start, start + block):
                    scene[0] = SCENES[(k // 50) % len(SCENES)]
                    bt.tick()
                per_tick[name].append((time.thread_time() - t0) / block)
            states = {tuple((n.status, n.feedback_message) for n in t.root.iterate()) for t in trees.values()}
            assert len(states) == 1, f"statuses differ after tick {start + block}"
    print(f"city tree (every frame), {args.ticks} ticks x {args.repeats}, scripted leaves; load {load0:.1f}-"
          f"{os.getloadavg()[0]:.1f}, {time.strftime('%H:%M', time.gmtime())} UTC; every node's status agreed")
    base = statistics.median(per_tick["Tree, generators"])
    for name, xs in per_tick.items():
        m = statistics.median(xs)
        print(f"  {name:<18} {1e6 * m:7.1f} us a tick, {1e3 * m * 50:6.2f} ms per simulated second (50 Hz), "
              f"ratio {m / base:.3f}")


if __name__ == "__main__":
    main()
