"""One simulated run without any I/O: the car, its sensors, the traffic and the scorer on one clock.

The Zenoh node (sim/node.py) drives this in lockstep; tests and benchmarks drive it directly. All
randomness comes from one seeded generator, consumed in a fixed order, so a run is a function of
(world, config, seed, the commands received at each tick).
"""

from __future__ import annotations

import math
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridges.types import Image, Odometry, Pose, Scan
from sim.camera import Billboard, Camera, CameraParams
from sim.car import Car, CarParams, WheelOdometry
from sim.lidar import Lidar, LidarParams
from sim.scoring import Scorer
from sim.world import World, vary_traffic
from skills.raycast import RayCaster


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    physics_dt: float = 0.005
    car: CarParams = field(default_factory=CarParams)
    lidar: LidarParams = field(default_factory=LidarParams)
    camera: CameraParams = field(default_factory=CameraParams)
    odom_rate_hz: float = 50.0
    pose_noise_xy: float = 0.02  # m, what a good MCL achieves on this map
    pose_noise_yaw: float = 0.01  # rad
    lidar_enabled: bool = True
    pose_enabled: bool = True  # publish the localized pose (racetree sim --no-pose: not, but an initialpose)
    initial_pose_std: tuple[float, float] = (0.2, 0.1)  # m, rad: the initialpose's spread without the pose
    camera_enabled: bool = True
    goals: tuple[tuple[float, float], ...] = ()
    laps: int = 0
    goal_tolerance: float = 0.5


@dataclass(frozen=True)
class Sample:
    """One sensor sample. A camera frame rendered on a worker (:meth:`Simulation.render_on`) holds a
    future until it is read: ``value`` waits for it."""

    channel: str  # scan, image, odom, pose, initialpose
    stamp: float  # when it was taken (its header stamp)
    raw: Scan | Image | Odometry | Pose | Future

    @property
    def value(self) -> Scan | Image | Odometry:
        return self.raw.result() if isinstance(self.raw, Future) else self.raw

    @property
    def pending(self) -> bool:
        return isinstance(self.raw, Future)


