"""End to end: at a long camera delay the lane follower's latency compensation is what keeps the
car on its line. `python -m sim --world track` with the real service, compensated and not."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.cli import tree_with

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "trees" / "track_racing.yaml"


def _tree(tmp_path: Path, compensate: bool) -> Path:
    return tree_with(TREE, tmp_path / f"tree_{compensate}.yaml", "FollowLane", compensate=compensate)


@pytest.mark.slow
def test_compensation_keeps_the_line_at_130_ms(tmp_path):
    """130 ms from capture to delivery, the realistic imperfections, the first 26 s (the start,
    a straight, the first curve and the back straight). Compensated, the car stays within a few
    cm of its line; uncompensated, the same gains (those of a loop without delay) swing wider
    after the step from the lane's middle until the car crosses the line (within 6-9 s) and stops.

    bench/track_latency.py: 100 ms is the largest delay the uncompensated follower stands, and
    the compensated one still holds its line, 0 breaches, at 140 ms. At 120 ms (this test's delay
    until issue 12) the uncompensated follower is marginal: it crossed its line within 26 s on
    seeds 0 and 2 but not 1 and 3, and how wide it had swung moved with every detail of the frames
    (docs/benchmarks.md, issue 12: the camera's render made cheaper). At 130 ms it crosses on
    every seed 0-3, at 3.3-3.9x the compensated swing (0.060-0.069 m) with the floor's levels of
    detail on, 3.7-7.9x (0.063-0.068 m) with them off. Without the compensation both runs cross, so the test fails.
    tests/test_lane_follow.py shows the difference on the step response."""
    from sim.worldgen import INNER_R, STRAIGHT

    procs = {}
    for comp in (True, False):
        cmd = [sys.executable, "-m", "sim", "--world", "track", "--camera-latency", "0.13", "--imperfections",
               "realistic", "--seed", "0", "--laps", "3", "--max-time", "26", "--quiet",
               "--tree", str(_tree(tmp_path, comp)), "--trace", str(tmp_path / f"t_{comp}.csv"),
               "--report", str(tmp_path / f"r_{comp}.json")]
        procs[comp] = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    swing, breaches = {}, {}
    for comp, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        report = tmp_path / f"r_{comp}.json"
        assert report.exists(), err[-2000:]
        breaches[comp] = json.loads(report.read_text())["infractions"]["lane_breaches"]
        t, x, y = np.loadtxt(tmp_path / f"t_{comp}.csv", delimiter=",", skiprows=1).T
        offset = np.hypot(x - np.clip(x, -STRAIGHT / 2, STRAIGHT / 2), y) - INNER_R  # from the inner line
        settled = (t > 3.0) & (t < 24.0)  # after the step from the lane's middle
        swing[comp] = float(np.abs(offset[settled] - 0.3).max())
    assert breaches[True] == 0 and swing[True] < 0.075, (breaches, swing)
    assert breaches[False] >= 1 and swing[False] > 2.5 * swing[True], (breaches, swing)
