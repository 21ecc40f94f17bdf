"""The car-side half of ``racetree deploy``: install a bundle, roll back, start/stop, report status.

``install.sh`` (in every bundle) creates the dependency venv and unpacks the racetree wheel, then
runs ``python -m racetree.deploy.agent install --root ROOT --bundle DIR`` from that wheel. The
other commands run from the current release: ``<root>/current/bin/python -m racetree.deploy.agent
status|rollback|start|stop --root ROOT``.

Layout under the root (docs/deploy.md)::

    envs/<deps>/          a venv with the dependency wheels; shared by releases with the same set
    releases/<id>/        site/ (racetree), bin/, trees/, maps/, profile.yaml, zenoh/, security/,
                          units/, release.json
    current, previous     links to releases; units run everything through current/
    run/                  without systemd: each unit's supervisor state and log

The units run under systemd when it is PID 1 (``/run/systemd/system`` exists) and under
:mod:`racetree.deploy.supervise` otherwise (``RACETREE_INIT=supervisor`` forces that).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from racetree.deploy.units import ORDER

KEEP = 2  # current and previous


class AgentError(Exception):
    pass


def say(message: str) -> None:
    print(f"[car] {message}", file=sys.stderr, flush=True)


def _link(path: Path, target: Path) -> None:
    """Point ``path`` at ``target`` atomically (a rename over the old link)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    tmp.symlink_to(target)
    tmp.replace(path)


def _release(root: Path, link: str) -> dict | None:
    path = root / link
    if not path.is_symlink():
        return None
    try:
        return json.loads((path.resolve() / "release.json").read_text())
    except OSError:
        return None


# --- unit managers -----------------------------------------------------------------------------

def uses_systemd() -> bool:
    if os.environ.get("RACETREE_INIT") == "supervisor":
        return False
    return Path("/run/systemd/system").is_dir()


def _units(root: Path) -> list[str]:
    d = root / "current" / "units"
    present = {p.stem for p in d.glob("*.service")}
    return [u for u in ORDER if u in present]


class Systemd:
    name = "systemd"

    def __init__(self, root: Path):
        self.root = root
        self.sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]

    def _ctl(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*self.sudo, "systemctl", *args], capture_output=True, text=True)

    def install(self) -> None:
        for unit in _units(self.root):
            src = self.root / "current" / "units" / f"{unit}.service"
            result = subprocess.run([*self.sudo, "install", "-m", "0644", str(src), f"/etc/systemd/system/{unit}.service"],
                                    capture_output=True, text=True)
            if result.returncode:
                raise AgentError(f"cannot install {unit}.service: {result.stderr.strip()}")
        self._ctl("daemon-reload")
        self._ctl("enable", *(f"{u}.service" for u in _units(self.root)))

    def start(self, units: list[str]) -> None:
        for unit in units:
            result = self._ctl("restart", f"{unit}.service")
            if result.returncode:
                raise AgentError(f"systemctl restart {unit}: {result.stderr.strip()}")

    def stop(self, units: list[str]) -> None:
        for unit in reversed(units):
            self._ctl("stop", f"{unit}.service")

    def state(self, unit: str) -> dict:
        out = self._ctl("show", f"{unit}.service", "-p", "ActiveState,MainPID,NRestarts,ActiveEnterTimestamp").stdout
        fields = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
        pid = int(fields.get("MainPID", "0") or 0) or None
        return {"state": fields.get("ActiveState", "unknown"), "pid": pid,
                "restarts": int(fields.get("NRestarts", "0") or 0), "since": fields.get("ActiveEnterTimestamp")}


def _alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie is not running
    with contextlib.suppress(OSError):
        if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
            return False
    return True


