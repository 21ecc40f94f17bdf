"""ROS 2 CDR encoding and decoding of the car's messages, through rosbags' type store.

rosbags is an independent, maintained implementation of ROS 2 serialization that needs no ROS
install; we only add the ackermann_msgs definitions it does not ship. Every decoder here turns any
malformed payload into :class:`DecodeError`, so the I/O layer can drop and count it. The messages
of the sensor stream (scan, image, odometry, drive, clock) are encoded by hand, hundreds a
simulated second; rosbags stays their reference (tests/test_cdr.py) and every other's encoder.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridges.types import Drive, Image, Odometry, Pose, PoseList, Scan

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


def _sec_nanosec(t: float) -> tuple[int, int]:
    sec = math.floor(t)
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return int(sec), nsec


def _time(t: float):
    sec, nsec = _sec_nanosec(t)
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _header(stamp: float, frame_id: str):
    return _T["std_msgs/msg/Header"](stamp=_time(stamp), frame_id=frame_id)


def _seconds_of(sec: int, nanosec: int) -> float:
    return sec + nanosec * 1e-9


def _seconds(t) -> float:
    return _seconds_of(t.sec, t.nanosec)


def _quat_from_yaw(yaw: float):
    return _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def yaw_from_quaternion(q) -> float:
    return _yaw_of(q.x, q.y, q.z, q.w)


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


class _Writer:
    """Little-endian CDR, as rosbags writes it: each field aligned to its own size, counted from
    after the 4-byte encapsulation header."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def align(self, size: int) -> None:
        self.buf += b"\0" * (-(len(self.buf) - 4) % size)

    def pack(self, fmt: struct.Struct, align: int, *values) -> None:
        self.align(align)
        self.buf += fmt.pack(*values)

    def string(self, text: str) -> None:
        raw = text.encode() + b"\0"
        self.pack(_U32, 4, len(raw))
        self.buf += raw

    def header(self, stamp: float, frame_id: str) -> None:
        self.pack(_TIME, 4, *_sec_nanosec(stamp))
        self.string(frame_id)

    def array(self, values: np.ndarray, dtype: str) -> None:
        """A sequence: its length, then the elements (the length's 4-byte alignment suits float32)."""
        data = np.ascontiguousarray(values, dtype=dtype)
        self.pack(_U32, 4, data.size)
        self.align(data.itemsize)
        self.buf += data.tobytes()


_U32, _TIME = struct.Struct("<I"), struct.Struct("<iI")
_SCAN_FLOATS, _DRIVE_FLOATS = struct.Struct("<7f"), struct.Struct("<5f")
_POSE, _TWIST = struct.Struct("<7d"), struct.Struct("<6d")
_NO_COVARIANCE = bytes(36 * 8)
_F8 = np.dtype("<f8")

# The sensor stream's codecs write their bytes by hand: through rosbags' message objects a
# payload costs the simulator 2-3x the time (bench/codecs.py; more with cold caches in a run),
# and a 760 kB frame goes into a fresh bytearray that bytes() then copies again, up to 0.6 ms
# when the pages are new. tests/test_cdr.py checks each against rosbags' bytes, paddings included.


def image_parts(image: Image) -> tuple[bytearray, np.ndarray]:
    """A frame's CDR in two parts: every byte before the pixels, and the pixels (contiguous bgr8),
    which follow them as they are; so a writer can put both into a buffer of its own."""
    pixels = np.ascontiguousarray(image.pixels, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"a bgr8 frame is (height, width, 3), not {pixels.shape}")
    h, w = pixels.shape[:2]
    out = _Writer()
    out.header(image.stamp, image.frame_id)
    out.pack(_U32, 4, h)
    out.pack(_U32, 4, w)
    out.string("bgr8")
    out.buf.append(0)  # is_bigendian
    out.pack(_U32, 4, w * 3)  # step
    out.pack(_U32, 4, pixels.nbytes)
    return out.buf, pixels


def encode_image(image: Image) -> bytes:
    head, pixels = image_parts(image)
    return b"".join((head, pixels.data))


def encode_scan(scan: Scan) -> bytes:
    n = len(scan.ranges)
    out = _Writer()
    out.header(scan.stamp, scan.frame_id)
    out.pack(_SCAN_FLOATS, 4, scan.angle_min, scan.angle_min + scan.angle_increment * (n - 1), scan.angle_increment,
             0.0, scan.scan_time, scan.range_min, scan.range_max)
    out.array(scan.ranges, "<f4")
    out.pack(_U32, 4, 0)  # no intensities
    return bytes(out.buf)


