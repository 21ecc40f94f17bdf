"""``racetree deploy --host user@car``: build a bundle, copy it over ssh, install and start it on the car.

A second deploy upgrades in place and keeps the previous release; ``--rollback`` returns to it;
``--status`` reports the releases, the units and the liveliness tokens seen on the car's router.
``--bundle DIR`` writes the bundle for an offline install (``sh DIR/install.sh`` on the car), and
``--dry-run`` prints every step and writes nothing. docs/deploy.md walks through a first install.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path

from racetree.deploy.bundle import DeployError, Options, Step, plan
from racetree.deploy.remote import Car, RemoteError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", metavar="USER@CAR", help="the car, as ssh takes it (a Host alias works)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--status", action="store_true", help="report releases, unit states and liveliness tokens")
    what.add_argument("--rollback", action="store_true", help="return to the previous release and restart")
    what.add_argument("--bundle", metavar="DIR", help="write the bundle here (offline install: sh DIR/install.sh)")
    p.add_argument("--dry-run", action="store_true", help="print every step; write nothing, change nothing")
    p.add_argument("--profile", default="course_car", help="car profile, name or path (default course_car)")
    p.add_argument("--tree", action="append", metavar="TREE",
                   help="tree file to ship; the first is the one the service runs; repeatable (default trees/track_racing.yaml)")
    p.add_argument("--security", metavar="DIR", help="a `racetree security init` directory: TLS, mTLS, passwords, ACL")
    p.add_argument("--root", default="/opt/racetree", help="install root on the car (default /opt/racetree)")
    p.add_argument("--bridge", default="bundled", metavar="bundled|none|PATH",
                   help="bundled: zenohd + ros2dds plugin from scripts/build_zenoh_bridge.sh; PATH: the car's own "
                        "zenoh-bridge-ros2dds; none: a router already runs there")
    p.add_argument("--zenoh-port", type=int, default=7447, help="the car router's port (default 7447)")
    p.add_argument("--listen-host", default="0.0.0.0", help="address the car's router listens on (default all)")
    p.add_argument("--ros-domain", type=int, default=0, help="ROS_DOMAIN_ID of the car's DDS nodes")
    p.add_argument("--ros-distro", default="humble", help="the car's ROS 2 distro (the bridge's Gid layout depends on it)")
    p.add_argument("--router-env", action="append", default=[], metavar="K=V", help="environment for the router unit")
    p.add_argument("--wheelhouse", metavar="DIR", help="take every wheel from here, not the package index")
    p.add_argument("--name", default="racetree", help="service name (its token racetree/alive/NAME)")
    p.add_argument("--ssh-config", metavar="FILE", help="ssh -F FILE")
    p.add_argument("--ssh-port", type=int, help="ssh -p PORT")
    p.add_argument("--identity", metavar="KEY", help="ssh -i KEY")


def _options(args) -> Options:
    env = {}
    for item in args.router_env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise DeployError(f"--router-env takes KEY=VALUE, got {item!r}")
        env[key] = value
    opts = Options(root=args.root.rstrip("/") or "/", profile=args.profile, security=Path(args.security) if args.security else None,
                   bridge=args.bridge, port=args.zenoh_port, listen_host=args.listen_host, ros_domain=args.ros_domain,
                   ros_distro=args.ros_distro, router_env=env, wheelhouse=Path(args.wheelhouse) if args.wheelhouse else None,
                   name=args.name)
    if args.tree:
        opts.trees = args.tree
    return opts


def _car(args) -> Car:
    if not args.host:
        raise DeployError("--host USER@CAR is needed (or --bundle DIR for an offline install)")
    return Car(args.host, args.ssh_config, args.ssh_port, args.identity)


def _agent(opts: Options, command: str) -> list[str]:
    """The car-side agent of the current release, or a clear word when nothing is installed."""
    python = shlex.quote(f"{opts.root}/current/bin/python")
    return ["sh", "-c", f"test -x {python} || {{ echo 'nothing is installed under {opts.root} "
                        f"(no current release)' >&2; exit 3; }}; exec {python} -m racetree.deploy.agent {command} "
                        f"--root {shlex.quote(opts.root)}"]


def _print_steps(steps: list[Step]) -> None:
    for i, step in enumerate(steps, 1):
        print(f"  {i}. {step.what}")


def _run_steps(steps: list[Step]) -> None:
    for i, step in enumerate(steps, 1):
        print(f"racetree deploy: {i}/{len(steps)} {step.what}", file=sys.stderr, flush=True)
        step.run()


def _report(status: dict) -> None:
    cur = status.get("current") or {}
    prev = status.get("previous") or {}
    print(f"racetree deploy: {status['root']} runs {cur.get('release', 'nothing')} "
          f"(previous {prev.get('release', 'none')}) under {status['manager']}", file=sys.stderr)
    for unit, st in status.get("units", {}).items():
        print(f"  {unit:<18} {st['state']:<10} pid {st.get('pid') or '-':<8} release {st.get('release') or '-'}"
              f"  restarts {st.get('restarts', 0)}", file=sys.stderr)
    print(f"  liveliness: {', '.join(status.get('alive') or []) or 'none'}"
          + (f" ({status['alive_error']})" if status.get("alive_error") else ""), file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from racetree.diagnostics import InputError

    try:
        return _run(args)
    except InputError as exc:  # a tree or profile with errors: FILE:LINE:COL, exit 2 as everywhere
        print(exc, file=sys.stderr)
        return 2
    except (DeployError, RemoteError) as exc:
        print(f"racetree deploy: {exc}", file=sys.stderr)
        return 1


def _run(args) -> int:
    opts = _options(args)
    if args.status or args.rollback:
        car = _car(args)
        argv = _agent(opts, "status" if args.status else "rollback")
        if args.dry_run:
            print("racetree deploy (dry run): would run on the car:\n  " + " ".join(car.command(argv)))
            return 0
        try:
            out, code = car.run(argv, stream=True), 0
        except RemoteError as exc:
            if not exc.stdout.strip().startswith("{"):
                raise DeployError(str(exc)) from None
            out, code = exc.stdout, 1
        status = json.loads(out)
        print(json.dumps(status, indent=2))
        _report(status)
        return code
    if args.bundle:
        out = Path(args.bundle)
        if out.exists() and any(out.iterdir()):
            raise DeployError(f"{out} exists and is not empty")
        meta, steps = plan(opts, out)
        if args.dry_run:
            print(f"racetree deploy (dry run): would write the bundle {out} with these steps:")
            _print_steps(steps)
            return 0
        _run_steps(steps)
        print(f"racetree deploy: wrote {out}; on the car: sh {out.name}/install.sh (installs under {opts.root})")
        return 0
    car = _car(args)
    if args.dry_run:
        meta, steps = plan(opts, Path("<tmp>/bundle"))
        incoming = f"{opts.root}/incoming/{meta['release']}"
        print(f"racetree deploy (dry run) to {car.host}; every step, nothing written:")
        _print_steps([Step(f"ask the car for its CPU, Python and init: {' '.join(car.ssh())} uname -m; python3 ...", None),
                      *(Step(f"[bundle] {s.what}", None) for s in steps),
                      Step(f"copy the bundle to {car.host}:{incoming} (tar over ssh)", None),
                      Step(f"on the car: sh {incoming}/install.sh: make envs/<deps> unless there, install "
                           f"releases/{meta['release']}, point current at it (the old one becomes previous), "
                           "(re)start the units with systemd or, without it, supervised processes", None),
                      Step(f"report: {opts.root}/current/bin/python -m racetree.deploy.agent status", None)])
        return 0
    facts = car.probe()
    opts.python, opts.machine = facts["python"], facts["machine"]
    print(f"racetree deploy: {car.host} is {facts['machine']} with Python {facts['python']}, init {facts['init']}",
          file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="racetree-bundle-") as tmp:
        out = Path(tmp) / "bundle"
        meta, steps = plan(opts, out)
        _run_steps(steps)
        incoming = f"{opts.root}/incoming/{meta['release']}"
        print(f"racetree deploy: copying {_size(out)} to {car.host}:{incoming}", file=sys.stderr, flush=True)
        car.send(out, incoming)
    try:
        out, failed = car.run(["sh", f"{incoming}/install.sh"], stream=True), None
    except RemoteError as exc:  # the agent still prints its status when the service did not come up
        out, failed = exc.stdout, exc
    finally:
        car.run(["rm", "-rf", incoming])
    if failed is not None and not out.strip().startswith("{"):
        raise failed
    status = json.loads(out)
    print(json.dumps(status, indent=2))
    _report(status)
    return 0 if failed is None else 1


def _size(path: Path) -> str:
    total = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return f"{total / 1e6:.0f} MB"


