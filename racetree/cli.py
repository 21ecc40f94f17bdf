"""``racetree``: check, render and run mission trees; send goals; read status; simulate.

Exit codes, for scripts: 0 success, 1 a runtime failure (nothing answered, a goal was rejected),
2 invalid input (a file with errors, a bad argument), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
import time
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_INPUT = 0, 1, 2
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROOT = Path(__file__).resolve().parents[1]


def _input_error(exc) -> int:
    print(exc, file=sys.stderr)
    return EXIT_INPUT


# --- check / render ---------------------------------------------------------------------------

def _sniff(path: Path) -> str:
    """Which loader a YAML file is for, by its top-level keys."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return "tree"  # the tree loader reports the read or syntax error with its position
    if isinstance(data, dict) and "root" not in data and "map" in data:
        return "world"
    if isinstance(data, dict) and "root" not in data and set(data) & {"zenoh", "keys", "key_style", "limits", "rates"}:
        return "profile"
    return "tree"


def _tree_args(args) -> dict:
    """The ``--set NAME=VALUE`` tree arguments; raises ValueError with a message for the user."""
    from racetree.loader import parse_assignments

    return parse_assignments(getattr(args, "set", None) or [])


def cmd_check(args) -> int:
    from racetree.diagnostics import InputError
    from racetree.loader import load
    from racetree.profile import load_profile

    try:
        tree_args = _tree_args(args)
    except ValueError as exc:
        return _input_error(exc)
    failed = False
    for name in args.files:
        path = Path(name)
        kind = _sniff(path)
        try:
            if kind == "profile":
                load_profile(str(path))
                print(f"{path}: ok (profile)")
            elif kind == "world":
                from sim.world import WorldError, load_world

                try:
                    load_world(path)
                except WorldError as exc:  # the simulator keeps its own error type (it never imports racetree)
                    raise InputError([]) from exc
                print(f"{path}: ok (world)")
            else:
                spec = load(path, args=tree_args)
                spec.build()
                bound = "".join(f", {k}={v}" for k, v in spec.args.items())
                print(f"{path}: ok ({spec.node_count()} nodes{bound})")
        except InputError as exc:
            failed = True
            print(exc.__cause__ if exc.__cause__ is not None else exc, file=sys.stderr)
    return EXIT_INPUT if failed else EXIT_OK


def cmd_render(args) -> int:
    from racetree import render
    from racetree.diagnostics import InputError
    from racetree.loader import load

    try:
        spec = load(args.file)
        root = spec.build()
    except InputError as exc:
        return _input_error(exc)
    text = {"ascii": render.ascii_tree, "dot": render.dot_tree,
            "svg": lambda r: render.svg_tree(r, spec.name)}[args.format](root)
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    return EXIT_OK


# --- run ---------------------------------------------------------------------------------------

def _progress_line(status: dict) -> str:
    if status.get("waiting_for"):
        return f"[{status['clock']}] {status['state']}: {status['hint']}"
    t = status["ticks"]
    d = status["drive"]
    tick = f"{t.get('median_ms', 0):.2f}/{t.get('max_ms', 0):.1f} ms" if "median_ms" in t else "-"
    when = status["time"] if status["clock"] == "sim" else status["uptime_s"]
    return (f"[{status['clock']} {when:9.2f}s] ticks {t['count']} ({t['wall_hz']:.0f}/s wall) tick {tick} "
            f"| goals {len(status['goals'])} {status['mission']} | drive {d['speed']:+.2f} m/s {d['steering_angle']:+.3f} rad "
            f"<- {d['source']}: {d['reason']}")


def _progress(service, stop: threading.Event, every: float) -> None:
    tty = sys.stderr.isatty()
    while not stop.wait(every):
        line = _progress_line(service.status())
        sys.stderr.write(("\r" + line[:160].ljust(160)) if tty else line + "\n")
        sys.stderr.flush()
    if tty:
        sys.stderr.write("\n")