def _odometry_frames(frame_id: str, child_frame_id: str) -> bytes:
    """The bytes between an odometry's stamp and its pose: both frame names and the padding to
    the pose's 8-byte alignment (they depend on the names alone, as the stamp is 8 bytes)."""
    key = (frame_id, child_frame_id)
    mid = _ODOM_FRAMES.get(key)
    if mid is None:
        out = _Writer()
        out.header(0.0, frame_id)
        out.string(child_frame_id)
        out.align(8)
        mid = _ODOM_FRAMES[key] = bytes(out.buf[12:])
    return mid


_ODOM_FRAMES: dict[tuple[str, str], bytes] = {}


def encode_odometry(odom: Odometry) -> bytes:
    # The simulator sends 90 of these a second: the layout's fixed parts come from a cache, and
    # the message is one join (what _Writer writes, byte for byte; tests/test_cdr.py checks it).
    cov = odom.covariance
    cov = cov.tobytes() if isinstance(cov, np.ndarray) and cov.dtype == _F8 and cov.size == 36 and \
        cov.flags.c_contiguous else np.asarray(cov, dtype="<f8").reshape(36).tobytes()
    return b"".join((b"\x00\x01\x00\x00", _TIME.pack(*_sec_nanosec(odom.stamp)),
                     _odometry_frames(odom.frame_id, odom.child_frame_id),
                     _POSE.pack(odom.x, odom.y, 0.0, 0.0, 0.0, math.sin(odom.yaw / 2), math.cos(odom.yaw / 2)), cov,
                     _TWIST.pack(odom.speed, 0.0, 0.0, 0.0, 0.0, odom.yaw_rate), _NO_COVARIANCE))


def encode_drive(d: Drive) -> bytes:
    # Once a tick from the service: the frame name and its padding from a cache, one join
    # (what _Writer writes, byte for byte; tests/test_cdr.py checks it against rosbags).
    mid = _DRIVE_FRAMES.get(d.frame_id)
    if mid is None:
        out = _Writer()
        out.header(0.0, d.frame_id)
        out.align(4)
        mid = _DRIVE_FRAMES[d.frame_id] = bytes(out.buf[12:])
    return b"".join((b"\x00\x01\x00\x00", _TIME.pack(*_sec_nanosec(d.stamp)), mid,
                     _DRIVE_FLOATS.pack(d.steering_angle, d.steering_angle_velocity, d.speed, d.acceleration,
                                        d.jerk)))


_DRIVE_FRAMES: dict[str, bytes] = {}


def encode_clock(t: float) -> bytes:
    return b"\x00\x01\x00\x00" + _TIME.pack(*_sec_nanosec(t))


# The sensor stream's decoders read their values by hand too: through rosbags' message objects an
# odometry sample cost the service 58 us, a scan 33, a frame 84 (each several a tick, on the Zenoh
# receive thread; bench/codecs.py). Each reads only the exact layout rosbags writes (little-endian,
# every field in place, nothing after the last) and returns None for anything else, which then goes
# through rosbags as before: the same value or the same DecodeError, whatever the payload
# (tests/test_cdr.py compares both routes on rosbags' bytes and on fuzzed, truncated, flipped ones).

_CDR_LE = b"\x00\x01\x00\x00"
_U32X2 = struct.Struct("<II")


def _string_at(buf: bytes | memoryview, pos: int) -> tuple[str, int]:
    """A CDR string at ``pos`` (aligned to 4 first): its text and the position after it."""
    pos += -(pos - 4) % 4
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    if n < 1 or end > len(buf) or buf[end - 1] != 0:
        raise ValueError("not a CDR string")
    return bytes(buf[pos:end - 1]).decode(), end


def _header_at(buf: bytes | memoryview) -> tuple[float, str, int]:
    if buf[:4] != _CDR_LE:
        raise ValueError("not little-endian CDR")
    sec, nanosec = _TIME.unpack_from(buf, 4)
    frame_id, pos = _string_at(buf, 12)
    return _seconds_of(sec, nanosec), frame_id, pos


