"""Track laps at a real camera's latency, with and without the lane follower's latency compensation.

    .venv/bin/python bench/track_latency.py laps  [--seeds 0-4] [--latency 0.06] [--imperfections realistic]
    .venv/bin/python bench/track_latency.py sweep [--latencies 0.02,0.04,0.06,0.08,0.1] [--peers 0.06,0.1] [--plot F.png]
    .venv/bin/python bench/track_latency.py lanes [--lanes 3,6] [--clockwise 3]

Each run is ``python -m sim --world track --laps 3 ...`` with the real service as a subprocess;
"uncompensated" is the same tree with ``FollowLane.compensate: false``. A lockstep run is a function
of its seed, so the laps do not depend on the host's load; two runs go at a time (``--jobs``).
Reports are kept in ``--out`` (default /tmp/track_latency) and reused when present (``--fresh``
reruns them), so a campaign can be resumed. Peers, side by side: the compensated and the
uncompensated follower on the same seeds and delays (the sweep runs the uncompensated one only at
``--peers``: a 3-lap run takes minutes of wall time on a shared host). The lap floor is the lane's running line
(0.3 m outside its inner line) at 4 m/s (sim.track_lanes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim import track_lanes  # noqa: E402
from sim.cli import tree_with  # noqa: E402
from sim.world import load_world, resolve_world  # noqa: E402

TREE = ROOT / "trees" / "track_racing.yaml"
LIMIT_S = 51.0


def uncompensated_tree(out: Path) -> Path:
    """trees/track_racing.yaml with the lane follower's latency compensation off."""
    return tree_with(TREE, out / "track_racing_uncompensated.yaml", "FollowLane", compensate=False)


def run(out: Path, name: str, args: list[str], fresh: bool) -> dict:
    report = out / f"{name}.json"
    if report.exists() and not fresh:
        return json.loads(report.read_text())
    cmd = [sys.executable, "-m", "sim", "--world", "track", "--quiet", "--max-time", "400", "--report", str(report),
           *args]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if not report.exists():
        raise RuntimeError(f"{name}: no report\n{res.stderr[-2000:]}")
    print(f"  {name}: {json.loads(report.read_text())['lap_times_s']}", file=sys.stderr, flush=True)
    return json.loads(report.read_text())


def campaign(out: Path, jobs: dict[str, list[str]], parallel: int, fresh: bool) -> dict[str, dict]:
    with ThreadPoolExecutor(parallel) as pool:
        futures = {name: pool.submit(run, out, name, a, fresh) for name, a in jobs.items()}
        return {name: f.result() for name, f in futures.items()}


def _name(imp: str, lat: float, seed: int, kind: str) -> str:
    return f"laps_{imp}_{lat:g}_s{seed}_{kind}"


def _laps(r: dict) -> str:
    return " / ".join(f"{t:.3f}" for t in r["lap_times_s"]) or "-"


