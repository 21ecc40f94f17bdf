"""Decode + convert cost of the car's two big messages, against rosbags' plain deserialize.

Run: ``.venv/bin/python bench/codecs.py [--repeats N]``

Peers, on the same payload bytes: rosbags' ``deserialize_cdr`` alone (what a user of the library
gets: a message object, no plain types, no validation), and ``bridges.cdr`` decode (rosbags'
deserialize + conversion to ``bridges.types`` + checks). The ratio is the price of the conversion
and the checks; the budget share is the decode time over the sensor's frame period (40 Hz LiDAR:
25 ms, 30 Hz camera: 33.3 ms). Encoding (the simulator's side) is printed too, and then for every
codec with a hand-written encoder against rosbags serializing the same message (its peer, the
reference the tests hold it to), interleaved value by value.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridges import cdr  # noqa: E402
from bridges.types import Drive, Image, Odometry, Scan  # noqa: E402


def median_us(fn, repeats: int) -> float:
    for _ in range(min(50, repeats)):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1000.0


def image_payload(encoding: str) -> bytes:
    h, w = 376, 672
    channels = 4 if encoding.endswith("a8") else 3
    data = np.random.default_rng(0).integers(0, 256, (h, w, channels), dtype=np.uint8)
    T = cdr.TYPESTORE.types
    msg = T["sensor_msgs/msg/Image"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="zed"),
        height=h, width=w, encoding=encoding, is_bigendian=0, step=w * channels, data=data.reshape(-1))
    return cdr.serialize(msg, "sensor_msgs/msg/Image")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3000)
    args = ap.parse_args()
    n = args.repeats

    scan = Scan(1.0, -2.35619, 0.0043633, 0.06, 30.0,
                np.random.default_rng(0).uniform(0.1, 10, 1081).astype(np.float32))
    scan_bytes = cdr.SCAN.encode(scan)
    image = Image(1.0, np.random.default_rng(1).integers(0, 256, (376, 672, 3), dtype=np.uint8))
    image_bytes = cdr.IMAGE.encode(image)
    store = cdr.TYPESTORE

    rows = []

    def row(name, payload, typename, codec, budget_ms, encode=None):
        plain = median_us(lambda: store.deserialize_cdr(payload, typename), n)
        ours = median_us(lambda: codec.decode(payload), n)
        enc = median_us(encode, max(200, n // 10)) if encode else float("nan")
        rows.append((name, len(payload), plain, ours, ours / plain, 100.0 * ours / (budget_ms * 1000.0), enc))

    row("LaserScan 1081 beams", scan_bytes, "sensor_msgs/msg/LaserScan", cdr.SCAN, 25.0,
        lambda: cdr.SCAN.encode(scan))
    row("Image 672x376 bgr8", image_bytes, "sensor_msgs/msg/Image", cdr.IMAGE, 1000 / 30,
        lambda: cdr.IMAGE.encode(image))
    for enc in ("rgb8", "bgra8"):
        row(f"Image 672x376 {enc} (-> bgr copy)", image_payload(enc), "sensor_msgs/msg/Image", cdr.IMAGE, 1000 / 30)

    print(f"median of {n} runs each, microseconds")
    print(f"{'message':34} {'bytes':>8} {'rosbags':>9} {'bridges':>9} {'ratio':>6} {'budget':>8} {'encode':>9}")
    for name, size, plain, ours, ratio, share, enc in rows:
        print(f"{name:34} {size:8d} {plain:9.1f} {ours:9.1f} {ratio:6.2f} {share:7.3f}% {enc:9.1f}")
    print("budget = bridges decode time / frame period (LaserScan 40 Hz = 25 ms, Image 30 Hz = 33.3 ms)")

    print(f"\nencode, microseconds, median of 5 interleaved rounds of {n // 5} runs each (a frame: "
          f"{max(200, n // 10) // 5}): rosbags (to_ros + serialize_cdr + bytes) against bridges.cdr's hand-written "
          f"encoder")
    print(f"{'message':34} {'rosbags':>9} {'bridges':>9} {'speed-up':>9}")
    values = [("LaserScan 1081 beams", cdr.SCAN, scan), ("Image 672x376 bgr8", cdr.IMAGE, image),
              ("Odometry", cdr.ODOMETRY, Odometry(1.0, 1.0, 2.0, 0.3, 1.0, 0.1, "odom", "base_link")),
              ("AckermannDriveStamped", cdr.DRIVE, Drive(1.0, 1.0, 0.1)), ("Clock", cdr.CLOCK, 1.02)]
    for name, codec, value in values:
        reps = max(200, n // 10) if codec is cdr.IMAGE else n
        peer = []
        ours = []
        for _ in range(5):  # interleaved rounds: the machine's load moves both alike
            peer.append(median_us(lambda c=codec, v=value: cdr.serialize(c.to_ros(v), c.typename), reps // 5))
            ours.append(median_us(lambda c=codec, v=value: c.encode(v), reps // 5))
        p, o = statistics.median(peer), statistics.median(ours)
        print(f"{name:34} {p:9.1f} {o:9.1f} {p / o:8.1f}x")


if __name__ == "__main__":
    main()
