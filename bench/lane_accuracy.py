"""Lane detection accuracy on the course's labelled track frames: the original team's pipeline
against ``skills.lane.detect_lane``, side by side.

Run: ``.venv/bin/python bench/lane_accuracy.py [-v]``

Metric (issue 4): a labelled boundary is *hit* when the detected line, extended, passes within
15 px horizontally of the label at both of the label's rows. A boundary labelled null is a *false
line* when a line is reported for it. The original pipeline only reports a left line.

The original pipeline is re-implemented here (not shipped): grey > 150, erode 4x4, dilate 3x3,
skeletonize, HoughLines (rho 1, theta 1 deg, threshold 50), merge lines within 50 px and 10 deg,
keep slope <= -0.3, and take the strongest remaining line as the left line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from skimage.morphology import dilation, erosion, skeletonize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "track_frames"
TOLERANCE_PX = 15.0

Line = tuple[tuple[float, float], tuple[float, float]]


def load_frames(data: Path = DATA) -> list[tuple[str, np.ndarray, dict]]:
    """(name, image, label) for every labelled frame; exits cleanly when the data is absent."""
    labels = data / "labels.json"
    if not labels.exists():
        print(f"skipped: {labels} absent (the course data lives in ../shared/data)")
        raise SystemExit(0)
    frames = []
    for entry in json.loads(labels.read_text())["frames"]:
        img = cv2.imread(str(data / entry["file"]), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"{data / entry['file']}: cannot read image")
        frames.append((entry["file"], img, entry))
    return frames


def horizontal_error(line: Line | None, label) -> float:
    """Largest horizontal distance between ``line`` (extended) and the label, at the label's rows."""
    if line is None:
        return math.inf
    (u1, v1), (u2, v2) = line
    if abs(v2 - v1) < 1e-9:
        return math.inf
    worst = 0.0
    for lu, lv in label:
        u = u1 + (u2 - u1) * (lv - v1) / (v2 - v1)
        worst = max(worst, abs(u - lu))
    return worst


# --- the original team's pipeline -------------------------------------------------------------


def _hough_to_points(rho: float, theta: float) -> Line:
    c, s = math.cos(theta), math.sin(theta)
    x0, y0 = c * rho, s * rho
    return ((x0 - 1000 * s, y0 + 1000 * c), (x0 + 1000 * s, y0 - 1000 * c))


def original_pipeline(image_bgr: np.ndarray, opencv_morphology: bool = False) -> Line | None:
    """The original team's left-line detector, as described in their report and FACTS.md."""
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    mask = (grey > 150).astype(np.uint8)
    if opencv_morphology:
        mask = cv2.erode(mask, np.ones((4, 4), np.uint8))
        mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    else:
        mask = erosion(mask, np.ones((4, 4), np.uint8))
        mask = dilation(mask, np.ones((3, 3), np.uint8))
    skel = skeletonize(mask.astype(bool)).astype(np.uint8) * 255
    lines = cv2.HoughLines(skel, 1, math.pi / 180, 50)
    if lines is None:
        return None
    merged: list[list[float]] = []  # [rho, theta, count], strongest first (Hough order)
    for rho, theta in lines[:, 0, :]:
        for m in merged:
            if abs(m[0] - rho) < 50 and abs(m[1] - theta) < math.radians(10):
                m[0] = (m[0] * m[2] + rho) / (m[2] + 1)
                m[1] = (m[1] * m[2] + theta) / (m[2] + 1)
                m[2] += 1
                break
        else:
            merged.append([float(rho), float(theta), 1.0])
    for rho, theta, _ in merged:
        (u1, v1), (u2, v2) = _hough_to_points(rho, theta)
        if abs(u2 - u1) < 1e-9:
            continue
        slope = (v2 - v1) / (u2 - u1)
        if slope <= -0.3:
            return ((u1, v1), (u2, v2))
    return None


# --- evaluation -------------------------------------------------------------------------------


def evaluate(detector, frames, sides=("left", "right")) -> dict:
    """Hit and false-line counts per side; ``detector(img)`` returns ``{side: Line | None}``."""
    stats = {s: {"labelled": 0, "hit": 0, "null": 0, "false": 0, "misses": []} for s in sides}
    for name, img, label in frames:
        found = detector(img)
        for side in sides:
            st = stats[side]
            if label[side] is None:
                st["null"] += 1
                if found.get(side) is not None:
                    st["false"] += 1
                    st["misses"].append((name, "false line"))
            else:
                st["labelled"] += 1
                err = horizontal_error(found.get(side), label[side])
                if err <= TOLERANCE_PX:
                    st["hit"] += 1
                else:
                    st["misses"].append((name, f"{err:.0f} px"))
    return stats


def _ours(img):
    from skills.lane import detect_lane

    est = detect_lane(img)
    return {"left": est.left, "right": est.right}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true", help="list the missed frames")
    args = ap.parse_args()
    frames = load_frames()
    orig = evaluate(lambda im: {"left": original_pipeline(im)}, frames, sides=("left",))
    ours = evaluate(_ours, frames)

    def rate(st, key, of):
        n = st[of]
        return f"{st[key]}/{n} ({100 * st[key] / n:.0f}%)" if n else "n/a"

    print(f"{len(frames)} labelled frames, tolerance {TOLERANCE_PX:.0f} px at both label rows")
    print(f"{'':28s}{'original':>18s}{'ours':>18s}")
    print(f"{'left hit rate':28s}{rate(orig['left'], 'hit', 'labelled'):>18s}{rate(ours['left'], 'hit', 'labelled'):>18s}")
    print(f"{'left false line (null)':28s}{rate(orig['left'], 'false', 'null'):>18s}{rate(ours['left'], 'false', 'null'):>18s}")
    print(f"{'right hit rate':28s}{'(not detected)':>18s}{rate(ours['right'], 'hit', 'labelled'):>18s}")
    print(f"{'right false line (null)':28s}{'(not detected)':>18s}{rate(ours['right'], 'false', 'null'):>18s}")
    if args.verbose:
        for who, st in (("original", orig), ("ours", ours)):
            for side, s in st.items():
                listed = ", ".join(f"{Path(n).stem} {why}" for n, why in s["misses"])
                print(f"{who} {side} misses: {listed}")


if __name__ == "__main__":
    main()
