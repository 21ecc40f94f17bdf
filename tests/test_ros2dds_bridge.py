"""A real ROS 2 <-> Zenoh bridge: stand-in car on DDS -> zenohd + ros2dds plugin -> Zenoh, and back.

The slow tests need zenohd and the plugin built by scripts/build_zenoh_bridge.sh (cached outside
the repository); without them they are skipped with that instruction.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from bridges import cdr
from bridges.keystyle import Ros2ddsStyle
from bridges.types import Drive
from racetree.profile import load_profile
from tests.conftest_bridge import (  # noqa: F401 - fixtures
    dds_domain,
    launch_ros2dds_bridge,
    ros2dds_bridge,
    standin_car,
)
from tests.standin_car import (
    SCAN_ANGLE_MIN,
    SCAN_BEAMS,
    SCAN_INCREMENT,
    AckermannDrive,
    AckermannDriveStamped,
    Gid,
    Header,
    LaserScan,
    NodeEntitiesInfo,
    Odometry,
    ParticipantEntitiesInfo,
    Point,
    Pose,
    PoseWithCovariance,
    Quaternion,
    StandinCar,
    Time,
    Twist,
    TwistWithCovariance,
    Vector3,
    scan_ranges,
)


def test_standin_car_speaks_ros2_cdr():
    """The stand-in's DDS samples are byte for byte what rosbags (i.e. a ROS 2 node) writes."""
    header = Header(Time(12, 500), "laser")
    ranges = scan_ranges(3)
    scan = LaserScan(header, -1.0, 1.0, 0.5, 0.0, 0.025, 0.06, 30.0, ranges.tolist(), [])
    ros = cdr.TYPESTORE.types
    ros_header = ros["std_msgs/msg/Header"](stamp=ros["builtin_interfaces/msg/Time"](sec=12, nanosec=500),
                                            frame_id="laser")
    ros_scan = ros["sensor_msgs/msg/LaserScan"](header=ros_header, angle_min=-1.0, angle_max=1.0, angle_increment=0.5,
                                                time_increment=0.0, scan_time=np.float32(0.025), range_min=np.float32(0.06),
                                                range_max=30.0, ranges=ranges, intensities=np.zeros(0, np.float32))
    assert scan.serialize() == cdr.serialize(ros_scan, "sensor_msgs/msg/LaserScan")

    odom = Odometry(Header(Time(12, 500), "odom"), "base_link",
                    PoseWithCovariance(Pose(Point(1.0, 2.0, 0.0), Quaternion(0.0, 0.0, math.sin(0.25), math.cos(0.25))),
                                       [float(i) for i in range(36)]),
                    TwistWithCovariance(Twist(Vector3(0.75, 0.0, 0.0), Vector3(0.0, 0.0, 0.1)), [0.0] * 36))
    decoded = cdr.ODOMETRY.decode(odom.serialize())  # float64 alignment: XCDR1, as ROS 2 writes
    assert (decoded.x, decoded.y, decoded.speed, decoded.yaw_rate) == (1.0, 2.0, 0.75, 0.1)
    assert decoded.yaw == pytest.approx(0.5) and decoded.covariance[35] == 35.0

    drive = AckermannDriveStamped(Header(Time(12, 500), "base_link"), AckermannDrive(0.25, 0.0, 1.5, 0.0, 0.0))
    assert drive.serialize() == cdr.DRIVE.encode(Drive(12 + 500e-9, 1.5, 0.25))

    # ros_discovery_info in the Humble layout (24-byte Gids), as rosbags' Humble store defines it.
    humble = get_typestore(Stores.ROS2_HUMBLE).types
    gid = list(range(16)) + [0] * 8
    info = ParticipantEntitiesInfo(Gid(gid), [NodeEntitiesInfo("/", "standin_car", [Gid(gid)], [Gid(gid), Gid(gid)])])
    rgid = humble["rmw_dds_common/msg/Gid"](data=np.array(gid, np.uint8))
    rinfo = humble["rmw_dds_common/msg/ParticipantEntitiesInfo"](gid=rgid, node_entities_info_seq=[
        humble["rmw_dds_common/msg/NodeEntitiesInfo"](node_namespace="/", node_name="standin_car",
                                                      reader_gid_seq=[rgid], writer_gid_seq=[rgid, rgid])])
    store = get_typestore(Stores.ROS2_HUMBLE)
    assert info.serialize() == bytes(store.serialize_cdr(rinfo, "rmw_dds_common/msg/ParticipantEntitiesInfo"))


