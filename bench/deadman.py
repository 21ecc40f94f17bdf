"""How fast the deadman stops the car: SIGKILL of a driving service, and a killed router.

    .venv/bin/python bench/deadman.py [--kills 20] [--router-kills 5] [--zenohd PATH]

Real processes on loopback (tests/deadman_rig.py): a router (a Python router session, or zenohd
with ``--zenohd``), ``racetree run`` driving at 1 m/s, ``racetree deadman``, and an observer that
timestamps what arrives on the safety key. Per kill: SIGKILL the service, time until the first stop
arrives at the observer, restart the service, wait until it drives and the deadman has let go.
Router kills: SIGKILL the router, time until the deadman logged ``router_lost`` (its stops cannot
leave the car without a router; journald keeps the log); SIGKILL the service too, restart the
router, time from its port being open until the first stop reaches the observer (which retries
every 20 ms, so the figure is the deadman's reconnection); restart the service. The router and the
deadman run with the deployed units' ``Nice=`` (as root) unless ``--default-priority``; the
observer, standing for the mux's side, runs at the default priority either way. Prints p50/p99/max and the load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.deadman_rig import Rig  # noqa: E402


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def line(name: str, values: list[float]) -> str:
    ms = [v * 1000 for v in values]
    return (f"{name:<44} n={len(ms):<3} p50 {statistics.median(ms):7.1f} ms  p99 {pct(ms, 0.99):7.1f} ms  "
            f"max {max(ms):7.1f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--router-kills", type=int, default=5)
    ap.add_argument("--zenohd", type=Path, help="use this zenohd as the router (default: a Python router)")
    ap.add_argument("--default-priority", action="store_true",
                    help="run the router and deadman at the default priority, not the units' Nice= values")
    args = ap.parse_args()
    kill, decided, lost, back = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp, Rig(Path(tmp), args.zenohd, not args.default_priority) as rig:
        rig.wait_driving()
        for i in range(args.kills):
            wall = time.time()
            t = rig.kill_service()
            latency = rig.first_stop_after(t)
            if latency is None:
                print(f"kill {i}: NO STOP within 3 s", file=sys.stderr)
                return 1
            kill.append(latency)
            decided.append(rig.stop_logged_after(wall) - wall)
            rig.start_service()
            rig.wait_driving()
        for i in range(args.router_kills):
            wall = rig.kill_router()
            noticed = rig.router_lost_after(wall)
            if noticed is None:
                print(f"router kill {i}: the deadman did not notice within 3 s", file=sys.stderr)
                return 1
            lost.append(noticed)
            rig.kill_service()  # and the service with it: the car must be held when the router returns
            rig.start_router()
            up = time.monotonic()
            first = rig.first_stop_after(up, timeout=10)
            if first is None:
                print(f"router kill {i}: no stop after the router returned", file=sys.stderr)
                return 1
            back.append(first)
            rig.start_service()
            rig.wait_driving()
    load = os.getloadavg()
    nice = "default priority" if args.default_priority else "the units' Nice= (router -5, deadman -10)"
    print(f"deadman latency, {'zenohd' if args.zenohd else 'Python router'}, {nice}; "
          f"load average {load[0]:.2f} {load[1]:.2f}")
    print(line("SIGKILL service -> stop on safety key", kill))
    print(line("SIGKILL service -> deadman decides (its log)", decided))
    print(line("SIGKILL router -> deadman logs router_lost", lost))
    if back:
        print(line("router back -> first stop on safety key", back))
    return 0


if __name__ == "__main__":
    sys.exit(main())
