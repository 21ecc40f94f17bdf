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
command: a latency trial (the car's LiDAR muted, :class:`Sensors` publishing instead) puts a wall
in front of the car and measures from the first scan that shows it to the first stop at the car,
then takes it away and measures to the first driving one.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from tests.standin_car import StandinCar

REPO = Path(__file__).resolve().parents[1]
SPEED = 1.25

def guarded_tree(*branches: str, clear_s: float | None = None) -> str:
    """A tree whose first branch holds the car for a LiDAR return within 0.1 m ahead
    (ObstacleAhead: the stand-in's scans, 1 m and more, never trigger it), then ``branches``
    (YAML lines of the root Selector's children, indented by four spaces)."""
    clear = "" if clear_s is None else f", clear_s: {clear_s}"
    return ("name: guarded\nroot:\n  type: Selector\n  name: Root\n  memory: false\n  children:\n"
            "    - type: Sequence\n      name: Safety\n      memory: false\n      children:\n"
            f"        - {{type: ObstacleAhead, name: Obstacle ahead, distance: 0.1, margin: 0.0{clear}}}\n"
            "        - {type: Stop, name: Safety stop, priority: safety, reason: obstacle}\n" + "".join(branches))


TREE = guarded_tree(
    "    - type: Sequence\n      name: Go\n      memory: false\n      children:\n"
    "        - {type: SensorFresh, name: Camera fresh, sensor: image, max_age: 2.0}\n"
    f"        - {{type: ConstantDrive, name: Drive, speed: {SPEED}, reason: driving}}\n", clear_s=0.0)


SENSORS_SCRIPT = """
import json, sys, threading, time
import numpy as np, zenoh
from bridges import cdr
from bridges.types import Image, Scan
endpoint = sys.argv[1]
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
session = zenoh.open(conf)
state = {"scan_hz": 40.0, "image_hz": 15.0, "obstacle": False, "flip": None, "seq": 0}
lock = threading.Lock()
def control(sample):
    with lock:
        new = json.loads(sample.payload.to_bytes())
        if new.get("seq", 0) > state["seq"]:  # a new flip
            state["flip"] = new["seq"]
        elif "seq" in new:  # the same again: its answer was lost, say it again
            if new["seq"] in done:
                flipped.put(done[new["seq"]])
            return
        state.update(new)
# the answers must not queue behind (or be dropped with) a flood of frames on the same link
flipped = session.declare_publisher("rig/flipped", congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.REAL_TIME)
done = {}
session.declare_subscriber("rig/sensors", control)
pixels = np.broadcast_to(np.arange(376, dtype=np.uint8)[:, None, None], (376, 672, 3)).copy()
image = cdr.IMAGE.encode(Image(time.time(), pixels, "zed_left_camera_optical_frame"))
ranges = {False: (1.0 + (np.arange(1081) % 50) / 10.0).astype(np.float32), True: np.full(1081, 0.1, np.float32)}
scans = {k: cdr.SCAN.encode(Scan(0.0, -2.356, 0.004363, 0.06, 30.0, r)) for k, r in ranges.items()}
def loop(key, rate, payload):
    try:
        run(key, rate, payload)
    except BaseException:
        import traceback
        traceback.print_exc()
        raise
def run(key, rate, payload):
    pub = session.declare_publisher(key)
    due = time.monotonic()
    while True:
        with lock:
            hz, data, flip = state[rate], payload(), state["flip"] if key == "scan" else None
            if flip is not None:
                state["flip"] = None
        pub.put(data)
        if flip is not None:
            done[flip] = json.dumps({"seq": flip, "t": time.monotonic()})
            flipped.put(done[flip])
        due = max(due + 1.0 / hz, time.monotonic() - 0.1)
        time.sleep(max(0.0, due - time.monotonic()))
threading.Thread(target=loop, args=("zed/zed_node/rgb/image_rect_color", "image_hz", lambda: image), daemon=True).start()
threading.Thread(target=loop, args=("scan", "scan_hz", lambda: scans[state["obstacle"]]), daemon=True).start()
print("ready", flush=True)
sys.stdin.read()
"""


class Sensors:
    """A process that publishes the LiDAR (40 Hz) and the camera (15 Hz, 672x376 bgr8: 758 kB of
    CDR) on the Zenoh side of the bridge, at rates and with a wall ahead or not as told (over
    Zenoh, key ``rig/sensors``). Its own process, so that a flood loads it and the router, not
    the car whose arrival times measure the commands. It says when the first scan showing a new
    state left it (``rig/flipped``, ``time.monotonic``, the same clock in every process)."""

    def __init__(self, session: zenoh.Session, endpoint: str):
        self.session = session
        self._seq = 0
        self._flips: list[dict] = []
        self._sub = session.declare_subscriber("rig/flipped", lambda s: self._flips.append(json.loads(s.payload.to_bytes())))
        self.log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - open for the process's life, closed in close()
        self.proc = subprocess.Popen([sys.executable, "-c", SENSORS_SCRIPT, endpoint], cwd=REPO, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"

    def set(self, **state) -> None:
        self.session.put("rig/sensors", json.dumps(state))

    def flip(self, obstacle: bool, timeout: float = 5.0) -> float:
        """Put (or take away) the wall; the publish time of the first scan that shows it. The
        order is numbered and sent again every 0.5 s until the process says it was done (a
        flood once left one unanswered: the answer is sent at real-time priority now, blocking)."""
        self._seq += 1
        order = {"obstacle": obstacle, "seq": self._seq}
        end = time.monotonic() + timeout
        sent = 0.0
        while time.monotonic() < end:
            if time.monotonic() - sent > 0.5:
                self.set(**order)
                sent = time.monotonic()
            for f in self._flips:
                if f["seq"] == self._seq:
                    return f["t"]
            time.sleep(0.0005)
        self.log.seek(0)
        raise AssertionError(f"the sensor process did not flip to obstacle={obstacle} (order {self._seq}); "
                             f"alive: {self.proc.poll() is None}; its stderr:\n{self.log.read()[-3000:]}")

    def close(self) -> None:
        self._sub.undeclare()
        self.proc.kill()
        self.proc.communicate()
        self.log.close()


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

    def latency_trial(self, sensors: Sensors, timeout: float = 3.0) -> tuple[float, float]:
        """(wall ahead -> stop, wall gone -> driving) at the car, s: two sensor-to-command latencies,
        from the first scan of ``sensors`` that shows the change to the first command that does."""
        self.wait_driving(time.monotonic(), timeout)
        time.sleep(0.03)
        seen = sensors.flip(True)
        stopped = self.first(seen, False, timeout)
        time.sleep(0.03)
        seen_clear = sensors.flip(False)
        driving = self.first(seen_clear, True, timeout)
        return stopped - seen, driving - seen_clear
