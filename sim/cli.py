"""``racetree sim``: the simulator, the service as a subprocess, a mission, a report.

The racetree CLI mounts this module (``add_arguments`` and ``run``); ``python -m sim`` runs it alone.
The simulator's session is the Zenoh router; the service is started exactly as on a car
(``racetree run TREE --profile sim --connect tcp/127.0.0.1:PORT``), so what is tested is the code
that drives the car.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import yaml
import zenoh

from sim import faults as faultlib
from sim import imperfections, track_lanes
from sim.camera import CameraParams
from sim.car import CarParams
from sim.engine import SimConfig, Simulation
from sim.node import SimNode, client_config, free_port, router_config
from sim.world import WorldError, load_world, resolve_world

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TREES = {"track": ROOT / "trees" / "track_racing.yaml", "city": ROOT / "trees" / "city_driving.yaml"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # "--goals -2.9,23.2;..." (every point of the course basement is negative): argparse takes a
    # word starting with "-" for an option unless it is a plain number; no option here looks like "-2".
    parser._negative_number_matcher = re.compile(r"^-\.?\d")
    parser.add_argument("--world", default="city", help="track, city, or a world YAML file (default: city)")
    parser.add_argument("--tree", help="mission tree YAML (default: trees/track_racing.yaml on a track "
                                       "world, trees/city_driving.yaml otherwise)")
    parser.add_argument("--goals", help='goals "x,y;x,y;..." in the map frame (default: the world\'s); '
                                        "the tree drives back to the start after them, scored as the last leg")
    parser.add_argument("--laps", type=int, help="laps to drive on a track world (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    parser.add_argument("--report", help="write the JSON report here (it is printed either way)")
    parser.add_argument("--plot", help="draw the path and infractions over the map into this PNG")
    parser.add_argument("--camera-noise", type=float, default=3.0, help="per-pixel noise std, grey levels (3)")
    parser.add_argument("--camera-exposure", type=float, default=0.06,
                        help="per-frame exposure gain std, relative (0.06)")
    parser.add_argument("--camera-blur", type=float, default=0.0, help="Gaussian blur sigma in pixels (0: off)")
    parser.add_argument("--camera-latency", type=float, default=CameraParams.latency_s,
                        help=f"seconds from a frame's capture to its delivery ({CameraParams.latency_s:g})")
    parser.add_argument("--no-pose", action="store_true",
                        help="withhold the localized pose (pf/pose/odom): the service must localize itself")
    imperfections.add_arguments(parser)
    parser.add_argument("--lane", type=int, help="track: start in this lane (1 = innermost; default the world's start)")
    parser.add_argument("--clockwise", action="store_true",
                        help="track: race clockwise (the tree then follows the right line of the lane)")
    parser.add_argument("--trace", help="write the driven path (t, x, y every 0.1 s) to this CSV")
    parser.add_argument("--events", help="write the service's events (racetree/events, JSON lines) to this file")
    parser.add_argument("--max-time", type=float, default=600.0, help="stop after this many simulated seconds")
    parser.add_argument("--profile", default="sim", help="car profile the service runs with (default: sim)")
    parser.add_argument("--tick-hz", type=float, help="service tick rate (default: the profile's rates.tick_hz)")
    parser.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="use this Zenoh router (e.g. zenohd on tcp/127.0.0.1:7447) instead of being one; "
                             "the service connects to it too")
    parser.add_argument("--no-service", action="store_true",
                        help="do not start the service; wait for one started by hand (prints the port)")
    parser.add_argument("--startup-timeout", type=float, default=60.0,
                        help="wall seconds to wait for the service's liveliness token")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="inject a fault (repeatable): CHANNEL-KIND@START:DURATION[,PARAM], e.g. "
                             f"scan-dropout@20:0.5; kinds: {', '.join(faultlib.KINDS)} (docs/sim.md)")
    parser.add_argument("--max-age", action="append", default=[], metavar="CHANNEL=S",
                        help="the input deadline the fault report judges staleness by (default: the service's "
                             "own, limits.max_age of its profile, read from racetree/status)")
    parser.add_argument("--stale-reaction", type=float, default=0.1, metavar="S",
                        help="reaction allowed after an input's deadline before the car must brake (0.1 s)")
    parser.add_argument("--record", metavar="FILE.mcap",
                        help="record the run's Zenoh traffic to this MCAP file (racetree record)")


def parse_goals(text: str) -> list[tuple[float, float]]:
    goals = []
    for k, part in enumerate(p for p in text.split(";") if p.strip()):
        xy = part.split(",")
        try:
            x, y = (float(v) for v in xy)
        except ValueError:
            raise ValueError(f"--goals: goal {k + 1} {part.strip()!r} is not 'x,y'") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"--goals: goal {k + 1} is not finite")
        goals.append((x, y))
    if not goals:
        raise ValueError("--goals: no goals given")
    return goals


def _profile_path(profile: str) -> Path:
    """A profile given as a file, or by name (racetree/profiles/NAME.yaml)."""
    path = Path(profile)
    return path if path.is_file() else ROOT / "racetree" / "profiles" / f"{profile}.yaml"


def _tick_hz(profile: str) -> float:
    try:
        return float(yaml.safe_load(_profile_path(profile).read_text())["rates"]["tick_hz"])
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return 50.0


def service_max_ages(session: zenoh.Session, profile: str) -> dict[str, float]:
    """Each input's maximum age as the running service has it (``watchdog.max_age`` of
    ``racetree/status``: the simulator never imports racetree); from a service without one, the
    profile's ``limits.sensor_timeout_s`` for every sensor and the car's command expiry for the clock."""
    for reply in session.get("racetree/status", timeout=5.0):
        with contextlib.suppress(AttributeError, TypeError, ValueError):
            ages = json.loads(reply.ok.payload.to_bytes())["watchdog"]["max_age"]
            return {ch: float(ages[ch]) for ch in faultlib.CHANNELS if ch in ages}
    try:
        default = float(((yaml.safe_load(_profile_path(profile).read_text()) or {}).get("limits") or {}).get("sensor_timeout_s", 0.5))
    except (OSError, AttributeError, TypeError, ValueError, yaml.YAMLError):
        default = 0.5
    return {**dict.fromkeys(faultlib.SENSORS, default), "clock": SimNode.COMMAND_TIMEOUT_S}


def mission_goals(world, goals: list[tuple[float, float]], tolerance: float) -> list[tuple[float, float]]:
    """The legs the simulator scores: the goals, then the return to start (unless the last goal is it)."""
    sx, sy, _ = world.start
    if not goals or math.hypot(goals[-1][0] - sx, goals[-1][1] - sy) > tolerance:
        goals = [*goals, (sx, sy)]
    return goals


def world_arguments(world, tree: Path) -> list[str]:
    """``--set`` options binding the tree's world arguments to this world's files.

    A tree names its map, centerline and traffic map (lights, signs) as tree arguments
    (docs/trees.md); the simulator binds those the tree declares to the world it simulates, so one
    tree drives any world. The service's loader checks them like any other parameter value."""
    try:
        declared = (yaml.safe_load(tree.read_text()) or {}).get("args") or {}
    except (OSError, AttributeError, yaml.YAMLError):
        return []  # the service reports the tree's own problems with their positions
    files = {"map": world.map_file, "centerline": world.lane_file, "traffic": world.path.resolve()}
    return [arg for name, value in files.items() if name in declared and value is not None
            for arg in ("--set", f"{name}={value}")]


