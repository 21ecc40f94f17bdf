"""A stand-in car behind the ros2dds bridge driven by ``racetree run``, for the input watchdogs
and the flood test. Used by tests/test_protections_e2e.py and bench/stale_lidar.py.

The car (tests/standin_car.py) publishes its LiDAR at 40 Hz and odometry at 50 Hz on DDS; zenohd
with the ros2dds plugin routes them to the service and its commands back; the service runs a tree
that drives at a constant speed behind a LiDAR obstacle check (ObstacleAhead, which by itself
fails safe only after its own ``max_age`` of 0.5 s) while the camera is alive (so the service
takes in the camera too, as the flood test needs). A trial mutes the car's LiDAR and measures,
on the car's side, from the last scan it published to the first stop command that reaches it
(both ``time.monotonic`` in this process), then unmutes it and measures the resumption.

The obstacle check lets go at once (``clear_s: 0``), so a scan's content shows in the very next
command: a latency trial puts a wall in front of the car and measures from the first scan that
shows it to the first stop at the car, then takes it away and measures to the first driving one.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from tests.standin_car import StandinCar

REPO = Path(__file__).resolve().parents[1]
SPEED = 1.25

TREE = f"""name: scan_drive
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Safety
      memory: false
      children:
        - {{type: ObstacleAhead, name: Obstacle ahead, distance: 0.1, margin: 0.0, clear_s: 0.0}}
        - {{type: Stop, name: Safety stop, priority: safety, reason: obstacle}}
    - type: Sequence
      name: Go
      memory: false
      children:
        - {{type: SensorFresh, name: Camera fresh, sensor: image, max_age: 2.0}}
        - {{type: ConstantDrive, name: Drive, speed: {SPEED}, reason: driving}}
"""


FLOOD_SCRIPT = """
import json, sys, time
import numpy as np, zenoh
from bridges import cdr
from bridges.types import Image
endpoint, key, hz, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
session = zenoh.open(conf)
pub = session.declare_publisher(key)
pixels = np.broadcast_to(np.arange(376, dtype=np.uint8)[:, None, None], (376, 672, 3)).copy()
payload = cdr.IMAGE.encode(Image(time.time(), pixels, "zed_left_camera_optical_frame"))
print("ready", flush=True)
sent, start = 0, time.monotonic()
while time.monotonic() - start < seconds:
    pub.put(payload)
    sent += 1
    time.sleep(max(0.0, start + sent / hz - time.monotonic()))
