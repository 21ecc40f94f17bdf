"""End to end over real Zenoh (`racetree sim`, the service as a subprocess): a pedestrian stepping
out in front of the car, and a car parked nose-in at a box. Small hand-made worlds, about 20-40 s
simulated each."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from skills.maps import OccupancyMap, save_centerline, save_map

ROOT = Path(__file__).resolve().parents[1]
def city_tree(directory: Path, map_yaml: Path, lane: Path, traffic: bool) -> Path:
    """trees/city_driving.yaml on this world's map, with its Traffic branch (YieldToPedestrian among
    the traffic leaves; this world has no lights, signs or crosswalks) or without it."""
    doc = yaml.safe_load((ROOT / "trees" / "city_driving.yaml").read_text())
    if not traffic:
        doc["root"]["children"] = [c for c in doc["root"]["children"] if c.get("name") != "Traffic"]
    # racetree sim binds these from the world it simulates; the defaults name the same files
    doc["args"] = {"map": str(map_yaml), "centerline": str(lane), "traffic": str(map_yaml.parent / "world.yaml")}
    path = directory / "tree.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def room(directory: Path, occupied: np.ndarray, lane, doc: dict) -> tuple[Path, Path, Path]:
    save_map(OccupancyMap.from_grid(occupied, 0.05), directory / "room.yaml")
    save_centerline(np.asarray(lane, dtype=float), directory / "lane.json")
    world = directory / "world.yaml"
    world.write_text(yaml.safe_dump({"map": "room.yaml", "lane": "lane.json", **doc}, sort_keys=False))
    return world, directory / "room.yaml", directory / "lane.json"


def walls(w: float, h: float, wall: float = 0.5) -> np.ndarray:
    cols, rows = int(round((w + 2 * wall) / 0.05)), int(round((h + 2 * wall) / 0.05))
    k = int(round(wall / 0.05))
    occ = np.ones((rows, cols), dtype=bool)
    occ[k:rows - k, k:cols - k] = False
    return occ


def run_sim(tmp_path: Path, world: Path, tree: Path, goals: str, max_time: float) -> tuple[dict, list]:
    report, trace = tmp_path / "report.json", tmp_path / "trace.csv"
    proc = subprocess.run([sys.executable, "-m", "racetree", "sim", "--world", str(world), "--tree", str(tree),
                           f"--goals={goals}", "--max-time", str(max_time), "--quiet", "--report", str(report),
                           "--trace", str(trace)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert report.exists(), f"no report (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
    rows = [(float(r["t"]), float(r["x"]), float(r["y"])) for r in csv.DictReader(trace.open())]
    return json.loads(report.read_text()), rows


YIELD = True  # False: the tree without YieldToPedestrian, which this test must fail
PED_X, PED_Y0, PED_Y1, PED_SPEED, PED_START = 9.0, 0.9, 4.1, 0.7, 1.5


@pytest.mark.slow
def test_a_pedestrian_stepping_out_stops_the_car_short_and_the_leg_resumes(tmp_path):
    period = 60.0
    doc = {"start": {"x": 1.5, "y": 2.1825, "yaw": 0.0},
           "pedestrians": [{"path": [[PED_X, PED_Y0], [PED_X, PED_Y1]], "speed": PED_SPEED, "period_s": period,
                            "phase_s": period - PED_START}]}
    world, map_yaml, lane = room(tmp_path, walls(16.0, 4.0), [[1.0, 2.5], [16.0, 2.5]], doc)
    tree = city_tree(tmp_path, map_yaml, lane, traffic=YIELD)
    rep, rows = run_sim(tmp_path, world, tree, "14.5,2.18", 30.0)
    assert rep["legs_completed"] >= 1, rep  # the leg past the crossing was driven to its end
    assert rep["infractions"]["pedestrian_collisions"] == 0 and rep["infractions"]["collisions"] == 0
    # the car stood still before the crossing while the pedestrian walked through the lane ...
    x_stop = next(x for (_, x, _), (_, x2, _) in zip(rows, rows[1:], strict=False) if 4.0 < x < PED_X and abs(x2 - x) < 1e-4)
    assert PED_X - x_stop > 1.2  # base_link 1.2 m short of the person's path: the bumper 0.8 m
    # (without YieldToPedestrian, YIELD = False, the safety corridor alone brakes too late: contact)
    # it went on past the crossing once the way was clear
    assert max(x for _, x, _ in rows) > 14.0


@pytest.mark.slow
def test_a_car_parked_nose_in_at_a_box_backs_up_and_completes_the_leg(tmp_path):
    occ = walls(12.0, 6.0)
    box = (slice(int(2.5 / 0.05), int(5.0 / 0.05)), slice(int(4.3 / 0.05), int(5.1 / 0.05)))  # y 2-4.5, x 3.8-4.6
    occ[box] = True
    doc = {"start": {"x": 3.3, "y": 3.2, "yaw": 0.0}}  # the bumper 0.09 m from the box
    world, map_yaml, lane = room(tmp_path, occ, [[1.0, 1.6], [12.0, 1.6]], doc)
    tree = city_tree(tmp_path, map_yaml, lane, traffic=False)
    rep, rows = run_sim(tmp_path, world, tree, "10,1.28", 45.0)
    assert rep["infractions"]["collisions"] == 0
    assert rep["legs_completed"] >= 1, rep
    assert min(x for _, x, _ in rows) < 3.3 - 0.3  # it reversed away from the box first