def _inf(r: dict) -> str:
    i = r["infractions"]
    return f"{i['lane_breaches']} / {i['collisions']}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("laps", "sweep", "lanes"))
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--latency", type=float, default=0.06)
    ap.add_argument("--latencies", default="0.02,0.04,0.06,0.08,0.1")
    ap.add_argument("--lanes", default="3,6")
    ap.add_argument("--clockwise", default="3", help="lanes also raced clockwise")
    ap.add_argument("--peers", default="0.06,0.1", help="sweep: delays at which the uncompensated one runs too")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sweep and lane runs")
    ap.add_argument("--imperfections", default="realistic", choices=("none", "realistic"))
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="/tmp/track_latency")
    ap.add_argument("--plot", help="sweep: draw lap time against delay into this PNG")
    ap.add_argument("--fresh", action="store_true", help="rerun even when a report exists")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    nocomp = uncompensated_tree(out)
    base = ["--laps", str(a.laps), "--imperfections", a.imperfections]
    imp = a.imperfections
    if a.what == "laps":
        lo, _, hi = a.seeds.partition("-")
        seeds = list(range(int(lo), int(hi or lo) + 1))
        jobs = {}
        for s in seeds:
            common = [*base, "--seed", str(s), "--camera-latency", str(a.latency)]
            jobs[_name(imp, a.latency, s, "comp")] = common
            jobs[_name(imp, a.latency, s, "nocomp")] = [*common, "--tree", str(nocomp)]
        res = campaign(out, jobs, a.jobs, a.fresh)
        print(f"camera delay {a.latency * 1000:g} ms, imperfections {imp}; laps (s), breaches / collisions\n")
        print("| seed | compensated: laps | breaches / collisions | uncompensated: laps | breaches / collisions |")
        print("|---|---|---:|---|---:|")
        ok = True
        for s in seeds:
            c, n = res[_name(imp, a.latency, s, "comp")], res[_name(imp, a.latency, s, "nocomp")]
            ok &= c["completed"] and max(c["lap_times_s"]) <= LIMIT_S and _inf(c) == "0 / 0"
            print(f"| {s} | {_laps(c)} | {_inf(c)} | {_laps(n)} | {_inf(n)} |")
        print(f"\ncompensated: every lap <= {LIMIT_S} s with 0 breaches and 0 collisions: {ok}")
    elif a.what == "sweep":
        lats = [float(v) for v in a.latencies.split(",")]
        peers = {float(v) for v in a.peers.split(",") if v}
        jobs = {}
        for lat in lats:
            common = [*base, "--seed", str(a.seed), "--camera-latency", str(lat)]
            jobs[_name(imp, lat, a.seed, "comp")] = common
            if lat in peers:
                jobs[_name(imp, lat, a.seed, "nocomp")] = [*common, "--tree", str(nocomp)]
        res = campaign(out, jobs, a.jobs, a.fresh)
        none = {"lap_times_s": [], "completed": False, "infractions": {"lane_breaches": "-", "collisions": "-"}}
        print(f"seed {a.seed}, imperfections {imp}; slowest lap (s) and all laps, breaches / collisions "
              "(DNF: no lap completed)\n")
        print("| camera delay | compensated: slowest | laps | b / c | uncompensated: slowest | laps | b / c |")
        print("|---:|---:|---|---:|---:|---|---:|")
        best = {"comp": None, "nocomp": None}
        rows = []
        for lat in lats:
            row = []
            for kind in ("comp", "nocomp"):
                r = res.get(_name(imp, lat, a.seed, kind), none)
                slow = max(r["lap_times_s"]) if r["completed"] else float("nan")
                row.append(slow)
                if slow <= LIMIT_S and _inf(r) == "0 / 0" and (best[kind] is None or lat > best[kind]):
                    best[kind] = lat
            c, n = (res.get(_name(imp, lat, a.seed, k), none) for k in ("comp", "nocomp"))
            cells = [f"{v:.3f}" if v == v else ("DNF" if r is not none else "not run") for v, r in zip(row, (c, n), strict=True)]
            print(f"| {lat * 1000:g} ms | {cells[0]} | {_laps(c)} | {_inf(c)} | {cells[1]} | {_laps(n)} | {_inf(n)} |")
            rows.append((lat, *row))
        for kind, lat in best.items():
            text = "none" if lat is None else f"{lat * 1000:g} ms"
            print(f"\nlargest delay with every lap <= {LIMIT_S} s, {kind}: {text}", end="")
        print()
        if a.plot:
            _plot(rows, a.plot, f"track, 3 laps, seed {a.seed}, imperfections {imp}")
    else:
        world = load_world(resolve_world("track"))
        lanes = [int(v) for v in a.lanes.split(",")]
        cws = {int(v) for v in a.clockwise.split(",") if v}
        runs = [(lane, False) for lane in lanes] + [(lane, True) for lane in sorted(cws)]
        jobs = {}
        for lane, cw in runs:
            args = [*base, "--seed", str(a.seed), "--camera-latency", str(a.latency), "--lane", str(lane)]
            jobs[f"lane{lane}{'_cw' if cw else ''}_{imp}_{a.latency:g}_s{a.seed}"] = args + (["--clockwise"] if cw else [])
        res = campaign(out, jobs, a.jobs, a.fresh)
        print(f"seed {a.seed}, camera delay {a.latency * 1000:g} ms, imperfections {imp}\n")
        print("| lane | direction | running line | floor | laps | slowest / floor | breaches / collisions |")
        print("|---:|---|---:|---:|---|---:|---:|")
        for lane, cw in runs:
            floor = track_lanes.lap_floor_s(world, lane)
            r = res[f"lane{lane}{'_cw' if cw else ''}_{imp}_{a.latency:g}_s{a.seed}"]
            slow = max(r["lap_times_s"]) if r["lap_times_s"] else float("nan")
            print(f"| {lane} | {'clockwise' if cw else 'counter-clockwise'} | "
                  f"{track_lanes.running_line_m(world, lane):.2f} m | {floor:.3f} | {_laps(r)} | "
                  f"{100 * (slow / floor - 1):+.2f} % | {_inf(r)} |")
    return 0


def _plot(rows, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lat = [r[0] * 1000 for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(lat, [r[1] for r in rows], "o-", label="compensated")
    ax.plot(lat, [r[2] for r in rows], "s--", label="uncompensated")
    ax.axhline(LIMIT_S, color="red", lw=1, label=f"{LIMIT_S:g} s target")
    ax.set_xlabel("camera delay, capture to delivery (ms)")
    ax.set_ylabel("slowest of 3 laps (s)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
