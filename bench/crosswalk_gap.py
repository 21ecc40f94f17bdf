"""How close the car came to the world's pedestrians, from the traces of `racetree sim` runs.

StopForCrosswalk lets a car waiting at the line go past a person who stands still at the kerb
more than 0.5 m from its line; its risk is a person who starts walking just as the car sets off.
The scorer only counts contact, so this measures the margin: for each run, the least gap between
the car's body (the scorer's rectangle) and a pedestrian's circle, what each was doing then, and
the least gap in the 4 s after each time the car set off from a crosswalk stop.

    racetree sim --world basement --seed N --trace out/basement_N.csv --events out/basement_N.events.jsonl
    python bench/crosswalk_gap.py --world basement out/basement_*.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.car import CarParams  # noqa: E402
from sim.world import load_world, vary_traffic  # noqa: E402

AFTER_S = 4.0  # s after setting off from a crosswalk stop that count as "setting off"


def gaps(trace: np.ndarray, people, car: CarParams) -> np.ndarray:
    """(len(trace), len(people)) gaps in metres between the body and each person's circle."""
    t, x, y = trace.T
    step = np.hypot(np.diff(x), np.diff(y))
    heading = np.arctan2(np.diff(y), np.diff(x))
    yaw = np.empty_like(x)
    last = 0.0
    for k in range(len(x)):  # heading of motion, held while standing
        if k < len(step) and step[k] > 0.005:
            last = heading[k]
        yaw[k] = last
    out = np.empty((len(t), len(people)))
    c, s = np.cos(yaw), np.sin(yaw)
    for j, p in enumerate(people):
        px, py = np.array([p.position(tt) for tt in t]).T
        bx, by = c * (px - x) + s * (py - y), -s * (px - x) + c * (py - y)
        qx = np.clip(bx, -car.rear_overhang, car.front)
        qy = np.clip(by, -car.width / 2, car.width / 2)
        out[:, j] = np.hypot(bx - qx, by - qy) - p.radius
    return out


def _starts_walking(person, t: float, horizon: float = 15.0) -> float:
    """Seconds from ``t`` until ``person`` next sets off (0 if walking at ``t``)."""
    moving = [math.dist(person.position(t + k * 0.05), person.position(t + k * 0.05 + 0.05)) > 1e-4
              for k in range(int(horizon / 0.05))]
    return 0.05 * moving.index(True) if True in moving else math.inf


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="basement")
    ap.add_argument("traces", nargs="+", help="trace CSVs named ..._<seed>.csv, events beside them (.ev or "
                    ".events.jsonl)")
    args = ap.parse_args(argv)
    base = load_world(ROOT / "maps" / args.world / "world.yaml") if "/" not in args.world else load_world(args.world)
    car = CarParams()
    rows = []
    for name in args.traces:
        path = Path(name)
        seed = int(re.search(r"(\d+)\.csv$", path.name).group(1))
        world = vary_traffic(base, seed)
        with path.open() as f:
            trace = np.array([[float(r["t"]), float(r["x"]), float(r["y"])] for r in csv.DictReader(f)])
        g = gaps(trace, world.pedestrians, car).min(axis=1)
        k = int(np.argmin(g))
        speed = np.hypot(*np.diff(trace[:, 1:], axis=0).T) / np.diff(trace[:, 0])
        ped = world.pedestrians[0]
        walking = math.dist(ped.position(trace[k, 0]), ped.position(trace[k, 0] + 0.1)) > 0.01
        events = next((p for p in (path.with_suffix(".ev"), path.with_name(path.stem + ".events.jsonl")) if p.exists()),
                      None)
        set_off = []
        if events is not None:
            evs = [json.loads(line) for line in events.read_text().splitlines() if line.strip()]
            for e in evs:
                if e.get("type") == "crosswalk_clear":
                    window = (trace[:, 0] >= e["t"]) & (trace[:, 0] <= e["t"] + AFTER_S)
                    if window.any():
                        set_off.append((float(g[window].min()), _starts_walking(ped, e["t"])))
        rows.append((seed, float(g[k]), float(trace[k, 0]), float(speed[min(k, len(speed) - 1)]), walking, set_off))
    print("| seed | least gap (m) | at t (s) | car speed there (m/s) | person | least gap in the 4 s after each crosswalk "
          "release (m), the person setting off that many s after it |")
    print("|---|---|---|---|---|---|")
    for seed, gap, t, v, walking, set_off in sorted(rows):
        after = ", ".join(f"{s:.2f} ({w:.1f} s)" for s, w in set_off) or "-"
        print(f"| {seed} | {gap:.2f} | {t:.1f} | {v:.2f} | {'walking' if walking else 'standing'} | {after} |")
    least = min(r[1] for r in rows)
    releases = [s for r in rows for s, _ in r[5]]
    print(f"\nleast gap over {len(rows)} runs: {least:.2f} m; after a crosswalk release: "
          f"{min(releases):.2f} m over {len(releases)} releases" if releases else f"\nleast gap: {least:.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
