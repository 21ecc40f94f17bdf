"""Traffic perception: speed and results of the light and stop-sign detectors.

1. Per-frame CPU time (median, p90; one core, OpenCV single-threaded) on 672x376 frames, real
   track frames and simulator frames interleaved, beside the original team's plain HSV threshold;
   and both detectors on a frame, alone and sharing its colour work as the service's leaves do.
2. What each detector reports on every real photo in ../shared/data.
3. Rates on the simulator's camera: a light 1-8 m ahead in the right state, a sign 0.5-6 m ahead
   found with its ground distance within 10 % or 0.1 m, and false reports on as many frames with
   neither in view (with distractors: the other object, pedestrians, objects seen from behind),
   on grey and on the track's red floor, with the default and a harsher exposure.

Run: ``.venv/bin/python bench/perception.py [--frames 100] [--rounds 3]``
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sim.camera import CameraParams  # noqa: E402
from sim.scenes import HARSH, TRACK_FLOOR_BGR, SceneMaker  # noqa: E402
from skills.colour import ColourTable, FrameColours  # noqa: E402
from skills.homography import Homography  # noqa: E402
from skills.stoplight import NONE, light_bands, read_light  # noqa: E402
from skills.stopsign import detect_stop_signs, sign_band, sign_ground_point  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
LIGHT_DISTRACTORS = [(), ("stop_sign",), ("pedestrian",), ("light_red_back",), ("stop_sign", "pedestrian")]
SIGN_DISTRACTORS = [(), ("light_red",), ("light_green",), ("pedestrian",), ("stop_sign_back",)]


def original_hsv_threshold(image_bgr: np.ndarray, band: tuple[float, float] = (0.0, 0.7), min_pixels: int = 50) -> bool:
    """The original team's kind of light detector: red HSV pixels counted in a band of rows."""
    h = image_bgr.shape[0]
    hsv = cv2.cvtColor(image_bgr[int(band[0] * h):int(band[1] * h)], cv2.COLOR_BGR2HSV)
    red = cv2.inRange(hsv, (0, 100, 100), (10, 255, 255)) | cv2.inRange(hsv, (170, 100, 100), (179, 255, 255))
    return cv2.countNonZero(red) >= min_pixels


def sign_distance_ok(found: tuple[float, float] | None, truth: tuple[float, float]) -> bool:
    if found is None:
        return False
    d_true = math.hypot(*truth)
    return abs(math.hypot(*found) - d_true) <= max(0.1 * d_true, 0.1)


def sim_rates(n: int, seed: int) -> list[dict]:
    """One row per (camera, floor): light and sign hit and false rates over ``n`` frames each."""
    h = Homography.course()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cam_name, params in (("default", CameraParams()), ("harsh", HARSH)):
            for floor_name, floor in (("grey", None), ("red", TRACK_FLOOR_BGR)):
                maker = SceneMaker(Path(tmp) / f"{cam_name}-{floor_name}", params, floor, seed=seed)
                rng = np.random.default_rng(seed)
                row = {"camera": cam_name, "floor": floor_name, "n": n}
                right = 0
                for i in range(n):
                    kind = ("light_red", "light_green")[i % 2]
                    s = maker.scene(rng, kind, rng.uniform(1.0, 8.0), others=(("pedestrian",) if i % 5 == 0 else ()))
                    right += read_light(s.image).state == kind.removeprefix("light_")
                false_light = sum(read_light(maker.scene(rng, None, 3.0, LIGHT_DISTRACTORS[i % 5]).image).state != NONE
                                  for i in range(n))
                found = close = 0
                for i in range(n):
                    s = maker.scene(rng, "stop_sign", rng.uniform(0.5, 6.0), others=(("pedestrian",) if i % 5 == 0 else ()))
                    dets = detect_stop_signs(s.image)
                    found += bool(dets)
                    close += bool(dets) and sign_distance_ok(sign_ground_point(dets[0].box, h), s.ground)
                false_sign = sum(bool(detect_stop_signs(maker.scene(rng, None, 3.0, SIGN_DISTRACTORS[i % 5]).image))
                                 for i in range(n))
                row.update(light_right=right, light_false=false_light, sign_found=found, sign_close=close,
                           sign_false=false_sign)
                rows.append(row)
    return rows


