"""A ROS 2 car on DDS without ROS: cyclonedds writers and readers with ROS 2's DDS names and types.

It publishes what the course car's drivers publish (``rt/scan``, ``rt/odom``,
``rt/zed/zed_node/rgb/image_rect_color``), subscribes to the Ackermann mux inputs
(``rt/vesc/input/navigation`` and ``rt/vesc/low_level/input/safety``), and announces its node on
``ros_discovery_info`` as every ROS 2 node does. The announcement matters: the ros2dds bridge routes
only topics of announced ROS nodes; a plain DDS writer on rt/scan is discovered and ignored.

Discovery is unicast on 127.0.0.1 (:func:`cyclone_config`): loopback here has no multicast, and
the bridge under test must be given the same configuration (``CYCLONEDDS_URI``).
"""

# No `from __future__ import annotations`: cyclonedds resolves IdlStruct field types at run time.

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from cyclonedds.core import Listener, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from bridges.types import Drive


def cyclone_config(domain_id: int) -> str:
    """Cyclone DDS XML for unicast discovery on loopback (no multicast), for one domain."""
    return (
        f'<CycloneDDS><Domain id="{domain_id}"><General>'
        '<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
        "<AllowMulticast>false</AllowMulticast></General>"
        '<Discovery><Peers><Peer address="127.0.0.1"/></Peers>'
        "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>"
        "</Discovery></Domain></CycloneDDS>"
    )


# --- ROS 2 message types as DDS sees them (typename = the ROS 2 DDS type name) ------------------

@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header
    angle_min: float32
    angle_max: float32
    angle_increment: float32
    time_increment: float32
    scan_time: float32
    range_min: float32
    range_max: float32
    ranges: sequence[float32]
    intensities: sequence[float32]


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class AckermannDrive(IdlStruct, typename="ackermann_msgs::msg::dds_::AckermannDrive_"):
    steering_angle: float32
    steering_angle_velocity: float32
    speed: float32
    acceleration: float32
    jerk: float32


@dataclass
class AckermannDriveStamped(IdlStruct, typename="ackermann_msgs::msg::dds_::AckermannDriveStamped_"):
    header: Header
    drive: AckermannDrive


# rmw_dds_common, Humble layout: a Gid is 24 bytes (the 16-byte DDS GUID, zero-padded).
@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 24]


@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: sequence[Gid]
    writer_gid_seq: sequence[Gid]


@dataclass
class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid
    node_entities_info_seq: sequence[NodeEntitiesInfo]


# Iron and later: the Gid is the 16-byte GUID itself. Same DDS type names, other layout.
@dataclass
class Gid16(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 16]


