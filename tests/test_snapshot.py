"""Tree snapshots: published on change in the py_trees_js shape, a late joiner's full copy, the hub that
gathers them per service, the terminal view; and a status that says what the service waits for."""

from __future__ import annotations

import io
import json
import textwrap
import threading
import time

import numpy as np
import py_trees
import pytest

from racetree.arbiter import Arbiter
from racetree.clock import SimClock
from racetree.goals import GoalError, parse_goal_message
from racetree.loader import load
from racetree.profile import Profile
from racetree.service import Service, input_writer
from racetree.snapshot import TreeSnapshots, summarise
from racetree.viewer.hub import Hub
from racetree.viewer.tty import render_text, run_tty
from tests.conftest import REPO, zenoh_session
from tests.test_service_zenoh import TREE, wait_for


def ticking(path=REPO / "trees" / "city_driving.yaml"):
    py_trees.blackboard.Blackboard.clear()
    tree = py_trees.trees.BehaviourTree(load(path).build())
    writer = input_writer()
    clock = SimClock()
    clock.set(0.0)
    arbiter = Arbiter(clock)
    tree.setup(clock=clock, arbiter=arbiter)
    snaps = TreeSnapshots(tree, "svc", "city_driving")
    tree.visitors.append(snaps)
    state = {"tick": 0}

    def tick(t: float):
        clock.set(t)
        tree.tick()
        state["tick"] += 1
        text = snaps.after_tick(state["tick"], t, arbiter.decide())
        return None if text is None else json.loads(text)

    return tree, writer, snaps, tick


def test_snapshots_come_on_change_in_the_py_trees_js_shape():
    tree, writer, snaps, tick = ticking()
    first = tick(0.0)
    assert first is not None
    assert {"behaviours", "visited_path", "changed", "blackboard", "decision", "tick", "time"} <= set(first)
    root = first["behaviours"]["1"]
    assert root["name"] == "City driving" and root["status"] == "RUNNING"
    assert [first["behaviours"][c]["name"] for c in root["children"]] == [c.name for c in tree.root.children]
    assert set(root) >= {"id", "name", "status", "colour", "children", "data"}
    plan = next(b for b in first["behaviours"].values() if b["name"] == "Plan route")
    assert plan["data"]["Type"] == "behaviors.navigation.PlanPath"
    assert plan["data"]["Parameters"]["lane_offset"] == 0.3175
    assert "/mission/path" in plan["data"]["Keys"]["write"] and "/sensors/pose" in plan["data"]["Keys"]["read"]
    assert set(first["visited_path"]) <= set(first["behaviours"]) and "1" in first["visited_path"]
    assert first["decision"]["reason"] == "obstacle ahead"  # no scan yet: ObstacleAhead fails safe
    assert json.loads(json.dumps(first)) == first  # JSON as it stands


def test_only_a_change_publishes_and_a_late_joiner_gets_everything(tmp_path):
    path = tmp_path / "tree.yaml"
    path.write_text(textwrap.dedent(TREE))
    tree, writer, snaps, tick = ticking(path)
    first = tick(0.0)
    assert first["decision"]["reason"] == "no goals"
    # Nothing changed: nothing published, tick after tick, though sensor values change every tick.
    for k in range(1, 40):
        writer.set("/sensors/scan_received", k * 0.02)
        assert tick(k * 0.02) is None
    # A goal changes statuses, the winning command and blackboard keys: published at once.
    writer.set("/mission/goals", [(40.3175, 14.0)])
    writer.set("/mission/goals_version", 1)
    snap = tick(0.8)
    assert snap is not None and snap["tick"] == 41 and snap["time"] == 0.8
    assert snap["blackboard"]["changed"]["/mission/goals"] == [[40.3175, 14.0]]
    assert not any(k.startswith("/sensors/") for k in snap["blackboard"]["changed"])
    assert snap["decision"]["source"] == "ConstantDrive" and snap["decision"]["speed"] == 1.25
    # The late joiner's copy: the latest snapshot with every key.
    full = snaps.full_snapshot()
    assert full["tick"] == 41 and full["changed"] is False
    assert full["blackboard"]["data"]["/mission/goals_version"] == 1 and "/sensors/scan" in full["blackboard"]["data"]


def test_a_feedback_change_alone_publishes_at_most_every_detail_period():
    tree, writer, snaps, tick = ticking()
    wait = next(n for n in tree.root.iterate() if n.name == "Waiting for goals")
    assert tick(0.0) is not None
    published = []
    for k in range(1, 101):  # 2 s at 50 Hz with a feedback message that changes every tick
        wait.feedback_message = f"tick {k}"
        published.append(tick(k * 0.02) is not None)
    assert 3 <= sum(published) <= 5  # every 0.5 s, not 100 times


def test_summaries_are_bounded_and_json():
    path = np.column_stack([np.linspace(0, 50, 5000), np.zeros(5000)])
    rows = summarise(path)
    assert len(rows) <= 401 and rows[0] == [0.0, 0.0] and rows[-1] == [50.0, 0.0]
    assert summarise(np.zeros((480, 640, 3), np.uint8)) == {"shape": [480, 640, 3], "dtype": "uint8"}
    assert summarise(float("nan")) == "nan" and summarise(1 / 3) == 0.3333
    assert len(summarise(list(range(1000)))) == 65
    assert summarise("x" * 1000).endswith("...") and len(summarise("x" * 1000)) < 210


