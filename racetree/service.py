"""The racetree service: a loaded tree ticking against Zenoh input, one drive command per tick.

Per tick: move the sensor values and goal messages that arrived since the last tick onto the
blackboard, tick the tree (behaviours propose drive commands), let the arbiter pick one, publish it
stamped with the tick's clock time, and publish the status if its summary changed.

The same class runs on the car (wall clock, ROS 2 bridge keys) and against the simulator (``clock``
key, lockstep): only the profile differs.

The tree can be replaced while the service runs (:meth:`Service.replace_tree`, between two ticks;
racetree/reload.py and racetree/mission.py use it): the session, the inputs and the goals stay.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import py_trees
from py_trees.common import Access, Status

from behaviors.proposals import Priority, Proposal
from bridges.types import Drive
from racetree import goals as goal_msgs
from racetree import ticking
from racetree import watchdog as wd
from racetree.arbiter import Arbiter, Decision
from racetree.bus import Bus, Events, SensorInbox
from racetree.clock import SimClock, WallClock
from racetree.latency import LatencyRecorder
from racetree.link import LinkMonitor
from racetree.loader import TreeSpec
from racetree.profile import Profile
from racetree.runner import Runner
from racetree.scene import SCENE_KEY, scene_from_tree
from racetree.snapshot import TreeSnapshots

log = logging.getLogger("racetree")

SENSOR_CHANNELS = ("scan", "image", "odom", "pose", "initialpose")  # initialpose: for Localize
WAITING_HINT = {"clock": "the profile ticks on simulated time and no message came on the 'clock' key yet: start "
                         "the simulator (racetree sim), replay a recording (racetree replay), or run on wall "
                         "time with --profile local (or a car profile); goals wait until the first tick"}


def channels_read(channels: tuple[str, ...] = SENSOR_CHANNELS) -> tuple[str, ...]:
    """The sensor channels whose value or receive time some behaviour on the blackboard reads.

    The service subscribes to these only: a channel no leaf reads is not worth a byte of the
    link. Behind zenoh-bridge-ros2dds an unsubscribed topic is not even routed off the car, and a
    760 kB camera frame costs the service 0.3 ms to take in (copy, decode) whether read or not."""
    meta = py_trees.blackboard.Blackboard.metadata
    return tuple(ch for ch in channels
                 if any(k in meta and meta[k].read for k in (f"/sensors/{ch}", f"/sensors/{ch}_received")))


def input_writer() -> py_trees.blackboard.Client:
    """The client through which the service puts each tick's inputs on the blackboard: every
    sensor and goal key registered for writing and set to its value before any input came."""
    writer = py_trees.blackboard.Client(name="racetree.service")
    for ch in SENSOR_CHANNELS:
        for key in (f"/sensors/{ch}", f"/sensors/{ch}_received"):
            writer.register_key(key=key, access=Access.WRITE)
            writer.set(key, None)
    for key, value in (("/mission/goals", []), ("/mission/goals_version", 0), ("/mission/state", "")):
        writer.register_key(key=key, access=Access.WRITE)
        writer.set(key, value)
    return writer


#: each sensor channel's two keys (value, receive time), as _apply_inputs writes them
INPUT_KEYS = {ch: (f"/sensors/{ch}", f"/sensors/{ch}_received") for ch in SENSOR_CHANNELS}


class Tree(py_trees.trees.BehaviourTree):
    """py_trees' BehaviourTree, ticked the same way, with two cuts that change no state:

    * no walk of every node after the tick when no visitor asks for it (a "full" visitor): the
      service's snapshot visitor sees only the ticked nodes, and the walk (a generator through
      all ~45 nodes and a list built per node) cost more than the visitor itself;
    * the tick itself without a generator per node (:mod:`racetree.ticking`: the same calls in
      the same order, ~11 ms of CPU per simulated second in the city tree was py_trees' generator
      machinery), when every node is of a class it re-states and every visitor only records which
      nodes were ticked (:class:`~racetree.snapshot.TreeSnapshots`), which it is then given after
      the tick in the order py_trees would have yielded them.

    Otherwise (a full visitor, another visitor, py_trees logging at debug level, a node class
    racetree.ticking does not know) the tick is py_trees' own. A tree whose structure is changed
    through :meth:`insert_subtree`, :meth:`replace_subtree` or :meth:`prune_subtree` is checked
    again; a change made to a composite directly needs :meth:`structure_changed`."""

    def __init__(self, root: py_trees.behaviour.Behaviour) -> None:
        super().__init__(root)
        self._known: bool | None = None  # every node's tick re-stated in racetree.ticking (asked once)

    def structure_changed(self) -> None:
        self._known = None

    def insert_subtree(self, *args, **kwargs) -> bool:
        self._known = None
        return super().insert_subtree(*args, **kwargs)

    def replace_subtree(self, *args, **kwargs) -> bool:
        self._known = None
        return super().replace_subtree(*args, **kwargs)

    def prune_subtree(self, *args, **kwargs) -> bool:
        self._known = None
        return super().prune_subtree(*args, **kwargs)

    def _fast(self) -> bool:
        if self._known is None:
            self._known = ticking.known(self.root)
        return self._known and all(type(v) is TreeSnapshots for v in self.visitors) \
            and not ticking.debug_logging()

    def tick(self, pre_tick_handler=None, post_tick_handler=None) -> None:
        visitors = self.visitors
        if any(v.full for v in visitors):
            super().tick(pre_tick_handler, post_tick_handler)
            return
        if pre_tick_handler is not None:
            pre_tick_handler(self)
        for handler in self.pre_tick_handlers:
            handler(self)
        for visitor in visitors:
            visitor.initialise()
        if self._fast():
            ticked: list[py_trees.behaviour.Behaviour] = []
            ticking.tick(self.root, ticked)
            for node in ticked:
                for visitor in visitors:
                    node.visit(visitor)
        else:
            for node in self.root.tick():
                for visitor in visitors:
                    node.visit(visitor)
        for visitor in visitors:
            visitor.finalise()
        for handler in self.post_tick_handlers:
            handler(self)
        if post_tick_handler is not None:
            post_tick_handler(self)
        self.count += 1


def forget_tree_clients(root: py_trees.behaviour.Behaviour) -> None:
    """Unregister the blackboard clients of a tree's behaviours. py_trees keeps clients and key
    metadata globally, so a replaced tree would otherwise stay registered (its keys "read" by no
    one alive, e.g. a sensor subscription kept for nothing). A key no remaining client uses is
    removed with its value."""
    for node in root.iterate():
        for client in node.blackboards:
            if client.unique_identifier in py_trees.blackboard.Blackboard.clients:
                client.unregister(clear=True)


class Service:
    def __init__(self, spec: TreeSpec, profile: Profile, name: str = "racetree",
                 connect: list[str] | None = None, listen: list[str] | None = None, mode: str | None = None):
        self.spec = spec
        self.profile = profile
        self.name = name
        self.clock = SimClock() if profile.clock == "sim" else WallClock()
        self.arbiter = Arbiter(self.clock, profile.limits.proposal_timeout_s, profile.limits.max_speed,
                               profile.limits.max_steering)
        self.inbox = SensorInbox(self.clock, stamp_age=profile.clock == "sim" or profile.limits.stamp_age)
        self._frames = wd.FrameRepeat()
        wd.warm_kernels()
        self.latency = LatencyRecorder()  # sensor arrival -> the drive command that first used it
        self._goal_queue: queue.SimpleQueue[goal_msgs.GoalCommand] = queue.SimpleQueue()
        self.goals: list[tuple[float, float]] = []
        self.goals_version = 0
        self.goals_rejected = 0
        self.faults = 0
        self.state = "starting"
        self.decision = Decision(0.0, 0.0, 0, "starting", "arbiter")
        self._last_summary: Any = None
        self._stop = threading.Event()
        self._started_wall = time.monotonic()
        self._said_waiting = False
        self._between_ticks: queue.SimpleQueue[Callable[[], bool]] = queue.SimpleQueue()

        py_trees.blackboard.Blackboard.clear()  # one service per process owns the blackboard
        self.tree = Tree(spec.build())
        self.writer = input_writer()

        self.bus = Bus(profile, connect, listen, mode)
        self.events = Events(self.bus.json_publisher("events"), self.clock)
        self.link = (LinkMonitor(self.bus.session, self.events, lambda: self.bus.has_subscribers("events"))
                     if self.bus.connects_out else None)
        self.runner = Runner(self._tick, self.clock, 1.0 / profile.tick_hz)
        self._publish_drive = self.bus.ros_publisher("drive")
        self._publish_safety = self.bus.ros_publisher("safety")
        self._publish_status = self.bus.json_publisher("status")
        self.sensors: tuple[str, ...] = ()
        self.watchdog = wd.InputWatchdog(profile.limits.max_age)
        # Which channels the leaves ticked in a tick read: of every sensor, since a replaced tree
        # (hot reload, mission switch) may read one the first did not.
        self.ticked_reads = wd.TickedReads(SENSOR_CHANNELS)
        self.clock_watch = (wd.ClockWatch(lambda: self.clock.last_sample, profile.limits.max_age["clock"],
                                       self._clock_stale, self._clock_fresh)
                            if isinstance(self.clock, SimClock) else None)
        self._subscribe_sensors()
        self.bus.subscribe_raw("goals", self._on_goal_message)
        self.bus.subscribe_ros("clicked_goals", self._on_clicked_goals,
                               lambda reason: self._reject_goal(f"bad PoseArray on {profile.key('clicked_goals')}: {reason}"))
        if isinstance(self.clock, SimClock):
            self.bus.subscribe_ros("clock", self.clock.receive, lambda reason: self._sensor_dropped("clock", reason))
        self.bus.json_queryable("status", self.status)
        self._attach_snapshots()
        self._setup_tree()
        self.alive_key = self.bus.declare_alive(name)

    def _setup_tree(self) -> None:
        # 60 s: the leaves load maps and compile their numba kernels here, and on a loaded 2-core host
        # (a campaign beside other jobs) that took more than 15 s. py_trees times the setup out with a
        # signal, which only the main thread may set: a tree replaced on another runner thread waits.
        main = threading.current_thread() is threading.main_thread()
        self.tree.setup(timeout=60.0 if main else py_trees.common.Duration.INFINITE, clock=self.clock,
                        arbiter=self.arbiter, events=self.events, profile=self.profile,
                        ticked=self.ticked_reads.leaves)

    def _subscribe_sensors(self) -> None:
        """Subscribe to the sensor channels the tree reads that are not subscribed yet (a channel
        stays subscribed for the service's life: a later tree may read it again)."""
        for ch in channels_read():
            if ch not in self.sensors:
                self.bus.subscribe_ros(ch, self._sensor_callback(ch),
                                       lambda reason, ch=ch: self._sensor_dropped(ch, reason))
                self.sensors = tuple(c for c in SENSOR_CHANNELS if c in (*self.sensors, ch))

    # --- replacing the tree (hot reload, mission switch) ------------------------------------------
    def call_between_ticks(self, action: Callable[[], bool]) -> None:
        """Run ``action`` on the runner's thread before the next tick (thread-safe). It returns
        True when it published that tick's drive command itself (the tree is then not ticked)."""
        self._between_ticks.put(action)

    def _run_between_ticks(self) -> bool:
        if self._between_ticks.empty():  # the runner's thread is the one taker: not empty stays so
            return False
        sent = False
        while True:
            try:
                action = self._between_ticks.get_nowait()
            except queue.Empty:
                return sent
            sent = action() or sent

    def replace_tree(self, spec: TreeSpec, stop_reason: str | None = None) -> None:
        """Halt the running tree and set ``spec``'s up in its place; runner thread only (between ticks).

        The new tree is built first, so a build error raises :class:`InputError` with nothing
        changed. Then the old tree is halted (running leaves terminate and withdraw their proposals;
        the arbiter forgets the rest), with ``stop_reason`` a stop is this tick's drive command (and
        safety command), the old tree's blackboard clients are unregistered (keys only it used go,
        keys the new tree also uses keep their values; the service's input writer stays), and the
        new tree is set up. If its setup raises, the previous tree is built and set up again
        (restarted) and the error is raised."""
        root = spec.build()
        old, old_spec = self.tree, self.spec
        self._halt_tree(old)
        if stop_reason is not None:
            stop = Decision(0.0, 0.0, int(Priority.SAFETY), stop_reason, "service")
            self._send(stop)
            self._note_change(stop)
            self.decision = stop
        forget_tree_clients(old.root)
        try:
            self._install_tree(spec, root)
        except Exception:
            self._halt_tree(self.tree)
            forget_tree_clients(root)
            self._install_tree(old_spec, old_spec.build())
            raise

    def _halt_tree(self, tree: py_trees.trees.BehaviourTree) -> None:
        if tree.root.status == Status.RUNNING:
            tree.interrupt()
        tree.shutdown()
        self.arbiter.clear()

    def _install_tree(self, spec: TreeSpec, root: py_trees.behaviour.Behaviour) -> None:
        self.tree, self.spec = Tree(root), spec
        # Afresh: it caches what each leaf reads by id(), and a dead leaf's id can come back.
        self.ticked_reads = wd.TickedReads(SENSOR_CHANNELS)
        self._snapshot_tree()
        self._setup_tree()
        self._subscribe_sensors()

    # --- input callbacks (Zenoh threads): decode, validate, enqueue; never touch the tree -------
    def _sensor_dropped(self, channel: str, reason: str) -> None:
        dropped = self.inbox.drop(channel, reason)
        if dropped == 1 or dropped % 100 == 0:  # say it once, then every hundredth
            self.events.emit("sensor_dropped", channel=channel, dropped=dropped, reason=reason)

    def _on_sensor(self, channel: str, value) -> None:
        """A decoded sample to the inbox, unless it carries no news: a scan with no usable return
        or a frame identical to the last (a frozen driver) is counted and does not make the input
        fresh, so the watchdog stops the car at its deadline as if it were silent."""
        self._sensor_callback(channel)(value)

    def _sensor_callback(self, channel: str) -> Callable[[Any], None]:
        """What :meth:`_on_sensor` does for ``channel``, as one callable for its subscriber: ~210
        samples a simulated second go through it on the receive thread in front of each clock, so
        the channel's checks are chosen here, once, and the rest go straight to the inbox."""
        if channel == "scan":
            return self._on_scan
        if channel == "image":
            return self._on_image
        return functools.partial(self.inbox.put, channel)

    def _on_scan(self, value) -> None:
        if wd.scan_usable(value):
            self.inbox.put("scan", value)
        else:
            self._sensor_rejected("scan", "invalid")

    def _on_image(self, value) -> None:
        if self._frames.repeated(value.pixels):
            self._sensor_rejected("image", "frozen")
        else:
            self.inbox.put("image", value)

    def _sensor_rejected(self, channel: str, why: str) -> None:
        n = self.inbox.reject(channel, why)
        if n == 1 or n % 100 == 0:  # say it once, then every hundredth
            self.events.emit("sensor_rejected", channel=channel, why=why, count=n)

    def _reject_goal(self, reason: str) -> None:
        self.goals_rejected += 1
        self.events.emit("goal_rejected", reason=reason)

    def _on_goal_message(self, payload: bytes) -> None:
        try:
            command = goal_msgs.parse_goal_message(payload, self.profile.limits.max_goals)
        except goal_msgs.GoalError as exc:
            self._reject_goal(str(exc))
            return
        self._goal_queue.put(command)
        if self._said_waiting and self.waiting_for():  # a simulator puts goals just before its first clock
            self.events.emit("goal_queued", reason=f"waiting for {self.waiting_for()}: the goals apply at the "
                             "first tick", hint=WAITING_HINT[self.waiting_for()])

    def _on_clicked_goals(self, poses) -> None:
        try:
            command = goal_msgs.pose_array_command(poses.frame_id, [(float(x), float(y)) for x, y, _ in poses.poses],
                                                   self.profile.limits.max_goals)
        except goal_msgs.GoalError as exc:
            self._reject_goal(f"PoseArray on {self.profile.key('clicked_goals')}: {exc}")
            return
        self._goal_queue.put(command)

    # --- the tick --------------------------------------------------------------------------------
    def _apply_inputs(self) -> None:
        # Straight into the blackboard's storage, as RaceBehaviour.write does: the writer holds
        # every sensor key for writing, and its set() resolved and checked the name each time.
        storage = None if py_trees.blackboard.Blackboard.activity_stream is not None else \
            py_trees.blackboard.Blackboard.storage
        for channel, (value, received) in self.inbox.take().items():
            keys = INPUT_KEYS.get(channel)
            if storage is None or keys is None:
                self.writer.set(f"/sensors/{channel}", value)
                self.writer.set(f"/sensors/{channel}_received", received)
            else:
                storage[keys[0]] = value
                storage[keys[1]] = received
        while not self._goal_queue.empty():  # the runner's thread is the one taker (an Empty raised costs more)
            try:
                command = self._goal_queue.get_nowait()
            except queue.Empty:
                break
            if command.mode == "cancel":
                self.goals = []
            elif command.mode == "append":
                self.goals = self.goals + list(command.goals)
            else:
                self.goals = list(command.goals)
            self.goals_version += 1
            self.writer.set("/mission/goals", list(self.goals))
            self.writer.set("/mission/goals_version", self.goals_version)
            self.events.emit("goals_cancelled" if command.mode == "cancel" else "goal_accepted",
                             mode=command.mode, count=len(command.goals), goals=[list(g) for g in command.goals],
                             version=self.goals_version)

    def _tick(self) -> None:
        step = self.clock.check_jump()
        if step:
            self._clock_jumped(step)
        if self._run_between_ticks():  # a mission switch: this tick's command was the stop between two trees
            return
        self._apply_inputs()
        self.ticked_reads.start()
        try:
            self.tree.tick()
        except Exception as exc:  # a broken behaviour must not take the car's stop command with it
            self.faults += 1
            if self.faults == 1 or self.faults % 100 == 0:
                self.events.emit("fault", error=f"{type(exc).__name__}: {exc}", count=self.faults,
                                 where=traceback.format_exc(limit=-1).strip().splitlines()[-2:])
            self.arbiter.clear()
        self._guard_inputs()
        decision = self.arbiter.decide()
        self._send(decision)
        self.latency.used(self.inbox.taken, time.monotonic())
        self._note_change(decision)
        self.decision = decision
        summary = self._summary()
        if summary != self._last_summary:
            self._last_summary = summary
            self._publish_status(self.status())
        snapshot = self.snapshots.after_tick(self.runner.stats.count + 1, self.clock.now(), decision)
        if snapshot is not None:
            self._publish_tree(snapshot)

    # --- watchdogs (racetree.watchdog, docs/reliability.md) -----------------------------------------
    def _guard_inputs(self) -> None:
        """A stop above every tree priority while an input the ticked leaves read is stale."""
        now = self.clock.now()
        began, ended = self.watchdog.check(now, wd.received_times(self.sensors), self.ticked_reads.readers,
                                           self.inbox.rejected())
        for st in began:
            self.events.emit("input_stale", channel=st.channel, reason=st.reason, max_age_s=st.max_age,
                             age_s=None if st.age is None else round(st.age, 4), readers=st.readers)
        for st, lasted in ended:
            self.events.emit("input_fresh", channel=st.channel, stale_s=round(lasted, 4))
        reason = self.watchdog.reason
        if reason:
            self.arbiter.propose(Proposal(0.0, 0.0, wd.WATCHDOG_PRIORITY, reason, wd.SOURCE))
        else:
            self.arbiter.withdraw(wd.SOURCE)

    def _clock_jumped(self, step: float) -> None:
        """Move the jump out of every time the service keeps: ages and timeouts go on as before."""
        wd.shift_received(SENSOR_CHANNELS, step)
        self.arbiter.shift(step)
        self.watchdog.shift(step)
        for node in self.tree.root.iterate():  # and out of the leaves' own timers
            jumped = getattr(node, "clock_jumped", None)
            if jumped is not None:
                jumped(step)
        self.events.emit("clock_jump", step_s=round(step, 4), clock="sim" if self.clock.sim else "wall",
                         count=self.clock.jumps)

    def _clock_stale(self, age: float) -> None:
        limit = self.clock_watch.max_age
        self.events.emit("input_stale", channel="clock", age_s=round(age, 4), max_age_s=limit,
                         reason=f"stale clock: {age:.2f} s without a sample (max {limit:.2f} s); no tick runs "
                                "until it comes back", readers=[])
        self._publish_status(self.status())

    def _clock_fresh(self, silent: float) -> None:
        self.events.emit("input_fresh", channel="clock", stale_s=round(silent, 4))

    def _send(self, decision: Decision) -> None:
        drive = Drive(self.clock.now(), decision.speed, decision.steering_angle)
        # Safety first: the drive command closes the tick, so a simulator that acts on it has
        # every command of that tick in hand.
        if decision.is_safety:
            self._publish_safety(drive)
        self._publish_drive(drive)

    def _note_change(self, decision: Decision) -> None:
        old = self.decision
        if (old.source, old.reason) == (decision.source, decision.reason):
            return
        kind = "preempted" if decision.priority > old.priority else "drive_source"
        self.events.emit(kind, source=decision.source, reason=decision.reason, priority=decision.priority,
                         previous=old.source, previous_reason=old.reason)

    # --- status -----------------------------------------------------------------------------------
    def _mission_state(self) -> str:
        if py_trees.blackboard.Blackboard.activity_stream is not None:
            return self.writer.get("/mission/state") or ""
        return py_trees.blackboard.Blackboard.storage.get("/mission/state") or ""  # the writer's own key

    def _summary(self) -> tuple:
        root = self.tree.root
        tip = self.tree.tip()
        return (self.state, root.status.value, tip.name if tip else None, self.goals_version,
                self._mission_state(), self.decision.source, self.decision.reason)

    def waiting_for(self) -> str | None:
        """What the service waits for before its first tick (None once it ticks)."""
        if self.state == "running" and isinstance(self.clock, SimClock) and not self.clock.started:
            return "clock"
        return None

    def _stopped_for(self, d: Decision) -> dict | None:
        """Why the car is held, while a traffic or safety stop wins: what (a red light, a stop sign,
        a pedestrian, an obstacle), where (from the leaf's ``stopped_for`` event) and who said so."""
        if d.speed != 0.0 or d.priority < Priority.TRAFFIC:
            return None
        event = self.events.latest.get(("stopped_for", d.source))
        if event is None:
            return {"what": d.reason, "source": d.source}
        return {k: v for k, v in event.items() if k not in ("wall", "type")}

    def status(self) -> dict:
        tip = self.tree.tip()
        d = self.decision
        waiting = self.waiting_for()
        return {
            "name": self.name,
            "tree": self.spec.name,
            "args": self.spec.args,
            "state": f"waiting for {waiting}" if waiting else self.state,
            **({"waiting_for": waiting, "hint": WAITING_HINT[waiting]} if waiting else {}),
            "clock": "sim" if self.clock.sim else "wall",
            "time": round(self.clock.now(), 4),
            "uptime_s": round(time.monotonic() - self._started_wall, 2),
            "root_status": self.tree.root.status.value,
            "tip": tip.name if tip else None,
            "mission": self._mission_state(),
            "goals": [list(g) for g in self.goals],
            "goals_version": self.goals_version,
            "goals_rejected": self.goals_rejected,
            "drive": {"speed": round(d.speed, 4), "steering_angle": round(d.steering_angle, 4),
                      "priority": d.priority, "source": d.source, "reason": d.reason},
            "stopped_for": self._stopped_for(d),
            "ticks": self.runner.stats.summary(),
            **self._fault_status(),
            "watchdog": self._watchdog_status(),
            "link": self.link.summary() if self.link else None,
            "sensors": self.inbox.summary(),
            "latency": self.latency.summary(),
            "sensors_unused": [ch for ch in SENSOR_CHANNELS if ch not in self.sensors],
            "recent_events": self.events.recent[-10:],
        }

    def _fault_status(self) -> dict:
        """``faults`` (every exception caught: in a leaf, or around the tick), and per node the
        leaves' faults (behaviors.base.RaceBehaviour.fault) and time budget overruns."""
        leaves = [n for n in self.tree.root.iterate() if getattr(n, "faults", 0) or getattr(n, "overruns", 0)]
        faults = {n.name: {"count": n.faults, "error": n.last_fault} for n in leaves if n.faults}
        overruns = {n.name: {"count": n.overruns, "worst_ms": round(n.worst_s * 1000, 2),
                             "budget_ms": round(n.budget * 1000, 2)} for n in leaves if n.overruns}
        return {"faults": self.faults + sum(f["count"] for f in faults.values()), "node_faults": faults,
                "node_overruns": overruns}

    def _watchdog_status(self) -> dict:
        out = {**self.watchdog.summary(), "clock_jumps": self.clock.jumps}
        if self.clock_watch is not None:
            age = self.clock_watch.age()
            out["clock"] = {"age_s": None if age is None else round(age, 4), "stale": self.clock_watch.stale_since is not None,
                            "stops": self.clock_watch.stops}
        return out

    # --- life cycle -------------------------------------------------------------------------------
    def run(self, max_ticks: int | None = None, duration: float | None = None) -> None:
        self.state = "running"
        self.events.emit("started", tree=self.spec.name, args=self.spec.args, profile=self.profile.name, alive=self.alive_key,
                         sensors=list(self.sensors))
        waiting = threading.Timer(2.0, self._say_waiting)
        waiting.daemon = True
        waiting.start()
        if self.clock_watch is not None:
            self.clock_watch.start()
        try:
            self.runner.run(self._stop, max_ticks=max_ticks, duration=duration)
        finally:
            waiting.cancel()
            if self.clock_watch is not None:
                self.clock_watch.stop()
            self.shutdown()

    def _say_waiting(self) -> None:
        """Tell the events key (and the status) once when the first tick is late, and why."""
        waiting = self.waiting_for()
        if waiting:
            self._said_waiting = True
            self.events.emit("waiting", waiting_for=waiting, hint=WAITING_HINT[waiting])
            self._publish_status(self.status())

    # --- snapshots (racetree/tree, racetree/scene; docs/viewer.md) --------------------------------
    def _attach_snapshots(self) -> None:
        self._snapshot_tree()
        self._publish_tree = self.bus.json_text_publisher("tree")
        self.bus.json_queryable("tree", lambda: self.snapshots.full_snapshot())
        self.bus.json_queryable_at(SCENE_KEY, self.scene)

    def _snapshot_tree(self) -> None:
        """A new snapshot series (and scene) for the current tree."""
        self.snapshots = TreeSnapshots(self.tree, service=self.name, tree_name=self.spec.name)
        self.tree.visitors.append(self.snapshots)
        self._scene: dict | None = None

    def scene(self) -> dict:
        """The map and centerline of the tree's leaves, loaded at the first query (a viewer may never ask)."""
        if self._scene is None:
            self._scene = {"service": self.name, **scene_from_tree(self.tree.root)}
        return self._scene

    def stop(self) -> None:
        """Ask a running service to stop (thread- and signal-safe)."""
        self._stop.set()

    def shutdown(self) -> None:
        """Halt the tree, command a stop on both drive keys, say so, and close the session."""
        if self.state == "stopped":
            return
        self.state = "stopped"
        if self.tree.root.status == Status.RUNNING:
            self.tree.interrupt()
        self.arbiter.clear()
        stop = Decision(0.0, 0.0, 0, "shutdown", "service")
        drive = Drive(self.clock.now(), 0.0, 0.0)
        self._publish_drive(drive)
        self._publish_safety(drive)
        self.decision = stop
        self.events.emit("stopped", ticks=self.runner.stats.count)
        self._publish_status(self.status())
        self.tree.shutdown()
        if self.link:
            self.link.close()
        self.bus.close()
