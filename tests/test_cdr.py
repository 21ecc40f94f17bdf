"""CDR codecs against rosbags' own messages, and fuzzing: only DecodeError may come out of decode."""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridges import cdr
from bridges.cdr import DecodeError
from bridges.types import Drive, Image, Odometry, Pose, PoseList, Scan

# An independent type store: the codecs' bytes must equal what rosbags writes for messages built
# here from rosbags' classes, not from bridges.cdr's helpers.
_ACK = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\n"
    "float32 speed\nfloat32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n",
}
STORE = get_typestore(Stores.ROS2_HUMBLE)
for _name, _text in _ACK.items():
    STORE.register(get_types_from_msg(_text, _name))
T = STORE.types

STAMP = 1234.25  # exact in binary, so sec/nanosec round-trip exactly
YAW = 0.75


def _time():
    return T["builtin_interfaces/msg/Time"](sec=1234, nanosec=250_000_000)


def _header(frame):
    return T["std_msgs/msg/Header"](stamp=_time(), frame_id=frame)


def _pose(x, y, yaw):
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def ros_bytes(msg, typename):
    return bytes(STORE.serialize_cdr(msg, typename))


RANGES = np.linspace(0.5, 9.5, 19).astype(np.float32)
RANGES[3] = np.inf
PIXELS = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
COV = np.arange(36, dtype=np.float64)


def case_scan():
    msg = T["sensor_msgs/msg/LaserScan"](
        header=_header("laser"), angle_min=-2.25, angle_max=2.25, angle_increment=0.25, time_increment=0.0,
        scan_time=0.03125, range_min=0.125, range_max=30.0, ranges=RANGES, intensities=np.zeros(0, np.float32))
    return cdr.SCAN, msg, Scan(STAMP, -2.25, 0.25, 0.125, 30.0, RANGES, "laser", 0.03125)


def case_image():
    msg = T["sensor_msgs/msg/Image"](header=_header("zed"), height=4, width=5, encoding="bgr8", is_bigendian=0,
                                      step=15, data=PIXELS.reshape(-1))
    return cdr.IMAGE, msg, Image(STAMP, PIXELS, "zed")


