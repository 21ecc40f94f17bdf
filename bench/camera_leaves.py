"""CPU per camera frame of the two camera leaves' detectors, on recorded city frames.

    .venv/bin/python bench/camera_leaves.py record --seconds 40 --out /tmp/city-frames.npy
    .venv/bin/python bench/camera_leaves.py measure --frames /tmp/city-frames.npy [--out det.pkl]

``record``: the city mission in-process (sim.engine.Simulation, camera on, seed 1) driven by the
default city tree in lockstep, as bench/service_tick.py records; every camera frame is saved.

``measure``: per frame what StopForLight and StopForSign do with ``every_frame: true``: one
FrameColours of the frame on the shared ColourTable, ``read_light`` and ``detect_stop_signs``,
timed together with ``time.process_time`` (OpenCV's worker threads count). Between frames a 24 MB buffer is read through, as the
service's tick, the Zenoh decode and the simulator on the other core do to the caches between two
frames (the in-tick figure the colour work showed was 3x its warm-loop figure). ``--warm`` leaves
that out. ``--out`` pickles every frame's reading and detections, to compare two trees' outputs
(run the baseline with PYTHONPATH and cwd at an exported tree).
"""

from __future__ import annotations

import argparse
import pickle
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path.cwd() if (Path.cwd() / "skills").is_dir() else Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def record(seconds: float, out: Path, seed: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from service_tick import Rig, lockstep_inputs

    from sim.cli import mission_goals
    from sim.engine import SimConfig, Simulation
    from sim.world import load_world, resolve_world

    world = load_world(resolve_world("city"))
    goals = mission_goals(world, list(world.goals), SimConfig.goal_tolerance)
    sim = Simulation(world, SimConfig(seed=seed, goals=tuple(goals)))
    rig = Rig(None)
    frames = []
    for k, t, inputs in lockstep_inputs(sim, seconds):
        if "image" in inputs:  # at most one a tick (30 Hz frames, 50 Hz ticks)
            frames.append(np.array(inputs["image"].pixels))
        decision, _ = rig.tick(t, inputs, goals if k == 0 else None)
        sim.command(decision.speed, decision.steering_angle, at=t)
    np.save(out, np.stack(frames))
    print(f"{len(frames)} frames of {seconds:g} s saved to {out}")


def measure(frames_path: Path, warm: bool, out: Path | None, repeats: int) -> None:
    from behaviors.traffic import SharedColours
    from skills.stoplight import read_light
    from skills.stopsign import detect_stop_signs

    frames = np.load(frames_path, mmap_mode="r")
    frames = [np.array(f) for f in frames]  # each its own allocation, as a decoded frame is
    shared = SharedColours()
    shared.prepare()
    thrash = np.ones(24 << 20, dtype=np.uint8)

    class Img:  # what the leaves get: a bridges.types.Image-like holder, a new one a frame
        def __init__(self, pixels):
            self.pixels = pixels

    results, times = [], []
    for rep in range(repeats):
        per = []
        for f in frames:
            if not warm:
                thrash[::64].sum()
            img = Img(f)
            t0 = time.process_time()
            light = read_light(f, colours=shared.of(img))
            signs = detect_stop_signs(f, colours=shared.of(img))
            per.append(time.process_time() - t0)
            if rep == 0:
                results.append((light, signs))
        times.append(per)
    flat = [min(ts) for ts in zip(*times, strict=True)]
    lit = sum(r[0].state != "none" for r in results)
    signed = sum(bool(r[1]) for r in results)
    print(f"{len(frames)} frames ({'warm' if warm else 'caches flushed between frames'}), {repeats} repeats: "
          f"per frame CPU mean {1e3 * statistics.fmean(flat):.3f} ms, median {1e3 * statistics.median(flat):.3f} ms, "
          f"p90 {1e3 * float(np.percentile(flat, 90)):.3f} ms; {lit} frames with a light, {signed} with a sign")
    if out is not None:
        out.write_bytes(pickle.dumps(results))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--seconds", type=float, default=40.0)
    rec.add_argument("--seed", type=int, default=1)
    rec.add_argument("--out", type=Path, required=True)
    mea = sub.add_parser("measure")
    mea.add_argument("--frames", type=Path, required=True)
    mea.add_argument("--warm", action="store_true")
    mea.add_argument("--repeats", type=int, default=3)
    mea.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.cmd == "record":
        record(args.seconds, args.out, args.seed)
    else:
        measure(args.frames, args.warm, args.out, args.repeats)


if __name__ == "__main__":
    main()
