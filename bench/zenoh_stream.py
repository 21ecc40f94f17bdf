"""The simulator's Zenoh traffic without the simulator: what the stream alone costs the node's process.

    .venv/bin/python bench/zenoh_stream.py [--ticks 3000] [--conf KEY=JSON5 ...] [--client-conf KEY=JSON5 ...]

This process opens a router session as sim.node does and puts, per 20 ms tick, what the city run
puts (odometry every tick, pose and a 1081-beam scan on 4 ticks of 5, a 672x376 frame on 3 of 5,
then the express clock), with the node's lookahead of two ticks; a client process subscribes to
all of it with bridges.keystyle.in_order (as the service does) and answers each clock with a drive
command, which this process takes in a direct callback (``--drive-channel``: from a FifoChannel
on the main thread, as tried for sim.node in branch rt5-node: no gain). Prints this process's
CPU per simulated second by thread (/proc) and its context switches per tick. ``--conf`` and
``--client-conf`` put Zenoh config keys on either session (e.g.
``transport/link/tx/queue/batching/time_limit=10``) to compare transport settings.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from bench.sim_threads import thread_stats  # noqa: E402
from bridges.cdr import CLOCK, DRIVE, ODOMETRY, encode_image, encode_scan  # noqa: E402
from bridges.keystyle import in_order  # noqa: E402
from bridges.types import Drive, Image, Odometry, Scan  # noqa: E402
from sim.node import client_config, free_port, router_config  # noqa: E402

TICK_S = 0.02
CHANNELS = ("scan", "image", "odom", "pose", "clock")


def configured(conf: zenoh.Config, settings: list[str]) -> zenoh.Config:
    for setting in settings:
        key, value = setting.split("=", 1)
        conf.insert_json5(key, value)
    return conf


def client(port: int, settings: list[str]) -> None:
    """The service's side: every channel through in_order, a drive for each clock."""
    session = zenoh.open(configured(client_config(port), settings))
    drive = session.declare_publisher("drive")

    def on_clock(payload: bytes) -> None:
        drive.put(DRIVE.encode(Drive(CLOCK.decode(payload), 0.5, 0.1)))

    subs = [session.declare_subscriber(ch, in_order(lambda payload: None)) for ch in CHANNELS[:-1]]
    subs.append(session.declare_subscriber("clock", in_order(on_clock)))
    sys.stdin.read()  # until the parent closes it
    session.close()


def stream(ticks: int, settings: list[str], client_settings: list[str], drive_channel: bool = False) -> dict:
    port = free_port()
    session = zenoh.open(configured(router_config(port), settings))
    pubs = {ch: session.declare_publisher(ch, congestion_control=zenoh.CongestionControl.BLOCK, express=ch == "clock")
            for ch in CHANNELS}
    cond = threading.Condition()
    drives: set[int] = set()

    def on_drive(payload: bytes) -> None:
        d = DRIVE.decode(payload)
        with cond:
            drives.add(round(d.stamp * 1e9))
            cond.notify_all()

    channel = drive_channel
    sub = session.declare_subscriber("drive", zenoh.handlers.FifoChannel(1024) if channel else in_order(on_drive))
    proc = subprocess.Popen([sys.executable, __file__, "--client", str(port), "--client-conf", *client_settings],
                            stdin=subprocess.PIPE)
    try:
        while not pubs["clock"].matching_status.matching:
            time.sleep(0.05)
        time.sleep(0.5)
        rng = np.random.default_rng(0)
        pixels = rng.integers(0, 256, (376, 672, 3), dtype=np.uint8)
        ranges = rng.random(1081).astype(np.float32)
        warm = 50
        for k in range(ticks + warm):
            if k == warm:
                t0, c0, w0 = thread_stats(), time.process_time(), time.perf_counter()
            t = round(k * TICK_S, 9)
            odom = Odometry(t, 1.0, 2.0, 0.3, 1.0, 0.1)
            pubs["odom"].put(zenoh.ZBytes(ODOMETRY.encode(odom)))
            if k % 5:
                pubs["pose"].put(zenoh.ZBytes(ODOMETRY.encode(odom)))
                pubs["scan"].put(zenoh.ZBytes(encode_scan(Scan(t, -2.35, 0.0044, 0.1, 10.0, ranges))))
            if k % 5 in (0, 2, 3):
                pubs["image"].put(zenoh.ZBytes(encode_image(Image(t, pixels, "zed_left_camera_optical_frame"))))
            pubs["clock"].put(zenoh.ZBytes(CLOCK.encode(t)))
            if k >= 2:  # the node's lookahead: the drive for tick k - 2 before clock k + 1
                want = round(round((k - 2) * TICK_S, 9) * 1e9)
                if channel:  # read on this thread, as sim.node does without faults
                    while want not in drives:
                        drives.add(round(DRIVE.decode(sub.recv().payload.to_bytes()).stamp * 1e9))
                    drives.discard(want)
                    continue
                with cond:
                    while want not in drives:
                        cond.wait(0.5)
                    drives.discard(want)
        t1, c1, w1 = thread_stats(), time.process_time(), time.perf_counter()
    finally:
        proc.stdin.close()
        proc.wait(10)
        sub.undeclare()
        session.close()
    sim_s = ticks * TICK_S
    cpu: dict[str, float] = {}
    switches: dict[str, float] = {}
    for tid, (name, c, s) in t1.items():
        _, cb, sb = t0.get(tid, (name, 0.0, 0))
        key = "main" if tid == os.getpid() else name.rstrip("0123456789-_")
        cpu[key] = cpu.get(key, 0.0) + 1000 * (c - cb) / sim_s
        switches[key] = switches.get(key, 0.0) + (s - sb) / ticks
    return {"process_cpu_ms_per_sim_s": round(1000 * (c1 - c0) / sim_s, 1), "rtf": round(sim_s / (w1 - w0), 1),
            "threads_cpu_ms_per_sim_s": {k: round(v, 1) for k, v in sorted(cpu.items(), key=lambda kv: -kv[1]) if v},
            "context_switches_per_tick": {k: round(v, 2) for k, v in switches.items() if v >= 0.01},
            "load": round(os.getloadavg()[0], 2), "utc": time.strftime("%H:%M:%S", time.gmtime())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--conf", nargs="*", default=[], help="KEY=JSON5 on the node's (router) session")
    ap.add_argument("--client-conf", nargs="*", default=[], help="KEY=JSON5 on the client's session")
    ap.add_argument("--drive-channel", action="store_true",
                    help="read the drive from a FifoChannel on the main thread (tried for sim.node, rt5-node) instead of a callback")
    ap.add_argument("--client", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        client(args.client, args.client_conf)
        return 0
    print(json.dumps(stream(args.ticks, args.conf, args.client_conf, args.drive_channel)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
