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
def test_compensation_keeps_the_line_at_120_ms(tmp_path):
    """120 ms from capture to delivery, the realistic imperfections, the first 26 s (the start,
    a straight, the first curve and the back straight). Compensated, the car stays within a few
    cm of its line; uncompensated, the same gains (those of a loop without delay) swing wider on
    every curve until the car crosses the line (at 25.0 s, seed 0) and stops.

    At 80 ms both hold their line on this track (bench/track_latency.py: 100 ms is the largest
    delay the uncompensated follower stands, 120 ms the compensated one's, for laps <= 51 s);
    tests/test_lane_follow.py shows the 80 ms difference on the step response."""
    from sim.worldgen import INNER_R, STRAIGHT

    procs = {}
    for comp in (True, False):
        cmd = [sys.executable, "-m", "sim", "--world", "track", "--camera-latency", "0.12", "--imperfections",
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
        settled = (t > 3.0) & (t < 24.0)  # after the step from the lane's middle, before the crossing
        swing[comp] = float(np.abs(offset[settled] - 0.3).max())
    assert breaches[True] == 0 and swing[True] < 0.075, (breaches, swing)
    assert breaches[False] >= 1 and swing[False] > 1.8 * swing[True], (breaches, swing)