class Simulation:
    def __init__(self, world: World, config: SimConfig | None = None, camera: Camera | None = None):
        self.cfg = config or SimConfig()
        world = self.world = vary_traffic(world, self.cfg.seed)  # lights and pedestrians vary with the seed
        self.rng = np.random.default_rng(self.cfg.seed)
        sx, sy, syaw = world.start
        self.car = Car(self.cfg.car, sx, sy, syaw, world.map)
        self.odom = WheelOdometry(self.cfg.car, self.rng)
        self.lidar = Lidar(world.map, self.cfg.lidar) if self.cfg.lidar_enabled else None
        if self.cfg.camera_enabled:
            # The camera sees walls further than the LiDAR's 10 m: its own, longer caster.
            caster = RayCaster(world.map, self.cfg.camera.wall_range)
            self.camera = camera or Camera(world, self.cfg.camera, caster=caster, seed=self.cfg.seed)
        else:
            self.camera = None
        self.scorer = Scorer(world, list(self.cfg.goals), self.cfg.laps, self.cfg.car, self.cfg.goal_tolerance)
        self.t = 0.0
        self._step = 0
        self._peds_key: tuple = (None, None)  # (time, world.pedestrians) self._peds is for
        self._peds: list[tuple[float, float, float]] = []
        periods = {"odom": 1.0 / self.cfg.odom_rate_hz}
        if self.lidar is not None:
            periods["scan"] = 1.0 / self.cfg.lidar.rate_hz
        if self.camera is not None:
            periods["image"] = 1.0 / self.cfg.camera.rate_hz
        self._periods = periods
        self._next_due = dict.fromkeys(periods, 0.0)
        self._first_due = 0.0  # min(self._next_due.values())
        self._started = False
        self._executor: Executor | None = None
        # Scoring of steps computed ahead of the lockstep (advance(hold=True)) waits here until
        # commit(t): the scorer, and so the report, then never sees past what was published.
        self._held: list[tuple] = []
        self.scored_t = 0.0
        self.scored_state = self.car.state

    def render_on(self, executor: Executor | None) -> None:
        """Render camera frames on ``executor`` (one worker keeps them in order) while physics and
        the LiDAR go on; None renders inline. The frame's pose, billboards and random draws are
        taken when it falls due, so the run is the same either way; OpenCV releases the GIL, so
        the render really runs beside the caller."""
        self._executor = executor

    # --- control ---------------------------------------------------------------------------------
    def command(self, speed: float, steering: float, at: float | None = None) -> None:
        """A drive command received at time ``at`` (default: now); it reaches the wheels after the
        car's actuation latency."""
        self.car.command(self.t if at is None else at, speed, steering)

    def start(self) -> list[Sample]:
        """The samples due at t = 0 (every sensor's first one). Without the localized pose, first
        an ``initialpose`` at the world's start, as a user gives the car's own filter with RViz's
        "2D Pose Estimate" (covariance from ``initial_pose_std``; it draws no random number)."""
        self._started = True
        self._score()
        first = []
        if not self.cfg.pose_enabled:
            xy, yaw = self.cfg.initial_pose_std
            cov = np.zeros(36)
            cov[0] = cov[7] = xy * xy
            cov[35] = yaw * yaw
            first.append(Sample("initialpose", 0.0, Pose(0.0, *self.world.start, "map", cov)))
        return first + self._due()

    def advance(self, t_to: float, hold: bool = False) -> list[Sample]:
        """Step physics up to ``t_to``; returns the sensor samples that fell due on the way.

        ``hold``: keep the steps' scoring until :meth:`commit` (for steps computed ahead of time)."""
        if not self._started:
            raise RuntimeError("call start() first")
        out: list[Sample] = []
        dt = self.cfg.physics_dt
        while self.t < t_to - 1e-9:
            self._step += 1
            t_new = min(self._step * dt, t_to)
            h = t_new - self.t
            self.car.step(self.t, h)
            self.odom.update(self.car.state.speed, self.car.yaw_rate(), h)
            self.t = t_new
            self._score(hold)
            out.extend(self._due())
        return out

    def commit(self, t: float) -> None:
        """Score the held steps up to time ``t``."""
        n = 0
        while n < len(self._held) and self._held[n][0] <= t + 1e-9:
            self._apply_score(self._held[n])
            n += 1
        del self._held[:n]

    # --- world state -----------------------------------------------------------------------------
    def pedestrians(self) -> list[tuple[float, float, float]]:
        """(x, y, radius) of each pedestrian now. Scoring asks at every step, and the LiDAR and the
        camera again at the same time: computed once per time (do not modify the list)."""
        peds = self.world.pedestrians
        if self._peds_key[0] != self.t or self._peds_key[1] is not peds:  # (a soak swaps the world)
            self._peds = [(*p.position(self.t), p.radius) for p in peds]
            self._peds_key = (self.t, peds)
        return self._peds

    def lights_red(self) -> list[bool]:
        return [lt.is_red(self.t) for lt in self.world.traffic_lights]

    def billboards(self) -> list[Billboard]:
        out = [Billboard(f"light_{lt.state(self.t)}", lt.x, lt.y, lt.yaw)
               for lt in self.world.traffic_lights]
        out += [Billboard("stop_sign", s.x, s.y, s.yaw) for s in self.world.stop_signs]
        out += [Billboard("pedestrian", x, y) for x, y, _ in self.pedestrians()]
        return out

    def _score(self, hold: bool = False) -> None:
        entry = (self.t, self.car.state, self.car.colliding, self.pedestrians(), self.lights_red())
        if hold:
            self._held.append(entry)
            return
        self.commit(self.t)
        self._apply_score(entry)

    def _apply_score(self, entry: tuple) -> None:
        self.scorer.update(*entry)
        self.scored_t, self.scored_state = entry[0], entry[1]

    def _due(self) -> list[Sample]:
        if self.t + 1e-9 < self._first_due:  # most physics steps: no sensor is due
            return []
        out = []
        for channel, period in self._periods.items():
            if self.t + 1e-9 >= self._next_due[channel]:
                self._next_due[channel] += period
                if self._next_due[channel] <= self.t:  # never fall behind by more than one period
                    self._next_due[channel] = self.t + period
                out.extend(self._render(channel))
        self._first_due = min(self._next_due.values())
        return out

    def _render(self, channel: str) -> list[Sample]:
        s = self.car.state
        t = self.t
        if channel == "odom":
            o = self.odom
            return [Sample("odom", t, Odometry(t, o.x, o.y, o.yaw, o.speed, o.yaw_rate, "odom", "base_link"))]
        if channel == "scan":
            ranges = self.lidar.scan(s.x, s.y, s.yaw, self.pedestrians(), self.rng)
            lp = self.cfg.lidar
            scan = Scan(t, lp.angle_min, lp.angle_increment, lp.min_range, lp.max_range, ranges, "laser",
                        1.0 / lp.rate_hz)
            # The localized pose comes with each scan, as the car's particle filter publishes it;
            # its noise is drawn either way, so --no-pose changes no other random draw.
            n = self.rng.standard_normal(3)
            pose = Odometry(t, s.x + self.cfg.pose_noise_xy * n[0], s.y + self.cfg.pose_noise_xy * n[1],
                            _wrap(s.yaw + self.cfg.pose_noise_yaw * n[2]), s.speed, self.car.yaw_rate(), "map",
                            "base_link")
            return [Sample("scan", t, scan), Sample("pose", t, pose)] if self.cfg.pose_enabled else [Sample("scan", t, scan)]
        if channel == "image":
            cam = self.camera
            if cam.p.drop_rate > 0 and self.rng.random() < cam.p.drop_rate:
                return []  # lost on the way; the slot passes
            exposure = cam.conditions(cam.draw_exposure(self.rng), t, s.x, s.y, s.yaw, self.car.yaw_rate())
            if self._executor is None:
                return [Sample("image", t, self._frame(t, s.x, s.y, s.yaw, self.billboards(), None, exposure))]
            return [Sample("image", t, self._executor.submit(self._frame, t, s.x, s.y, s.yaw, self.billboards(), None,
                                                          exposure))]
        raise ValueError(channel)

    def _frame(self, t: float, x: float, y: float, yaw: float, billboards: list[Billboard], rng: Any,
               exposure: Any = None) -> Image:
        pixels = self.camera.render(x, y, yaw, billboards, rng, exposure)
        return Image(t, pixels, "zed_left_camera_optical_frame")

    def report(self, wall_time: float) -> dict:
        return self.scorer.report(self.scored_t, wall_time, self.cfg.seed)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