def _bad(message: str) -> int:
    print(message, file=sys.stderr)
    return 2


def _wait_alive(session: zenoh.Session, proc: subprocess.Popen | None, timeout: float) -> str | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.liveliness().get("racetree/alive/*", timeout=0.5):
            if reply.ok is not None:
                return str(reply.ok.key_expr)
        if proc is not None and proc.poll() is not None:
            return None
        time.sleep(0.1)
    return None


class ServiceWatch:
    """Whether the service is there: its process runs (when the simulator started it) and its
    liveliness token is up. While it is not (it died, or the router or link is down) the node
    waits for no drive command: the car's mux runs out its last command and stops it, and the
    world goes on at the wall clock's pace until the service is back."""

    def __init__(self, session: zenoh.Session, proc: subprocess.Popen | None):
        self.proc = proc
        self.tokens: set[str] = set()
        self.lost = 0  # times the last token went away
        self._sub = session.liveliness().declare_subscriber("racetree/alive/*", self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.tokens.add(key)
        elif key in self.tokens:
            self.tokens.discard(key)
            if not self.tokens:
                self.lost += 1

    def alive(self) -> bool:
        return bool(self.tokens) and (self.proc is None or self.proc.poll() is None)


def _stop(proc: subprocess.Popen | None, timeout: float = 5.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run(args: argparse.Namespace) -> int:
    try:
        world = load_world(resolve_world(args.world))
    except WorldError as exc:
        return _bad(str(exc))
    laps = 0
    if world.kind == "track" and not args.goals:
        laps = args.laps if args.laps is not None else 1
        if laps < 1:
            return _bad("--laps must be at least 1")
        goals: list[tuple[float, float]] = []
    else:
        try:
            goals = parse_goals(args.goals) if args.goals else list(world.goals)
        except ValueError as exc:
            return _bad(str(exc))
        if not goals:
            return _bad(f"--goals: {world.path} has no default goals; give --goals \"x,y;x,y\"")
        for k, (gx, gy) in enumerate(goals):
            if not world.map.is_free_world(gx, gy):
                return _bad(f"--goals: goal {k + 1} ({gx:g}, {gy:g}) is not on a free cell of {world.map.source}")
    try:
        faults = faultlib.parse_faults(args.fault)
        max_ages = faultlib.parse_max_ages(args.max_age)
    except faultlib.FaultError as exc:
        return _bad(str(exc))
    if not (math.isfinite(args.stale_reaction) and args.stale_reaction >= 0):
        return _bad(f"--stale-reaction must be a number >= 0, got {args.stale_reaction}")
    for name in ("camera_noise", "camera_exposure", "camera_blur", "camera_latency"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            return _bad(f"--{name.replace('_', '-')} must be a number >= 0, got {value}")
    try:
        car_imperfect, camera_imperfect = imperfections.chosen(args)
        world, floor = _track_start(world, args)
    except ValueError as exc:
        return _bad(str(exc))
    camera = CameraParams(noise_std=args.camera_noise, gain_std=args.camera_exposure, blur_sigma=args.camera_blur,
                          bias_std=CameraParams.bias_std if args.camera_exposure > 0 else 0.0,
                          latency_s=args.camera_latency, **camera_imperfect)
    # The service gets the goals as given and drives back to its start itself (the tree's job);
    # the simulator still scores the return to start as the last leg.
    scored = mission_goals(world, goals, SimConfig.goal_tolerance) if not laps else []
    config = SimConfig(seed=args.seed, laps=laps, goals=tuple(scored), camera=camera, pose_enabled=not args.no_pose,
                       car=CarParams(**car_imperfect))
    tree = None
    if not args.no_service:
        tree = Path(args.tree).resolve() if args.tree else DEFAULT_TREES["track" if world.kind == "track" else "city"]
        if not tree.is_file():
            return _bad(f"{tree}: mission tree not found (give --tree FILE)")
    if floor is not None and not args.quiet:
        print(floor, file=sys.stderr)
    tick_s = 1.0 / (args.tick_hz or _tick_hz(args.profile))

    # The camera renders on one worker beside the physics (sim.node): OpenCV's own thread pool
    # would only split each warp across the same two cores the service needs, for 15 ms of CPU
    # more per simulated second and no faster a run.
    cv2.setNumThreads(1)
    port = args.port or free_port()
    endpoint = args.connect or f"tcp/127.0.0.1:{port}"
    session = zenoh.open(client_config(args.connect) if args.connect else router_config(port))
    proc = None
    node = None
    recorder = None
    events: list[bytes] = []
    event_log = session.declare_subscriber("racetree/events", lambda sample: events.append(sample.payload.to_bytes())) \
        if args.events else None
    scratch = None
    try:
        if args.record:
            recorder = _start_recorder(args.record, endpoint, args.startup_timeout)
            if recorder is None:
                return 1
        if tree is not None:
            if args.clockwise:
                scratch = tempfile.TemporaryDirectory(prefix="racetree-sim-")
                tree = _clockwise_tree(tree, Path(scratch.name))
            cmd = [sys.executable, "-m", "racetree", "run", str(tree), "--profile", args.profile,
                   "--connect", endpoint, *world_arguments(world, tree)]
            proc = subprocess.Popen(cmd, stdout=sys.stderr, cwd=str(ROOT))
        else:
            print(f"sim: {'connected to' if args.connect else 'router on'} {endpoint}; waiting for racetree/alive/*",
                  file=sys.stderr)
        sim = Simulation(world, config)
        injector = None
        if faults:
            periods = {"scan": 1.0 / config.lidar.rate_hz, "pose": 1.0 / config.lidar.rate_hz,
                       "image": 1.0 / config.camera.rate_hz, "odom": 1.0 / config.odom_rate_hz, "clock": tick_s}
            injector = faultlib.FaultInjector(faults, tick_s, {"image": config.camera.latency_s}, periods)
        watch = ServiceWatch(session, proc)
        node = SimNode(sim, session, tick_s=tick_s, realtime=args.realtime, faults=injector, peer_alive=watch.alive)
        alive = _wait_alive(session, proc, args.startup_timeout)
        if alive is None:
            why = f"exited with code {proc.returncode}" if proc is not None and proc.poll() is not None else \
                f"no racetree/alive/* token within {args.startup_timeout:g} s"
            print(f"sim: the service {why}", file=sys.stderr)
            return 1
        if faults:
            max_ages = {**service_max_ages(session, args.profile), **max_ages}
        if goals:
            session.put("racetree/goals", json.dumps({"goals": [list(g) for g in goals], "mode": "replace"}))
            time.sleep(0.2)  # let the goal intake take them before the first tick
        last_line = 0.0
        away = None  # (sim time, wall time) when the service went away
        try:
            while not sim.scorer.done and node.t < args.max_time - 1e-9:
                if proc is not None and proc.poll() is not None:
                    print(f"\nsim: the service exited with code {proc.returncode} at t = {node.t:.2f} s",
                          file=sys.stderr)
                    break
                if watch.alive():
                    away = None
                else:  # no service: the world goes on at the wall clock's pace
                    away = away or (node.t, time.perf_counter())
                    ahead = (node.t - away[0]) - (time.perf_counter() - away[1])
                    if ahead > 0:
                        time.sleep(ahead)
                node.tick()
                if not args.quiet and node.wall_elapsed() - last_line >= 1.0:
                    last_line = node.wall_elapsed()
                    _progress(node)
        except KeyboardInterrupt:  # Ctrl-C: still report what was driven so far
            print(f"\nsim: interrupted at t = {node.t:.2f} s", file=sys.stderr)
        wall = node.wall_elapsed()
        if not args.quiet:
            _progress(node)
            print(file=sys.stderr)
        report = sim.report(wall)
        if injector is not None:
            car = config.car
            report["faults"] = injector.report(max_ages, args.stale_reaction, car.latency_s, car.max_accel,
                                               car.max_decel)
        text = json.dumps(report, indent=2)
        print(text)
        if args.report:
            Path(args.report).write_text(text + "\n")
        if event_log is not None:
            _stop(proc)  # its last events (the stop) are in before the file is written
            time.sleep(0.2)
            Path(args.events).write_bytes(b"".join(e.rstrip(b"\n") + b"\n" for e in list(events)))
        if args.trace:
            lines = ["t,x,y"] + [f"{t:.3f},{x:.6f},{y:.6f}" for t, x, y in sim.scorer.path]
            Path(args.trace).write_text("\n".join(lines) + "\n")
        if args.plot:
            from sim.plot import plot_run

            plot_run(world, sim.scorer, args.plot, f"{world.name}, seed {args.seed}")
        if node.stats.missed_ticks or node.stats.dropped:
            print(f"sim: {node.stats.missed_ticks} missed ticks, {node.stats.dropped} undecodable commands",
                  file=sys.stderr)
        return 0 if report["completed"] else 1
    finally:
        _stop(proc)
        _stop(recorder, timeout=120)  # after the service, so its last status and snapshot are in the file;
        # the recorder finishes writing what it queued (camera frames) before it closes the file
        if node is not None:
            node.close()
        session.close()
        if scratch is not None:
            scratch.cleanup()


def _track_start(world, args: argparse.Namespace):
    """The world with ``--lane`` / ``--clockwise`` applied, and a line on its lap floor (track)."""
    if world.kind != "track":
        if args.lane is not None or args.clockwise:
            raise ValueError("--lane and --clockwise need a track world")
        return world, None
    if args.lane is not None or args.clockwise:
        world = track_lanes.start_in_lane(world, args.lane or track_lanes.lane_of_start(world), args.clockwise)
    lane = track_lanes.lane_of_start(world)
    length = track_lanes.running_line_m(world, lane)
    return world, (f"sim: lane {lane}, {'clockwise' if args.clockwise else 'counter-clockwise'}: running line "
                   f"{length:.2f} m ({track_lanes.RUNNING_OFFSET_M:g} m outside the inner line), lap floor "
                   f"{track_lanes.lap_floor_s(world, lane):.3f} s at 4 m/s")


def tree_with(tree: Path, out: Path, kind: str, **params) -> Path:
    """A copy of the tree file, written to ``out``, with ``params`` set on every ``kind`` leaf."""
    doc = yaml.safe_load(tree.read_text())

    def walk(node):
        if isinstance(node, dict):
            if node.get("type") == kind:
                node.update(params)
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(doc)
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _clockwise_tree(tree: Path, out_dir: Path) -> Path:
    """The tree with every FollowLane on the right line: clockwise, the inner line is on the right."""
    return tree_with(tree, out_dir / tree.name, "FollowLane", side="right")


def _start_recorder(path: str, endpoint: str, timeout: float) -> subprocess.Popen | None:
    """``racetree record`` as a process of its own (the simulator never imports racetree), started
    before the service and waited for (its liveliness token), so the file holds the whole run."""
    cmd = [sys.executable, "-m", "racetree", "record", path, "--connect", endpoint]
    proc = subprocess.Popen(cmd, stdout=sys.stderr, cwd=str(ROOT))
    deadline = time.monotonic() + timeout
    with zenoh.open(client_config(endpoint)) as probe:
        while time.monotonic() < deadline and proc.poll() is None:
            if any(r.ok is not None for r in probe.liveliness().get("racetree/recorder/*", timeout=0.5)):
                return proc
            time.sleep(0.1)
    print(f"sim: the recorder {'exited' if proc.poll() is not None else 'did not start'} (racetree record {path})",
          file=sys.stderr)
    _stop(proc)
    return None


def _progress(node: SimNode) -> None:
    sc = node.sim.scorer
    wall = node.wall_elapsed()
    rtf = node.t / wall if wall > 0 else 0.0
    n = sum(sc.counts().values())
    line = (f"sim {node.t:7.1f} s  x{rtf:5.1f} realtime  legs {sc.legs_completed}/{sc.legs_total}  "
            f"infractions {n}  missed ticks {node.stats.missed_ticks}")
    end = "\r" if sys.stderr.isatty() else "\n"
    print(line, end=end, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