def big_tree(n_branches: int) -> str:
    """A tree of 3 + 6 * n_branches nodes (the shape bench/tick.py ticks)."""
    branches = [{"type": "Sequence", "name": f"Branch {i}", "memory": False, "children": [
        {"type": "Inverter", "name": f"Not goals {i}", "child": {"type": "HaveGoals", "name": f"Goals {i}"}},
        {"type": "Timeout", "name": f"Limit {i}", "duration": 100.0,
         "child": {"type": "ConstantDrive", "name": f"Drive {i}", "speed": 1.0}},
        {"type": "Failure", "name": f"Fail {i}"}]} for i in range(n_branches)]
    import yaml

    return yaml.safe_dump({"name": "big", "root": {"type": "Selector", "name": "Root", "memory": False, "children": [
        *branches, {"type": "Stop", "name": "Idle", "priority": "idle", "reason": "idle"}]}}, sort_keys=False)


def test_a_200_node_tree_snapshots_and_draws_in_a_terminal(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text(big_tree(33))
    tree, writer, snaps, tick = ticking(path)
    snap = tick(0.0)
    assert len(snap["behaviours"]) == 200
    text = render_text({"service": "car2/racetree", "snapshot": snap, "status": {}})
    lines = text.splitlines()
    assert len(lines) == 3 + 200
    assert lines[3] == "\u25b6 Root" and "\u251c\u2500 \u25b6 Branch 0" in lines
    assert "\u251c\u2500 \u00b7 Branch 1" in lines  # not ticked: the selector stopped at Branch 0
    assert "drive +1.00 m/s +0.000 rad <- Drive 0: constant drive (priority 100)   tip: Drive 0" in text
    assert any("\u2502  \u251c\u2500" in line for line in lines)  # nested levels are drawn


def test_goal_rejections_stay_readable():
    with pytest.raises(GoalError) as exc:
        parse_goal_message(b'{"goals": [[1e308, 0]]}')
    assert str(exc.value) == "goal 0 is 1e+308 m from the map origin (limit 10000 m)"
    with pytest.raises(GoalError) as exc:
        parse_goal_message(json.dumps({"goals": [list(range(500))]}).encode())
    assert len(str(exc.value)) < 140 and "characters)" in str(exc.value)


@pytest.fixture
def sim_service(tmp_path, router_endpoint):
    """A service on the sim profile (ticks on `clock`) in namespace car1, and no simulator."""
    path = tmp_path / "tree.yaml"
    path.write_text(textwrap.dedent(TREE))
    profile = Profile(name="sim", clock="sim", tick_hz=50.0)
    profile.zenoh.mode = "peer"
    profile.zenoh.namespace = "car1"
    service = Service(load(path), profile, name="svc", connect=[router_endpoint])
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    yield service
    service.stop()
    thread.join(timeout=5)


def test_a_service_waiting_for_clock_says_so_and_a_viewer_joins_late(sim_service, router_endpoint):
    from bridges.cdr import CLOCK

    client = zenoh_session("client", connect=[router_endpoint])
    events = []
    client.declare_subscriber("car1/racetree/events", lambda s: events.append(json.loads(s.payload.to_bytes())))
    status = json.loads(next(r for r in client.get("car1/racetree/status", timeout=2.0) if r.ok).ok.payload.to_bytes())
    assert status["state"] == "waiting for clock" and status["waiting_for"] == "clock"
    assert "--profile local" in status["hint"] and "racetree sim" in status["hint"]
    wait_for(lambda: [e for e in events if e["type"] == "waiting"], timeout=4.0)
    client.put("car1/racetree/goals", json.dumps({"goals": [[1.0, 2.0]]}))
    queued = wait_for(lambda: [e for e in events if e["type"] == "goal_queued"])
    assert "waiting for clock" in queued[0]["reason"]

    for k in range(1, 30):  # the clock comes: the service ticks, the goal applies
        client.put("car1/clock", CLOCK.encode(k * 0.02))
        time.sleep(0.005)
    wait_for(lambda: sim_service.runner.stats.count > 5)
    client.put("car2/racetree/tree", b"{not json")  # a malformed snapshot from elsewhere: counted, not fatal
    hub = Hub(Profile(), [router_endpoint])
    try:
        frame = wait_for(lambda: (f := hub.frame("car1/svc"))["snapshot"] and f)
        names = {b["name"] for b in frame["snapshot"]["behaviours"].values()}
        assert {"Root", "Go", "HaveGoals", "ConstantDrive"} <= names
        assert frame["snapshot"]["decision"]["source"] == "ConstantDrive"
        assert frame["snapshot"]["blackboard"]["data"]["/mission/goals"] == [[1.0, 2.0]]  # the full copy
        client.put("car2/racetree/tree", b"{not json")
        wait_for(lambda: hub.dropped >= 1)
        assert [s["id"] for s in hub.service_list()] == ["car1/svc"]
        out, stop = io.StringIO(), threading.Event()  # --tty: the first service seen, redrawn until stopped
        tty = threading.Thread(target=run_tty, args=(hub, None, 0.05, stop, out))
        tty.start()
        wait_for(lambda: out.getvalue().count("\u25b6 Root") >= 2)
        stop.set()
        tty.join(2)
        assert "car1/svc  tree test" in out.getvalue() and "<- ConstantDrive: constant drive" in out.getvalue()
    finally:
        hub.close()
        client.close()
    assert "waiting_for" not in sim_service.status()
