"""The city mission over many seeds and worlds: `racetree sim --world W --seed N`, as a user runs it.

Each run is the real CLI in a subprocess (simulator + service over Zenoh, the default
trees/city_driving.yaml unchanged; the world binds the tree's map, centerline and traffic map).
Prints one line per run as it ends and then the table docs/benchmarks.md quotes: success (every leg
done, back at the start, no infraction of any kind), mission time, infractions, and every stop the
car made with its reason (the service's `stopped_for` events, and safety stops from its drive
decisions).

    python bench/city_campaign.py                       # city and basement, seeds 1-10
    python bench/city_campaign.py --worlds city --seeds 1-3 --out out/campaign

Each run's driven path is kept beside its report (`<world>_<seed>.csv`, for bench/crosswalk_gap.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def stops(events: list[dict]) -> list[str]:
    """Every stop the car made, in order, as 'what at (x, y)' (traffic) or the safety reason."""
    out = []
    for e in events:
        if e.get("type") == "stopped_for":
            pos = e.get("position")
            out.append(f"{e['what']} at ({pos[0]:.1f}, {pos[1]:.1f})" if pos else e["what"])
        elif e.get("type") == "preempted" and e.get("priority", 0) >= 300:
            out.append(f"safety: {e['reason']}")
        elif e.get("type") in ("mission_failed", "light_too_late", "light_lost"):
            out.append(f"{e['type']}: {e.get('reason', e.get('position'))}")
    return out


def run_one(world: str, seed: int, out: Path, max_time: float) -> dict:
    report, events = out / f"{world}_{seed}.json", out / f"{world}_{seed}.events.jsonl"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "racetree", "sim", "--world", world, "--seed", str(seed),
                           "--report", str(report), "--events", str(events), "--trace", str(out / f"{world}_{seed}.csv"),
                           "--quiet", "--max-time", str(max_time)],
                          cwd=ROOT, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if not report.exists():
        return {"world": world, "seed": seed, "ok": False, "error": proc.stderr[-500:], "wall_s": wall}
    rep = json.loads(report.read_text())
    evs = [json.loads(line) for line in events.read_text().splitlines() if line.strip()] if events.exists() else []
    infractions = sum(rep["infractions"].values())
    ok = rep["completed"] and rep["returned_to_start"] and infractions == 0
    return {"world": world, "seed": seed, "ok": ok, "legs": f"{rep['legs_completed']}/{rep['legs_total']}",
            "mission_s": rep["sim_time_s"], "rtf": rep["realtime_factor"], "infractions": rep["infractions"],
            "stops": stops(evs), "wall_s": round(wall, 1)}


def table(results: list[dict]) -> str:
    lines = ["| world | seed | result | legs | mission (s) | infractions | stops (reason at position) |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['world']} | {r['seed']} | error | | | | {r['error'][-80:]!r} |")
            continue
        bad = ", ".join(f"{k} {v}" for k, v in r["infractions"].items() if v) or "0"
        seen = Counter(r["stops"])  # each distinct stop once, in order, with how often it happened
        stops = "; ".join(f"{s}" + (f" x{seen[s]}" if seen[s] > 1 else "") for s in dict.fromkeys(r["stops"]))
        lines.append(f"| {r['world']} | {r['seed']} | {'ok' if r['ok'] else 'FAIL'} | {r['legs']} | {r['mission_s']:.1f} "
                     f"| {bad} | {stops or '-'} |")
    lines.append("")
    for world in dict.fromkeys(r["world"] for r in results):
        rs = [r for r in results if r["world"] == world]
        done = [r for r in rs if r["ok"]]
        mean = sum(r["mission_s"] for r in done) / len(done) if done else float("nan")
        kinds = Counter(s.split(" at ")[0].split(":")[0] for r in rs for s in r.get("stops", []))
        lines.append(f"- {world}: {len(done)}/{len(rs)} clean missions, mean mission time {mean:.1f} s (clean runs); "
                     f"stops: {', '.join(f'{k} x{v}' for k, v in kinds.most_common()) or 'none'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default="city,basement", help="comma-separated worlds (default city,basement)")
    ap.add_argument("--seeds", default="1-10", help="e.g. 1-10 or 1,4,7")
    ap.add_argument("--max-time", type=float, default=400.0, help="simulated seconds before a run counts as failed")
    ap.add_argument("--out", default=str(ROOT / "out" / "campaign"), help="reports, events and the table go here")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for world in args.worlds.split(","):
        for seed in seeds(args.seeds):
            r = run_one(world, seed, out, args.max_time)
            results.append(r)
            print(f"{world} seed {seed}: {'ok' if r['ok'] else 'FAIL'} {r.get('legs', '')} "
                  f"{r.get('mission_s', '')} s, infractions {r.get('infractions', r.get('error'))}, "
                  f"stops {r.get('stops')}, wall {r['wall_s']} s", flush=True)
            (out / "results.json").write_text(json.dumps(results, indent=1))
    text = table(results)
    (out / "table.md").write_text(text + "\n")
    print(text)
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