def case_odometry():
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=1.5, y=0.0, z=0.0),
                                           angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=-0.5)),
        covariance=np.zeros(36))
    msg = T["nav_msgs/msg/Odometry"](
        header=_header("odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(3.0, -4.0, YAW), covariance=COV), twist=twist)
    return cdr.ODOMETRY, msg, Odometry(STAMP, 3.0, -4.0, YAW, 1.5, -0.5, "odom", "base_link", COV)


def case_drive():
    drive = T["ackermann_msgs/msg/AckermannDrive"](steering_angle=0.25, steering_angle_velocity=0.0, speed=2.5,
                                                    acceleration=0.0, jerk=0.0)
    msg = T["ackermann_msgs/msg/AckermannDriveStamped"](header=_header("base_link"), drive=drive)
    return cdr.DRIVE, msg, Drive(STAMP, 2.5, 0.25)


def case_pose_array():
    poses = [(1.0, 2.0, 0.5), (-3.0, 4.0, -1.0)]
    msg = T["geometry_msgs/msg/PoseArray"](header=_header("map"), poses=[_pose(*p) for p in poses])
    return cdr.POSE_ARRAY, msg, PoseList(STAMP, poses, "map")


def case_clock():
    return cdr.CLOCK, T["rosgraph_msgs/msg/Clock"](clock=_time()), STAMP


def case_pose_stamped():
    msg = T["geometry_msgs/msg/PoseStamped"](header=_header("map"), pose=_pose(5.0, 6.0, YAW))
    return cdr.POSE_STAMPED, msg, Pose(STAMP, 5.0, 6.0, YAW, "map")


def case_pose_cov():
    msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=_header("map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(5.0, 6.0, YAW), covariance=COV))
    return cdr.POSE_COV, msg, Pose(STAMP, 5.0, 6.0, YAW, "map", COV)


def case_string():
    return cdr.STRING, T["std_msgs/msg/String"](data="stop sign ahead"), "stop sign ahead"


def case_float32():
    return cdr.FLOAT32, T["std_msgs/msg/Float32"](data=0.375), 0.375


def case_bool():
    return cdr.BOOL, T["std_msgs/msg/Bool"](data=True), True


CASES = [case_scan, case_image, case_odometry, case_drive, case_pose_array, case_clock, case_pose_stamped,
         case_pose_cov, case_string, case_float32, case_bool]
IDS = [c.__name__[5:] for c in CASES]


def assert_same(a, b):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    elif isinstance(a, float):
        assert a == pytest.approx(b, abs=1e-12)
    elif hasattr(a, "__slots__") and not isinstance(a, str | bool):
        assert type(a) is type(b)
        for name in a.__slots__:
            assert_same(getattr(a, name), getattr(b, name))
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert a == b


def test_every_codec_is_tested():
    assert {c()[0].typename for c in CASES} == set(cdr.CODECS)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_encode_equals_rosbags_bytes(case):
    codec, msg, value = case()
    expected = ros_bytes(msg, codec.typename)
    assert expected[:4] == b"\x00\x01\x00\x00"
    assert codec.encode(value) == expected


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_decode_rosbags_bytes(case):
    codec, msg, value = case()
    assert_same(codec.decode(ros_bytes(msg, codec.typename)), value)


def test_bgr8_image_is_a_view_not_a_copy():
    codec, msg, _ = case_image()
    payload = ros_bytes(msg, codec.typename)
    pixels = codec.decode(payload).pixels
    assert pixels.shape == (4, 5, 3) and pixels.flags.c_contiguous
    assert not pixels.flags.owndata and not pixels.flags.writeable  # a read-only view on the payload


@pytest.mark.parametrize("frame_id", ["", "z", "ze", "zed", "zed_", "zed_left_camera_optical_frame"])
@pytest.mark.parametrize("shape", [(4, 5), (1, 1), (3, 7), (376, 672)])
def test_image_encoder_writes_rosbags_bytes(frame_id, shape):
    """The hand-written image encoder against rosbags for every padding of the two strings."""
    pixels = np.random.default_rng(sum(shape)).integers(0, 256, (*shape, 3), dtype=np.uint8)
    for stamp, (sec, nsec) in [(STAMP, (1234, 250_000_000)), (0.0, (0, 0)), (12.999_999_999_7, (13, 0)),
                               (67.123456789, (67, 123456789))]:
        msg = T["sensor_msgs/msg/Image"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                            frame_id=frame_id),
            height=shape[0], width=shape[1], encoding="bgr8", is_bigendian=0, step=shape[1] * 3,
            data=pixels.reshape(-1))
        assert cdr.IMAGE.encode(Image(stamp, pixels, frame_id)) == ros_bytes(msg, "sensor_msgs/msg/Image")
    # A strided view (every other column) encodes its pixels, not its buffer.
    wide = np.random.default_rng(1).integers(0, 256, (shape[0], 2 * shape[1], 3), dtype=np.uint8)
    view = wide[:, ::2]
    assert cdr.IMAGE.decode(cdr.IMAGE.encode(Image(STAMP, view, frame_id))).pixels.tolist() == view.tolist()


@pytest.mark.parametrize("frame_id", ["", "l", "la", "las", "lase", "laser_frame"])
def test_hand_written_encoders_write_rosbags_bytes(frame_id):
    """Every codec with its own encoder against rosbags serializing its message object, for every
    padding the strings leave before the fields that follow them."""
    rng = np.random.default_rng(len(frame_id))
    for k in range(20):
        stamp = float(rng.uniform(0, 2e4)) if k else 0.0
        ranges = rng.uniform(0.05, 12.0, int(rng.integers(1, 1082))).astype(np.float32)
        ranges[rng.random(ranges.size) < 0.1] = np.inf
        values = [
            (cdr.SCAN, Scan(stamp, float(rng.uniform(-3, 0)), float(rng.uniform(1e-3, 1e-2)), 0.06, 10.0, ranges,
                            frame_id, float(rng.uniform(0, 0.1)))),
            (cdr.ODOMETRY, Odometry(stamp, *rng.normal(0, 30, 2), float(rng.uniform(-4, 4)), *rng.normal(0, 2, 2),
                                    frame_id, frame_id[::-1] + "x" * k, rng.normal(0, 1, 36))),
            (cdr.DRIVE, Drive(stamp, *rng.normal(0, 2, 5), frame_id)),
            (cdr.CLOCK, stamp),
        ]
        for codec, value in values:
            assert codec.encoder is not None
            assert codec.encode(value) == cdr.serialize(codec.to_ros(value), codec.typename), (codec.typename, k)


def test_image_encoder_rejects_what_is_not_bgr8():
    with pytest.raises(ValueError, match=r"\(height, width, 3\)"):
        cdr.IMAGE.encode(Image(STAMP, np.zeros((4, 5), np.uint8)))


@pytest.mark.parametrize("encoding,channels", [("rgb8", 3), ("bgra8", 4), ("rgba8", 4)])
def test_other_colour_encodings_become_bgr(encoding, channels):
    bgr = PIXELS
    src = {"rgb8": bgr[..., ::-1], "bgra8": np.dstack([bgr, np.full(bgr.shape[:2], 255, np.uint8)]),
           "rgba8": np.dstack([bgr[..., ::-1], np.full(bgr.shape[:2], 255, np.uint8)])}[encoding]
    msg = T["sensor_msgs/msg/Image"](header=_header("zed"), height=4, width=5, encoding=encoding, is_bigendian=0,
                                      step=5 * channels, data=np.ascontiguousarray(src).reshape(-1))
    out = cdr.IMAGE.decode(ros_bytes(msg, "sensor_msgs/msg/Image")).pixels
    np.testing.assert_array_equal(out, bgr)
    assert out.flags.c_contiguous


def test_padded_image_rows():
    rows = np.zeros((4, 16), np.uint8)
    rows[:, :15] = PIXELS.reshape(4, 15)
    msg = T["sensor_msgs/msg/Image"](header=_header("zed"), height=4, width=5, encoding="bgr8", is_bigendian=0,
                                      step=16, data=rows.reshape(-1))
    np.testing.assert_array_equal(cdr.IMAGE.decode(ros_bytes(msg, "sensor_msgs/msg/Image")).pixels, PIXELS)


@pytest.mark.parametrize("encoding,step,size,reason", [
    ("mono16", 10, 40, "not supported"), ("bgr8", 14, 56, "expected"), ("bgr8", 15, 59, "expected")])
def test_bad_images_are_decode_errors(encoding, step, size, reason):
    msg = T["sensor_msgs/msg/Image"](header=_header("zed"), height=4, width=5, encoding=encoding, is_bigendian=0,
                                      step=step, data=np.zeros(size, np.uint8))
    with pytest.raises(DecodeError, match=reason):
        cdr.IMAGE.decode(ros_bytes(msg, "sensor_msgs/msg/Image"))


def test_non_finite_pose_is_a_decode_error():
    codec, msg, _ = case_odometry()
    msg.pose.pose.position.x = float("nan")
    with pytest.raises(DecodeError, match="non-finite"):
        codec.decode(ros_bytes(msg, codec.typename))


def test_type_names_and_hashes():
    assert cdr.dds_typename("sensor_msgs/msg/LaserScan") == "sensor_msgs::msg::dds_::LaserScan_"
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        cdr.dds_typename("LaserScan")
    with pytest.raises(KeyError, match="known"):
        cdr.codec_for("sensor_msgs/msg/Imu")


# --- fuzzing: any bytes in, a value or DecodeError out ------------------------------------------

VALID = {c()[0].typename: ros_bytes(c()[1], c()[0].typename) for c in CASES}
CODEC_NAMES = sorted(cdr.CODECS)
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def _only_decode_error(codec, payload):
    """Any outcome but an exception other than DecodeError (which propagates and fails the test)."""
    with contextlib.suppress(DecodeError):
        codec.decode(payload)


@pytest.mark.parametrize("typename", CODEC_NAMES)
@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_random_bytes(typename, data):
    _only_decode_error(cdr.CODECS[typename], data)


@pytest.mark.parametrize("typename", CODEC_NAMES)
@FUZZ
@given(data=st.binary(max_size=64))
def test_fuzz_valid_header_random_body(typename, data):
    _only_decode_error(cdr.CODECS[typename], b"\x00\x01\x00\x00" + data)


@pytest.mark.parametrize("typename", CODEC_NAMES)
def test_every_truncation(typename):
    payload = VALID[typename]
    for n in range(len(payload)):
        _only_decode_error(cdr.CODECS[typename], payload[:n])


@pytest.mark.parametrize("typename", CODEC_NAMES)
def test_every_single_bit_flip(typename):
    payload = bytearray(VALID[typename])
    codec = cdr.CODECS[typename]
    for i in range(len(payload) * 8):
        flipped = bytearray(payload)
        flipped[i // 8] ^= 1 << (i % 8)
        _only_decode_error(codec, bytes(flipped))


@pytest.mark.parametrize("typename", CODEC_NAMES)
@FUZZ
@given(data=st.data())
def test_fuzz_multi_bit_flips(typename, data):
    payload = bytearray(VALID[typename])
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(payload) * 8 - 1))
        payload[i // 8] ^= 1 << (i % 8)
    _only_decode_error(cdr.CODECS[typename], bytes(payload))


def test_decode_error_names_the_type():
    with pytest.raises(DecodeError, match="LaserScan"):
        cdr.SCAN.decode(b"\x00\x01\x00\x00\x01")


# --- the hand-written decoders: the same value or the same DecodeError as rosbags' route ------------

HAND_DECODED = [c for c in (cdr.SCAN, cdr.IMAGE, cdr.ODOMETRY, cdr.CLOCK, cdr.DRIVE) if c.decoder is not None]


def _outcome(codec, payload):
    """("value", fields as exact bytes/reprs) or ("error", message) of decoding ``payload``."""
    try:
        value = codec.decode(payload)
    except DecodeError as exc:
        return "error", str(exc)
    return "value", _exact(value)


def _exact(value):
    if isinstance(value, np.ndarray):
        return value.dtype.str, value.shape, value.flags.writeable, value.tobytes()
    if isinstance(value, float):
        return float.hex(value) if not math.isnan(value) else "nan"
    if hasattr(value, "__slots__") and not isinstance(value, str | bool):
        return type(value).__name__, tuple(_exact(getattr(value, n)) for n in value.__slots__)
    return type(value).__name__, value


def _payloads(codec):
    """Valid messages (frame names of every length mod 4 and 8, a padded image, intensities), each
    truncated at every byte, each with every single bit flipped, and with bytes after the end."""
    out = []
    for frame in ("", "a", "ab", "abc", "laser", "odom_frame"):
        _, msg, _ = next(c() for c in CASES if c()[0] is codec)
        if hasattr(msg, "header"):
            msg.header.frame_id = frame
        if hasattr(msg, "child_frame_id"):
            msg.child_frame_id = frame[::-1] + "x"
        out.append(ros_bytes(msg, codec.typename))
    if codec is cdr.SCAN:
        _, msg, _ = case_scan()
        msg.intensities = np.ones(len(RANGES), np.float32)
        out.append(ros_bytes(msg, codec.typename))
    if codec is cdr.IMAGE:
        padded = np.zeros((4, 17), np.uint8)
        padded[:, :15] = PIXELS.reshape(4, 15)
        for encoding, step, data in (("bgr8", 17, padded.reshape(-1)), ("rgb8", 15, PIXELS.reshape(-1)),
                                     ("mono8", 5, np.zeros(20, np.uint8)), ("bgr8", 15, np.zeros(7, np.uint8))):
            out.append(ros_bytes(T["sensor_msgs/msg/Image"](header=_header("zed"), height=4, width=5, encoding=encoding,
                                                            is_bigendian=0, step=step, data=data), codec.typename))
    valid = list(out)
    for payload in valid[:2]:
        out += [payload[:n] for n in range(len(payload))]
        out += [payload + b"\0", payload + b"\0\0\0\0", b"\x01" + payload[1:], payload[:2] + b"\x01" + payload[3:]]
        for i in range(len(payload) * 8):
            flipped = bytearray(payload)
            flipped[i // 8] ^= 1 << (i % 8)
            out.append(bytes(flipped))
    return valid, out


@pytest.mark.parametrize("codec", HAND_DECODED, ids=[c.typename for c in HAND_DECODED])
def test_hand_decoder_equals_rosbags_route(codec):
    rosbags_route = dataclasses.replace(codec, decoder=None)
    valid, payloads = _payloads(codec)
    assert all(codec.decoder(p) is not None for p in valid if _outcome(rosbags_route, p)[0] == "value")
    taken = 0
    for payload in payloads:
        assert _outcome(codec, payload) == _outcome(rosbags_route, payload), payload
        taken += codec.decoder(payload) is not None
    assert taken > len(valid)  # the flips of values are read by hand, not all sent back to rosbags
