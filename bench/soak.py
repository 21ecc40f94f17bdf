"""Soak (issue 15): city missions back to back for 30 simulated minutes, the real service over Zenoh.

    .venv/bin/python bench/soak.py [--minutes 30] [--realtime] [--seed 1] [--json soak.json]

One service (``racetree run trees/city_driving.yaml --profile sim``, a process of its own, as
``racetree sim`` starts it) and one simulator (this process: the Zenoh node ``racetree sim`` runs,
as router) live through the whole soak, on one simulated timeline. Mission k: the goals are
cancelled (so the tree records a new start), the lights' and pedestrians' phases become those of
seed ``--seed + k`` (sim.world.vary_traffic), a fresh scorer takes the world's goals and the return
to where the car now stands, and the goals are sent; the mission ends when the scorer has every
leg (or after ``--mission-timeout`` simulated seconds). Every ``--every`` simulated seconds the
service's status and both processes' resident memory are read.

Reported: missions done and their infractions; tick time percentiles over the whole soak (the
status's ``ticks.since_start``); sensor-to-command latency per channel (the status's ``latency``:
a sample's arrival in the service's Zenoh callback to the publication of the drive command of the
tick that first used it); dropped samples (malformed, superseded by a newer one before a tick took
it, and drive commands the simulator waited for in vain); memory growth of both processes after
``--warmup`` simulated minutes. Goals (issue 15): memory grows at most 5 % after warm-up, and with
``--realtime`` (simulated time paced to the wall clock) the p99 latency is under 20 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from sim.cli import _stop, _wait_alive, mission_goals, world_arguments  # noqa: E402
from sim.engine import SimConfig, Simulation  # noqa: E402
from sim.node import SimNode, free_port, router_config  # noqa: E402
from sim.scoring import Scorer  # noqa: E402
from sim.world import load_world, resolve_world, vary_traffic  # noqa: E402


def rss_mb(pid: int) -> float:
    """Resident set size of a live process (Linux /proc), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def status(session: zenoh.Session, timeout: float = 5.0) -> dict | None:
    for reply in session.get("racetree/status", timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def growth(samples: list[tuple[float, float]], warmup_s: float) -> dict:
    """Memory after warm-up: first and last sample, growth in %, and the fitted slope in MB / 10 min."""
    after = [(t, mb) for t, mb in samples if t >= warmup_s]
    if len(after) < 2:
        return {}
    t, mb = np.array(after).T
    slope = float(np.polyfit(t, mb, 1)[0]) * 600.0 if len(after) >= 3 else float("nan")
    return {"after_warmup_mb": round(float(mb[0]), 1), "end_mb": round(float(mb[-1]), 1),
            "max_mb": round(float(mb.max()), 1), "growth_pct": round(100.0 * (mb[-1] - mb[0]) / mb[0], 2),
            "slope_mb_per_10min": round(slope, 2)}


class Soak:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.world = load_world(resolve_world("city"))
        self.tree = Path(args.tree).resolve()
        self.port = free_port()
        self.session = zenoh.open(router_config(self.port))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "racetree", "run", str(self.tree), "--profile", "sim",
             "--connect", f"tcp/127.0.0.1:{self.port}", *world_arguments(self.world, self.tree)],
            cwd=ROOT, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL if args.service_log is None else open(args.service_log, "w"))  # noqa: SIM115
        self.node = None
        self._events = None
        if args.events:  # every event of the service, a JSON object a line (racetree sim --events does the same)
            out = open(args.events, "w")  # noqa: SIM115 - open for the soak's life
            self._events = (out, self.session.declare_subscriber(
                "racetree/events", lambda sample: out.write(sample.payload.to_bytes().decode() + "\n")))
        self.samples: list[dict] = []
        self.missions: list[dict] = []

    def goals(self, text: dict) -> None:
        self.session.put("racetree/goals", json.dumps(text))

    def run(self) -> dict:
        args = self.args
        print(f"soak: waiting for the service (racetree/alive/*) on tcp/127.0.0.1:{self.port}", file=sys.stderr)
        if _wait_alive(self.session, self.proc, 120) is None:
            raise RuntimeError("the service did not come up")
        world = self.world
        goals = list(world.goals)
        cfg = SimConfig(seed=args.seed, goals=tuple(mission_goals(world, goals, SimConfig.goal_tolerance)))
        sim = Simulation(world, cfg)
        self.node = node = SimNode(sim, self.session, realtime=args.realtime,
                                   peer_alive=lambda: self.proc.poll() is None)
        end_s, every = 60.0 * args.minutes, args.every
        next_sample = 0.0
        k = 0
        wall0 = time.perf_counter()
        while node.t < end_s - 1e-9:
            seed = args.seed + k
            if k > 0:  # the next mission: a new start, the next seed's traffic, a fresh scorer
                self.goals({"cancel": True})
                for _ in range(10):
                    node.tick()
                sim.world = vary_traffic(world, seed)
                here = (sim.car.state.x, sim.car.state.y)
                sim.scorer = Scorer(sim.world, [*goals, here], 0, cfg.car, cfg.goal_tolerance)
            self.goals({"goals": [list(g) for g in goals], "mode": "replace"})
            t0 = node.t
            while not sim.scorer.done and node.t - t0 < args.mission_timeout and node.t < end_s - 1e-9:
                node.tick()
                if node.t >= next_sample:
                    self.sample(node.t)
                    next_sample += every
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the service exited with code {self.proc.returncode}")
            s = sim.scorer
            self.missions.append({"seed": seed, "t0": round(t0, 2), "time_s": round(node.t - t0, 2),
                                  "legs": f"{s.legs_completed}/{s.legs_total}", "done": s.done,
                                  "infractions": s.counts(),
                                  "where": [{"kind": i.kind, "t": i.t, "x": round(i.x, 2), "y": round(i.y, 2)}
                                            for i in s.infractions]})
            print(f"soak: mission {k + 1} (seed {seed}) {'done' if s.done else 'cut short'} in "
                  f"{node.t - t0:.1f} s, legs {s.legs_completed}/{s.legs_total}, infractions {s.counts()}; "
                  f"{node.t / 60:.1f}/{args.minutes:g} simulated min, {time.perf_counter() - wall0:.0f} s wall",
                  file=sys.stderr)
            k += 1
        self.sample(node.t)
        return self.report(time.perf_counter() - wall0)

    def sample(self, t: float) -> None:
        st = status(self.session)
        self.samples.append({"t": round(t, 2), "service_rss_mb": rss_mb(self.proc.pid),
                             "simulator_rss_mb": rss_mb(os.getpid()), "status": st})

    def report(self, wall: float) -> dict:
        args, node = self.args, self.node
        last = self.samples[-1]["status"] or {}
        warm = 60.0 * args.warmup
        memory = {proc: growth([(s["t"], s[f"{proc}_rss_mb"]) for s in self.samples], warm)
                  for proc in ("service", "simulator")}
        sensors = last.get("sensors", {})
        infractions: dict[str, int] = {}
        for m in self.missions:
            for kind, n in m["infractions"].items():
                infractions[kind] = infractions.get(kind, 0) + n
        return {
            "command": " ".join(["bench/soak.py", *sys.argv[1:]]),
            "realtime": args.realtime, "simulated_s": round(node.t, 1), "wall_s": round(wall, 1),
            "load_average": os.getloadavg(), "missions": len(self.missions),
            "missions_done": sum(m["done"] for m in self.missions), "infractions": infractions,
            "ticks": last.get("ticks", {}), "latency": last.get("latency", {}),
            "dropped": {ch: {"malformed": v.get("dropped", 0), "superseded": v.get("superseded", 0),
                             "received": v.get("received", 0)} for ch, v in sensors.items()},
            "missed_ticks": node.stats.missed_ticks, "memory": memory, "warmup_min": args.warmup,
            "mission_list": self.missions,
            "memory_samples": [(s["t"], round(s["service_rss_mb"], 1), round(s["simulator_rss_mb"], 1))
                               for s in self.samples],
        }

    def close(self) -> None:
        _stop(self.proc)
        if self._events is not None:
            self._events[1].undeclare()
            self._events[0].close()
        if self.node is not None:
            self.node.close()
        self.session.close()