def _client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class _Inbox:
    def __init__(self):
        self.lock = threading.Lock()
        self.items: dict[str, list[bytes]] = {}

    def add(self, name):
        def callback(payload: bytes):
            with self.lock:
                self.items.setdefault(name, []).append(payload)
        return callback

    def count(self, name) -> int:
        with self.lock:
            return len(self.items.get(name, []))

    def wait(self, counts: dict[str, int], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(self.count(k) >= n for k, n in counts.items()):
                return True
            time.sleep(0.02)
        return False


@pytest.mark.slow
def test_sensors_cross_the_bridge(ros2dds_bridge, standin_car):  # noqa: F811 - fixtures
    profile = load_profile("course_car")
    style = Ros2ddsStyle()
    inbox = _Inbox()
    session = _client(ros2dds_bridge.endpoint)
    try:
        subs = [style.subscriber(session, "scan", "sensor_msgs/msg/LaserScan", inbox.add("scan")),
                style.subscriber(session, "odom", "nav_msgs/msg/Odometry", inbox.add("odom")),
                style.subscriber(session, profile.key("image"), "sensor_msgs/msg/Image", inbox.add("image"))]
        ok = inbox.wait({"scan": 10, "odom": 10, "image": 3}, timeout=25)
        assert ok, (f"got { {k: len(v) for k, v in inbox.items.items()} } after the car published "
                    f"{standin_car.published}; bridge log tail:\n{ros2dds_bridge.log()[-4000:]}")
        assert "Discovered ROS Node /standin_car" in ros2dds_bridge.log()
        with inbox.lock:
            scans = [cdr.SCAN.decode(p) for p in inbox.items["scan"]]
            odoms = [cdr.ODOMETRY.decode(p) for p in inbox.items["odom"]]
            images = [cdr.IMAGE.decode(p) for p in inbox.items["image"][:2]]
        seqs = []
        for scan in scans:
            assert len(scan.ranges) == SCAN_BEAMS and scan.frame_id == "laser"
            assert scan.angle_min == pytest.approx(SCAN_ANGLE_MIN, abs=1e-6)
            assert scan.angle_increment == pytest.approx(SCAN_INCREMENT, abs=1e-9)
            seq = round((float(scan.ranges[0]) - 1.0) * 1000)
            np.testing.assert_allclose(scan.ranges, scan_ranges(seq), atol=1e-5)
            assert abs(scan.stamp - time.time()) < 60
            seqs.append(seq)
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # in order, no duplicates
        odom = odoms[-1]
        assert (odom.x, odom.y, odom.speed, odom.child_frame_id) == (1.0, 2.0, 0.75, "base_link")
        assert odom.yaw == pytest.approx(0.5)
        for image in images:
            assert image.pixels.shape == (376, 672, 3)
            np.testing.assert_array_equal(image.pixels[:, 0, 0], np.arange(376, dtype=np.uint8))
        del subs
    finally:
        session.close()


@pytest.mark.slow
def test_drive_commands_reach_the_car(ros2dds_bridge, standin_car):  # noqa: F811 - fixtures
    """A Zenoh put on the course car's drive and safety keys arrives at the mux inputs' readers."""
    profile = load_profile("course_car")
    style = Ros2ddsStyle()
    session = _client(ros2dds_bridge.endpoint)
    try:
        drive = style.publisher(session, profile.key("drive"), profile.typename("drive"))
        safety = style.publisher(session, profile.key("safety"), profile.typename("safety"))
        sent: dict[float, Drive] = {}
        end = time.monotonic() + 25
        i = 0
        # The route Zenoh -> ROS exists once the plugin has discovered the car's reader: keep sending
        # until commands arrive, then check every one that arrived against what was sent.
        while time.monotonic() < end:
            i += 1
            d = Drive(1000.0 + i * 0.5, speed=0.5 + i * 0.01, steering_angle=-0.3 + i * 0.001, frame_id="base_link")
            sent[d.stamp] = d
            drive.put(cdr.DRIVE.encode(d))
            safety.put(cdr.DRIVE.encode(Drive(d.stamp, 0.0, 0.0)))
            if len(standin_car.drives) >= 5 and len(standin_car.safety) >= 5:
                break
            time.sleep(0.05)
        got = standin_car.wait_for("drives", 5, timeout=1)
        stops = standin_car.wait_for("safety", 5, timeout=1)
        assert len(got) >= 5 and len(stops) >= 5, (
            f"{len(got)} drives / {len(stops)} safety stops of {i}; log tail:\n{ros2dds_bridge.log()[-4000:]}")
        for d in got:
            want = sent[d.stamp]
            assert d.speed == pytest.approx(want.speed, rel=1e-6)  # float32 on the wire
            assert d.steering_angle == pytest.approx(want.steering_angle, rel=1e-6)
            assert d.frame_id == "base_link"
        assert all(s.speed == 0.0 and s.stamp in sent for s in stops)
        stamps = [d.stamp for d in got]
        assert stamps == sorted(stamps)
    finally:
        session.close()


@pytest.mark.slow
def test_unannounced_dds_writers_are_not_routed(ros2dds_bridge, standin_car, dds_domain):  # noqa: F811
    """Why the stand-in announces itself: without ros_discovery_info the bridge routes nothing."""
    inbox = _Inbox()
    session = _client(ros2dds_bridge.endpoint)
    try:
        Ros2ddsStyle().subscriber(session, "hidden/scan", "sensor_msgs/msg/LaserScan", inbox.add("hidden"))
        with StandinCar(dds_domain, node_name="plain_dds", scan_topic="/hidden/scan", odom_topic="/hidden/odom",
                        image_topic="/hidden/image", drive_topic="/hidden/drive", safety_topic="/hidden/safety",
                        announce=False) as hidden:
            time.sleep(2.0)
            assert hidden.published["scan"] >= 40
        assert inbox.count("hidden") == 0
        assert "ROS:/hidden/scan" not in ros2dds_bridge.log()
        assert standin_car.published["scan"] > 0  # the announced car kept being routed meanwhile
    finally:
        session.close()


TINY_TREE = """\
name: bridge_e2e
root:
  type: Selector
  memory: false
  children:
    - type: Sequence
      memory: false
      children:
        - {type: SensorFresh, sensor: scan, max_age: 0.5}
        - {type: ConstantDrive, speed: 1.25, steering_angle: 0.125, reason: bridge test}
    - {type: Stop, reason: no scan yet}
"""


@pytest.mark.slow
def test_service_drives_the_car_through_the_bridge(ros2dds_bridge, standin_car, tmp_path):  # noqa: F811
    """stand-in car -> DDS -> zenohd + plugin -> `racetree run` -> drive commands back at the car."""
    tree = tmp_path / "tree.yaml"
    tree.write_text(TINY_TREE)
    start = time.time()
    before = len(standin_car.drives)
    proc = subprocess.run(
        [sys.executable, "-m", "racetree", "run", str(tree), "--profile", "course_car",
         "--connect", ros2dds_bridge.endpoint, "--mode", "client", "--duration", "2.5", "--quiet"],
        capture_output=True, text=True, timeout=40, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    time.sleep(0.3)  # the last commands in flight
    got = [d for d in standin_car.drives[before:] if d.stamp >= start - 1]
    assert len(got) >= 40, f"{len(got)} commands; service said:\n{proc.stdout}\n{proc.stderr}"
    driving = [d for d in got if d.speed > 0]
    # The tree drives only on fresh scans, so driving commands prove scans reached the service too.
    assert len(driving) >= 0.5 * len(got), [(d.speed, d.steering_angle) for d in got[:10]]
    for d in driving:
        assert d.speed == pytest.approx(1.25) and d.steering_angle == pytest.approx(0.125)
    assert all(d.speed in (0.0, pytest.approx(1.25)) for d in got)
    stamps = [d.stamp for d in got]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] > 1.5
    rate = (len(got) - 1) / (stamps[-1] - stamps[0])
    assert 20 < rate < 60, rate  # course_car ticks at 40 Hz, one command per tick


@pytest.mark.slow
@pytest.mark.parametrize("distro", ["jazzy"])
def test_iron_and_later_discovery_layout(distro, dds_domain, tmp_path):  # noqa: F811
    """A Jazzy car (16-byte Gids) behind a bridge started with ROS_DISTRO=jazzy is routed too."""
    domain = dds_domain + 1  # apart from the Humble bridge and car of the other tests
    with launch_ros2dds_bridge(domain, tmp_path, ros_distro=distro) as bridge, \
            StandinCar(domain, distro=distro, odom_hz=0) as car:
        inbox = _Inbox()
        session = _client(bridge.endpoint)
        try:
            Ros2ddsStyle().subscriber(session, "scan", "sensor_msgs/msg/LaserScan", inbox.add("scan"))
            assert inbox.wait({"scan": 5}, timeout=20), f"{car.published}; log:\n{bridge.log()[-3000:]}"
            assert len(cdr.SCAN.decode(inbox.items["scan"][0]).ranges) == SCAN_BEAMS
        finally:
            session.close()
