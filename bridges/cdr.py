"""ROS 2 CDR encoding and decoding of the car's messages, through rosbags' type store.

rosbags is an independent, maintained implementation of ROS 2 serialization that needs no ROS
install; we only add the ackermann_msgs definitions it does not ship. Every decoder here turns any
malformed payload into :class:`DecodeError`, so the I/O layer can drop and count it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from bridges.types import Drive, Image, Odometry, PoseList, Scan

ACKERMANN_DRIVE_MSG = """\
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
"""
ACKERMANN_DRIVE_STAMPED_MSG = """\
std_msgs/Header header
ackermann_msgs/AckermannDrive drive
"""


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""


def _make_typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(ACKERMANN_DRIVE_MSG, "ackermann_msgs/msg/AckermannDrive"))
    types.update(get_types_from_msg(ACKERMANN_DRIVE_STAMPED_MSG, "ackermann_msgs/msg/AckermannDriveStamped"))
    store.register(types)
    return store


TYPESTORE = _make_typestore()
_T = TYPESTORE.types


def _time(t: float):
    sec = math.floor(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return _T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nsec)


def _header(stamp: float, frame_id: str):
    return _T["std_msgs/msg/Header"](stamp=_time(stamp), frame_id=frame_id)


def _seconds(t) -> float:
    return t.sec + t.nanosec * 1e-9


def _quat_from_yaw(yaw: float):
    return _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def yaw_from_quaternion(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def serialize(msg: Any, typename: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, typename))


def deserialize(payload: bytes | memoryview, typename: str) -> Any:
    try:
        return TYPESTORE.deserialize_cdr(payload, typename)
    except Exception as exc:  # rosbags raises struct.error, IndexError, ValueError, ...
        raise DecodeError(f"not a valid {typename}: {type(exc).__name__}: {exc}") from exc


# --- per-type conversions -----------------------------------------------------------------------

def scan_to_ros(scan: Scan):
    n = len(scan.ranges)
    return _T["sensor_msgs/msg/LaserScan"](
        header=_header(scan.stamp, scan.frame_id),
        angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_min + scan.angle_increment * (n - 1)),
        angle_increment=float(scan.angle_increment),
        time_increment=0.0,
        scan_time=float(scan.scan_time),
        range_min=float(scan.range_min),
        range_max=float(scan.range_max),
        ranges=np.asarray(scan.ranges, dtype=np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


def scan_from_ros(m) -> Scan:
    return Scan(_seconds(m.header.stamp), float(m.angle_min), float(m.angle_increment), float(m.range_min),
                float(m.range_max), m.ranges, m.header.frame_id, float(m.scan_time))


def image_to_ros(image: Image):
    pixels = np.ascontiguousarray(image.pixels, dtype=np.uint8)
    h, w = pixels.shape[:2]
    return _T["sensor_msgs/msg/Image"](
        header=_header(image.stamp, image.frame_id), height=h, width=w, encoding="bgr8",
        is_bigendian=0, step=w * 3, data=pixels.reshape(-1),
    )


def image_from_ros(m) -> Image:
    if m.encoding not in ("bgr8", "rgb8"):
        raise DecodeError(f"image encoding {m.encoding!r} is not supported (bgr8 or rgb8)")
    h, w, step = int(m.height), int(m.width), int(m.step)
    if step < w * 3 or len(m.data) != h * step:
        raise DecodeError(f"image data is {len(m.data)} bytes, expected {h}x{step} for {w}x{h} bgr8")
    pixels = np.asarray(m.data).reshape(h, step)[:, : w * 3].reshape(h, w, 3)
    if m.encoding == "rgb8":
        pixels = pixels[..., ::-1]
    return Image(_seconds(m.header.stamp), pixels, m.header.frame_id)


def odometry_to_ros(odom: Odometry):
    T = _T
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(odom.x), y=float(odom.y), z=0.0),
                                         orientation=_quat_from_yaw(odom.yaw)),
        covariance=np.asarray(odom.covariance, dtype=np.float64).reshape(36),
    )
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=float(odom.speed), y=0.0, z=0.0),
                                           angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(odom.yaw_rate))),
        covariance=np.zeros(36, dtype=np.float64),
    )
    return T["nav_msgs/msg/Odometry"](header=_header(odom.stamp, odom.frame_id), child_frame_id=odom.child_frame_id,
                                      pose=pose, twist=twist)


def odometry_from_ros(m) -> Odometry:
    p = m.pose.pose
    return Odometry(_seconds(m.header.stamp), float(p.position.x), float(p.position.y), yaw_from_quaternion(p.orientation),
                    float(m.twist.twist.linear.x), float(m.twist.twist.angular.z), m.header.frame_id, m.child_frame_id,
                    np.asarray(m.pose.covariance))


def drive_to_ros(d: Drive):
    drive = _T["ackermann_msgs/msg/AckermannDrive"](
        steering_angle=float(d.steering_angle), steering_angle_velocity=float(d.steering_angle_velocity),
        speed=float(d.speed), acceleration=float(d.acceleration), jerk=float(d.jerk))
    return _T["ackermann_msgs/msg/AckermannDriveStamped"](header=_header(d.stamp, d.frame_id), drive=drive)


def drive_from_ros(m) -> Drive:
    d = m.drive
    return Drive(_seconds(m.header.stamp), float(d.speed), float(d.steering_angle), float(d.steering_angle_velocity),
                 float(d.acceleration), float(d.jerk), m.header.frame_id)


def pose_list_to_ros(p: PoseList):
    T = _T
    poses = [T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                         orientation=_quat_from_yaw(yaw)) for x, y, yaw in p.poses]
    return T["geometry_msgs/msg/PoseArray"](header=_header(p.stamp, p.frame_id), poses=poses)


def pose_list_from_ros(m) -> PoseList:
    return PoseList(_seconds(m.header.stamp),
                    [(float(q.position.x), float(q.position.y), yaw_from_quaternion(q.orientation)) for q in m.poses],
                    m.header.frame_id)


def clock_to_ros(t: float):
    return _T["rosgraph_msgs/msg/Clock"](clock=_time(t))


def clock_from_ros(m) -> float:
    return _seconds(m.clock)


@dataclass(frozen=True)
class Codec:
    """Bytes <-> plain value for one ROS 2 message type."""

    typename: str
    to_ros: Callable[[Any], Any]
    from_ros: Callable[[Any], Any]

    def encode(self, value: Any) -> bytes:
        return serialize(self.to_ros(value), self.typename)

    def decode(self, payload: bytes | memoryview) -> Any:
        msg = deserialize(payload, self.typename)
        try:
            value = self.from_ros(msg)
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError(f"cannot convert {self.typename}: {type(exc).__name__}: {exc}") from exc
        _check_finite(value, self.typename)
        return value


def _check_finite(value: Any, typename: str) -> None:
    """Reject NaN/inf where a number must be finite (ranges may legitimately be inf)."""
    numbers = []
    if isinstance(value, Odometry):
        numbers = [value.x, value.y, value.yaw, value.speed, value.yaw_rate]
    elif isinstance(value, Drive):
        numbers = [value.speed, value.steering_angle]
    elif isinstance(value, Scan):
        numbers = [value.angle_min, value.angle_increment]
    elif isinstance(value, PoseList):
        numbers = [c for pose in value.poses for c in pose]
    if not all(math.isfinite(v) for v in numbers):
        raise DecodeError(f"{typename} carries a non-finite value")


SCAN = Codec("sensor_msgs/msg/LaserScan", scan_to_ros, scan_from_ros)
IMAGE = Codec("sensor_msgs/msg/Image", image_to_ros, image_from_ros)
ODOMETRY = Codec("nav_msgs/msg/Odometry", odometry_to_ros, odometry_from_ros)
DRIVE = Codec("ackermann_msgs/msg/AckermannDriveStamped", drive_to_ros, drive_from_ros)
POSE_ARRAY = Codec("geometry_msgs/msg/PoseArray", pose_list_to_ros, pose_list_from_ros)
CLOCK = Codec("rosgraph_msgs/msg/Clock", clock_to_ros, clock_from_ros)
