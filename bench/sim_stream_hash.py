"""The node's published stream as one hash: every sample's key and payload bytes, in arrival order.

    .venv/bin/python bench/sim_stream_hash.py [TICKS]   (default 300; run from each tree, PYTHONPATH and cwd there)

A SimNode in tests/test_sim_node.py's box world (camera on) answered, in another session, by a
driver that steers from the latest pose before each clock (so the run depends on which samples came
before which clock), as tests/test_sim_node.py's Driver does. Two trees whose lines match put the
same bytes in the same order. Prints the sample count, the hash, the node's published counts, its
missed ticks and the car's final x.
"""

from __future__ import annotations

import hashlib
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bridges.cdr import CLOCK, DRIVE, ODOMETRY  # noqa: E402
from bridges.types import Drive  # noqa: E402
from sim.camera import CameraParams  # noqa: E402
from sim.engine import SimConfig, Simulation  # noqa: E402
from sim.node import SimNode, client_config, free_port, router_config  # noqa: E402
from sim.testing import box_world  # noqa: E402
from sim.world import load_world  # noqa: E402


def main(ticks: int) -> None:
    world = load_world(box_world(Path(tempfile.mkdtemp()), size=(12.0, 4.0), start=(1.5, 2.5, 0.0)))
    port = free_port()
    session = zenoh.open(router_config(port))
    sim = Simulation(world, SimConfig(seed=1, camera=CameraParams()))
    node = SimNode(sim, session)
    client = zenoh.open(client_config(port))
    drive = client.declare_publisher("drive")
    digest, count, lock, poses = hashlib.sha256(), [0], threading.Lock(), []

    def on_sample(sample: zenoh.Sample) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        with lock:
            digest.update(key.encode())
            digest.update(hashlib.sha256(data).digest())
            count[0] += 1
        if key == "pf/pose/odom":
            poses.append(ODOMETRY.decode(data))
        elif key == "clock":
            t = CLOCK.decode(data)
            pose = next((p for p in reversed(poses) if p.stamp <= t + 1e-9), None)
            steer = 0.0 if pose is None else 0.3 * math.sin(3.0 * pose.x)
            drive.put(DRIVE.encode(Drive(t, 1.0, steer)))

    sub = client.declare_subscriber("**", zenoh.handlers.Callback(on_sample, indirect=False))
    time.sleep(0.5)
    for _ in range(ticks):
        node.tick()
    node.flush(wait=True)
    time.sleep(0.5)
    print(count[0], digest.hexdigest()[:16], node.stats.published, node.stats.missed_ticks,
          round(sim.car.state.x, 6))
    sub.undeclare()
    node.close()
    client.close()
    session.close()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