def real_photos() -> list[tuple[str, str, str, str]]:
    """(file, original threshold, read_light, detect_stop_signs) for every real photo."""
    out = []
    files = sorted(DATA.glob("lights/*.png")) + sorted(DATA.glob("signs/*.jpg"))
    files += sorted(DATA.glob("track_frames/lane_3/*.png"), key=lambda p: int(p.stem.removeprefix("image")))
    for f in files:
        img = cv2.imread(str(f))
        r = read_light(img)
        light = r.state if r.box is None else f"{r.state} {r.score:.2f} at {_box(r.box)}"
        signs = detect_stop_signs(img)
        sign = "; ".join(f"{d.score:.2f} at {_box(d.box)}" for d in signs) or "none"
        out.append((str(f.relative_to(DATA)), "fires" if original_hsv_threshold(img) else "-", light, sign))
    return out


def _box(b) -> str:
    return f"({b.x0:.0f},{b.y0:.0f})-({b.x1:.0f},{b.y1:.0f})"


def timing(rounds: int, seed: int) -> dict[str, list[float]]:
    """CPU ms per frame of each detector over real track frames and simulator frames, the
    detectors interleaved frame by frame so that load on the shared machine hits all alike."""
    frames = [cv2.imread(str(f)) for f in sorted(DATA.glob("track_frames/lane_3/*.png"))]
    with tempfile.TemporaryDirectory() as tmp:
        maker = SceneMaker(Path(tmp), seed=seed)
        rng = np.random.default_rng(seed)
        kinds = ["light_red", "light_green", "stop_sign", None]
        frames += [maker.scene(rng, kinds[i % 4], rng.uniform(1.0, 6.0), ("pedestrian",)).image for i in range(68)]
    table = ColourTable([*light_bands(), sign_band()])

    def shared(img):  # what the service's two camera leaves do with a frame
        colours = FrameColours(img, table)
        return read_light(img, colours=colours), detect_stop_signs(img, colours=colours)

    peers = {
        "original HSV threshold (light)": original_hsv_threshold,
        "skills.stoplight.read_light": read_light,
        "skills.stopsign.detect_stop_signs (classical)": detect_stop_signs,
        "read_light + detect_stop_signs, each alone": lambda img: (read_light(img), detect_stop_signs(img)),
        "read_light + detect_stop_signs sharing the frame's colours (ColourTable)": shared,
    }
    for fn in peers.values():
        fn(frames[0])
    times: dict[str, list[float]] = {k: [] for k in peers}
    for _ in range(rounds):
        for img in frames:
            for name, fn in peers.items():
                t0 = time.thread_time()
                fn(img)
                times[name].append((time.thread_time() - t0) * 1e3)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100, help="simulator frames per case and setting")
    ap.add_argument("--rounds", type=int, default=3, help="timing passes over the frames")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-photos", action="store_true", help="leave out the per-photo listing")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")

    times = timing(args.rounds, args.seed)
    base = statistics.median(times["original HSV threshold (light)"])
    print("\n| detector | median ms | p90 ms | median / original |\n|---|---:|---:|---:|")
    for name, ts in times.items():
        med, p90 = statistics.median(ts), float(np.percentile(ts, 90))
        print(f"| {name} | {med:.2f} | {p90:.2f} | {med / base:.2f} |")

    if DATA.is_dir() and not args.skip_photos:
        photos = real_photos()
        print("\n| photo | original threshold | read_light | detect_stop_signs |\n|---|---|---|---|")
        for row in photos:
            print("| " + " | ".join(row) + " |")
        track = [r for r in photos if r[0].startswith("track_frames")]
        print(f"\ntrack frames: original threshold fires on {sum(r[1] == 'fires' for r in track)}/{len(track)}, "
              f"read_light reports a light on {sum(r[2] != NONE for r in track)}/{len(track)}, "
              f"a stop sign is reported on {sum(r[3] != 'none' for r in track)}/{len(track)}")

    rows = sim_rates(args.frames, args.seed)
    print("\n| camera | floor | light right state | light false | sign found | sign distance ok | sign false |")
    print("|---|---|---:|---:|---:|---:|---:|")
    tot = dict.fromkeys(("n", "light_right", "light_false", "sign_found", "sign_close", "sign_false"), 0)
    for r in rows:
        for k in tot:
            tot[k] += r[k]
        print(f"| {r['camera']} | {r['floor']} | {_pct(r['light_right'], r['n'])} | {_pct(r['light_false'], r['n'])} "
              f"| {_pct(r['sign_found'], r['n'])} | {_pct(r['sign_close'], r['n'])} | {_pct(r['sign_false'], r['n'])} |")
    n = tot["n"]
    print(f"| all | | {_pct(tot['light_right'], n)} | {_pct(tot['light_false'], n)} | {_pct(tot['sign_found'], n)} "
          f"| {_pct(tot['sign_close'], n)} | {_pct(tot['sign_false'], n)} |")


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / max(n, 1):.1f} % ({k}/{n})"


if __name__ == "__main__":
    main()
