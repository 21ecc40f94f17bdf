"""What the input watchdog adds to a service tick of the city tree.

    .venv/bin/python bench/watchdog_tick.py [--seconds 40]

The city run's inputs (bench/service_tick.py's recording: the simulator in-process, every sample
through its CDR codec, in lockstep) replayed into two trees built from trees/city_driving.yaml,
interleaved tick by tick: as the service ticked before the watchdog, and with what
racetree.service.Service._guard_inputs adds (each ticked leaf noting itself for TickedReads, then
InputWatchdog.check on the blackboard's receive stamps, and the watchdog's proposal or withdrawal).
Both must decide alike (the recording never lets an input go stale; it has no camera frames, so
the image is left out). Prints the median and mean
tick (CPU of the thread, ``time.thread_time``) and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from behaviors.base import RaceBehaviour  # noqa: E402
from bench.service_tick import Rig, _decision_key, record  # noqa: E402
from racetree import watchdog as wd  # noqa: E402
from racetree.profile import MAX_AGE_DEFAULTS  # noqa: E402
from racetree.service import SENSOR_CHANNELS, channels_read  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=40.0, help="simulated seconds of the city run")
    args = parser.parse_args()
    recording = record(None, args.seconds, 0)
    plain, guarded = Rig(None), Rig(None)
    # the recording has no camera (bench/service_tick.py renders none): the watchdog guards the others
    sensors = tuple(ch for ch in channels_read(SENSOR_CHANNELS) if any(ch in t.inputs for t in recording))
    reads, dog = wd.TickedReads(sensors), wd.InputWatchdog(MAX_AGE_DEFAULTS)
    for node in guarded.tree.root.iterate():  # what setup(ticked=...) gives the service's leaves
        if isinstance(node, RaceBehaviour):
            node._ticked = reads.leaves
    times: dict[str, list[float]] = {"plain": [], "watchdog": []}

    def tick_plain(tick):
        t0 = time.thread_time()
        decision, _ = plain.tick(tick.t, tick.inputs, tick.goals)
        times["plain"].append(time.thread_time() - t0)
        return decision

    def tick_guarded(tick):
        import py_trees

        t0 = time.thread_time()
        py_trees.blackboard.Blackboard.storage = guarded.storage
        guarded.clock.set(tick.t)
        for channel, value in tick.inputs.items():
            guarded.writer.set(f"/sensors/{channel}", value)
            guarded.writer.set(f"/sensors/{channel}_received", tick.t)
        if tick.goals is not None:
            guarded.goals_version += 1
            guarded.writer.set("/mission/goals", list(tick.goals))
            guarded.writer.set("/mission/goals_version", guarded.goals_version)
        reads.start()
        guarded.tree.tick()
        dog.check(tick.t, wd.received_times(sensors), reads.readers)
        if dog.reason:
            raise SystemExit(f"t={tick.t:.2f}: the recording let an input go stale: {dog.reason}")
        guarded.arbiter.withdraw(wd.SOURCE)
        decision = guarded.arbiter.decide()
        times["watchdog"].append(time.thread_time() - t0)
        return decision

    for k, tick in enumerate(recording):
        order = (tick_plain, tick_guarded) if k % 2 == 0 else (tick_guarded, tick_plain)
        out = [f(tick) for f in order]
        if _decision_key(out[0]) != _decision_key(out[1]):
            raise SystemExit(f"tick {k}: the guarded tree decided otherwise")
    med = {k: statistics.median(v) * 1e6 for k, v in times.items()}
    mean = {k: statistics.fmean(v) * 1e6 for k, v in times.items()}
    print(f"city tree, {len(recording)} ticks, sensors read: {', '.join(sensors)}")
    for k in times:
        print(f"  {k:<10} median {med[k]:8.1f} us   mean {mean[k]:8.1f} us")
    print(f"  ratio      median {med['watchdog'] / med['plain']:.3f}   mean {mean['watchdog'] / mean['plain']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
