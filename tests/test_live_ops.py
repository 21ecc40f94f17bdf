"""Hot reload and mission switching of a running service, end to end over real Zenoh on loopback.

The service runs in this process (so the arbiter and py_trees' global blackboard can be looked
at) against a router session; a client session watches the drive commands and events as a car
and an operator would, and puts edits' effects and mission names through the real keys.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path

import py_trees
import pytest

from bridges import cdr
from racetree import cli
from racetree.mission import Missions, parse_missions
from racetree.profile import Profile
from racetree.reload import Reloader, TreeSource
from racetree.service import Service

RELOAD_LIMIT_S = 1.0

# Tree A: a branch on a key of its own (/a/goals, by a remap; never set, so it fails), then a drive.
TREE_A = """name: {name}
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Own goals
      memory: false
      children:
        - type: HaveGoals
          remap: {{/mission/goals: /a/goals}}
        - type: Stop
          reason: own goals
    - include: drive.yaml
"""
DRIVE = "root:\n  type: ConstantDrive\n  name: {name}\n  speed: {speed}\n"
TREE_B = "name: b\nroot:\n  type: ConstantDrive\n  name: Drive B\n  speed: 2.0\n"


def write(path: Path, text: str) -> None:
    """Write in place (as most editors' plain save does), so the file keeps its inode."""
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


class Car:
    """What a car and an operator see: drive speeds with their arrival time, and every event."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.drives: list[tuple[float, float]] = []
        self.events: list[dict] = []
        session.declare_subscriber("drive", self._on_drive)
        session.declare_subscriber("racetree/events", self._on_event)

    def _on_drive(self, sample) -> None:
        speed = cdr.DRIVE.decode(sample.payload.to_bytes()).speed
        with self.lock:
            self.drives.append((time.monotonic(), speed))

    def _on_event(self, sample) -> None:
        with self.lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def speeds_since(self, t: float) -> list[float]:
        with self.lock:
            return [v for at, v in self.drives if at >= t]

    def first(self, speed: float, since: float, timeout: float = 5.0) -> float:
        """Arrival time of the first drive command at ``speed`` after ``since``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                hits = [at for at, v in self.drives if at >= since and v == speed]
            if hits:
                return hits[0]
            time.sleep(0.005)
        raise AssertionError(f"no drive at {speed} m/s within {timeout:g} s; saw {self.speeds_since(since)[-10:]}")

    def event(self, kind: str, timeout: float = 5.0) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                hits = [e for e in self.events if e["type"] == kind]
            if hits:
                return hits[-1]
            time.sleep(0.01)
        raise AssertionError(f"no {kind} event within {timeout:g} s; saw {[e['type'] for e in self.events]}")


@pytest.fixture
def trees(tmp_path):
    (tmp_path / "a.yaml").write_text(TREE_A.format(name="a"))
    (tmp_path / "drive.yaml").write_text(DRIVE.format(name="Drive A", speed=1.0))
    (tmp_path / "b.yaml").write_text(TREE_B)
    return tmp_path


@pytest.fixture
def live(trees, router_endpoint, client):
    """A running service on tree a with missions a and b, --watch on, and the car watching."""
    profile = Profile(name="test", clock="wall", tick_hz=50.0)
    profile.zenoh.mode = "peer"
    # stale proposals would stay fresh for 30 s: a switch that left one behind cannot hide it
    profile.limits.proposal_timeout_s = 30.0
    allowed = {name: TreeSource(trees / f"{name}.yaml", args_base=trees) for name in ("a", "b")}
    service = Service(allowed["a"].load(), profile, name="svc", connect=[router_endpoint])
    missions = Missions(service, allowed, current="a")
    reloader = Reloader(service, missions.current_source).start()
    car = Car(client)
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    car.first(1.0, 0.0, timeout=20.0)
    yield service, car, trees
    reloader.stop()
    service.stop()
    thread.join(timeout=5)


def tree_clients(service) -> set:
    return {c.unique_identifier for node in service.tree.root.iterate() for c in node.blackboards}


def test_a_good_edit_takes_effect_within_a_second_and_keeps_the_goals(live, client):
    service, car, trees = live
    client.put("racetree/goals", '{"goals": [[3, 4]]}')
    car.event("goal_accepted")
    tree_before = service.tree
    edited = time.monotonic()
    write(trees / "drive.yaml", DRIVE.format(name="Drive A", speed=1.5))  # an included file
    took = car.first(1.5, edited) - edited
    assert took < RELOAD_LIMIT_S, f"the edit reached the car after {took:.3f} s"
    reloaded = car.event("tree_reloaded")
    assert reloaded["tree"] == "a" and str(trees / "drive.yaml") in reloaded["files"]
    assert service.tree is not tree_before
    assert service.goals == [(3.0, 4.0)] and service.goals_version == 1  # the service's goals stay
    assert py_trees.blackboard.Blackboard.storage["/mission/goals"] == [(3.0, 4.0)]
    # the old tree's clients are gone: only the writer's and the new tree's remain
    assert set(py_trees.blackboard.Blackboard.clients) == tree_clients(service) | {service.writer.id()}
    # an editor that saves by writing a new file and renaming it over the old one is seen too
    (trees / "drive.yaml.new").write_text(DRIVE.format(name="Drive A", speed=0.75))
    edited = time.monotonic()
    os.replace(trees / "drive.yaml.new", trees / "drive.yaml")
    assert car.first(0.75, edited) - edited < RELOAD_LIMIT_S


def test_a_bad_edit_changes_nothing_and_the_events_say_where(live):
    service, car, trees = live
    tree_before = service.tree
    write(trees / "a.yaml", TREE_A.format(name="a").replace("type: Stop\n", "type: Stopp\n"))
    rejected = car.event("reload_rejected")
    assert any(re.match(re.escape(str(trees / "a.yaml")) + r":\d+:\d+: .*Stopp", e) for e in rejected["errors"]), rejected
    write(trees / "drive.yaml", DRIVE.format(name="Drive A", speed="[1.0"))  # a YAML syntax error
    rejected = car.event("reload_rejected", timeout=5.0)
    seen = time.monotonic()
    time.sleep(0.5)
    # the running tree went on: the same tree, still ticking, still driving at 1.0
    assert service.tree is tree_before and service.state == "running"
    speeds = car.speeds_since(seen)
    assert len(speeds) > 10 and set(speeds) == {1.0}, speeds
    assert [e["type"] for e in car.events].count("tree_reloaded") == 0


def test_a_mission_switch_stops_the_car_between_and_leaves_nothing_stale(live, client):
    service, car, _ = live
    writer_id = service.writer.id()
    old_clients = tree_clients(service)
    assert "/a/goals" in py_trees.blackboard.Blackboard.metadata  # tree a's own key
    asked = time.monotonic()
    client.put("racetree/mission", "b")
    first_b = car.first(2.0, asked)
    switched = car.event("mission_switched")
    assert (switched["mission"], switched["previous"], switched["tree"]) == ("b", "a", "b")
    # the car was commanded stopped between the last command of a and the first of b
    with car.lock:
        window = [v for at, v in car.drives if asked - 0.5 <= at <= first_b]
    last_a = max(i for i, v in enumerate(window) if v == 1.0)
    assert 0.0 in window[last_a:], f"no stop between the missions: {window}"
    # no proposal of a's leaves is left in the arbiter, nothing of a on the blackboard
    assert set(service.arbiter._latest) <= {"Drive B"}, service.arbiter._latest
    board = py_trees.blackboard.Blackboard
    assert set(board.clients) == tree_clients(service) | {writer_id}
    assert not old_clients & set(board.clients)
    assert "/a/goals" not in board.metadata and "/a/goals" not in board.storage
    live_ids = set(board.clients)
    for key, meta in board.metadata.items():
        assert (meta.read | meta.write | meta.exclusive) <= live_ids, key
    # the service's inputs stay: its writer still owns the sensor and goal keys
    assert service.writer.id() == writer_id and board.metadata["/mission/goals"].write == {writer_id}


def test_an_unknown_mission_is_refused_with_a_reason_and_a_known_one_switches(live, router_endpoint, capsys):
    service, car, _ = live
    tree_before = service.tree
    code = cli.main(["mission", "city", "--connect", router_endpoint, "--wait", "5"])
    assert code == cli.EXIT_FAIL
    rejected = json.loads(capsys.readouterr().out)
    assert rejected["type"] == "mission_rejected" and "unknown mission 'city'" in rejected["reason"]
    assert "allowed: a, b" in rejected["reason"]
    assert service.tree is tree_before
    assert cli.main(["mission", "b", "--connect", router_endpoint, "--wait", "10"]) == cli.EXIT_OK
    assert json.loads(capsys.readouterr().out)["type"] == "mission_switched"
    assert service.spec.name == "b"


def test_mission_options_are_checked():
    assert parse_missions(["city=trees/city_driving.yaml", "track=t.yaml"]) == {
        "city": "trees/city_driving.yaml", "track": "t.yaml"}
    for bad, message in ((["city"], "NAME=FILE"), (["a b=x.yaml"], "letters"), (["a=x", "a=y"], "twice")):
        with pytest.raises(ValueError, match=message):
            parse_missions(bad)


def test_an_edit_whose_setup_fails_is_refused_and_the_previous_tree_drives_on(live):
    service, car, trees = live
    spec_before = service.spec
    (trees / "bad_map.yaml").write_text("image: missing.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    write(trees / "drive.yaml", "root:\n  type: Localize\n  map: bad_map.yaml\n  start: [0, 0]\n")
    failed = car.event("reload_failed", timeout=10.0)
    assert failed["running"] == "a" and "missing.png" in failed["error"], failed
    assert service.spec is spec_before  # the previous tree, set up again
    car.first(1.0, time.monotonic())
    assert set(py_trees.blackboard.Blackboard.clients) == tree_clients(service) | {service.writer.id()}
