"""The city mission end to end: `racetree sim --world city` with trees/city_driving.yaml.

The real CLI in a subprocess: the simulator is the Zenoh router, the service is started exactly as
on a car, and the report is the simulator's scoring from the car's true state. The default world
and goals are what `make demo` drives (about 77 s simulated, 12-16 s wall here).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _sim(tmp_path: Path, *args: str, timeout: float = 85.0) -> tuple[dict, float, subprocess.CompletedProcess]:
    report = tmp_path / "report.json"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "racetree", "sim", "--world", "city",
                           "--report", str(report), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    wall = time.monotonic() - t0
    assert report.exists(), f"no report (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(report.read_text()), wall, proc


@pytest.mark.slow
def test_city_mission_completes_every_leg_without_collisions_or_breaches(tmp_path):
    pytest.importorskip("sim.cli")
    plot = tmp_path / "path.png"
    rep, wall, proc = _sim(tmp_path, "--seed", "0", "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "legs 4/4" in proc.stderr  # the progress line
    assert plot.stat().st_size > 20_000  # the driven path over the map
    assert rep["completed"] and rep["returned_to_start"]
    assert rep["legs_total"] == 4 and rep["legs_completed"] == 4  # three default goals and the start
    assert rep["infractions"]["collisions"] == 0
    assert rep["infractions"]["lane_breaches"] == 0  # the car kept right of the centerline
    # each leg includes the 5 s stand at its goal (the last leg ends on arrival at the start)
    assert all(t > 5.0 for t in rep["lap_times_s"][:-1])
    assert rep["sim_time_s"] < 120.0  # 126 m of loop and 15 s of waiting
    assert json.loads(proc.stdout) == rep  # stdout carries the report and nothing else
    assert wall < 85.0
