"""Localize: the service's own particle filter, for a car that has none, off the tick's path.

An MCL update (skills.localization, 2000 particles x 100 beams) takes 26-38 ms here, more than a
50 Hz tick. So the filter runs on a worker thread (:class:`MCLWorker`) that takes the newest scan
and odometry the tick hands it (older ones it had no time for are skipped, never queued), and the
tick reads the worker's newest estimate and moves it on by the odometry since that scan: a fresh
pose every tick, at the cost of a few milliseconds of the tick's own. The filter's ray-casting
kernel releases the GIL, so the worker really runs beside the tick.

In lockstep with the simulator this makes a run depend on how fast the worker was: the only
nondeterminism in the service, and the price of a filter that cannot keep up with the tick.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from py_trees.common import Access, Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.registry import register
from bridges.types import Odometry
from skills.localization import MCL, MCLConfig, compose, relative_motion
from skills.maps import MapError, load_map


class MCLWorker:
    """A thread that runs MCL updates on the newest (scan, odometry) pair it was given.

    ``submit`` never blocks; ``latest`` is (scan stamp, estimate (x, y, yaw), odometry pose at that
    scan) or None before the first update. ``stop`` ends the thread (it finishes the update it is in).
    """

    def __init__(self, mcl: MCL, name: str = "racetree-mcl"):
        self.mcl = mcl
        self.updates = 0
        self.skipped = 0  # pairs replaced before the worker got to them
        self.cpu_s = 0.0  # thread CPU time spent in updates
        self.error: str | None = None
        self._cond = threading.Condition()
        self._pending = None
        self._latest = None
        self._reset = None  # (pose, std) to start again around, for the worker to apply
        self._odom = None  # odometry pose of the last update (the worker's own)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, stamp: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
               odom: tuple[float, float, float]) -> None:
        with self._cond:
            if self._pending is not None:
                self.skipped += 1
            self._pending = (stamp, ranges, angle_min, angle_increment, odom)
            self._cond.notify()

    def latest(self):
        with self._cond:
            return self._latest

    def reset(self, pose: tuple[float, float, float], std=(0.3, 0.3, 0.1)) -> None:
        """Start again around ``pose`` (an initial pose), dropping what is pending."""
        with self._cond:
            self._pending = None
            self._latest = None
            self._reset = (tuple(pose), tuple(std))
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            # The lock guards the hand-over only: the update itself runs outside it, so the tick's
            # submit() and latest() never wait for a filter update.
            with self._cond:
                while self._pending is None and self._reset is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                job, self._pending = self._pending, None
                reset, self._reset = self._reset, None
            if reset is not None:
                self.mcl.initialize(*reset)
                self._odom = None
            if job is None:
                continue
            stamp, ranges, angle_min, angle_increment, odom = job
            t0 = time.thread_time()
            try:
                if self._odom is not None:
                    self.mcl.motion_update(relative_motion(self._odom, odom))
                self.mcl.sensor_update(ranges, angle_min, angle_increment)
            except ValueError as exc:  # a malformed scan: dropped and said, never a dead thread
                self.error = str(exc)
                continue
            self._odom = odom
            est = self.mcl.estimate()[0]
            self.cpu_s += time.thread_time() - t0
            with self._cond:
                self.updates += 1
                if self._reset is None:  # an estimate from before a reset is of no use
                    self._latest = (stamp, (float(est[0]), float(est[1]), float(est[2])), odom)

    def __del__(self) -> None:  # a leaf set up without terminate (a test) must not leak its thread
        self._stop = True


@register
class Localize(RaceBehaviour):
    """Write the localized pose from the service's own MCL; FAILURE always, so it never decides.

    Put it first under the root selector: it ticks every tick and the leaves after it read
    ``/sensors/pose`` as if the car's particle filter had published it. Each new scan goes with
    the odometry to an :class:`MCLWorker`; each tick writes the worker's newest estimate moved on
    by the odometry since its scan. The filter starts around ``start`` / ``start_yaw`` (the
    mission's start pose) and starts again around ``/sensors/initialpose`` whenever that changes
    (a bridges.types.Pose, e.g. an RViz "2D Pose Estimate"). The pose is stale (``pose_received``
    not updated) while the newest estimate is older than ``max_lag`` seconds.

    Reads ``/sensors/scan``, ``/sensors/odom`` and ``/sensors/initialpose``; writes
    ``/sensors/pose`` (bridges.types.Odometry, map frame, the odometry's speed and yaw rate) and
    ``/sensors/pose_received``. The worker starts in setup() and stops in shutdown(). With
    ``report_s`` it emits a ``localization`` event with the pose that often (bench/localize_service.py
    compares them with the simulator's true path).
    """

    PARAMS = {
        "map": Param("path", doc="ROS map_server YAML of the map to localize on"),
        "start": Param("point", doc="start position (x, y), m, map frame"),
        "start_yaw": Param(float, 0.0, "start heading, rad"),
        "start_std": Param(float, 0.3, "m of spread of the initial cloud (and a third of it in rad)", minimum=0.01),
        "particles": Param(int, 2000, "particles", minimum=50),
        "beams": Param(int, 100, "beams per update", minimum=10),
        "lidar_x": Param(float, 0.27, "LiDAR position ahead of the car's origin, m"),
        "max_lag": Param(float, 1.0, "s after which the newest estimate is too old to use", minimum=0.05),
        "seed": Param(int, 0, "the filter's random seed", minimum=0),
        "report_s": Param(float, 0.0, "emit a localization event with the pose every this many s (0: never)",
                          minimum=0.0),
    }
    KEYS = {
        "scan": Key("/sensors/scan"),
        "odom": Key("/sensors/odom"),
        "initialpose": Key("/sensors/initialpose", doc="bridges.types.Pose; a change restarts the filter there"),
        "pose": Key("/sensors/pose", Access.WRITE, "the localized pose (map frame)"),
        "pose_received": Key("/sensors/pose_received", Access.WRITE),
    }

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        try:
            occ = load_map(self.p.map)
        except MapError as exc:
            raise MapError(f"{self.name}: {exc}") from exc
        cfg = MCLConfig(n_particles=self.p.particles, n_beams=self.p.beams, laser_offset=(self.p.lidar_x, 0.0, 0.0))
        mcl = MCL(occ, cfg, rng=np.random.default_rng(self.p.seed))
        start = (self.p.start[0], self.p.start[1], self.p.start_yaw)
        mcl.initialize(start, (self.p.start_std, self.p.start_std, self.p.start_std / 3))
        # compile (or load) the filter's kernels here, not in the first tick's worker update
        mcl.log_likelihood(np.ones(3), np.zeros(3), mcl.particles[:2])
        if getattr(self, "worker", None) is not None:
            self.worker.stop()
        self.worker = MCLWorker(mcl, name=f"mcl-{self.name}")
        self.scan_stamp = None
        self.initial_stamp = None
        self.start = start
        self.reported_at = -math.inf

    def update(self) -> Status:
        initial = self.read("initialpose")
        if initial is not None and initial.stamp != self.initial_stamp:
            self.initial_stamp = initial.stamp
            self.worker.reset((initial.x, initial.y, initial.yaw), (self.p.start_std,) * 2 + (self.p.start_std / 3,))
            self.start = (initial.x, initial.y, initial.yaw)
            self.emit("initial_pose", x=round(initial.x, 3), y=round(initial.y, 3), yaw=round(initial.yaw, 3))
        odom = self.read("odom")
        scan = self.read("scan")
        if odom is None:
            self.feedback_message = "no odometry yet"
            return Status.FAILURE
        here = (odom.x, odom.y, odom.yaw)
        if not all(math.isfinite(v) for v in here):  # one bad reading must not poison the particles
            self.feedback_message = "odometry not finite: skipped"
            return Status.FAILURE
        if scan is not None and scan.stamp != self.scan_stamp:
            self.scan_stamp = scan.stamp
            self.worker.submit(scan.stamp, scan.ranges, scan.angle_min, scan.angle_increment, here)
        latest = self.worker.latest()
        now = self.now()
        if latest is None:
            self.feedback_message = f"localizing ({self.worker.updates} updates)"
            return Status.FAILURE
        stamp, est, at_odom = latest
        x, y, yaw = compose(est, relative_motion(at_odom, here))
        self.write("pose", Odometry(now, x, y, yaw, odom.speed, odom.yaw_rate, "map", "base_link"))
        lag = now - stamp
        if lag <= self.p.max_lag:
            self.write("pose_received", now)
        if self.p.report_s > 0 and now - self.reported_at >= self.p.report_s:
            self.reported_at = now
            self.emit("localization", t=round(now, 3), x=round(x, 4), y=round(y, 4), yaw=round(yaw, 4),
                      lag_s=round(lag, 3), updates=self.worker.updates, skipped=self.worker.skipped,
                      cpu_ms_per_update=round(1000 * self.worker.cpu_s / max(self.worker.updates, 1), 1))
        self.feedback_message = (f"({x:.2f}, {y:.2f}, {math.degrees(yaw):.0f} deg), estimate {lag * 1000:.0f} ms old, "
                                 f"{self.worker.updates} updates, {self.worker.skipped} scans skipped")
        return Status.FAILURE

    def shutdown(self) -> None:
        worker = getattr(self, "worker", None)
        if worker is not None:
            worker.stop()
            self.worker = None
