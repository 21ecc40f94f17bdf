"""Simulator speed: real-time factor of a city run, and LiDAR throughput against a numpy ray-march.

    .venv/bin/python bench/sim.py [--seconds 60] [--skip-service]

1. Real-time factor (sim seconds per wall second) of a city run with every sensor at its full rate
   (LiDAR 1081 beams at 40 Hz, camera 672x376 at 30 Hz, odometry 50 Hz, pose 40 Hz, 50 Hz ticks):
   a. the engine alone (no Zenoh), driven by pure pursuit in-process, with a per-part breakdown;
   b. the Zenoh node in lockstep with a responder process that decodes every sample (as the
      service must) and answers each clock with pure pursuit along the lane;
   c. the city mission with the real service in its own process and the node in this one, with
      where the node's wall time goes per tick (stepping physics and the sensors, waiting for a
      drive, the puts on its own thread) and the CPU each process spends per simulated second;
   d. ``racetree sim --world city|track`` with the real service, when its tree exists.
2. LiDAR beams/s: sim.lidar (the shared numba ray caster) against a plain numpy ray-march (all
   beams stepped together by half a cell), same map, same poses along the lane; plus how far
   apart their ranges are.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridges.cdr import CLOCK, DRIVE, IMAGE, ODOMETRY, SCAN  # noqa: E402
from bridges.types import Drive  # noqa: E402
from sim.engine import SimConfig, Simulation  # noqa: E402
from sim.lidar import Lidar, LidarParams  # noqa: E402
from sim.world import World, load_world, resolve_world  # noqa: E402
from skills.pure_pursuit import PurePursuit  # noqa: E402
from skills.trajectory import offset_polyline  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def driving_line(world: World) -> np.ndarray:
    """The path a lane follower drives: the centerline offset 0.3175 m right, twice round."""
    line = offset_polyline(world.lane, 0.3175) if world.kind == "city" else world.lane
    return np.vstack([line, line[1:]])


def drive_lane(sim: Simulation, world: World, seconds: float) -> None:
    """Drive a started ``sim`` for ``seconds`` at 2 m/s by pure pursuit along :func:`driving_line`,
    in 20 ms steps, in-process (no Zenoh, no service)."""
    pp, path = PurePursuit(lookahead=1.0), driving_line(world)
    t = 0.0
    while t < seconds - 1e-9:
        s = sim.car.state
        sim.command(2.0, pp.step(path, s.x, s.y, s.yaw, s.speed).steering)
        t = round(t + 0.02, 9)
        sim.advance(t)


def timed(totals: dict[str, float], name: str, fn, clock=time.perf_counter):
    """``fn``, adding the time of each call on ``clock`` (wall by default) to ``totals[name]``."""
    def wrapper(*a, **kw):
        t0 = clock()
        out = fn(*a, **kw)
        totals[name] += clock() - t0
        return out
    return wrapper


# --- 1a: the engine alone --------------------------------------------------------------------------
def engine_rtf(world: World, seconds: float) -> dict:
    sim = Simulation(world, SimConfig(seed=0))
    parts = {"lidar": 0.0, "camera": 0.0, "score": 0.0}
    # CPU time of this thread (everything runs on it here): a loaded host inflates wall time.
    sim.lidar.scan = timed(parts, "lidar", sim.lidar.scan, time.thread_time)
    sim.camera.render = timed(parts, "camera", sim.camera.render, time.thread_time)
    sim.scorer.update = timed(parts, "score", sim.scorer.update, time.thread_time)
    sim.start()
    t0, cpu0 = time.perf_counter(), time.process_time()
    drive_lane(sim, world, seconds)
    wall = time.perf_counter() - t0
    out = {"rtf": seconds / wall, "wall_s": wall, "infractions": sim.scorer.counts(),
           "sim_cpu_ms_per_sim_s": 1000 * (time.process_time() - cpu0) / seconds}
    out.update({f"{k}_ms_per_sim_s": 1000 * v / seconds for k, v in parts.items()})
    return out


# --- 1b: the node with a responder process ----------------------------------------------------------
def responder(port: int, world_spec: str) -> None:
    """A stand-in service: decode everything, answer each clock with pure pursuit on the latest
    pose that came before it (the simulator puts the next ticks' samples ahead of their clocks)."""
    import zenoh

    from sim.node import client_config

    world = load_world(resolve_world(world_spec))
    path = driving_line(world)
    pp = PurePursuit(lookahead=1.0)
    state = {"pose": None, "n": 0, "next": []}
    s = zenoh.open(client_config(port))
    drive = s.declare_publisher("drive", congestion_control=zenoh.CongestionControl.BLOCK)
    direct = zenoh.handlers.Callback

    def decode(codec, key):
        def cb(sample):
            value = codec.decode(sample.payload.to_bytes())
            state["n"] += 1
            if key == "pose":
                state["next"].append(value)
        return cb

    def on_clock(sample):
        t = CLOCK.decode(sample.payload.to_bytes())
        if state["next"]:
            state["pose"], state["next"] = state["next"][-1], []
        p = state["pose"]
        steer = pp.step(path, p.x, p.y, p.yaw, p.speed).steering if p is not None else 0.0
        drive.put(DRIVE.encode(Drive(t, 2.0, steer)))

    subs = [s.declare_subscriber(k, direct(decode(c, n), indirect=False)) for k, c, n in (
        ("scan", SCAN, "scan"), ("zed/zed_node/rgb/image_rect_color", IMAGE, "image"), ("odom", ODOMETRY, "odom"),
        ("pf/pose/odom", ODOMETRY, "pose"))]
    subs.append(s.declare_subscriber("clock", direct(on_clock, indirect=False)))
    token = s.liveliness().declare_token("racetree/alive/bench")
    sys.stdin.read()  # until the parent closes our stdin
    del token, subs
    s.close()


def node_rtf(world_spec: str, seconds: float) -> dict:
    import zenoh

    from sim.cli import _wait_alive
    from sim.node import SimNode, free_port, router_config

    world = load_world(resolve_world(world_spec))
    port = free_port()
    session = zenoh.open(router_config(port))
    proc = subprocess.Popen([sys.executable, __file__, "--responder", str(port), "--world", world_spec],
                            stdin=subprocess.PIPE)
    try:
        if _wait_alive(session, proc, 30) is None:
            raise RuntimeError("responder did not come up")
        sim = Simulation(world, SimConfig(seed=0))
        node = SimNode(sim, session)
        while node.t < seconds - 1e-9:
            node.tick()
        wall = node.wall_elapsed()
        return {"rtf": seconds / wall, "wall_s": wall, "missed_ticks": node.stats.missed_ticks,
                "published": node.stats.published, "infractions": sim.scorer.counts()}
    finally:
        proc.stdin.close()
        proc.wait(10)
        session.close()


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a live process (Linux /proc), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def breakdown_rtf(seconds: float, camera: bool = True, tree: Path | None = None) -> dict:
    """The city mission with the real service, the node in this process: where the wall time of a
    tick goes (the simulator stepping and rendering ahead, waiting for the drive, the puts) and how
    much CPU each process spends per simulated second (on two cores the sum bounds the factor)."""
    import zenoh

    from sim.cli import _stop, _wait_alive, mission_goals, world_arguments
    from sim.node import SimNode, free_port, router_config

    world = load_world(resolve_world("city"))
    tree = tree or ROOT / "trees" / "city_driving.yaml"
    goals = mission_goals(world, list(world.goals), SimConfig.goal_tolerance)
    port = free_port()
    session = zenoh.open(router_config(port))
    proc = subprocess.Popen([sys.executable, "-m", "racetree", "run", str(tree), "--profile", "sim",
                             "--connect", f"tcp/127.0.0.1:{port}", *world_arguments(world, tree)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    node = None
    try:
        if _wait_alive(session, proc, 60) is None:
            raise RuntimeError("the service did not come up")
        session.put("racetree/goals", json.dumps({"goals": [list(g) for g in goals], "mode": "replace"}))
        time.sleep(0.2)
        sim = Simulation(world, SimConfig(seed=0, goals=tuple(goals), camera_enabled=camera))
        node = SimNode(sim, session)
        phases = {"ahead": 0.0, "wait": 0.0, "put": 0.0}
        sim.advance = timed(phases, "ahead", sim.advance)
        node._publish = timed(phases, "put", node._publish)  # CDR encoding (but a frame's) and the put
        node._cond.wait = timed(phases, "wait", node._cond.wait)
        cpu0, svc0 = time.process_time(), _proc_cpu_s(proc.pid)
        node.tick()  # the first tick includes start-up work on both sides
        cpu0, svc0 = time.process_time(), _proc_cpu_s(proc.pid)
        wall0, t0 = node.wall_elapsed(), node.t
        phases.update(dict.fromkeys(phases, 0.0))  # the wrappers hold this very dict
        while not sim.scorer.done and node.t < seconds - 1e-9:
            node.tick()
        wall, sim_s = node.wall_elapsed() - wall0, node.t - t0
        cpu, svc = time.process_time() - cpu0, _proc_cpu_s(proc.pid) - svc0
        ticks = round(sim_s / node.tick_s)
        out = {"rtf": sim_s / wall, "sim_s": sim_s, "wall_s": wall, "missed_ticks": node.stats.missed_ticks,
               "sim_cpu_ms_per_sim_s": 1000 * cpu / sim_s, "service_cpu_ms_per_sim_s": 1000 * svc / sim_s}
        out.update({f"{k}_ms_per_tick": 1000 * v / ticks for k, v in phases.items()})
        out["other_ms_per_tick"] = 1000 * wall / ticks - sum(out[f"{k}_ms_per_tick"] for k in phases)
        return out
    finally:
        _stop(proc)
        if node is not None:
            node.close()
        session.close()


def service_rtf(world: str, seconds: float) -> dict | None:
    tree = {"city": "city_driving.yaml", "track": "track_racing.yaml"}[world]
    if not (ROOT / "trees" / tree).exists():
        return None
    report = ROOT / f".bench_sim_report_{world}.json"
    cmd = [sys.executable, "-m", "sim", "--world", world, "--max-time", str(seconds), "--report", str(report),
           "--quiet"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if not report.exists():
        return {"error": res.stderr.strip().splitlines()[-3:] if res.stderr else f"exit {res.returncode}"}
    data = json.loads(report.read_text())
    report.unlink()
    data["process_wall_s"] = wall
    return data


def traffic_trees(directory: Path) -> dict[str, Path]:
    """The default city tree, the same without its Traffic branch, and with the camera leaves
    reading every frame (not only where the map gate opens)."""
    import yaml

    src = ROOT / "trees" / "city_driving.yaml"
    doc = yaml.safe_load(src.read_text())
    bare = json.loads(json.dumps(doc))
    bare["root"]["children"] = [c for c in bare["root"]["children"] if c.get("name") != "Traffic"]
    every = json.loads(json.dumps(doc))
    for branch in every["root"]["children"]:
        for leaf in branch.get("children", []) if branch.get("name") == "Traffic" else []:
            if leaf["type"] in ("StopForLight", "StopForSign"):
                leaf["every_frame"] = True
    out = {"default": src}
    for name, d in (("no traffic branch", bare), ("traffic, every frame", every)):
        path = directory / f"{name.replace(' ', '_').replace(',', '')}.yaml"
        path.write_text(yaml.safe_dump(d, sort_keys=False))
        out[name] = path
    return out


def cpu_bound(cpu_ms: list[float], cores: int = 2) -> float:
    """The real-time factor the processes' CPU per simulated second allows on ``cores`` idle
    cores: their sum shares the cores, and none can go faster than one core."""
    return min(1000.0 * cores / sum(cpu_ms), 1000.0 / max(cpu_ms))


def traffic_pairs(seconds: float, rounds: int) -> None:
    """Issue 12's table: the city run with the traffic leaves reading every camera frame, beside
    the run without them and the engine alone, in alternating rounds (the order reversed every
    other round); the real-time factor's median and the CPU per simulated second of each process."""
    import tempfile

    city = load_world(resolve_world("city"))
    rows: dict[str, list[dict]] = {}
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        trees = traffic_trees(Path(tmp))
        runs = [("engine alone", None), *trees.items()]
        for k in range(rounds):
            for name, tree in runs if k % 2 == 0 else runs[::-1]:
                rows.setdefault(name, []).append(engine_rtf(city, seconds) if tree is None
                                                 else breakdown_rtf(seconds, tree=tree))
                loads.append(os.getloadavg()[0])
    rows = {name: rows[name] for name, _ in runs}
    print(f"\n## Real-time factor with the traffic leaves: city world, {seconds:g} s simulated per run, {rounds} "
          f"alternating rounds; load average {min(loads):.1f}-{max(loads):.1f} on {os.cpu_count()} cores")
    print("| run | real-time factor (median) | x vs without traffic leaves | simulator CPU ms / sim s | "
          "service CPU ms / sim s | sum | CPU bound on 2 idle cores | missed ticks |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    base = statistics.median(r["rtf"] for r in rows["no traffic branch"])
    for name, rs in rows.items():
        rtf = statistics.median(r["rtf"] for r in rs)
        cpu = [statistics.median(r["sim_cpu_ms_per_sim_s"] for r in rs)]
        if name != "engine alone":
            cpu.append(statistics.median(r["service_cpu_ms_per_sim_s"] for r in rs))
        missed = sum(r.get("missed_ticks", 0) for r in rs)
        print(f"| {name} | x{rtf:.2f} | {rtf / base:.2f} | {cpu[0]:.0f} | {cpu[1] if len(cpu) > 1 else 0:.0f} | "
              f"{sum(cpu):.0f} | x{cpu_bound(cpu):.1f} | {missed} |")
    e = rows["engine alone"]
    print("engine alone, CPU ms per simulated second by part (median): " + ", ".join(
        f"{k} {statistics.median(r[f'{k}_ms_per_sim_s'] for r in e):.0f}" for k in ("camera", "lidar", "score")))
    print("default: camera leaves only where the traffic map puts a light or sign ahead; every frame: "
          "StopForLight and StopForSign with every_frame: true (issue 12's run)")


# --- 2: LiDAR throughput ----------------------------------------------------------------------------
def numpy_march(occ_map, ox: float, oy: float, theta: np.ndarray, max_range: float) -> np.ndarray:
    """The plain vectorized ray-march a user would write: step every beam half a cell at a time."""
    step = occ_map.resolution / 2
    blocked = occ_map.occupied
    rows, cols = blocked.shape
    c, s = np.cos(theta), np.sin(theta)
    ranges = np.full(theta.shape, max_range)
    alive = np.ones(theta.shape, dtype=bool)
    for k in range(1, int(max_range / step) + 1):
        d = k * step
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        r, q = occ_map.world_to_cell(ox + d * c[idx], oy + d * s[idx])
        inside = (r >= 0) & (r < rows) & (q >= 0) & (q < cols)
        hit = ~inside | blocked[np.clip(r, 0, rows - 1), np.clip(q, 0, cols - 1)]
        hit_idx = idx[hit & inside]
        ranges[hit_idx] = d
        alive[idx[hit]] = False
    return ranges


def lidar_bench(world: World, label: str, n_poses: int = 40) -> dict:
    p = LidarParams(noise_std=0.0)
    lidar = Lidar(world.map, p)
    line = world.lane
    # Distinct poses: the LiDAR reuses its map cast when the pose repeats (a car standing still).
    idx = np.unique(np.linspace(0, len(line) - 2, n_poses).astype(int))
    poses = []
    for i in idx:
        (x0, y0), (x1, y1) = line[i], line[i + 1]
        poses.append((x0, y0, math.atan2(y1 - y0, x1 - x0)))
    lidar.scan(*poses[0])  # JIT/cache warm-up
    rel = p.angle_min + p.angle_increment * np.arange(p.beams)
    ours, peer, diffs = [], [], []
    for x, y, yaw in poses:  # interleaved, so both see the same machine load
        t0 = time.perf_counter()
        a = lidar.scan(x, y, yaw)
        ours.append(time.perf_counter() - t0)
        ox, oy = lidar.origin(x, y, yaw)
        t0 = time.perf_counter()
        b = numpy_march(world.map, ox, oy, yaw + rel, p.max_range)
        peer.append(time.perf_counter() - t0)
        a = np.where(np.isinf(a), p.max_range, a)
        diffs.append(np.abs(a - b))
    d = np.concatenate(diffs)
    ours_bps = p.beams / statistics.median(ours)
    peer_bps = p.beams / statistics.median(peer)
    return {"map": label, "ours_beams_per_s": ours_bps, "numpy_beams_per_s": peer_bps, "ratio": ours_bps / peer_bps,
            "ours_ms_per_scan": 1000 * statistics.median(ours), "numpy_ms_per_scan": 1000 * statistics.median(peer),
            "median_abs_diff_m": float(np.median(d)), "p99_abs_diff_m": float(np.percentile(d, 99))}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--skip-service", action="store_true")
    ap.add_argument("--traffic-pairs", type=int, metavar="N",
                    help="only the traffic leaves' cost: N alternating rounds of the engine alone and the city "
                         "service with, without and with every-frame traffic leaves")
    ap.add_argument("--responder", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--world", default="city", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.responder:
        responder(args.responder, args.world)
        return 0
    import cv2

    cv2.setNumThreads(1)  # as the simulator's process runs (sim/cli.py)
    if args.traffic_pairs:
        traffic_pairs(args.seconds, args.traffic_pairs)
        return 0
    print(f"cv2 threads {cv2.getNumThreads()}, {args.seconds:g} simulated seconds per run")
    city = load_world(resolve_world("city"))
    print("\n## LiDAR (1081 beams, 10 m max range)")
    maps = [(city, "city (maps/city, 0.05 m/px)")]
    basement = DATA / "stata_basement"
    if (basement / "stata_basement.yaml").exists():
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            lane = json.loads((basement / "full-lane.traj").read_text())["points"]
            w = Path(tmp) / "basement.yaml"
            w.write_text(f"map: {basement / 'stata_basement.yaml'}\nlane: {basement / 'full-lane.traj'}\n"
                         f"start: {{x: {lane[0]['x']}, y: {lane[0]['y']}, yaw: 1.3}}\n")
            maps.append((load_world(w), "stata_basement (course map, 0.0504 m/px)"))
    print("| map | sim.lidar beams/s | numpy march beams/s | ratio | ms/scan ours | ms/scan numpy | median / p99 range diff (m) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for world, label in maps:
        r = lidar_bench(world, label)
        print(f"| {label} | {r['ours_beams_per_s']:.3g} | {r['numpy_beams_per_s']:.3g} | {r['ratio']:.0f}x | "
              f"{r['ours_ms_per_scan']:.2f} | {r['numpy_ms_per_scan']:.1f} | "
              f"{r['median_abs_diff_m']:.3f} / {r['p99_abs_diff_m']:.3f} |")

    print("\n## Real-time factor, city world, every sensor at full rate")
    e = engine_rtf(city, args.seconds)
    print(f"engine alone: x{e['rtf']:.1f} real time ({e['wall_s']:.2f} s wall); per simulated second: "
          f"camera {e['camera_ms_per_sim_s']:.0f} ms, lidar {e['lidar_ms_per_sim_s']:.0f} ms, "
          f"scoring {e['score_ms_per_sim_s']:.0f} ms; infractions {e['infractions']}")
    n = node_rtf("city", args.seconds)
    print(f"node + responder process over Zenoh: x{n['rtf']:.1f} real time ({n['wall_s']:.2f} s wall), "
          f"missed ticks {n['missed_ticks']}, published {n['published']}")
    if not args.skip_service:
        b = breakdown_rtf(args.seconds)
        print(f"node + the real service (city mission), measured per tick: x{b['rtf']:.1f} real time over "
              f"{b['sim_s']:.1f} s simulated; the node's main thread per 20 ms tick: stepping and sensors "
              f"{b['ahead_ms_per_tick']:.2f} ms, waiting for a drive {b['wait_ms_per_tick']:.2f} ms, encoding and puts "
              f"{b['put_ms_per_tick']:.2f} ms, rest {b['other_ms_per_tick']:.2f} ms; CPU per simulated second: "
              f"simulator {b['sim_cpu_ms_per_sim_s']:.0f} ms, service {b['service_cpu_ms_per_sim_s']:.0f} ms; "
              f"missed ticks {b['missed_ticks']}")
        b = breakdown_rtf(args.seconds, camera=False)
        print(f"the same without the camera (what it costs): x{b['rtf']:.1f} real time; CPU per simulated second: "
              f"simulator {b['sim_cpu_ms_per_sim_s']:.0f} ms, service {b['service_cpu_ms_per_sim_s']:.0f} ms")
    for world in ([] if args.skip_service else ["city", "track"]):
        s = service_rtf(world, args.seconds)
        if s is None:
            print(f"service on {world}: its tree does not exist yet; skipped")
        elif "error" in s:
            print(f"service on {world}: run failed: {s['error']}")
        else:
            print(f"racetree sim --world {world} (the service in its own process): x{s['realtime_factor']} real "
                  f"time, {s['sim_time_s']} s simulated in {s['wall_time_s']} s; legs {s['legs_completed']}/"
                  f"{s['legs_total']}, infractions {s['infractions']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
