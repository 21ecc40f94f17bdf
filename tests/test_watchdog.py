"""The input watchdog's logic, clock jump detection and handling, and the inbox's bound, without Zenoh."""

from __future__ import annotations

import textwrap
import time

import py_trees
import pytest
from py_trees.common import Access

from behaviors.proposals import Priority, Proposal
from racetree import clock as clock_mod
from racetree import watchdog as wd
from racetree.arbiter import Arbiter
from racetree.bus import HOLD_MAX, SensorInbox
from racetree.clock import SimClock, WallClock
from racetree.loader import load

MAX = {"scan": 0.15, "image": 0.3, "odom": 0.2, "pose": 0.3, "clock": 1.0}


def test_fresh_inputs_pass_and_a_stale_one_starts_and_ends_an_episode():
    dog = wd.InputWatchdog(MAX)
    readers = {"scan": ["Obstacle ahead"], "odom": ["Obstacle ahead"]}
    assert dog.check(10.0, {"scan": 9.9, "odom": 9.99}, readers) == ([], [])
    assert dog.reason is None
    began, ended = dog.check(10.2, {"scan": 9.9, "odom": 10.19}, readers)
    assert [s.channel for s in began] == ["scan"] and not ended
    assert dog.reason == "stale scan: 0.30 s old (max 0.15 s)"
    # the reason stays that of the episode's start (the status has the age now), and counts once
    assert dog.check(10.5, {"scan": 9.9, "odom": 10.49}, readers) == ([], [])
    assert dog.reason == "stale scan: 0.30 s old (max 0.15 s)" and dog.stops == 1
    assert dog.summary()["stale"]["scan"]["age_s"] == pytest.approx(0.6)
    began, ended = dog.check(10.6, {"scan": 10.58, "odom": 10.59}, readers)
    assert not began and [(s.channel, round(t, 3)) for s, t in ended] == [("scan", 0.4)]
    assert dog.reason is None and dog.summary()["stale"] == {}


def test_never_received_from_the_future_and_no_longer_read():
    dog = wd.InputWatchdog(MAX)
    readers = {"image": ["Follow lane"], "pose": ["Follow path"]}
    dog.check(5.0, {"image": None, "pose": 6.0}, readers)
    assert dog.reason == "stale pose: stamped 1.00 s in the future"  # the image's deadline runs from this first tick
    dog.check(5.31, {"image": None, "pose": 6.0}, readers)
    assert dog.reason == ("stale pose: stamped 1.00 s in the future; "
                          "stale image: none received yet (max 0.30 s)")
    # the branch that read them stopped being ticked: nobody depends on them, the car may move
    began, ended = dog.check(5.4, {"image": None, "pose": 6.0}, {})
    assert not began and {s.channel for s, _ in ended} == {"image", "pose"} and dog.reason is None


TREE = """
name: t
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Camera branch
      memory: false
      children:
        - {type: SensorFresh, name: Camera fresh, sensor: image, max_age: 0.3}
        - {type: FollowLane, name: Follow lane}
    - type: Sequence
      name: Scan branch
      memory: false
      children:
        - {type: ObstacleAhead, name: Obstacle ahead, remap: {/sensors/scan: /sensors/front, /sensors/scan_received: /sensors/front_received}}
        - {type: Stop, name: Blocked, priority: safety}
    - {type: Stop, name: Idle, priority: idle}
"""


@pytest.fixture
def tree(tmp_path):
    py_trees.blackboard.Blackboard.clear()
    path = tmp_path / "t.yaml"
    path.write_text(textwrap.dedent(TREE))
    clock = SimClock()
    clock.set(0.0)
    t = py_trees.trees.BehaviourTree(load(path).build())
    reads = wd.TickedReads(("scan", "image", "odom", "pose"))
    t.setup(clock=clock, arbiter=Arbiter(clock), events=None, profile=None, ticked=reads.leaves)
    t.add_pre_tick_handler(lambda _: reads.start())
    writer = py_trees.blackboard.Client(name="test")
    for key in ("/sensors/image_received", "/sensors/image", "/sensors/odom", "/sensors/scan_received"):
        writer.register_key(key=key, access=Access.WRITE)
        writer.set(key, None)
    yield t, reads, writer, clock
    py_trees.blackboard.Blackboard.clear()


def test_only_the_leaves_ticked_count_and_a_freshness_guard_is_not_a_dependency(tree):
    t, reads, writer, clock = tree
    t.tick()
    # no image: the guard fails, so Follow lane is not ticked and its camera is nobody's dependency
    # (the guard reads the image's stamp only to decide); the scan check reads odom, and its scan
    # under other names (remapped), which is not the service's scan
    assert reads.readers == {"odom": ["Obstacle ahead"]}
    writer.set("/sensors/image_received", 0.0)
    t.tick()
    # the camera branch runs, so the scan branch below it is not ticked
    assert reads.readers == {"image": ["Follow lane"], "odom": ["Follow lane"]}
    # back to the first path: its readers again (kept per path of ticked leaves, not the last tick's)
    writer.set("/sensors/image_received", None)
    t.tick()
    assert reads.readers == {"odom": ["Obstacle ahead"]}
    writer.set("/sensors/image_received", 0.0)
    t.tick()
    assert reads.readers == {"image": ["Follow lane"], "odom": ["Follow lane"]}