def _odometry_names(buf: bytes | memoryview) -> tuple[str, str, int]:
    """Both frame names of an odometry and where its pose starts; the bytes from the header's
    name to the pose depend on the names alone, so a stream's few layouts are read once
    (:data:`_ODOM_NAMES`) and the next samples only compare their bytes."""
    if type(buf) is bytes:
        (n,) = _U32.unpack_from(buf, 12)
        pos = 16 + n
        pos += -(pos - 4) % 4
        (n,) = _U32.unpack_from(buf, pos)
        pos += 4 + n
        pos += -(pos - 4) % 8
        known = _ODOM_NAMES.get(buf[12:pos])
        if known is not None:
            return known
    _, frame_id, pos = _header_at(buf)
    child, pos = _string_at(buf, pos)
    pos += -(pos - 4) % 8
    if type(buf) is bytes:
        if len(_ODOM_NAMES) >= 64:  # a stream has one layout; bounded all the same
            _ODOM_NAMES.clear()
        _ODOM_NAMES[buf[12:pos]] = (frame_id, child, pos)
    return frame_id, child, pos


_ODOM_NAMES: dict[bytes, tuple[str, str, int]] = {}
#: pose (7 doubles), its covariance skipped, twist (6 doubles): one unpack
_POSE_TWIST = struct.Struct("<7d288x6d")


def decode_odometry(buf: bytes | memoryview) -> Odometry | None:
    try:
        if buf[:4] != _CDR_LE:
            return None
        frame_id, child, pos = _odometry_names(buf)
        if pos + 680 != len(buf):
            return None
        x, y, _, qx, qy, qz, qw, speed, _, _, _, _, yaw_rate = _POSE_TWIST.unpack_from(buf, pos)
        covariance = np.frombuffer(buf, _F8, 36, pos + 56)
        stamp = _seconds_of(*_TIME.unpack_from(buf, 4))
    except (ValueError, struct.error, IndexError, UnicodeDecodeError):
        return None
    return Odometry(stamp, x, y, _yaw_of(qx, qy, qz, qw), speed, yaw_rate, frame_id, child,
                    covariance)


def decode_scan(buf: bytes | memoryview) -> Scan | None:
    try:
        stamp, frame_id, pos = _header_at(buf)
        pos += -(pos - 4) % 4
        angle_min, _, angle_increment, _, scan_time, range_min, range_max = _SCAN_FLOATS.unpack_from(buf, pos)
        (n,) = _U32.unpack_from(buf, pos + 28)
        ranges = np.frombuffer(buf, "<f4", n, pos + 32)
        pos += 32 + 4 * n
        (k,) = _U32.unpack_from(buf, pos)
    except (ValueError, struct.error, IndexError, UnicodeDecodeError):
        return None
    if pos + 4 + 4 * k != len(buf):
        return None
    return Scan(stamp, angle_min, angle_increment, range_min, range_max, ranges, frame_id, scan_time)


def decode_drive(buf: bytes | memoryview) -> Drive | None:
    """The simulator decodes one a tick on its receive thread (rosbags' route: 15 us, this 4)."""
    try:
        stamp, frame_id, pos = _header_at(buf)
        pos += -(pos - 4) % 4
        steer, steer_velocity, speed, acceleration, jerk = _DRIVE_FLOATS.unpack_from(buf, pos)
    except (ValueError, struct.error, IndexError, UnicodeDecodeError):
        return None
    if pos + 20 != len(buf):
        return None
    return Drive(stamp, speed, steer, steer_velocity, acceleration, jerk, frame_id)


def decode_clock(buf: bytes | memoryview) -> float | None:
    if len(buf) != 12 or buf[:4] != _CDR_LE:
        return None
    return _seconds_of(*_TIME.unpack_from(buf, 4))


