"""How long a hot reload and a mission switch take, against restarting the service (what changing a
mission meant before).

    .venv/bin/python bench/liveops.py [--edits 20] [--switches 20] [--restarts 3]

Real Zenoh on loopback: a router session, the service (this process, wall clock, 50 Hz) with the
reloader polling every 0.1 s, and a client standing for the car that timestamps each drive command
on arrival. Edit: rewrite the included drive file with another speed; the figure is from the write
to the first drive command at the new speed. Switch: put a mission name on ``racetree/mission``;
from the put to the first command of the other tree, with the stop commands in between counted.
Restart: ``racetree run`` started as a new process on the same tree (as after killing the old one);
from the spawn to its first drive command. Prints p50/p99/max, the ratio and the load.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.deadman import line  # noqa: E402
from racetree.mission import Missions  # noqa: E402
from racetree.profile import Profile  # noqa: E402
from racetree.reload import Reloader, TreeSource  # noqa: E402
from racetree.service import Service  # noqa: E402
from tests.conftest import free_port, zenoh_session  # noqa: E402
from tests.test_live_ops import DRIVE, TREE_A, TREE_B, Car, write  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edits", type=int, default=20)
    ap.add_argument("--switches", type=int, default=20)
    ap.add_argument("--restarts", type=int, default=3)
    args = ap.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_session("router", listen=[endpoint])
    client = zenoh_session("client", connect=[endpoint])
    car = Car(client)
    edits, switches, stops, restarts = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "a.yaml").write_text(TREE_A.format(name="a"))
        (d / "drive.yaml").write_text(DRIVE.format(name="Drive A", speed=1.0))
        (d / "b.yaml").write_text(TREE_B)
        profile = Profile(name="bench", clock="wall", tick_hz=50.0)
        profile.zenoh.mode = "peer"
        allowed = {n: TreeSource(d / f"{n}.yaml", args_base=d) for n in ("a", "b")}
        service = Service(allowed["a"].load(), profile, name="bench", connect=[endpoint])
        missions = Missions(service, allowed, current="a")
        reloader = Reloader(service, missions.current_source).start()
        runner = threading.Thread(target=service.run, daemon=True)
        runner.start()
        car.first(1.0, 0.0, timeout=30)
        for i in range(args.edits):
            speed = 1.5 if i % 2 == 0 else 1.0
            t = time.monotonic()
            write(d / "drive.yaml", DRIVE.format(name="Drive A", speed=speed))
            edits.append(car.first(speed, t) - t)
            time.sleep(0.2)
        for i in range(args.switches):
            to, speed, old = ("b", 2.0, 1.0) if i % 2 == 0 else ("a", 1.0, 2.0)
            t = time.monotonic()
            client.put("racetree/mission", to)
            first = car.first(speed, t)
            switches.append(first - t)
            with car.lock:
                window = [v for at, v in car.drives if t - 0.2 <= at <= first]
            last_old = max(i for i, v in enumerate(window) if v == old)
            stops.append(window[last_old:].count(0.0))
            time.sleep(0.2)
        reloader.stop()
        service.stop()
        runner.join(5)
        profile_file = d / "profile.yaml"
        profile_file.write_text("name: bench\nzenoh: {mode: client}\nclock: wall\n")
        for _ in range(args.restarts):
            t = time.monotonic()
            proc = subprocess.Popen([sys.executable, "-m", "racetree", "run", str(d / "a.yaml"), "--profile",
                                     str(profile_file), "--connect", endpoint, "--quiet"], cwd=d,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])))
            try:
                restarts.append(car.first(1.0, t, timeout=60) - t)
            finally:
                proc.terminate()
                proc.wait(10)
            time.sleep(0.5)
    client.close()
    router.close()
    load = os.getloadavg()
    print(f"hot reload and mission switch, 50 Hz wall clock, reloader polls every 0.1 s; load {load[0]:.2f} {load[1]:.2f}")
    print(line("edit -> first command of the reloaded tree", edits))
    print(line("mission put -> first command of the new tree", switches))
    print(f"{'stop commands between two missions':<44} min {min(stops)}  max {max(stops)}")
    print(line("restart: spawn -> first command", restarts))
    med = sorted(edits)[len(edits) // 2]
    print(f"median restart / median reload: x{sorted(restarts)[len(restarts) // 2] / med:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
