"""Run one unit's command the way systemd would, where systemd is not PID 1 (containers, CI).

``python -m racetree.deploy.supervise UNIT_FILE --state DIR`` starts the unit's ``ExecStart`` in its
``WorkingDirectory`` with its ``Environment``, appends its output to ``DIR/<unit>.log`` (journald's
stand-in) and restarts it after ``RestartSec`` when ``Restart=on-failure`` and it exits non-zero or
by a signal, as systemd does. ``DIR/<unit>.json`` holds the supervisor's and the child's pid, the
child's start time and the restart count; SIGTERM stops the child (SIGKILL after 5 s) and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from racetree.deploy.units import parse


def apply_nice(nice: int) -> None:
    """``Nice=`` as systemd applies it. Raising priority needs root (or CAP_SYS_NICE); without it
    the unit runs at the default priority rather than not at all."""
    with contextlib.suppress(PermissionError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def write_state(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(state))
    tmp.replace(path)


def supervise(unit_file: Path, state_dir: Path) -> int:
    unit = parse(unit_file)
    state_dir.mkdir(parents=True, exist_ok=True)
    state_path = state_dir / f"{unit.name}.json"
    stopping = threading.Event()
    child: list[subprocess.Popen] = []

    def on_term(*_):
        stopping.set()
        if child and child[0].poll() is None:
            child[0].terminate()
            # TimeoutStopSec=5, as the unit says: then SIGKILL. A daemon thread: the supervisor
            # returns once the child is gone, and a waiting timer held its exit the full 5 s (the
            # deploy test's every stop of three units took 15 s).
            killer = threading.Timer(5.0, lambda p=child[0]: p.poll() is None and p.kill())
            killer.daemon = True
            killer.start()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    restarts = 0
    state = {"unit": unit.name, "supervisor": os.getpid(), "pid": None, "state": "starting", "restarts": 0,
             "exec_start": unit.exec_start}
    while not stopping.is_set():
        with open(state_dir / f"{unit.name}.log", "ab") as log:
            proc = subprocess.Popen(unit.exec_start, cwd=unit.working_directory, stdout=log, stderr=subprocess.STDOUT,
                                    env={**os.environ, **unit.environment}, start_new_session=True,
                                    preexec_fn=(lambda: apply_nice(unit.nice)) if unit.nice else None)
        child[:] = [proc]
        state.update(pid=proc.pid, state="active", started=time.time(), restarts=restarts)
        write_state(state_path, state)
        try:
            code = proc.wait()
        except KeyboardInterrupt:
            code = proc.wait()
        state.update(pid=None, state="inactive" if stopping.is_set() else "activating", last_exit=code)
        write_state(state_path, state)
        failed = code != 0
        if stopping.is_set() or unit.restart == "no" or (unit.restart == "on-failure" and not failed):
            break
        restarts += 1
        stopping.wait(unit.restart_sec)
    state.update(pid=None, state="inactive" if stopping.is_set() else "failed")
    write_state(state_path, state)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m racetree.deploy.supervise", description=__doc__.splitlines()[0])
    ap.add_argument("unit", type=Path)
    ap.add_argument("--state", type=Path, required=True, help="directory for the unit's state and log")
    args = ap.parse_args(argv)
    return supervise(args.unit, args.state)


if __name__ == "__main__":
    sys.exit(main())
