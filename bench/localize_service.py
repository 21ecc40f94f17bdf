"""The service localizing itself (the default tree's Localize, `--no-pose`) against the simulator's pose.

    .venv/bin/python bench/localize_service.py [--world city] [--seeds 1 2 3] [--max-time 150] [--only no-pose]

For each seed, two `racetree sim` runs of the default tree (trees/city_driving.yaml) side by side,
alternating which goes first: ``sim pose`` (the simulator's localized pose, truth + 2 cm noise,
which Localize passes through) and ``--no-pose`` (no pose: the simulator puts an initialpose at the
world's start and Localize runs the service's MCL, 2000 particles x 100 beams, an update every
0.2 simulated s applied 0.2 s after its scan). Localize emits its pose every simulated second on
racetree/events; this script listens there and compares each with the simulator's true path
(`--trace`, every 0.1 s, interpolated). Prints per run: legs, infractions, mission time, realtime
factor, service tick median / p99 / max and overruns (ticks longer than the 20 ms period), and
for `--no-pose` the mean and max position error, MCL updates per simulated second, CPU ms per
update, and the ticks that waited for the worker (and how long, wall).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.node import client_config, free_port  # noqa: E402


def run(world: str, seed: int, max_time: float, no_pose: bool, tmp: Path) -> dict:
    port = free_port()
    trace, report = tmp / f"trace-{seed}-{no_pose}.csv", tmp / f"report-{seed}-{no_pose}.json"
    cmd = [sys.executable, "-m", "racetree", "sim", "--world", world, "--seed", str(seed), "--max-time",
           str(max_time), "--port", str(port), "--quiet", "--trace", str(trace), "--report", str(report)]
    if no_pose:
        cmd.append("--no-pose")
    events: list[dict] = []
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    session = None
    for _ in range(600):  # waits (up to 60 s: a loaded host) for the simulator's router to listen
        try:
            session = zenoh.open(client_config(port))
            break
        except Exception:  # noqa: BLE001 - zenoh raises its own error types while the port is closed
            time.sleep(0.1)
    lock = threading.Lock()

    def on_event(sample) -> None:
        ev = json.loads(sample.payload.to_bytes())
        if ev.get("type") == "localization":
            with lock:
                events.append(ev)

    sub = session.declare_subscriber("racetree/events", on_event) if session else None
    _, err = proc.communicate(timeout=600)
    if sub is not None:
        sub.undeclare()
        session.close()
    rep = json.loads(report.read_text())
    m = re.search(r"stopped after (\d+) ticks \(median ([\d.]+) ms, p99 ([\d.]+) ms, (\d+) overruns\)", err)
    out = {"report": rep, "ticks": int(m[1]) if m else None, "median_ms": float(m[2]) if m else None,
           "p99_ms": float(m[3]) if m else None, "overruns": int(m[4]) if m else None}
    tick_max = re.findall(r"tick [\d.]+/([\d.]+) ms", err)
    out["max_ms"] = max((float(v) for v in tick_max), default=None)
    path = np.loadtxt(trace, delimiter=",", skiprows=1)
    steps = np.hypot(np.diff(path[:, 1]), np.diff(path[:, 2]))
    out["driven_m"] = float(steps.sum())
    # when the car last moved (a mission that fails stands still from there on)
    out["moving_until_s"] = float(path[1:, 0][steps > 0.01].max()) if (steps > 0.01).any() else 0.0
    if no_pose and events:
        t = np.array([e["t"] for e in events])
        est = np.array([(e["x"], e["y"]) for e in events])
        true = np.column_stack([np.interp(t, path[:, 0], path[:, 1]), np.interp(t, path[:, 0], path[:, 2])])
        err_m = np.hypot(*(est - true).T)
        last = events[-1]
        moving = t <= out["moving_until_s"]
        if moving.any():
            out.update(loc_moving_mean_m=float(err_m[moving].mean()))
        out.update(loc_mean_m=float(err_m.mean()), loc_max_m=float(err_m.max()), loc_samples=len(err_m),
                   updates_per_s=last["updates"] / max(last["t"], 1e-9), cpu_ms_per_update=last["cpu_ms_per_update"],
                   waits=last["waits"], waited_ms=last["waited_ms"])
    return out


def line(name: str, seed: int, r: dict) -> str:
    rep = r["report"]
    inf = {k: v for k, v in rep["infractions"].items() if v}
    s = (f"{name:10s} seed {seed}: legs {rep['legs_completed']}/{rep['legs_total']} infractions {inf or 0} "
         f"mission {rep['sim_time_s']:.1f} s, driven {r['driven_m']:.0f} m (moving until {r['moving_until_s']:.0f} s) "
         f"x{rep['realtime_factor']:.1f} tick median {r['median_ms']} p99 {r['p99_ms']} max {r['max_ms']} ms, "
         f"overruns {r['overruns']}/{r['ticks']}")
    if "loc_mean_m" in r:
        s += (f" | error mean {r['loc_mean_m']:.3f} m (until it stops {r.get('loc_moving_mean_m', float('nan')):.3f} m) "
              f"max {r['loc_max_m']:.3f} m ({r['loc_samples']} samples), "
              f"{r['updates_per_s']:.1f} MCL updates per sim s, {r['cpu_ms_per_update']} CPU ms each, "
              f"{r['waits']} ticks waited for the worker ({r['waited_ms'] / 1000:.1f} s)")
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="city")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--max-time", type=float, default=150.0)
    ap.add_argument("--only", choices=("pose", "no-pose"), help="run one variant only")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        results = []
        for k, seed in enumerate(args.seeds):
            order = (False, True) if k % 2 == 0 else (True, False)
            if args.only:
                order = (args.only == "no-pose",)
            for no_pose in order:
                r = run(args.world, seed, args.max_time, no_pose, tmp)
                results.append((no_pose, seed, r))
                print(line("--no-pose" if no_pose else "sim pose", seed, r), flush=True)
        loc = [r for no_pose, _, r in results if no_pose and "loc_mean_m" in r]
        if loc:
            print(f"--no-pose over {len(loc)} runs: mean error {np.mean([r['loc_mean_m'] for r in loc]):.3f} m, "
                  f"overruns {sum(r['overruns'] or 0 for r in loc)}/{sum(r['ticks'] or 0 for r in loc)} ticks; "
                  f"sim pose: overruns {sum(r['overruns'] or 0 for p, _, r in results if not p)}/"
                  f"{sum(r['ticks'] or 0 for p, _, r in results if not p)}")


if __name__ == "__main__":
    main()
