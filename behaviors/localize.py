"""Localize: the car's own pose while it has one, the service's particle filter when it has none.

A car with a particle filter publishes its localized pose and the leaf passes it through. A car
without one (``racetree sim --no-pose``), or whose filter stopped publishing, gets the service's own
MCL (skills.localization), started from an initial pose (``initialpose``: RViz "2D Pose Estimate",
or the leaf's ``start``) or from the car's last pose moved on by the odometry.

An MCL update (2000 particles x 100 beams) takes 26-38 ms here, more than a 50 Hz tick, so the
filter runs on a worker thread (:class:`MCLWorker`) and the tick moves the worker's newest estimate
on by the odometry since its scan: a fresh pose every tick for a few microseconds of the tick's own.
The ray-casting kernel releases the GIL, so the worker really runs beside the tick.

On the wall clock the worker takes the newest scan whenever it is free and the tick uses whatever
estimate is newest. On the simulated clock that would make a run depend on how fast the worker
was, so there the schedule is fixed in simulated time instead: an update every ``sim_period`` s,
on the first new scan after it, and its estimate applied ``sim_latency`` s after that scan (the
tick waits for the worker if it is late). The latency is at least what the update costs on a
car, so the model is never optimistic, and a run stays a function of the seed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.registry import register
from bridges.types import Odometry
from skills.localization import MCL, MCLConfig, compose, relative_motion
from skills.maps import MapError, load_map

Pose3 = tuple[float, float, float]


class MCLWorker:
    """A thread that runs a filter's resets and updates in the order they were asked for.

    ``submit`` never blocks. With ``skip`` (the wall clock) an update still waiting when the next
    comes is replaced by it (counted in ``skipped``); without, every update runs, so the filter's
    random draws come in a fixed order. Results are ``(job, stamp, estimate, odometry at the scan)``;
    ``result(job)`` waits for one, ``latest()`` is the newest. ``make`` builds the filter on the
    thread (the map's ray-casting tables and the kernel load take about a second, off the service's
    start-up); ``stop`` ends the thread after the command it is in.
    """

    def __init__(self, make: Callable[[], MCL], skip: bool, name: str = "racetree-mcl"):
        self.mcl: MCL | None = None
        self.skip = skip
        self.updates = 0
        self.skipped = 0  # updates replaced before the worker got to them
        self.cpu_s = 0.0  # thread CPU time spent in updates
        self.error: str | None = None  # the last update that failed (a malformed scan), or building the filter
        self._make = make
        self._cond = threading.Condition()
        self._queue: deque[tuple] = deque()
        self._results: dict[int, tuple | None] = {}  # job -> result, None if it failed; taken by result()
        self._latest: tuple | None = None
        self._jobs = 0
        self._generation = 0  # resets asked for; an estimate from before the last one is of no use
        self._odom: Pose3 | None = None  # odometry pose of the last update (the worker's own)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, stamp: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
               odom: Pose3) -> int:
        """Queue an update on this scan and return its job number."""
        with self._cond:
            self._jobs += 1
            if self.skip and self._queue and self._queue[-1][0] == "update":
                self._queue.pop()
                self.skipped += 1
            self._queue.append(("update", self._jobs, self._generation, stamp, ranges, angle_min, angle_increment,
                                odom))
            self._cond.notify_all()
            return self._jobs

    def reset(self, pose: Pose3, std: Pose3) -> None:
        """Start the filter again around ``pose``, after what is queued (an estimate from before
        the reset is dropped)."""
        with self._cond:
            self._generation += 1
            self._latest = None
            self._queue.append(("reset", tuple(pose), tuple(std)))
            self._cond.notify_all()

    def latest(self) -> tuple | None:
        with self._cond:
            return self._latest

    def result(self, job: int, timeout: float = 60.0) -> tuple | None:
        """Wait for job ``job`` and return its result (None if it failed or came from before a
        reset); raises TimeoutError after ``timeout`` wall seconds."""
        with self._cond:
            if not self._cond.wait_for(lambda: job in self._results or self._stop, timeout=timeout):
                raise TimeoutError(f"MCL update {job} not done after {timeout:g} s")
            return self._results.pop(job, None)

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        try:
            self.mcl = self._make()
        except Exception as exc:  # noqa: BLE001 - said in ``error``; result() callers get None
            self.error = f"{type(exc).__name__}: {exc}"
        while True:
            # The lock guards the hand-over only: the update itself runs outside it, so the tick's
            # submit() and latest() never wait for a filter update.
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                command = self._queue.popleft()
            if command[0] == "reset":
                if self.mcl is not None:
                    self.mcl.initialize(command[1], command[2])
                self._odom = None
                continue
            _, job, generation, stamp, ranges, angle_min, angle_increment, odom = command
            out = self._update(stamp, ranges, angle_min, angle_increment, odom)
            with self._cond:
                if out is not None:
                    self.updates += 1
                current = out is not None and generation == self._generation
                self._results[job] = (job, *out) if current else None
                while len(self._results) > 64:  # the wall clock never asks for most of them
                    del self._results[next(iter(self._results))]
                if current:
                    self._latest = (job, *out)
                self._cond.notify_all()

    def _update(self, stamp: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
                odom: Pose3) -> tuple | None:
        if self.mcl is None:
            return None
        t0 = time.thread_time()
        try:
            if self._odom is not None:
                self.mcl.motion_update(relative_motion(self._odom, odom))
            self.mcl.sensor_update(ranges, angle_min, angle_increment)
        except ValueError as exc:  # a malformed scan: dropped and said, never a dead thread
            self.error = str(exc)
            return None
        self._odom = odom
        est = self.mcl.estimate()[0]
        self.cpu_s += time.thread_time() - t0
        return stamp, (float(est[0]), float(est[1]), float(est[2])), odom

    def __del__(self) -> None:  # a leaf set up without terminate (a test) must not leak its thread
        self._stop = True


def covariance_std(covariance, fallback: float) -> Pose3:
    """Std of x, y and yaw from a ROS 6x6 pose covariance (row-major), ``fallback`` (and a third of
    it for yaw) where it gives none: RViz's "2D Pose Estimate" sends 0.5 m and 0.26 rad."""
    std = [fallback, fallback, fallback / 3]
    if covariance is not None:
        cov = np.asarray(covariance, dtype=float).reshape(-1)
        if cov.size == 36:
            for k, i in enumerate((0, 7, 35)):
                if math.isfinite(cov[i]) and cov[i] > 0:
                    std[k] = max(math.sqrt(cov[i]), 0.01)
    return std[0], std[1], std[2]