@dataclass
class NodeEntitiesInfo16(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: sequence[Gid16]
    writer_gid_seq: sequence[Gid16]


@dataclass
class ParticipantEntitiesInfo16(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid16
    node_entities_info_seq: sequence[NodeEntitiesInfo16]


def _stamp(t: float) -> Header:
    sec = math.floor(t)
    return Header(Time(int(sec), min(int(round((t - sec) * 1e9)), 999_999_999)), "")


def _before_iron(distro: str) -> bool:
    return distro.lower()[:1] < "i"  # foxy, galactic, humble; as the ros2dds plugin compares them


_DOMAINS: dict[int, Domain] = {}

# --- the car --------------------------------------------------------------------------------------

SCAN_BEAMS = 1081
SCAN_ANGLE_MIN = -3 * math.pi / 4
SCAN_INCREMENT = (3 * math.pi / 2) / (SCAN_BEAMS - 1)


def scan_ranges(seq: int) -> np.ndarray:
    """A recognisable scan: beam i reads 1 + (i mod 50) / 10 m, plus seq / 1000 m."""
    return (1.0 + (np.arange(SCAN_BEAMS) % 50) / 10.0 + seq / 1000.0).astype(np.float32)


@dataclass
class StandinCar:
    """The car side of a bridge test. ``with StandinCar(domain) as car:`` starts it.

    ``drives`` / ``safety`` collect the Ackermann commands that arrive, as :class:`Drive` values.
    Rates of 0 publish nothing periodically; :meth:`publish_scan` etc. publish on demand.
    """

    domain_id: int
    node_name: str = "standin_car"
    scan_topic: str = "/scan"
    odom_topic: str = "/odom"
    image_topic: str = "/zed/zed_node/rgb/image_rect_color"
    drive_topic: str = "/vesc/input/navigation"
    safety_topic: str = "/vesc/low_level/input/safety"
    scan_hz: float = 40.0
    odom_hz: float = 50.0
    image_hz: float = 0.0
    image_shape: tuple[int, int] = (376, 672)
    announce: bool = True  # False: a plain DDS participant, which the ros2dds bridge must ignore
    distro: str = "humble"  # the ros_discovery_info layout: 24-byte Gids up to Humble, 16 after
    drives: list[Drive] = field(default_factory=list)
    safety: list[Drive] = field(default_factory=list)
    published: dict[str, int] = field(default_factory=lambda: {"scan": 0, "odom": 0, "image": 0})
    #: monotonic arrival time of each of ``drives`` / ``safety``, and of the last sample published per sensor
    drive_arrivals: list[float] = field(default_factory=list)
    safety_arrivals: list[float] = field(default_factory=list)
    last_published: dict[str, float] = field(default_factory=dict)
    #: sensors whose periodic publishing is paused (a driver that fell silent): ``muted.add("scan")``
    muted: set[str] = field(default_factory=set)
    #: rate multiplier per sensor, read at each period (a flood: ``speedup["scan"] = 10``)
    speedup: dict[str, float] = field(default_factory=dict)
    #: scans show a wall 0.1 m ahead (every beam) while set
    obstacle: bool = False

    def __post_init__(self):
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._image_frames: tuple[bytes, bytes] | None = None

    # lifecycle
    def __enter__(self) -> "StandinCar":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        if self.domain_id not in _DOMAINS:  # one Domain (config) per id and process; cars share it
            _DOMAINS[self.domain_id] = Domain(self.domain_id, cyclone_config(self.domain_id))
        dp = self._dp = DomainParticipant(self.domain_id)
        xcdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
        sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), xcdr1)
        reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10), xcdr1)

        def topic(name, kind):
            return Topic(dp, "rt" + name, kind)

        self._scan_w = DataWriter(dp, topic(self.scan_topic, LaserScan), qos=sensor)
        self._odom_w = DataWriter(dp, topic(self.odom_topic, Odometry), qos=reliable)
        self._image_w = DataWriter(dp, topic(self.image_topic, Image), qos=sensor)
        drives = Listener(on_data_available=lambda r: self._take(r, self.drives, self.drive_arrivals))
        safety = Listener(on_data_available=lambda r: self._take(r, self.safety, self.safety_arrivals))
        self._drive_r = DataReader(dp, topic(self.drive_topic, AckermannDriveStamped), qos=reliable, listener=drives)
        self._safety_r = DataReader(dp, topic(self.safety_topic, AckermannDriveStamped), qos=reliable, listener=safety)
        if self.announce:
            self._announce()
        for name, hz, fn in (("scan", self.scan_hz, self.publish_scan), ("odom", self.odom_hz, self.publish_odom),
                             ("image", self.image_hz, self.publish_image)):
            if hz > 0:
                t = threading.Thread(target=self._loop, args=(hz, fn, name), name=f"standin-{name}", daemon=True)
                t.start()
                self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        self._threads.clear()
        # cyclonedds deletes an entity when its Python object is finalized and has no public close;
        # finalize explicitly (children first) so the bridge sees the car leave now, not at GC.
        for name in ("_drive_r", "_safety_r", "_scan_w", "_odom_w", "_image_w", "_info_w", "_dp"):
            entity = self.__dict__.pop(name, None)
            if entity is not None:
                entity.__del__()

    def _announce(self) -> None:
        """Publish this node's ParticipantEntitiesInfo, as rmw does on ``ros_discovery_info``."""
        qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
                  Policy.History.KeepLast(1), Policy.DataRepresentation(use_cdrv0_representation=True))
        if _before_iron(self.distro):
            info_t, node_t, gid_t, pad = ParticipantEntitiesInfo, NodeEntitiesInfo, Gid, [0] * 8
        else:
            info_t, node_t, gid_t, pad = ParticipantEntitiesInfo16, NodeEntitiesInfo16, Gid16, []

        def gid(entity):
            return gid_t(list(entity.guid.bytes) + pad)

        self._info_w = DataWriter(self._dp, Topic(self._dp, "ros_discovery_info", info_t), qos=qos)
        node = node_t("/", self.node_name, [gid(self._drive_r), gid(self._safety_r)],
                      [gid(self._scan_w), gid(self._odom_w), gid(self._image_w)])
        self._info_w.write(info_t(gid(self._dp), [node]))

    def _loop(self, hz: float, fn, name: str) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if name not in self.muted:
                fn()
                self.last_published[name] = time.monotonic()
            next_t = max(next_t + 1.0 / (hz * self.speedup.get(name, 1.0)), time.monotonic() - 0.1)
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _take(self, reader, into: list[Drive], arrivals: list[float]) -> None:
        for s in reader.take(N=100):
            if not isinstance(s, AckermannDriveStamped):
                continue  # a sample info without data (e.g. disposed)
            d = s.drive
            with self._lock:
                arrivals.append(time.monotonic())
                into.append(Drive(s.header.stamp.sec + s.header.stamp.nanosec * 1e-9, d.speed, d.steering_angle,
                                  d.steering_angle_velocity, d.acceleration, d.jerk, s.header.frame_id))

    # publishing
    def publish_scan(self) -> None:
        seq = self.published["scan"]
        ranges = np.full(SCAN_BEAMS, 0.1, np.float32) if self.obstacle else scan_ranges(seq)
        msg = LaserScan(_stamp(time.time()), SCAN_ANGLE_MIN, -SCAN_ANGLE_MIN, SCAN_INCREMENT, 0.0, 0.025, 0.06, 30.0,
                        ranges.tolist(), [])
        msg.header.frame_id = "laser"
        self._scan_w.write(msg)
        self.published["scan"] = seq + 1

    def publish_odom(self, x: float = 1.0, y: float = 2.0, yaw: float = 0.5, speed: float = 0.75) -> None:
        pose = PoseWithCovariance(Pose(Point(x, y, 0.0), Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))),
                                  [0.0] * 36)
        twist = TwistWithCovariance(Twist(Vector3(speed, 0.0, 0.0), Vector3(0.0, 0.0, 0.0)), [0.0] * 36)
        header = _stamp(time.time())
        header.frame_id = "odom"
        self._odom_w.write(Odometry(header, "base_link", pose, twist))
        self.published["odom"] += 1

    def publish_image(self) -> None:
        h, w = self.image_shape
        if self._image_frames is None:  # two frames a grey level apart, taken in turn: a real sensor's
            rows = np.arange(h, dtype=np.uint8)[:, None, None]  # noise never repeats a frame, and the
            frame = np.ascontiguousarray(np.broadcast_to(rows, (h, w, 3)))  # service takes a repeat for
            other = frame.copy()                                    # a frozen camera (the last row
            other[-1, 1:] ^= 1                                      # differs; column 0 stays the row)
            self._image_frames = (frame.tobytes(), other.tobytes())
        header = _stamp(time.time())
        header.frame_id = "zed_left_camera_optical_frame"
        data = self._image_frames[self.published["image"] % 2]
        self._image_w.write(Image(header, h, w, "bgr8", 0, w * 3, data))
        self.published["image"] += 1

    def wait_for(self, what: str, count: int, timeout: float) -> list[Drive]:
        """Wait until ``drives`` or ``safety`` holds ``count`` commands; return a copy either way."""
        box = self.drives if what == "drives" else self.safety
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if len(box) >= count:
                    break
            time.sleep(0.01)
        with self._lock:
            return list(box)