def cmd_run(args) -> int:
    from racetree.diagnostics import InputError
    from racetree.mission import Missions, parse_missions
    from racetree.profile import load_profile
    from racetree.reload import Reloader, TreeSource
    from racetree.service import Service

    try:
        source = TreeSource(Path(args.tree), _tree_args(args))
        spec = source.load()
        profile = load_profile(args.profile)
        # the missions it may switch to: each checked now (their declared defaults), loaded again at a switch
        allowed = {name: TreeSource(Path(path)) for name, path in parse_missions(args.mission or []).items()}
        for mission in allowed.values():
            mission.load()
    except (InputError, ValueError) as exc:
        return _input_error(exc)
    if spec.name in allowed and allowed[spec.name].path.resolve() != source.path.resolve():
        return _input_error(f"--mission {spec.name}=... names another file than the running tree '{spec.name}'")
    allowed[spec.name] = source
    if args.namespace is not None:
        profile.zenoh.namespace = args.namespace or None
    if args.tick_hz:
        profile.tick_hz = args.tick_hz
    # Setting up can take seconds (maps, compiled kernels, the Zenoh session): say so, or it looks hung.
    print(f"racetree: setting up '{spec.name}' (loading maps, compiling kernels, opening Zenoh)...", file=sys.stderr)
    try:
        service = Service(spec, profile, name=args.name, connect=args.connect or None, listen=args.listen or None,
                          mode=args.mode)
    except InputError as exc:
        return _input_error(exc)
    except Exception as exc:  # zenoh.ZError and friends: say what failed, no traceback
        print(f"racetree run: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAIL
    missions = Missions(service, allowed, current=spec.name)
    reloader = Reloader(service, missions.current_source)
    interrupted = []

    def on_signal(signum, _frame):
        interrupted.append(signum)
        service.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"racetree: running '{spec.name}' ({spec.node_count()} nodes) with profile '{profile.name}', "
          f"{profile.tick_hz:g} Hz on the {profile.clock} clock; alive at {service.alive_key}", file=sys.stderr)
    done = threading.Event()
    if not args.quiet:
        threading.Thread(target=_progress, args=(service, done, args.progress_every), daemon=True).start()
    if args.watch:
        print(f"racetree: watching {', '.join(spec.files)} (an edit reloads the tree)", file=sys.stderr)
        reloader.start()
    try:
        service.run(max_ticks=args.ticks, duration=args.duration)
    finally:
        done.set()
        reloader.stop()
    stats = service.runner.stats.summary()
    print(f"racetree: stopped after {stats['count']} ticks (median {stats.get('median_ms', 0):.3f} ms, "
          f"p99 {stats.get('p99_ms', 0):.3f} ms, {stats['overruns']} overruns)", file=sys.stderr)
    return 130 if interrupted and signal.SIGINT in interrupted else EXIT_OK


# --- goal / status (clients) -------------------------------------------------------------------

def _client_session(args):
    import zenoh

    secured = getattr(args, "zenoh_config", None)  # TLS and credentials (racetree security init)
    conf = zenoh.Config.from_file(secured) if secured else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if args.connect or not secured:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect or [DEFAULT_ENDPOINT]))
    if args.namespace:
        conf.insert_json5("namespace", json.dumps(args.namespace))
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise SystemExit(_fail(f"cannot reach a Zenoh router at {', '.join(args.connect or [DEFAULT_ENDPOINT])}: {exc}")) from None


def _fail(message: str) -> int:
    print(f"racetree: {message}", file=sys.stderr)
    return EXIT_FAIL