class Supervisor:
    """Units as supervised processes: one ``racetree.deploy.supervise`` per unit, detached."""

    name = "supervisor"

    def __init__(self, root: Path):
        self.root = root
        self.run_dir = root / "run"

    def install(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)

    def _state(self, unit: str) -> dict:
        try:
            return json.loads((self.run_dir / f"{unit}.json").read_text())
        except (OSError, ValueError):
            return {}

    def start(self, units: list[str]) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        python = self.root / "current" / "bin" / "python"
        for unit in units:
            if _alive(self._state(unit).get("supervisor")):
                continue
            unit_file = self.root / "current" / "units" / f"{unit}.service"
            subprocess.Popen([str(python), "-m", "racetree.deploy.supervise", str(unit_file), "--state", str(self.run_dir)],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True, cwd="/")
            self._wait(unit, lambda s: _alive(s.get("pid")), 10, "start")

    def stop(self, units: list[str]) -> None:
        for unit in reversed(units):
            sup = self._state(unit).get("supervisor")
            if _alive(sup):
                os.kill(sup, signal.SIGTERM)
                end = time.monotonic() + 10
                while _alive(sup) and time.monotonic() < end:
                    time.sleep(0.05)
                if _alive(sup):
                    os.kill(sup, signal.SIGKILL)

    def _wait(self, unit: str, ok, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if ok(self._state(unit)):
                return
            time.sleep(0.05)
        raise AgentError(f"{unit} did not {what} within {timeout:g} s; see {self.run_dir / (unit + '.log')}")

    def state(self, unit: str) -> dict:
        s = self._state(unit)
        running = _alive(s.get("supervisor")) and _alive(s.get("pid"))
        state = "active" if running else ("activating" if _alive(s.get("supervisor")) else "inactive")
        return {"state": state, "pid": s.get("pid") if running else None, "restarts": s.get("restarts", 0),
                "since": s.get("started"), "log": str(self.run_dir / f"{unit}.log")}


def manager(root: Path):
    return Systemd(root) if uses_systemd() else Supervisor(root)


# --- commands -----------------------------------------------------------------------------------

def install(root: Path, bundle: Path) -> dict:
    meta = json.loads((bundle / "bundle.json").read_text())
    release_id = meta["release"]
    env = root / "envs" / meta["deps"]
    if not (env / ".complete").exists():
        raise AgentError(f"{env} is not a complete environment (install.sh makes it)")
    releases = root / "releases"
    target = releases / release_id
    if target.exists():
        raise AgentError(f"release {release_id} is already installed (in {target})")
    staging = releases / f".{release_id}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    say(f"installing release {release_id} into {target}")
    shutil.copytree(bundle / "release", staging, symlinks=True)
    shutil.copytree(bundle / "site", staging / "site", symlinks=True)  # this process imports from the bundle's copy
    bin_dir = staging / "bin"
    bin_dir.mkdir(exist_ok=True)
    _script(bin_dir / "python", f'#!/bin/sh\nPYTHONPATH="{target}/site" exec "{env}/bin/python" "$@"\n')
    _script(bin_dir / "racetree", f'#!/bin/sh\nexec "{target}/bin/python" -m racetree "$@"\n')
    (staging / "release.json").write_text(json.dumps({**meta, "installed": time.time(), "env": str(env)}, indent=2))
    staging.rename(target)

    old = (root / "current").resolve() if (root / "current").is_symlink() else None
    mgr = manager(root)
    units_before = _units(root) if old else []
    if old is not None and old != target:
        _link(root / "previous", old)
    _link(root / "current", target)
    _prune(root)
    restart(root, mgr, units_before)
    return _ready_status(root)


def _script(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(0o755)


def _prune(root: Path) -> None:
    keep = {p.resolve() for p in (root / "current", root / "previous") if p.is_symlink()}
    for release in (root / "releases").iterdir():
        if release.resolve() not in keep and not release.name.startswith("."):
            say(f"removing old release {release.name}")
            shutil.rmtree(release, ignore_errors=True)
    envs = set()
    for release in keep:
        with contextlib.suppress(OSError, ValueError):
            envs.add(Path(json.loads((release / "release.json").read_text())["env"]).name)
    for env in (root / "envs").iterdir():
        if env.name not in envs:
            say(f"removing unused environment {env.name}")
            shutil.rmtree(env, ignore_errors=True)


def restart(root: Path, mgr=None, running_before: list[str] | None = None) -> None:
    mgr = mgr or manager(root)
    units = _units(root)
    mgr.stop(list(dict.fromkeys([*(running_before or []), *units])))
    mgr.install()
    say(f"starting {', '.join(units)} with {mgr.name}")
    mgr.start(units)


def wait_ready(root: Path, timeout: float = 90.0) -> bool:
    """Wait for the service's liveliness token on the car's router (a first start compiles every
    module it imports, tens of seconds on a small car)."""
    meta = _release(root, "current") or {}
    key = f"racetree/alive/{meta.get('name', 'racetree')}"
    say(f"waiting for the service's liveliness token {key} (up to {timeout:g} s)")
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if key in alive_tokens(root, timeout=1.0)[0]:
            return True
        time.sleep(0.5)
    say(f"no {key} after {timeout:g} s: see the unit logs")
    return False


def _ready_status(root: Path) -> dict:
    ready = wait_ready(root)  # first: the status then shows the token it waited for
    return {**status(root), "ready": ready}


def rollback(root: Path) -> dict:
    prev, cur = root / "previous", root / "current"
    if not prev.is_symlink() or not prev.resolve().is_dir():
        raise AgentError(f"no previous release under {root} to roll back to")
    old_current, old_previous = cur.resolve(), prev.resolve()
    say(f"rolling back from {old_current.name} to {old_previous.name}")
    units_before = _units(root)
    _link(cur, old_previous)
    _link(prev, old_current)
    restart(root, manager(root), units_before)
    return _ready_status(root)


def _proc_release(pid: int | None) -> str | None:
    """The release a running process was started from: its cwd (units start in current/)."""
    if not pid:
        return None
    try:
        return Path(os.readlink(f"/proc/{pid}/cwd")).name
    except OSError:
        return None


def alive_tokens(root: Path, timeout: float = 2.0) -> tuple[list[str], str | None]:
    """Liveliness tokens under racetree/alive/** seen through the car's router, with the deadman's
    credentials (it may read them under the generated access control)."""
    try:
        import zenoh

        from racetree.profile import load_profile, zenoh_config

        cur = root / "current"
        profile = load_profile(str(cur / "profile.yaml"))
        meta = json.loads((cur / "release.json").read_text())
        if meta.get("deadman_config"):
            profile.zenoh.config_file = meta["deadman_config"]
        session = zenoh.open(zenoh_config(profile, mode="client"))
    except Exception as exc:
        return [], f"{type(exc).__name__}: {exc}"
    try:
        replies = session.liveliness().get(f"{profile.key('alive')}/**", timeout=timeout)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None), None
    finally:
        session.close()


def status(root: Path) -> dict:
    mgr = manager(root)
    units = {}
    for unit in _units(root) if (root / "current").is_symlink() else []:
        state = mgr.state(unit)
        state["release"] = _proc_release(state.get("pid"))
        units[unit] = state
    alive, error = alive_tokens(root) if units else ([], None)
    releases = sorted(p.name for p in (root / "releases").iterdir() if not p.name.startswith(".")) \
        if (root / "releases").is_dir() else []
    return {"root": str(root), "manager": mgr.name, "current": _release(root, "current"),
            "previous": _release(root, "previous"), "releases": releases, "units": units, "alive": alive,
            **({"alive_error": error} if error else {})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m racetree.deploy.agent", description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=("install", "rollback", "status", "start", "stop"))
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--bundle", type=Path, help="install: the unpacked bundle")
    args = ap.parse_args(argv)
    root = args.root.resolve()
    try:
        if args.command == "install":
            if args.bundle is None:
                raise AgentError("install needs --bundle DIR")
            result = install(root, args.bundle.resolve())
        elif args.command == "rollback":
            result = rollback(root)
        elif args.command == "start":
            restart(root)
            result = _ready_status(root)
        elif args.command == "stop":
            manager(root).stop(_units(root))
            result = status(root)
        else:
            result = status(root)
    except AgentError as exc:
        print(f"racetree deploy (car): {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=2))
    return 1 if result.get("ready") is False else 0


if __name__ == "__main__":
    sys.exit(main())