def decode_image(buf: bytes | memoryview) -> Image | None:
    """Through :func:`image_from_ros`, on the fields read by hand (its checks and conversions; an
    error there is left to rosbags' route, which says it as it always did)."""
    try:
        _, frame_id, pos = _header_at(buf)
        pos += -(pos - 4) % 4
        height, width = _U32X2.unpack_from(buf, pos)
        encoding, pos = _string_at(buf, pos + 8)
        is_bigendian = buf[pos]
        pos += 1 + (-(pos + 1 - 4) % 4)
        step, n = _U32X2.unpack_from(buf, pos)
        data = np.frombuffer(buf, np.uint8, n, pos + 8)
        if pos + 8 + n != len(buf):
            return None
        if encoding == "bgr8" and step == width * 3 and n == height * step:
            # what image_from_ros makes of an unpadded bgr8 frame (a camera's and the simulator's):
            # a view on the payload, its checks passed; without the message objects it reads
            return Image(_seconds_of(*_TIME.unpack_from(buf, 4)), data.reshape(height, width, 3), frame_id)
        stamp = _StampFields(*_TIME.unpack_from(buf, 4))
        return image_from_ros(_ImageFields(_HeaderFields(stamp, frame_id), height, width, encoding, is_bigendian,
                                           step, data))
    except Exception:  # noqa: BLE001 - rosbags' route decides what the error is
        return None


@dataclass(slots=True)
class _StampFields:
    sec: int
    nanosec: int


@dataclass(slots=True)
class _HeaderFields:
    stamp: _StampFields
    frame_id: str


@dataclass(slots=True)
class _ImageFields:
    """What :func:`image_from_ros` reads of a rosbags ``sensor_msgs/msg/Image``."""

    header: _HeaderFields
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: np.ndarray


# Encodings a car's camera driver may publish (the ZED wrapper publishes bgra8) -> channels.
# bgr8 stays a zero-copy view on the payload; others need one copy to become contiguous BGR.
_IMAGE_ENCODINGS = {"bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}
_TO_BGR = {"rgb8": cv2.COLOR_RGB2BGR, "bgra8": cv2.COLOR_BGRA2BGR, "rgba8": cv2.COLOR_RGBA2BGR}


def image_from_ros(m) -> Image:
    enc = m.encoding.lower()
    channels = _IMAGE_ENCODINGS.get(enc)
    if channels is None:
        raise DecodeError(f"image encoding {m.encoding!r} is not supported (bgr8, rgb8, bgra8, rgba8)")
    h, w, step = int(m.height), int(m.width), int(m.step)
    if step < w * channels or len(m.data) != h * step:
        raise DecodeError(f"image data is {len(m.data)} bytes, expected {h}x{step} for {w}x{h} {enc}")
    rows = np.asarray(m.data).reshape(h, step)
    pixels = rows[:, : w * channels].reshape(h, w, channels)
    if enc == "bgr8":
        if step != w * 3:  # padded rows: make it contiguous once, skills expect C order
            pixels = np.ascontiguousarray(pixels)
    else:  # OpenCV converts 40x faster than a numpy channel shuffle + copy (25 us vs 1 ms at 672x376)
        pixels = cv2.cvtColor(pixels if step == w * channels else np.ascontiguousarray(pixels), _TO_BGR[enc])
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


def _pose_to_ros(x: float, y: float, yaw: float):
    T = _T
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                       orientation=_quat_from_yaw(yaw))


def pose_stamped_to_ros(p: Pose):
    return _T["geometry_msgs/msg/PoseStamped"](header=_header(p.stamp, p.frame_id), pose=_pose_to_ros(p.x, p.y, p.yaw))


def pose_stamped_from_ros(m) -> Pose:
    q = m.pose
    return Pose(_seconds(m.header.stamp), float(q.position.x), float(q.position.y), yaw_from_quaternion(q.orientation),
                m.header.frame_id)


def pose_cov_to_ros(p: Pose):
    cov = np.zeros(36) if p.covariance is None else np.asarray(p.covariance, dtype=np.float64).reshape(36)
    pwc = _T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose_to_ros(p.x, p.y, p.yaw), covariance=cov)
    return _T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=_header(p.stamp, p.frame_id), pose=pwc)


def pose_cov_from_ros(m) -> Pose:
    q = m.pose.pose
    return Pose(_seconds(m.header.stamp), float(q.position.x), float(q.position.y), yaw_from_quaternion(q.orientation),
                m.header.frame_id, np.asarray(m.pose.covariance))


def _scalar(typename: str, kind: type):
    def to_ros(value):
        return _T[typename](data=kind(value))

    def from_ros(m):
        return kind(m.data)

    return to_ros, from_ros


