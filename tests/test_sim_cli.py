"""`racetree sim` end to end over real Zenoh, with a stand-in service (a goal-seeking client)."""

from __future__ import annotations

import argparse
import json
import math
import threading
import time

import pytest
import zenoh

from bridges.cdr import CLOCK, DRIVE, ODOMETRY
from bridges.types import Drive
from sim import cli
from sim.node import client_config, free_port
from sim.testing import box_world


class GoalSeeker(threading.Thread):
    """What the service does, reduced to a few lines: liveliness token, goals from racetree/goals,
    pose from pf/pose/odom, and on each clock t a drive stamped t towards the current goal; after
    the last one, back to where it started (the simulator sends only the goals)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.goals: list[list[float]] = []
        self.pose = None
        self.home = None
        self.stop = threading.Event()

    def run(self):
        time.sleep(0.3)
        s = zenoh.open(client_config(self.port))
        drive = s.declare_publisher("drive")
        direct = zenoh.handlers.Callback
        subs = [
            s.declare_subscriber("racetree/goals", direct(self._on_goals, indirect=False)),
            s.declare_subscriber("pf/pose/odom", direct(self._on_pose, indirect=False)),
            s.declare_subscriber("clock", direct(lambda smp: self._on_clock(smp, drive), indirect=False)),
        ]
        token = s.liveliness().declare_token("racetree/alive/seeker")
        self.stop.wait(60)
        del token, subs
        s.close()

    def _on_goals(self, sample):
        self.goals = json.loads(sample.payload.to_bytes())["goals"]
        self.goals.append("start")

    def _on_pose(self, sample):
        self.pose = ODOMETRY.decode(sample.payload.to_bytes())
        self.home = self.home or (self.pose.x, self.pose.y)

    def _on_clock(self, sample, drive):
        t = CLOCK.decode(sample.payload.to_bytes())
        speed, steer = 0.0, 0.0
        p = self.pose
        while p is not None and self.goals:
            gx, gy = self.home if self.goals[0] == "start" else self.goals[0]
            if math.hypot(gx - p.x, gy - p.y) < 0.3:
                self.goals.pop(0)
                continue
            err = math.atan2(gy - p.y, gx - p.x) - p.yaw
            err = math.atan2(math.sin(err), math.cos(err))
            speed, steer = 1.5, max(-0.34, min(0.34, 2.0 * err))
            break
        drive.put(DRIVE.encode(Drive(t, speed, steer)))


def _args(**kw):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    argv = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return parser.parse_args(argv)


@pytest.mark.slow
def test_mission_report_plot_and_determinism(tmp_path, capsys):
    world = box_world(tmp_path / "w", size=(12.0, 6.0), start=(1.5, 3.0, 0.0))
    reports = []
    for k in range(2):
        port = free_port()
        seeker = GoalSeeker(port)
        seeker.start()
        code = cli.run(_args(world=world, goals="6,3;9,4.5", no_service=True, port=port, seed=4, quiet=True,
                             report=tmp_path / f"r{k}.json", plot=tmp_path / f"p{k}.png", max_time=60))
        seeker.stop.set()
        seeker.join(5)
        assert code == 0
        reports.append(json.loads((tmp_path / f"r{k}.json").read_text()))
    out = capsys.readouterr().out
    assert json.loads(out[: out.index("}\n{") + 1] if "}\n{" in out else out)["completed"]
    a, b = reports
    assert a["completed"] and a["returned_to_start"]
    assert a["legs_completed"] == a["legs_total"] == 3
    assert a["infractions"]["collisions"] == 0
    assert a["realtime_factor"] > 1.0
    for r in (a, b):
        r.pop("wall_time_s")
        r.pop("realtime_factor")
    assert a == b  # same seed, same run
    assert (tmp_path / "p0.png").stat().st_size > 10_000


def test_the_world_binds_the_trees_map_arguments(tmp_path):
    from sim.world import load_world, resolve_world

    world = load_world(resolve_world("city"))
    tree = tmp_path / "t.yaml"
    tree.write_text("args: {map: a.yaml, traffic: b.yaml}\nroot: {type: Success}\n")
    assert cli.world_arguments(world, tree) == ["--set", f"map={world.map_file}",
                                                "--set", f"traffic={world.path.resolve()}"]
    tree.write_text("root: {type: Success}\n")  # a tree without arguments gets none
    assert cli.world_arguments(world, tree) == []


def test_bad_inputs_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("map: nope.yaml\n")
    assert cli.run(_args(world=bad, no_service=True)) == 2
    assert f"{bad}:1:1:" in capsys.readouterr().err
    world = box_world(tmp_path / "w")
    assert cli.run(_args(world=world, goals="1,2;x", no_service=True)) == 2
    assert "goal 2 'x' is not 'x,y'" in capsys.readouterr().err
    assert cli.run(_args(world=world, goals="0.1,0.1", no_service=True)) == 2
    assert "not on a free cell" in capsys.readouterr().err
    assert cli.run(_args(world=world, no_service=True)) == 2
    assert "has no default goals" in capsys.readouterr().err
    assert cli.run(_args(world=world, goals="3,3", tree=tmp_path / "none.yaml")) == 2
    assert "mission tree not found" in capsys.readouterr().err
    assert cli.run(_args(world=world, goals="3,3", no_service=True, camera_latency=float("nan"))) == 2
    assert "--camera-latency must be a number >= 0, got nan" in capsys.readouterr().err


@pytest.mark.slow
def test_the_real_service_drives_the_track_reproducibly(tmp_path):
    """`racetree sim` (the racetree CLI mounting sim.cli) with the service as a subprocess, twice
    with one seed: the same report and the same path, sample for sample."""
    import subprocess
    import sys

    if not cli.DEFAULT_TREES["track"].is_file():
        pytest.skip("trees/track_racing.yaml not written yet")
    reports = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        res = subprocess.run([sys.executable, "-m", "racetree", "sim", "--world", "track", "--max-time", "6", "--seed", "3",
                              "--quiet", "--report", str(out), "--trace", str(tmp_path / f"t{k}.csv")], cwd=cli.ROOT, capture_output=True, text=True,
                             timeout=120)
        assert out.exists(), res.stderr[-2000:]
        reports.append(json.loads(out.read_text()))
    a, b = reports
    assert a["sim_time_s"] == pytest.approx(6.0)
    assert a["infractions"] == dict.fromkeys(a["infractions"], 0)
    for r in (a, b):
        r.pop("wall_time_s")
        r.pop("realtime_factor")
    assert a == b
    trace = (tmp_path / "t0.csv").read_text()
    x_end = float(trace.strip().splitlines()[-1].split(",")[1])
    assert x_end > 8.0  # it drove down the straight
    # Lockstep is only reproducible because the service keeps the order of samples across keys
    # (bridges.keystyle.in_order): its tick at t sees every sample published before clock t.
    assert trace == (tmp_path / "t1.csv").read_text()
