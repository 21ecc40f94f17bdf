"""CPU of the service's receive callbacks (decode, checks, inbox), per channel, on the every-frame city stream.

    .venv/bin/python bench/service_rx.py --recording /tmp/svc-loop.pkl [--rounds 3]

bench/service_loop.py's recording (a lockstep city run with the camera on, each tick's samples),
replayed through a real ``racetree.service.Service`` as its subscribers receive them: each sample
encoded by its codec (not timed), then handed as bytes to the callback the service gave its Zenoh
subscriber (``racetree.bus.Bus.subscribe_ros``'s handler: the decode, the scan and frame checks,
the inbox; the clock's sample to ``SimClock.receive``), timed with ``time.thread_time``; then the
tick (``Runner._timed_tick``, timed apart). A sample decoded twice is not always the recording's
(an odometry's yaw goes through its quaternion again), so the decisions are not held to the
recording's: their digest is printed, and two trees must print the same.
What it leaves out is Zenoh's side of a sample: the receive thread, ``ZBytes.to_bytes`` (for a
760 kB frame ~125 us), the GIL taken for the callback. Here the callbacks run on the tick's
thread; in the service they run on Zenoh's, in front of each clock.

To compare two trees, run it from each (PYTHONPATH and cwd at an exported tree, the same
``--recording``), alternating: it needs only ``Bus.subscribe_ros`` and ``KeyStyle.subscriber``.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path.cwd() if (Path.cwd() / "racetree").is_dir() else Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.service_loop import TICK_S, decision_key, every_frame_tree  # noqa: E402
from bridges import cdr  # noqa: E402

ENCODERS = {"scan": cdr.SCAN, "odom": cdr.ODOMETRY, "pose": cdr.ODOMETRY, "image": cdr.IMAGE}


def replay(tree: Path, ticks: list[dict]) -> tuple[dict[str, float], dict[str, int], float, str]:
    """(thread CPU s of the callbacks per channel, samples per channel, thread CPU s of the ticks,
    a digest of every tick's decision)."""
    from bridges import keystyle
    from racetree.loader import load
    from racetree.profile import load_profile
    from racetree.service import Service

    callbacks: dict[str, object] = {}
    subscriber = keystyle.Ros2ddsStyle.subscriber

    def keep(self, session, topic, typename, callback):
        callbacks[topic] = callback
        return subscriber(self, session, topic, typename, callback)

    keystyle.Ros2ddsStyle.subscriber = keep
    try:
        profile = load_profile("sim")
        svc = Service(load(tree), profile, connect=[], listen=[], mode="peer")
    finally:
        keystyle.Ros2ddsStyle.subscriber = subscriber
    by_channel = {ch: callbacks[profile.key(ch)] for ch in (*svc.sensors, "clock")}
    svc.state = "running"
    cpu = dict.fromkeys(by_channel, 0.0)
    count = dict.fromkeys(by_channel, 0)
    tick_cpu = 0.0
    digest = hashlib.sha256()
    gc.collect()
    try:
        for tick in ticks:
            if tick["goals"] is not None:
                svc._on_goal_message(json.dumps({"goals": [list(g) for g in tick["goals"]], "mode": "replace"}).encode())
            payloads = [(ch, ENCODERS[ch].encode(v)) for ch, v in tick["inputs"].items()]
            payloads.append(("clock", cdr.encode_clock(tick["t"])))
            for channel, payload in payloads:
                handle = by_channel[channel]
                t0 = time.thread_time()
                handle(payload)
                cpu[channel] += time.thread_time() - t0
                count[channel] += 1
            svc.clock.advance(float("-inf"), timeout=1.0)
            t0 = time.thread_time()
            svc.runner._timed_tick()
            tick_cpu += time.thread_time() - t0
            digest.update(repr(decision_key(svc.decision)).encode())
    finally:
        svc.shutdown()
    return cpu, count, tick_cpu, digest.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, required=True, help="bench/service_loop.py's recording")
    ap.add_argument("--rounds", type=int, default=1, help="replays (the receive figures of each are printed)")
    args = ap.parse_args()
    ticks = pickle.loads(args.recording.read_bytes())
    sim_s = len(ticks) * TICK_S
    with tempfile.TemporaryDirectory(dir=ROOT, prefix=".service-rx-") as tmp:  # the tree's ../maps resolve
        tree = every_frame_tree(Path(tmp))
        for _ in range(args.rounds):
            load0 = os.getloadavg()[0]
            cpu, count, tick_cpu, decisions = replay(tree, ticks)
            per = "  ".join(f"{ch} {1e3 * s / sim_s:.2f} ({1e6 * s / max(count[ch], 1):.1f} us x {count[ch]})"
                            for ch, s in cpu.items())
            print(f"{time.strftime('%H:%M:%S', time.gmtime())} UTC load {load0:.1f}-{os.getloadavg()[0]:.1f}: "
                  f"receive callbacks {1e3 * sum(cpu.values()) / sim_s:.2f} ms per sim s [{per}]; "
                  f"tick {1e3 * tick_cpu / sim_s:.1f}; decisions sha256 {decisions}", flush=True)


if __name__ == "__main__":
    main()
