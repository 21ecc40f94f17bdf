"""The racetree command line as a user runs it: real processes, real files, real Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RACETREE = [sys.executable, "-m", "racetree"]

TREE = """\
name: cli
root:
  type: Selector
  memory: false
  children:
    - type: Sequence
      memory: false
      children:
        - type: HaveGoals
        - type: ConstantDrive
          speed: 0.5
    - type: Stop
      priority: idle
"""


def run(*args, timeout=60, **kw):
    return subprocess.run([*RACETREE, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO, **kw)


@pytest.fixture
def tree(tmp_path):
    path = tmp_path / "tree.yaml"
    path.write_text(TREE)
    return path


def test_check_ok_and_errors_exit_2_with_positions(tmp_path, tree):
    ok = run("check", str(tree), "racetree/profiles/sim.yaml")
    assert ok.returncode == 0, ok.stderr
    assert f"{tree}: ok (5 nodes)" in ok.stdout and "sim.yaml: ok (profile)" in ok.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(TREE.replace("HaveGoals", "HaveGoal").replace("speed: 0.5", "speed: fast"))
    res = run("check", str(tree), str(bad))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert lines == [
        f"{bad}:9:17: unknown node type 'HaveGoal' (did you mean 'HaveGoals'?)",
        f"{bad}:11:18: ConstantDrive 'ConstantDrive': parameter 'speed' must be a number, got 'fast'",
    ]


def test_check_bad_profile(tmp_path):
    bad = tmp_path / "car.yaml"
    bad.write_text("name: car\nzenoh:\n  mode: pear\nkeys:\n  drve: x\nrates: {tick_hz: -5}\n")
    res = run("check", str(bad))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"{bad}:3:9: 'mode' must be one of peer, client, router, got 'pear'",
        f"{bad}:5:3: unknown channel 'drve' (channels: scan, image, odom, pose, drive, safety, "
        "clicked_goals, clock, goals, mission, status, tree, events, alive)",
        f"{bad}:6:18: 'tick_hz' must be positive, got -5.0",
    ]


def test_render_formats(tree, tmp_path):
    ascii_out = run("render", str(tree))
    assert ascii_out.returncode == 0 and "HaveGoals" in ascii_out.stdout and "[o] Selector" in ascii_out.stdout
    dot = run("render", str(tree), "--format", "dot")
    assert dot.returncode == 0 and dot.stdout.lstrip().startswith(("digraph", "strict digraph"))
    svg_path = tmp_path / "tree.svg"
    svg = run("render", str(tree), "--format", "svg", "-o", str(svg_path))
    assert svg.returncode == 0
    root = ET.parse(svg_path).getroot()
    texts = [t.text for t in root.iter("{http://www.w3.org/2000/svg}text")]
    assert {"Selector", "Sequence", "HaveGoals", "ConstantDrive", "Stop"} <= set(texts)
    assert len(list(root.iter("{http://www.w3.org/2000/svg}line"))) == 4  # one edge per parent-child pair


def test_run_goal_status_over_zenoh(tree, tmp_path):
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = subprocess.Popen([*RACETREE, "run", str(tree), "--profile", "local", "--listen", endpoint,
                                "--progress-every", "0.5"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while True:
            st = run("status", "--connect", endpoint, "--compact", "--timeout", "1")
            if st.returncode == 0 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert st.returncode == 0, st.stderr
        assert json.loads(st.stdout)["state"] == "running"
        # negative numbers as written (every point of the course basement is negative)
        accepted = run("goal", "-2.9,23.2", "1.5,2", "-3,-4", "--connect", endpoint)
        assert accepted.returncode == 0, accepted.stderr
        assert json.loads(accepted.stdout)["type"] == "goal_accepted"
        rejected = run("goal", "1e9,0", "--connect", endpoint)
        assert rejected.returncode == 1 and "from the map origin" in json.loads(rejected.stdout)["reason"]
        status = json.loads(run("status", "--connect", endpoint, "--compact").stdout)
        assert status["goals"] == [[-2.9, 23.2], [1.5, 2.0], [-3.0, -4.0]] and status["goals_rejected"] == 1
        assert status["drive"]["source"] == "ConstantDrive"
        usage = run("goal", "--connect", endpoint)
        assert usage.returncode == 2
        time.sleep(1.2)
    finally:
        service.send_signal(signal.SIGTERM)
        _, err = service.communicate(timeout=20)
    assert service.returncode == 0, err
    assert "racetree: running 'cli'" in err and "racetree: stopped after" in err
    assert "<- ConstantDrive: constant drive" in err  # the progress line


def test_clients_fail_cleanly_without_a_service():
    from tests.conftest import free_port

    res = run("status", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5", timeout=60)
    assert res.returncode == 1 and "racetree:" in res.stderr and "Traceback" not in res.stderr


def test_help_lists_commands():
    res = run("--help")
    assert res.returncode == 0
    for command in ("check", "render", "run", "goal", "status"):
        assert command in res.stdout
    assert os.path.exists(REPO / "racetree" / "profiles" / "sim.yaml")


def test_check_worlds(tmp_path):
    ok = run("check", "maps/city/world.yaml", "maps/track/world.yaml")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.count("ok (world)") == 2
    bad = tmp_path / "world.yaml"
    bad.write_text("map: nothere.yaml\nstart: {x: 1}\n")
    res = run("check", str(bad))
    assert res.returncode == 2 and res.stderr.startswith(f"{bad}:1:1: ") and "Traceback" not in res.stderr


def test_sim_goals_take_negative_numbers():
    """``--goals "-2.9,23.2;..."`` reaches the goal check (argparse alone refuses it as an option)."""
    res = run("sim", "--world", "city", "--goals", "-9.5,-9.5;-2.5,3", "--no-service", timeout=120)
    assert res.returncode == 2, res.stderr
    assert "goal 1 (-9.5, -9.5) is not on a free cell" in res.stderr


def test_check_and_run_bind_tree_arguments_and_reject_unknown_ones():
    ok = run("check", "trees/city_driving.yaml", "--set", "map=maps/track/track.yaml")
    assert ok.returncode == 0, ok.stderr
    assert "map=maps/track/track.yaml" in ok.stdout
    bad = run("run", "trees/city_driving.yaml", "--set", "mapp=maps/track/track.yaml", "--ticks", "1")
    assert bad.returncode == 2
    assert bad.stderr.startswith("trees/city_driving.yaml:") and "--set mapp: the tree declares no argument" in bad.stderr
    malformed = run("check", "trees/city_driving.yaml", "--set", "map")
    assert malformed.returncode == 2 and "expected NAME=VALUE" in malformed.stderr