#: argparse takes any word that starts with "-" for an option unless it is a plain negative number
#: ("-2.9", not "-2.9,23.2"), and every point of the course basement is negative. A word that starts
#: with "-" and a digit (or "-." and a digit) is a value here: no racetree option looks like that.
NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def take_negative_values(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Let ``parser`` read "-2.9,23.2" as a value, as Python 3.13's argparse does."""
    parser._negative_number_matcher = NEGATIVE_VALUE  # the one hook argparse has for this (3.11, 3.12)
    return parser


def _parse_point(text: str) -> list[float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a goal is x,y in metres (e.g. 3.5,-1.2), got {text!r}") from None
    return [x, y]


def cmd_goal(args) -> int:
    if args.cancel == bool(args.points):
        print("racetree goal: give goal points (x,y ...) or --cancel, not both or neither", file=sys.stderr)
        return EXIT_INPUT
    payload = {"cancel": True} if args.cancel else {"goals": args.points, "mode": "append" if args.append else "replace"}
    return _put_and_wait(args, "racetree/goals", json.dumps(payload),
                         {"goal_accepted": EXIT_OK, "goals_cancelled": EXIT_OK, "goal_rejected": EXIT_FAIL})


def cmd_mission(args) -> int:
    return _put_and_wait(args, "racetree/mission", args.name,
                         {"mission_switched": EXIT_OK, "mission_rejected": EXIT_FAIL, "mission_failed": EXIT_FAIL})


def _put_and_wait(args, key: str, payload: str, answers: dict[str, int]) -> int:
    """Put ``payload`` on ``key`` and print the service's first answer on racetree/events (one of
    ``answers``: event type -> exit code), or fail after ``args.wait`` seconds."""
    session = _client_session(args)
    got: list[dict] = []
    answered = threading.Event()

    def on_event(sample) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if event.get("type") in answers:
            got.append(event)
            answered.set()

    try:
        sub = session.declare_subscriber("racetree/events", on_event) if args.wait > 0 else None
        time.sleep(0.05 if sub else 0)
        session.put(key, payload)
        if args.wait <= 0:
            print(payload)
            return EXIT_OK
        if not answered.wait(args.wait):
            return _fail(f"sent {payload} on {key} but no service answered on racetree/events within {args.wait:g} s")
        print(json.dumps(got[0]))
        return answers[got[0]["type"]]
    finally:
        session.close()


def cmd_status(args) -> int:
    session = _client_session(args)
    try:
        replies = [r for r in session.get("racetree/status", timeout=args.timeout) if r.ok is not None]
    finally:
        session.close()
    if not replies:
        return _fail(f"no service answered racetree/status within {args.timeout:g} s")
    for reply in replies:
        status = json.loads(reply.ok.payload.to_bytes())
        print(json.dumps(status, indent=None if args.compact else 2))
    return EXIT_OK


# --- sim / demo ----------------------------------------------------------------------------------

def _sim_module():
    try:
        import sim.cli as sim_cli
    except ImportError:
        return None
    return sim_cli if hasattr(sim_cli, "add_arguments") else None


def cmd_demo(args) -> int:
    sim_cli = _sim_module()
    if sim_cli is None:
        return _fail("the simulator is not installed in this checkout")
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    parser = argparse.ArgumentParser(prog="racetree sim")
    sim_cli.add_arguments(parser)
    sim_args = parser.parse_args(["--world", "city", "--report", str(out / "demo_report.json"),
                                  "--plot", str(out / "demo_path.png")])
    return sim_cli.run(sim_args)


# --- parser -------------------------------------------------------------------------------------

def _client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", metavar="EP",
                   help=f"Zenoh endpoint of a router or of the service (default {DEFAULT_ENDPOINT}); repeatable")
    p.add_argument("--namespace", metavar="NS", help="the service's namespace (keys are prefixed NS/)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh client config with TLS and credentials, e.g. clients/operator-NAME.json5 from `racetree security init`")


def build_parser(with_sim: bool = True, command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="racetree",
        description="Behavior-tree orchestration for small autonomous racecars over Zenoh.",
        epilog="Exit codes: 0 ok, 1 runtime failure, 2 invalid input. Docs: README.md, docs/trees.md, docs/keys.md.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("check", help="validate tree, profile and world files (FILE:LINE:COL errors, exit 2)")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="bind a tree argument (default: the tree's declared defaults); repeatable")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("render", help="draw a tree as ascii, dot or svg")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--format", choices=("ascii", "dot", "svg"), default="ascii")
    p.add_argument("-o", "--output", metavar="OUT", help="write here instead of stdout")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("run", help="run a tree as the service, against a car or a simulator over Zenoh")
    p.add_argument("tree", metavar="TREE")
    p.add_argument("--profile", default="sim", help="car profile: a name in racetree/profiles (sim, local, course_car) or a path")
    p.add_argument("--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to (overrides the profile); repeatable")
    p.add_argument("--listen", action="append", metavar="EP", help="Zenoh endpoint to listen on (overrides the profile); repeatable")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="bind a tree argument, e.g. --set map=FILE (a relative path is from the working directory); "
                        "repeatable")
    p.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh session mode (overrides the profile)")
    p.add_argument("--namespace", metavar="NS", help="prefix every key with NS/ (overrides the profile)")
    p.add_argument("--name", default="racetree", help="service name, for racetree/alive/<name> (default racetree)")
    p.add_argument("--tick-hz", type=float, help="tick rate (overrides the profile)")
    p.add_argument("--ticks", type=int, help="stop after this many ticks")
    p.add_argument("--duration", type=float, help="stop after this many clock seconds")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--progress-every", type=float, default=2.0, metavar="S", help="progress line period (s)")
    p.add_argument("--watch", action="store_true",
                   help="reload the tree when its file (or a file it includes) changes; a bad edit is refused "
                        "with its errors on racetree/events and the running tree goes on")
    p.add_argument("--mission", action="append", metavar="NAME=FILE",
                   help="a tree `racetree mission NAME` (racetree/mission) may switch to; repeatable. The running "
                        "tree is allowed under its own name")
    p.set_defaults(func=cmd_run)

    p = take_negative_values(sub.add_parser("goal", help="send goals to a running service on racetree/goals"))
    p.add_argument("points", nargs="*", type=_parse_point, metavar="X,Y", help="goal points in the map frame, in order")
    p.add_argument("--append", action="store_true", help="append to the current goals instead of replacing them")
    p.add_argument("--cancel", action="store_true", help="clear all goals")
    p.add_argument("--wait", type=float, default=2.0, metavar="S",
                   help="wait this long for the service's accept/reject event (0: fire and forget)")
    _client_options(p)
    p.set_defaults(func=cmd_goal)

    p = sub.add_parser("mission", help="switch a running service to another of its missions (racetree/mission)")
    p.add_argument("name", metavar="NAME", help="a mission the service allows (racetree run --mission NAME=FILE, "
                                                 "or the running tree's name)")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="wait this long for the service's switched/rejected event (0: fire and forget); "
                        "the new tree's setup may load maps")
    _client_options(p)
    p.set_defaults(func=cmd_mission)

    p = sub.add_parser("status", help="query a running service's status (JSON)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S")
    p.add_argument("--compact", action="store_true", help="one line of JSON")
    _client_options(p)
    p.set_defaults(func=cmd_status)

    # The simulator imports the camera and physics (seconds of start-up): mount it only when the
    # command line asks for it, so `racetree goal` and friends start fast.
    sim_cli = _sim_module() if with_sim else None
    sim_help = "simulate a mission: simulator and service over real Zenoh"
    if sim_cli is not None:
        p = sub.add_parser("sim", help=sim_help)
        sim_cli.add_arguments(p)
        p.set_defaults(func=sim_cli.run)
    else:
        sub.add_parser("sim", help=sim_help, add_help=False)
    p = sub.add_parser("demo", help="the default simulated mission (what `make demo` runs)")
    p.set_defaults(func=cmd_demo)
    _mount_modules(sub, command)
    from racetree import tools  # view, record, replay, nodes, schema

    tools.add_commands(sub)
    return parser


# Commands kept in modules of their own, imported only when the command line asks for one.
MODULE_COMMANDS = {
    "deploy": ("racetree.deploy.cli", "install, upgrade, roll back or inspect racetree on a car over ssh"),
    "security": ("racetree.security", "generate the CA, certificates, passwords and access control for a car"),
    "deadman": ("racetree.deadman", "on the car: put stops on the safety key while the service is not driving"),
}


def _mount_modules(sub, command: str | None) -> None:
    import importlib

    for name, (module, help_text) in MODULE_COMMANDS.items():
        if command != name:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=mod.__doc__.split("\n\n")[0])
        mod.add_arguments(p)
        p.set_defaults(func=mod.run)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(with_sim=command == "sim", command=command)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