def print_report(r: dict) -> None:
    la = r["load_average"]
    print(f"\n## Soak: {r['simulated_s'] / 60:.1f} simulated min in {r['wall_s'] / 60:.1f} wall min "
          f"({'--realtime' if r['realtime'] else 'as fast as it goes'}), load average {la[0]:.1f} {la[1]:.1f} "
          f"{la[2]:.1f} at the end; {r['missions']} missions, {r['missions_done']} done; infractions "
          f"{r['infractions']}; missed ticks {r['missed_ticks']}")
    t = r["ticks"].get("since_start", {})
    print(f"tick time (every tick): p50 {t.get('p50_ms')} ms, p90 {t.get('p90_ms')} ms, p99 {t.get('p99_ms')} ms, "
          f"max {t.get('max_ms')} ms; {r['ticks'].get('count')} ticks, {r['ticks'].get('overruns')} over 20 ms")
    print("| channel | samples used | p50 ms | p90 ms | p99 ms | max ms | received | malformed | superseded |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for ch, lat in r["latency"].items():
        d = r["dropped"].get(ch, {})
        print(f"| {ch} | {lat['count']} | {lat['p50_ms']} | {lat['p90_ms']} | {lat['p99_ms']} | {lat['max_ms']} | "
              f"{d.get('received', '-')} | {d.get('malformed', '-')} | {d.get('superseded', '-')} |")
    print(f"| process | RSS after {r['warmup_min']:g} min warm-up (MB) | at the end | max | growth | slope MB / 10 min |")
    print("|---|---:|---:|---:|---:|---:|")
    for proc, m in r["memory"].items():
        if m:
            print(f"| {proc} | {m['after_warmup_mb']} | {m['end_mb']} | {m['max_mb']} | {m['growth_pct']} % | "
                  f"{m['slope_mb_per_10min']} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes (30)")
    ap.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    ap.add_argument("--seed", type=int, default=1, help="seed of the first mission; mission k has seed + k")
    ap.add_argument("--tree", default=str(ROOT / "trees" / "city_driving.yaml"))
    ap.add_argument("--every", type=float, default=10.0, help="simulated s between status and memory samples")
    ap.add_argument("--warmup", type=float, default=3.0, help="simulated minutes before memory growth counts")
    ap.add_argument("--mission-timeout", type=float, default=300.0, help="simulated s after which a mission is cut")
    ap.add_argument("--json", help="write the full report (with every memory sample) here")
    ap.add_argument("--events", help="write the service's events (racetree/events, JSON lines) here")
    ap.add_argument("--service-log", help="write the service's stderr here (default: discarded)")
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)  # as the simulator's process runs (sim/cli.py)
    soak = Soak(args)
    try:
        report = soak.run()
    finally:
        soak.close()
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
