"""Traffic rules and goal intake end to end: `racetree sim` with the default city tree, over real Zenoh.

The real CLI in a subprocess: the simulator is the router, the service runs trees/city_driving.yaml
unchanged (the world binds its map, centerline and traffic map), the report and the trace are the
simulator's scoring from the car's true state, the events are what the service published.
"""

from __future__ import annotations

import base64
import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sim.testing import box_world

ROOT = Path(__file__).resolve().parents[1]
FRONT = 0.4125  # base_link to the front bumper
LANE_Y = 2.0 - 0.3175  # the right-hand lane of the corridor's centerline (y = 2)
LIGHT_X, SIGN_X = 8.0, 15.0


def _sim(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "racetree", "sim", "--quiet", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class StatusLog:
    """The statuses the service publishes on racetree/status, from a client of the simulator's router."""

    def __init__(self, port: int, proc: subprocess.Popen):
        from tests.conftest import zenoh_session

        deadline = time.monotonic() + 60
        while True:  # the simulator opens its router before it starts the service
            try:
                self.session = zenoh_session("client", connect=[f"tcp/127.0.0.1:{port}"])
                break
            except Exception:
                assert time.monotonic() < deadline and proc.poll() is None, "the simulator did not come up"
                time.sleep(0.1)
        self.items: list[dict] = []
        self.sub = self.session.declare_subscriber("racetree/status",
                                                   lambda s: self.items.append(json.loads(s.payload.to_bytes())))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory):
    """A 20 x 3 m corridor: a light at x = 8 (red for the first 8 s, then green), a stop sign at
    x = 15, both on the car's right facing it; one goal at the far end. 20 simulated seconds."""
    pytest.importorskip("sim.cli")
    d = tmp_path_factory.mktemp("corridor")
    world = box_world(d, size=(20.0, 3.0), start=(1.5, LANE_Y, 0.0), lane=np.array([[1.0, 2.0], [20.0, 2.0]]),
                      extra={"traffic_lights": [{"x": LIGHT_X, "y": 0.8, "yaw": math.pi, "red_s": 8.0,
                                                 "green_s": 60.0, "phase_s": 0.0}],
                             "stop_signs": [{"x": SIGN_X, "y": 0.8, "yaw": math.pi}]})
    report, trace, events = d / "report.json", d / "trace.csv", d / "events.jsonl"
    from tests.conftest import free_port

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "racetree", "sim", "--quiet", "--world", str(world), "--goals",
                             f"19,{LANE_Y}", "--seed", "0", "--max-time", "20", "--report", str(report), "--trace",
                             str(trace), "--events", str(events), "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    statuses = StatusLog(port, proc)  # every status the service publishes, as any Zenoh client sees them
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        statuses.close()
    assert report.exists(), err[-3000:]
    tr = np.loadtxt(trace, delimiter=",", skiprows=1)
    return json.loads(report.read_text()), tr, _events(events), statuses.items


@pytest.mark.slow
def test_a_red_light_stops_the_car_before_its_line_and_green_lets_it_go(corridor_run):
    rep, tr, events, _ = corridor_run
    t, x = tr[:, 0], tr[:, 1]
    assert rep["infractions"]["red_light_violations"] == 0 and rep["infractions"]["collisions"] == 0
    red = t < 8.0
    assert np.all(x[red] + FRONT < LIGHT_X)  # the front bumper stayed before the line while red
    still = red & (np.abs(np.gradient(x, t)) < 0.02)
    assert np.count_nonzero(still & (t > 3.0)) > 20  # it stood there (more than 2 s), not crept
    stand = x[still & (t > 3.0)]
    assert 0.3 < LIGHT_X - (stand.mean() + FRONT) < 1.2  # close to the line, smoothly stopped short of it
    assert x[t > 11.0].min() > LIGHT_X  # and went on after green
    kinds = [e["type"] for e in events]
    stop = next(e for e in events if e["type"] == "stopped_for" and e["what"] == "red light")
    assert stop["position"] == [LIGHT_X, 0.8] and stop["t"] < 8.0
    green = next(e for e in events if e["type"] == "light_green")
    assert 8.0 <= green["t"] < 8.6 and kinds.index("light_green") > kinds.index("stopped_for")
    reasons = [e["reason"] for e in events if e["type"] == "preempted"]
    assert "stopped_for red light at (8.00, 0.80)" in reasons  # the drive command said why


@pytest.mark.slow
def test_a_stop_sign_gives_a_full_stop_in_the_window_held_3_s(corridor_run):
    rep, tr, events, _ = corridor_run
    t, x = tr[:, 0], tr[:, 1]
    assert rep["infractions"]["stop_sign_violations"] == 0
    before = SIGN_X - x  # base_link to the sign's line, along the corridor
    still = (np.abs(np.gradient(x, t)) < 0.01) & (before >= 0.5) & (before <= 1.0)
    assert np.count_nonzero(still) * 0.1 >= 2.9  # standing in the 0.5-1 m window for the 3 s hold
    assert x.max() > SIGN_X + 1.0  # then it went on past the sign
    done = next(e for e in events if e["type"] == "sign_done")
    assert done["held_s"] >= 3.0 and 0.5 <= done["distance"] <= 1.0  # measured through the homography
    stop = next(e for e in events if e["type"] == "stopped_for" and e["what"] == "stop sign")
    assert abs(stop["position"][0] - SIGN_X) < 0.5 and abs(stop["position"][1] - 0.8) < 0.5
    assert sum(1 for e in events if e["type"] == "stopped_for" and e["what"] == "stop sign") == 1  # then ignored


