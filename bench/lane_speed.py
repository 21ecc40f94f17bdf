"""Lane detection speed on the labelled track frames, one core: the original team's pipeline
(scikit-image morphology, as they ran it, and with OpenCV morphology) against
``skills.lane.detect_lane``, interleaved frame by frame so machine load hits all alike.

Run: ``.venv/bin/python bench/lane_speed.py [--rounds 5]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lane_accuracy import evaluate, load_frames, original_pipeline  # noqa: E402

from skills.lane import detect_lane  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="passes over the frames")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    frames = load_frames()
    peers = {
        "original (skimage morphology)": lambda im: original_pipeline(im, opencv_morphology=False),
        "original (OpenCV morphology)": lambda im: original_pipeline(im, opencv_morphology=True),
        "ours (skills.lane.detect_lane)": detect_lane,
    }
    for fn in peers.values():  # warm up: imports, numba cache, lru caches
        fn(frames[0][1])
    times: dict[str, list[float]] = {k: [] for k in peers}
    for _ in range(args.rounds):
        for _, img, _ in frames:
            for name, fn in peers.items():
                t0 = time.perf_counter()
                fn(img)
                times[name].append(time.perf_counter() - t0)

    orig = evaluate(lambda im: {"left": original_pipeline(im)}, frames, sides=("left",))["left"]
    ours = evaluate(lambda im: {"left": detect_lane(im).left}, frames, sides=("left",))["left"]
    accuracy = {
        "original (skimage morphology)": orig["hit"] / orig["labelled"],
        "original (OpenCV morphology)": orig["hit"] / orig["labelled"],
        "ours (skills.lane.detect_lane)": ours["hit"] / ours["labelled"],
    }
    base = statistics.median(times["original (skimage morphology)"])
    print(f"{len(frames)} frames 672x376 x {args.rounds} rounds, one core, cv2 threads 1")
    print(f"{'':34s}{'median ms':>10s}{'p90 ms':>9s}{'speed-up':>10s}{'left hit':>10s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        p90 = statistics.quantiles(ts, n=10)[-1]
        print(f"{name:34s}{med * 1e3:10.2f}{p90 * 1e3:9.2f}{base / med:9.1f}x{accuracy[name] * 100:9.0f}%")


if __name__ == "__main__":
    main()
