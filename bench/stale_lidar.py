"""How fast a silent LiDAR stops the car, with the input watchdog and with the tree's own check
only; and the sensor-to-command latency, quiet and under a 10x scan and camera flood.

    .venv/bin/python bench/stale_lidar.py [--trials 40] [--flood-trials 20]

Real processes over real Zenoh (tests/watchdog_rig.py): the stand-in car on DDS (LiDAR 40 Hz,
odometry 50 Hz, camera 15 Hz), zenohd with the ros2dds plugin, ``racetree run`` on a tree that
drives behind ObstacleAhead. A trial mutes the car's LiDAR and times, at the car, the last scan
published to the first stop command received; then unmutes and times the first scan to the first
driving command. "watchdog off" is the same with ``limits.max_age.scan: 10`` (what the service did
before the watchdog: the tree's ObstacleAhead fails safe after its own 0.5 s). Latency trials put
a wall into the scans and time its first scan to the first stop at the car (and back), from a
sensor process on the Zenoh side publishing the LiDAR and the camera (672x376 bgr8) at their
rates (40 Hz, 15 Hz) or at 10x, alternated. Prints p50/p99/max and the load.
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

from bench.deadman import line  # noqa: E402
from tests.conftest_bridge import launch_ros2dds_bridge  # noqa: E402
from tests.standin_car import StandinCar  # noqa: E402
from tests.watchdog_rig import Rig, Sensors  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=40, help="LiDAR silences per setting")
    parser.add_argument("--flood-trials", type=int, default=20, help="latency trials per phase, quiet and flooded")
    args = parser.parse_args()
    print(f"load before: {os.getloadavg()[0]:.2f}")
    domain = 100 + os.getpid() % 100
    with tempfile.TemporaryDirectory() as tmp, launch_ros2dds_bridge(domain, Path(tmp) / "bridge") as bridge, \
            StandinCar(domain, image_hz=15.0) as car:
        results: dict[str, list] = {}
        for name, max_age in (("watchdog on (max_age.scan 0.15 s)", None), ("watchdog off (tree's own 0.5 s)", 10.0)):
            with Rig(car, bridge.endpoint, Path(tmp) / name.split()[1], scan_max_age=max_age) as rig:
                results[name] = [rig.trial() for _ in range(args.trials)]
                if max_age is None:
                    quiet, flooded = [], []
                    per = max(1, args.flood_trials // 4)
                    sensors = Sensors(rig.session, bridge.endpoint)
                    car.muted.add("scan")
                    for _ in range(4):  # alternated, so a change in load hits both alike
                        sensors.set(scan_hz=40.0, image_hz=15.0)
                        time.sleep(0.1)
                        quiet += [x for _ in range(per) for x in rig.latency_trial(sensors)]
                        sensors.set(scan_hz=400.0, image_hz=150.0)
                        time.sleep(0.2)
                        flooded += [x for _ in range(per) for x in rig.latency_trial(sensors)]
                    car.muted.discard("scan")
                    sensors.close()
        print(f"load after: {os.getloadavg()[0]:.2f}")
        for name, trials in results.items():
            print(line(f"{name}: last scan -> stop", [t.reaction_s for t in trials]))
            print(line(f"{name}: first scan -> driving", [t.resume_s for t in trials]))
        print(line("scan content -> command, quiet", quiet))
        print(line("scan content -> command, 10x flood", flooded))
        print(f"flood / quiet p50: {statistics.median(flooded) / statistics.median(quiet):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