@register
class Localize(RaceBehaviour):
    """Pass the car's pose through while it has one; localize with the service's MCL when not.
    FAILURE always, so it never decides.

    Put it first under the root selector: it ticks every tick, and the leaves after it read
    ``/sensors/pose`` either way. While the car's own pose (the service's ``pose`` channel) is at
    most ``handover_s`` old, the leaf only watches (``use_car_pose``; the filter idles). Without
    one, the filter runs from the newest of: an initial pose on ``/sensors/initialpose`` (a
    bridges.types.Pose with its covariance), the ``start`` parameter, the car's last pose moved on
    by the odometry. Until then the leaf writes nothing ("waiting for an initial pose"). Between
    filter updates the pose is the last estimate (or the initial pose) moved on by the odometry;
    it is stale (``pose_received`` not updated) while that estimate is older than ``max_lag``.

    Reads ``/sensors/scan``, ``/sensors/odom``, ``/sensors/initialpose``, ``/sensors/pose`` and its
    ``_received``; writes ``/sensors/pose`` (bridges.types.Odometry, map frame, the odometry's
    speed and yaw rate) and ``/sensors/pose_received`` while it localizes. Emits ``localizing``
    (why it took over, from where) and ``car_pose`` (handed back), ``initial_pose`` (taken) and
    ``initial_pose_rejected``; with ``report_s``, a ``localization`` event that often while it
    localizes (bench/localize_service.py compares them with the simulator's true path). The
    worker starts in setup() and stops in shutdown().
    """

    PARAMS = {
        "map": Param("path", doc="ROS map_server YAML of the map to localize on"),
        "use_car_pose": Param(bool, True, "pass the car's own pose through while it is fresh"),
        "handover_s": Param(float, 0.2, "s without the car's pose before the filter takes over", minimum=0.0),
        "start": Param("point", None, "initial position (x, y), m, map frame (else: initialpose or the car's pose)"),
        "start_yaw": Param(float, 0.0, "initial heading, rad"),
        "start_std": Param(float, 0.3, "m of spread of the initial cloud (and a third of it in rad), where the "
                                       "initial pose has no covariance", minimum=0.01),
        "particles": Param(int, 2000, "particles", minimum=50),
        "beams": Param(int, 100, "beams per update", minimum=10),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
        "max_lag": Param(float, 1.0, "s after which the newest estimate is too old to use", minimum=0.05),
        "sim_period": Param(float, 0.2, "simulated clock: s between filter updates", minimum=0.01),
        "sim_latency": Param(float, 0.2, "simulated clock: s from an update's scan to its estimate's use "
                                         "(at least the update's cost on the car)", minimum=0.0),
        "probe_every": Param(int, 0, "updates between the filter's probes along the heading (0: never; "
                                     "skills.localization.MCLConfig)", minimum=0),
        "seed": Param(int, 0, "the filter's random seed", minimum=0),
        "report_s": Param(float, 0.0, "emit a localization event with the pose every this many s while "
                                      "localizing (0: never)", minimum=0.0),
    }
    KEYS = {
        "scan": Key("/sensors/scan"),
        "odom": Key("/sensors/odom"),
        "initialpose": Key("/sensors/initialpose", doc="bridges.types.Pose; a new one restarts the filter there"),
        "pose": Key("/sensors/pose", Access.WRITE, "the localized pose (map frame)"),
        "pose_received": Key("/sensors/pose_received", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        try:
            occ = load_map(self.p.map)
        except MapError as exc:
            raise MapError(f"{self.name}: {exc}") from exc
        cfg = MCLConfig(n_particles=self.p.particles, n_beams=self.p.beams, laser_offset=(self.p.lidar_x, 0.0, 0.0),
                        probe_every=self.p.probe_every)

        def make() -> MCL:
            mcl = MCL(occ, cfg, rng=np.random.default_rng(self.p.seed))
            mcl.log_likelihood(np.ones(3), np.zeros(3), mcl.particles[:2])  # load the kernel now, not in an update
            return mcl

        if getattr(self, "worker", None) is not None:
            self.worker.stop()
        self.sim_clock = bool(getattr(self.clock, "sim", False))
        self.worker = MCLWorker(make, skip=not self.sim_clock, name=f"mcl-{self.name}")
        self.mode = "waiting"  # "car" (passing the car's pose through), "mcl" (localizing) or "waiting"
        self.estimate: tuple | None = None  # (stamp, map pose, odometry pose then) the pose is moved on from
        self.anchor: tuple | None = None  # (time, map pose, odometry pose, std): where the filter would start
        self.car_pose = None  # the car's pose object last seen; own writes are self.own
        self.car_pose_at = -math.inf
        self.own = None
        self.initial = None
        self.scan = None
        self.inflight: tuple[int, float] | None = None  # simulated clock: (job, time its estimate is due)
        self.next_update = -math.inf
        self.waits, self.waited_s = 0, 0.0  # simulated clock: ticks that waited for the worker, and how long
        self.reported_at = -math.inf
        self.anchor_new = False
        if self.p.start is not None:
            std = (self.p.start_std, self.p.start_std, self.p.start_std / 3)
            self.anchor = (-math.inf, (self.p.start[0], self.p.start[1], self.p.start_yaw), None, std)

    # --- the tick ---------------------------------------------------------------------------------
    def update(self) -> Status:
        now = self.now()
        odom = self.read("odom")
        here = None if odom is None else (odom.x, odom.y, odom.yaw)
        if here is not None and not all(math.isfinite(v) for v in here):  # one bad reading must not poison it
            here = None
        self._take_initial_pose(now)
        if self._car_pose_fresh(now, here):
            return Status.FAILURE
        if here is None:
            self.feedback_message = "no odometry yet" if odom is None else "odometry not finite: skipped"
            return Status.FAILURE
        if self.mode != "mcl" or self.anchor_new:
            if self.anchor is None:
                self.mode = "waiting"
                self.feedback_message = "waiting for an initial pose (initialpose: RViz 2D Pose Estimate) or the car's pose"
                return Status.FAILURE
            self._start_filter(now, here)
        self._run_filter(now, here)
        stamp, est, at_odom = self.estimate
        x, y, yaw = compose(est, relative_motion(at_odom, here))
        self.own = Odometry(now, x, y, yaw, odom.speed, odom.yaw_rate, "map", "base_link")
        self.write("pose", self.own)
        lag = now - stamp
        if lag <= self.p.max_lag:
            self.write("pose_received", now)
        if self.p.report_s > 0 and now - self.reported_at >= self.p.report_s:
            self.reported_at = now
            w = self.worker
            self.emit("localization", t=round(now, 3), x=round(x, 4), y=round(y, 4), yaw=round(yaw, 4),
                      lag_s=round(lag, 3), updates=w.updates, skipped=w.skipped, waits=self.waits,
                      waited_ms=round(1000 * self.waited_s, 1),
                      cpu_ms_per_update=round(1000 * w.cpu_s / max(w.updates, 1), 1))
        self.feedback_message = (f"({x:.2f}, {y:.2f}, {math.degrees(yaw):.0f} deg), estimate {lag * 1000:.0f} ms old, "
                                 f"{self.worker.updates} updates, {self.worker.skipped} scans skipped"
                                 + (f"; filter: {self.worker.error}" if self.worker.error else ""))
        return Status.FAILURE

    def _take_initial_pose(self, now: float) -> None:
        self.anchor_new = False
        initial = self.read("initialpose")
        if initial is None or initial is self.initial:
            return
        self.initial = initial
        if not all(math.isfinite(v) for v in (initial.x, initial.y, initial.yaw)) or initial.frame_id not in ("map", ""):
            self.emit("initial_pose_rejected", reason=f"frame {initial.frame_id!r}, ({initial.x}, {initial.y}, "
                      f"{initial.yaw}): an initial pose must be finite and in the map frame")
            return
        std = covariance_std(initial.covariance, self.p.start_std)
        self.anchor = (now, (initial.x, initial.y, initial.yaw), None, std)
        self.anchor_new = True
        self.emit("initial_pose", x=round(initial.x, 3), y=round(initial.y, 3), yaw=round(initial.yaw, 3),
                  std=[round(s, 3) for s in std], used=self.mode != "car")

    def _car_pose_fresh(self, now: float, here: Pose3 | None) -> bool:
        """Whether the car's own pose is fresh (then it stays on the board as it came)."""
        if not self.p.use_car_pose:
            return False
        pose = self.read("pose")
        if pose is not None and pose is not self.own and pose is not self.car_pose:  # the service wrote a new one
            self.car_pose = pose
            self.car_pose_at = now
            if here is not None:  # where the filter starts if the car's pose goes away
                self.anchor = (now, (pose.x, pose.y, pose.yaw), here, (0.1, 0.1, 0.05))
                self.anchor_new = False
            if self.mode != "car":
                self._stop_filter()
                self.emit("car_pose", reason="the car's own pose is back" if self.mode == "mcl" else "using the car's pose")
                self.mode = "car"
        if self.mode == "car" and now - self.car_pose_at <= self.p.handover_s:
            self.feedback_message = "the car's own pose"  # (its age would change the snapshot every tick)
            return True
        if self.mode == "car":
            self.anchor_new = True  # the car's last pose, moved on by the odometry
        return False

    def _start_filter(self, now: float, here: Pose3) -> None:
        t, pose, at_odom, std = self.anchor
        start = pose if at_odom is None else compose(pose, relative_motion(at_odom, here))
        self.anchor = (t, pose, here if at_odom is None else at_odom, std)
        self._stop_filter()
        self.worker.reset(start, std)
        self.estimate = (now, start, here)  # dead reckoning from the start until the first update
        why = "no car pose for %.2f s" % (now - self.car_pose_at) if self.mode == "car" else \
            "initial pose" if t == now else "start"
        self.mode = "mcl"
        self.emit("localizing", reason=why, x=round(start[0], 3), y=round(start[1], 3), yaw=round(start[2], 3))

    def _stop_filter(self) -> None:
        self.inflight = None
        self.next_update = -math.inf

    def _run_filter(self, now: float, here: Pose3) -> None:
        scan = self.read("scan")
        new_scan = scan is not None and scan is not self.scan
        self.scan = scan
        if not self.sim_clock:
            if new_scan:
                self.worker.submit(scan.stamp, scan.ranges, scan.angle_min, scan.angle_increment, here)
            latest = self.worker.latest()  # None since the last reset until its first update
            if latest is not None:
                self.estimate = latest[1:]
            return
        eps = 1e-6
        if self.inflight is not None and now >= self.inflight[1] - eps:  # its estimate is due: wait if need be
            t0 = time.perf_counter()
            result = self.worker.result(self.inflight[0])
            waited = time.perf_counter() - t0
            if waited > 1e-3:
                self.waits += 1
                self.waited_s += waited
            self.inflight = None
            if result is not None:
                self.estimate = result[1:]
        if self.inflight is None and new_scan and now >= self.next_update - eps:
            job = self.worker.submit(scan.stamp, scan.ranges, scan.angle_min, scan.angle_increment, here)
            self.inflight = (job, now + self.p.sim_latency)
            # drift-free: an update every sim_period on average, on the first scan at or after its time
            due = self.next_update + self.p.sim_period
            self.next_update = due if due > now + eps else now + self.p.sim_period

    def shutdown(self) -> None:
        worker = getattr(self, "worker", None)
        if worker is not None:
            worker.stop()
            self.worker = None