@dataclass(frozen=True)
class Codec:
    """Bytes <-> plain value for one ROS 2 message type."""

    typename: str
    to_ros: Callable[[Any], Any]
    from_ros: Callable[[Any], Any]
    encoder: Callable[[Any], bytes] | None = None  # a faster route to the same bytes
    decoder: Callable[[bytes | memoryview], Any] | None = None  # a faster route to the same value, or None

    def encode(self, value: Any) -> bytes:
        if self.encoder is not None:
            return self.encoder(value)
        return serialize(self.to_ros(value), self.typename)

    def decode(self, payload: bytes | memoryview) -> Any:
        if self.decoder is not None:
            value = self.decoder(payload)
            if value is not None:
                _check_finite(value, self.typename)
                return value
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
    kind = type(value)
    # The sensor stream's values first, by one sum: finite numbers sum to a finite one unless it
    # overflows, and a NaN or an infinity makes the sum one; only a sum that is not finite is
    # looked at number by number.
    if kind is Odometry:
        if math.isfinite(value.x + value.y + value.yaw + value.speed + value.yaw_rate):
            return
    elif kind is Scan:
        if math.isfinite(value.angle_min + value.angle_increment):
            return
    elif kind is Image or kind is float:
        return
    numbers = []
    if isinstance(value, Odometry):
        numbers = [value.x, value.y, value.yaw, value.speed, value.yaw_rate]
    elif isinstance(value, Drive):
        numbers = [value.speed, value.steering_angle]
    elif isinstance(value, Scan):
        numbers = [value.angle_min, value.angle_increment]
    elif isinstance(value, PoseList):
        numbers = [c for pose in value.poses for c in pose]
    elif isinstance(value, Pose):
        numbers = [value.x, value.y, value.yaw]
    if not all(math.isfinite(v) for v in numbers):
        raise DecodeError(f"{typename} carries a non-finite value")


SCAN = Codec("sensor_msgs/msg/LaserScan", scan_to_ros, scan_from_ros, encode_scan, decode_scan)
IMAGE = Codec("sensor_msgs/msg/Image", image_to_ros, image_from_ros, encode_image, decode_image)
ODOMETRY = Codec("nav_msgs/msg/Odometry", odometry_to_ros, odometry_from_ros, encode_odometry, decode_odometry)
DRIVE = Codec("ackermann_msgs/msg/AckermannDriveStamped", drive_to_ros, drive_from_ros, encode_drive, decode_drive)
POSE_ARRAY = Codec("geometry_msgs/msg/PoseArray", pose_list_to_ros, pose_list_from_ros)
CLOCK = Codec("rosgraph_msgs/msg/Clock", clock_to_ros, clock_from_ros, encode_clock, decode_clock)
POSE_STAMPED = Codec("geometry_msgs/msg/PoseStamped", pose_stamped_to_ros, pose_stamped_from_ros)
POSE_COV = Codec("geometry_msgs/msg/PoseWithCovarianceStamped", pose_cov_to_ros, pose_cov_from_ros)
STRING = Codec("std_msgs/msg/String", *_scalar("std_msgs/msg/String", str))
FLOAT32 = Codec("std_msgs/msg/Float32", *_scalar("std_msgs/msg/Float32", float))
BOOL = Codec("std_msgs/msg/Bool", *_scalar("std_msgs/msg/Bool", bool))

CODECS: dict[str, Codec] = {c.typename: c for c in (SCAN, IMAGE, ODOMETRY, DRIVE, POSE_ARRAY, CLOCK, POSE_STAMPED,
                                                     POSE_COV, STRING, FLOAT32, BOOL)}
"""Every codec by ROS type name (``sensor_msgs/msg/LaserScan``)."""


def codec_for(typename: str) -> Codec:
    """The codec of a ROS type name, with the list of known ones when there is none."""
    try:
        return CODECS[typename]
    except KeyError:
        raise KeyError(f"no codec for {typename!r}; known: {', '.join(sorted(CODECS))}") from None


def dds_typename(typename: str) -> str:
    """``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_``, the name on DDS and rmw_zenoh."""
    pkg, kind, name = _split_typename(typename)
    return f"{pkg}::{kind}::dds_::{name}_"


def _split_typename(typename: str) -> tuple[str, str, str]:
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS type name (pkg/msg/Name): {typename!r}")
    return parts[0], parts[1], parts[2]


def type_hash(typename: str) -> str:
    """The RIHS01 type hash (REP 2016) rmw_zenoh puts in keys on Iron and later."""
    return TYPESTORE.hash_rihs01(typename)