def test_sensor_reads_follow_remapping(tree):
    t, *_ = tree
    obstacle = next(n for n in t.root.iterate() if n.name == "Obstacle ahead")
    assert wd.sensor_reads(obstacle, ("scan", "odom")) == ("odom",)  # its scan is /sensors/front here


def test_wall_clock_steps_are_told_from_time_passing(monkeypatch):
    clock = WallClock()
    time.sleep(0.01)
    assert clock.check_jump() == 0.0  # time passed: wall and monotonic moved together
    offset = [0.0]
    real = time.time
    monkeypatch.setattr(clock_mod.time, "time", lambda: real() + offset[0])
    offset[0] = -3600.0  # an NTP step back by an hour
    assert clock.check_jump() == pytest.approx(-3600.0, abs=0.05)
    assert clock.check_jump() == 0.0 and clock.jumps == 1
    offset[0] += clock_mod.JUMP_S / 2  # a slew, not a step
    assert clock.check_jump() == 0.0


def test_a_sim_reset_ticks_at_once_at_the_new_time_and_reports_the_step_once():
    clock = SimClock()
    for t in (100.0, 100.02):
        clock.receive(t)
    assert clock.advance(float("-inf"), timeout=0.1) and clock.now() == 100.0
    clock.receive(100.01)  # reordered: ignored
    clock.receive(100.02)  # duplicate: ignored
    assert clock.ignored == 2
    clock.receive(0.0)  # the simulation restarted
    # the 100.02 still waiting is dropped with the old run; the tick due at 100.02 is at 0.0 now
    assert clock.advance(100.02, timeout=0.1) and clock.now() == 0.0
    assert clock.check_jump() == -100.0 and clock.check_jump() == 0.0 and clock.jumps == 1
    clock.receive(0.02)
    assert clock.advance(0.02, timeout=0.1) and clock.now() == 0.02


def test_a_jump_moved_out_of_the_stamps_keeps_ages_and_freshness():
    clock = SimClock()
    clock.set(100.0)
    arbiter = Arbiter(clock, timeout=0.25)
    arbiter.propose(Proposal(1.0, 0.0, Priority.MISSION, "go", "Drive"))
    clock.set(0.0)  # back by 100 s: an unmoved proposal would be from the future
    assert arbiter.decide().reason == "no fresh proposal"
    arbiter.propose(Proposal(1.0, 0.0, Priority.MISSION, "go", "Drive"))
    clock.set(100.1)
    arbiter.shift(100.0)  # moved: 0.1 s old, fresh
    assert arbiter.decide().source == "Drive"
    py_trees.blackboard.Blackboard.clear()
    py_trees.blackboard.Blackboard.storage.update({"/sensors/scan_received": 99.9, "/sensors/odom_received": None})
    wd.shift_received(("scan", "odom"), -100.0)
    assert wd.received_times(("scan", "odom")) == {"scan": pytest.approx(-0.1), "odom": None}
    py_trees.blackboard.Blackboard.clear()


def test_a_flood_on_the_sim_clock_holds_one_sample_per_pending_clock():
    clock = SimClock()
    inbox = SensorInbox(clock)
    clock.receive(0.0)
    assert clock.advance(float("-inf"), timeout=0.1)
    for i in range(1000):  # ten samples before each of 100 clocks ahead of the tick
        inbox.put("scan", i)
        if i % 10 == 9:
            clock.receive(0.01 * (i // 10 + 1))
    assert len(inbox._held["scan"]) == 100 <= HOLD_MAX
    assert inbox.stats["scan"].superseded == 900
    assert clock.advance(0.01, timeout=0.1)  # each tick sees the newest of what came before its clock
    assert inbox.take()["scan"][0] == 9
    assert clock.advance(0.02, timeout=0.1)
    assert inbox.take()["scan"][0] == 19 and len(inbox._held["scan"]) == 98


def test_on_the_wall_clock_an_age_is_measured_on_the_monotonic_clock(monkeypatch):
    clock = WallClock()
    inbox = SensorInbox(clock)
    inbox.put("scan", "a")
    real = time.time
    monkeypatch.setattr(clock_mod.time, "time", lambda: real() - 3600.0)
    value, received = inbox.take()["scan"]
    assert value == "a" and 0.0 <= clock.now() - received < 0.05


def test_clock_watch_says_stale_once_per_silence_and_fresh_when_it_returns():
    last = [time.monotonic()]
    said = []
    watch = wd.ClockWatch(lambda: last[0], 0.2, lambda age: said.append(("stale", age)),
                          lambda silent: said.append(("fresh", silent)))
    watch.poll()
    last[0] -= 0.3
    watch.poll()
    watch.poll()
    assert len(said) == 1 and said[0][0] == "stale" and said[0][1] == pytest.approx(0.3, abs=0.05)
    last[0] = time.monotonic()
    watch.poll()
    assert said[1][0] == "fresh" and said[1][1] == pytest.approx(0.3, abs=0.05) and watch.stops == 1