print(sent / (time.monotonic() - start), flush=True)
session.close()
"""


def flood_images(endpoint: str, hz: float, seconds: float, key: str = "zed/zed_node/rgb/image_rect_color"):
    """A process that puts one 672x376 bgr8 frame (CDR, 758 kB) on ``key`` at ``hz`` for ``seconds``:
    a camera driver gone wild, on the Zenoh side of the bridge. Returns the Popen once it publishes."""
    proc = subprocess.Popen([sys.executable, "-c", FLOOD_SCRIPT, endpoint, key, str(hz), str(seconds)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def profile_text(scan_max_age: float | None = None) -> str:
    """The course car's keys with the stand-in's odometry topic; ``scan_max_age`` overrides the
    LiDAR deadline (a large one turns the watchdog off for that input)."""
    limits = "" if scan_max_age is None else f"limits:\n  max_age: {{scan: {scan_max_age}}}\n"
    return ("name: standin\nzenoh: {mode: client}\nclock: wall\nrates: {tick_hz: 40}\n"
            "keys: {odom: odom, drive: vesc/input/navigation, safety: vesc/low_level/input/safety}\n" + limits)


@dataclass
class Trial:
    reaction_s: float  # last scan published -> first stop command at the car
    resume_s: float  # first scan again -> first driving command at the car


class Rig:
    """``racetree run`` on :data:`TREE` against ``car`` through the bridge at ``endpoint``."""

    def __init__(self, car: StandinCar, endpoint: str, workdir: Path, scan_max_age: float | None = None):
        self.car = car
        self.endpoint = endpoint
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "tree.yaml").write_text(TREE)
        (workdir / "profile.yaml").write_text(profile_text(scan_max_age))
        self.workdir = workdir
        self.events: list[dict] = []
        self.proc: subprocess.Popen | None = None
        self.session: zenoh.Session | None = None

    def connect(self) -> Rig:
        """The observer's session (events), without a service: for a test that runs its own."""
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(conf)
        self.session.declare_subscriber("racetree/events", lambda s: self.events.append(json.loads(s.payload.to_bytes())))
        return self

    def __enter__(self) -> Rig:
        self.connect()
        self.car.muted.discard("scan")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "racetree", "run", str(self.workdir / "tree.yaml"), "--profile",
             str(self.workdir / "profile.yaml"), "--connect", self.endpoint, "--mode", "client", "--duration", "600",
             "--quiet"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            self.wait_driving(time.monotonic(), timeout=60.0)  # the service's start (imports, numba cache)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.car.muted.discard("scan")
        self.car.obstacle = False
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.communicate()
        if self.session is not None:
            self.session.close()

    def output(self) -> str:
        return "" if self.proc is None or self.proc.stdout is None or self.proc.poll() is None else self.proc.stdout.read()

    def first(self, after: float, moving: bool, timeout: float) -> float:
        """Arrival time of the first drive command after ``after`` that moves (or stops) the car."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            with self.car._lock:
                arrivals, drives = list(self.car.drive_arrivals[seen:]), list(self.car.drives[seen:])
            for t, d in zip(arrivals, drives, strict=True):
                if t > after and (d.speed > 0) == moving:
                    return t
            seen += len(arrivals)
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"racetree run exited:\n{self.output()}")
            time.sleep(0.002)
        raise AssertionError(f"no {'driving' if moving else 'stop'} command within {timeout} s")

    def wait_driving(self, after: float, timeout: float) -> float:
        return self.first(after, True, timeout)

    def wait_steady(self, seconds: float = 0.3, timeout: float = 10.0) -> None:
        """Until the car has been driven without a stop for ``seconds`` (a loaded host delays a
        scan now and then, and a trial that starts inside such a stop measures nothing)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            start = self.wait_driving(time.monotonic(), timeout)
            try:
                self.first(start, False, seconds)
            except AssertionError:
                return
        raise AssertionError(f"the car was not driven steadily for {seconds} s within {timeout} s")

    def trial(self, timeout: float = 3.0) -> Trial:
        """One silence of the LiDAR: mute, measure the stop, unmute, measure the resumption."""
        self.wait_steady()
        self.car.muted.add("scan")
        time.sleep(0.05)  # the scan thread sees the mute at its next period
        last = self.car.last_published["scan"]
        stopped = self.first(last, False, timeout)
        time.sleep(0.1)
        self.car.muted.discard("scan")
        back = time.monotonic()
        while self.car.last_published["scan"] < back:
            time.sleep(0.001)
        first = self.car.last_published["scan"]
        driving = self.wait_driving(first, timeout)
        return Trial(stopped - last, driving - first)

    def _scan_after(self, t: float) -> float:
        """Publish time of the first scan after ``t``."""
        while self.car.last_published.get("scan", 0.0) <= t:
            time.sleep(0.0005)
        return self.car.last_published["scan"]

    def latency_trial(self, timeout: float = 3.0) -> tuple[float, float]:
        """(wall ahead -> stop, wall gone -> driving) at the car, s: two sensor-to-command latencies."""
        self.wait_driving(time.monotonic(), timeout)
        time.sleep(0.05)
        self.car.obstacle = True
        seen = self._scan_after(time.monotonic())
        stopped = self.first(seen, False, timeout)
        time.sleep(0.05)
        self.car.obstacle = False
        seen_clear = self._scan_after(time.monotonic())
        driving = self.first(seen_clear, True, timeout)
        return stopped - seen, driving - seen_clear
