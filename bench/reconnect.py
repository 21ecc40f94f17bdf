"""Time to resume after a router restart: racetree's connect retry against Zenoh's default.

    .venv/bin/python bench/reconnect.py [--restarts 5] [--down 1.0] [--zenohd PATH]

Real processes on loopback (tests/deadman_rig.py): zenohd, ``racetree run`` driving at 1 m/s as a
client of it, ``racetree deadman`` and an observer standing for the car (it retries every 20 ms,
so its own reconnection is not what is measured). Per restart: SIGKILL zenohd, leave it down
``--down`` s, start it again; "resume" is from its port being open to the first moving drive
command at the observer, "release" to the deadman's logged release. Two rigs side by side,
alternating restart by restart: ``racetree`` (profile.RECONNECT_RETRY: 0.1 s, then x1.5 up to
0.5 s) and ``zenoh default`` (its Zenoh file sets Zenoh's own default, 1 s, then x2 up to 4 s).
Prints p50/p99/max per rig and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.deadman import line  # noqa: E402
from tests.conftest_bridge import bridge_cache_dir  # noqa: E402
from tests.deadman_rig import PROFILE, Rig, wall_of  # noqa: E402

ZENOH_DEFAULT_RETRY = {"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2}


def rig_for(workdir: Path, zenohd: Path, default_retry: bool) -> Rig:
    rig = Rig(workdir, zenohd=zenohd)
    if default_retry:
        (rig.dir / "zenoh.json5").write_text(json.dumps({"connect": {"retry": ZENOH_DEFAULT_RETRY}}))
        (rig.dir / "profile.yaml").write_text(PROFILE.replace("zenoh: {mode: client}",
                                                              "zenoh: {mode: client, config_file: zenoh.json5}"))
    rig.start()
    rig.wait_driving()
    return rig


def restart(rig: Rig, down: float) -> tuple[float, float | None]:
    """(resume, release) seconds after the router listens again."""
    _, back = rig.restart_router(down)
    back_wall = wall_of(back)
    first = rig.first_drive_after(back, timeout=10)
    resume = None if first is None else first - back
    end = time.monotonic() + 10
    rig.wait_driving()
    released: list[float] = []
    while not released and time.monotonic() < end:  # its log can trail what the car sees
        released = [e["t"] for e in rig.deadman_log_events() if e["type"] == "deadman_release" and e["wall"] >= back_wall - 0.05]
        time.sleep(0.02)
    return (resume, released[0] - back_wall if released else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--restarts", type=int, default=5)
    ap.add_argument("--down", type=float, default=1.0, help="seconds the router stays down")
    ap.add_argument("--zenohd", type=Path, default=bridge_cache_dir() / "zenohd")
    args = ap.parse_args()
    results: dict[str, tuple[list[float], list[float]]] = {"racetree": ([], []), "zenoh default": ([], [])}
    with tempfile.TemporaryDirectory() as tmp:
        rigs = {name: rig_for(Path(tmp) / name.replace(" ", "_"), args.zenohd, name != "racetree") for name in results}
        try:
            for _ in range(args.restarts):
                for name, rig in rigs.items():
                    resume, release = restart(rig, args.down)
                    if resume is not None:
                        results[name][0].append(resume)
                    if release is not None:
                        results[name][1].append(release)
        finally:
            for rig in rigs.values():
                rig.stop()
    load = os.getloadavg()
    print(f"router restarts, zenohd down {args.down:g} s, {args.restarts} per rig; load {load[0]:.2f} {load[1]:.2f}")
    for name, (resume, release) in results.items():
        print(line(f"{name}: drive commands resume", resume))
        if release:
            print(line(f"{name}: deadman releases", release))
    ratio = (sorted(results["zenoh default"][0])[len(results["zenoh default"][0]) // 2]
             / sorted(results["racetree"][0])[len(results["racetree"][0]) // 2])
    print(f"median resume, zenoh default / racetree: x{ratio:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