@pytest.mark.slow
def test_the_status_says_what_the_car_stopped_for_where_and_who_said_so(corridor_run):
    *_, statuses = corridor_run
    running = [s for s in statuses if s["state"] == "running" and s["clock"] == "sim"]
    stops = [s["stopped_for"] for s in running if s["stopped_for"] is not None]
    light = next(s for s in stops if s["what"] == "red light")
    assert light["position"] == [LIGHT_X, 0.8] and light["source"] == "Stop for light" and light["t"] < 8.0
    sign = next(s for s in stops if s["what"] == "stop sign")
    assert sign["source"] == "Stop for sign" and abs(sign["position"][0] - SIGN_X) < 0.5 and 0.5 <= sign["distance"] <= 1.0
    driving = [s for s in running if s["drive"]["speed"] > 0.5]
    assert driving and all(s["stopped_for"] is None for s in driving)  # None while the car drives
    # each stop's status came while that stop held the car: traffic priority, speed 0
    for s in running:
        if s["stopped_for"] is not None:
            assert s["drive"]["speed"] == 0.0 and s["drive"]["priority"] >= 200 and s["drive"]["source"] == \
                s["stopped_for"]["source"]


# --- goals mid-run ---------------------------------------------------------------------------------
def _zenoh(port: int, *args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("zenoh")
    return subprocess.run([str(exe), "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", *args],
                          capture_output=True, text=True, timeout=30)


class EventLog:
    """The service's events, as any Zenoh client sees them."""

    def __init__(self, port: int):
        from tests.conftest import zenoh_session

        self.session = zenoh_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        self.events: list[dict] = []
        self.changed = threading.Condition()
        self.sub = self.session.declare_subscriber("racetree/events", self._on)

    def _on(self, sample) -> None:
        with self.changed:
            self.events.append(json.loads(sample.payload.to_bytes()))
            self.changed.notify_all()

    def wait(self, pred, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        with self.changed:
            while True:
                hit = next((e for e in self.events if pred(e)), None)
                if hit is not None or time.monotonic() > deadline:
                    assert hit is not None, f"no such event in {[e['type'] for e in self.events][-30:]}"
                    return hit
                self.changed.wait(0.2)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.mark.slow
def test_goals_from_zenoh_cli_and_a_pose_array_replace_the_mission_and_a_bad_goal_is_rejected(tmp_path):
    pytest.importorskip("sim.cli")
    from bridges.cdr import POSE_ARRAY
    from bridges.types import PoseList
    from tests.conftest import free_port

    port = free_port()
    report = tmp_path / "report.json"
    sim = subprocess.Popen([sys.executable, "-m", "racetree", "sim", "--world", "city", "--goals", "40.3175,14",
                            "--port", str(port), "--quiet", "--max-time", "120", "--report", str(report),
                            "--trace", str(tmp_path / "trace.csv")],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = None
    try:
        deadline = time.monotonic() + 60
        while log is None:
            try:
                log = EventLog(port)
            except Exception:
                assert time.monotonic() < deadline and sim.poll() is None, "the simulator did not come up"
                time.sleep(0.5)
        log.wait(lambda e: e["type"] == "path_planned" and e["goal"] == [40.3175, 14.0])

        # a third-party client replaces the mission mid-run: the car drives to the new goal instead
        b = [24.0, -0.3175]
        put = _zenoh(port, "put", "-k", "racetree/goals", "-v", json.dumps({"goals": [b]}))
        assert put.returncode == 0, put.stderr
        log.wait(lambda e: e["type"] == "goal_accepted" and e["goals"] == [b])
        log.wait(lambda e: e["type"] == "path_planned" and e["goal"] == b)

        # a malformed goal: rejected with the reason, and the mission goes on
        bad = _zenoh(port, "put", "-k", "racetree/goals", "-v", '{"goals": [[1, "x"]]}')
        assert bad.returncode == 0, bad.stderr
        rejected = log.wait(lambda e: e["type"] == "goal_rejected")
        assert "two numbers" in rejected["reason"]

        # an RViz-style PoseArray on shell_points replaces it again (further along the corridor)
        c = [34.0, -0.3175]
        cdr = POSE_ARRAY.encode(PoseList(0.0, [(c[0], c[1], 0.0)], "map"))
        put = _zenoh(port, "put", "-k", "shell_points", "--encoder", "base64", "-v", base64.b64encode(cdr).decode())
        assert put.returncode == 0, put.stderr
        log.wait(lambda e: e["type"] == "goal_accepted" and e["goals"] == [c])
        done = log.wait(lambda e: e["type"] == "goal_reached" and e["goal"] == c)
        assert not any(e["type"] == "fault" for e in log.events)
    finally:
        if log is not None:
            log.close()
        sim.send_signal(signal.SIGINT)
        _, err = sim.communicate(timeout=60)
    assert report.exists(), err[-3000:]
    tr = np.loadtxt(tmp_path / "trace.csv", delimiter=",", skiprows=1)
    # the car was at both replacement goals and never headed up to the first one; after the last
    # goal it drives back to the start round the loop (north first), and on a loaded host the
    # simulator runs a few simulated seconds of that before the SIGINT lands
    for gx, gy in ([24.0, -0.3175], [34.0, -0.3175]):
        assert np.hypot(tr[:, 1] - gx, tr[:, 2] - gy).min() < 0.5
    assert tr[tr[:, 0] <= done["t"], 2].max() < 2.0
