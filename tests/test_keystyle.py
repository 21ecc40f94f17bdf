"""Key styles: rmw_zenoh keys, hashes, attachments and graph tokens, over real Zenoh sessions."""

from __future__ import annotations

import socket
import threading
import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh.ext import Int64, z_deserialize, z_serialize

from bridges import cdr
from bridges.keystyle import (
    HUMBLE_HASH,
    RmwZenohStyle,
    Ros2ddsStyle,
    make_style,
    parse_rmw_attachment,
    rmw_attachment,
)
from bridges.types import Drive

SCAN, ODOM, DRIVE = "sensor_msgs/msg/LaserScan", "nav_msgs/msg/Odometry", "ackermann_msgs/msg/AckermannDriveStamped"
# Published RIHS01 hashes (ROS 2 Iron/Jazzy type descriptions, as rmw_zenoh and ros2 topic info -v show them).
PUBLISHED = {
    SCAN: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    ODOM: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    DRIVE: "RIHS01_48ca7612a08d3bb72744fd98b71b7cf2ea24c6ad50fa4e1aa0bbad963c90d8cf",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}


@pytest.mark.parametrize("typename", sorted(PUBLISHED))
def test_hashes_match_published(typename):
    assert cdr.type_hash(typename) == PUBLISHED[typename]


def test_rmw_zenoh_keys():
    style = RmwZenohStyle()
    assert style.key("/drive", DRIVE) == (
        "0/drive/ackermann_msgs::msg::dds_::AckermannDriveStamped_/" + PUBLISHED[DRIVE])
    assert style.key("scan", SCAN) == "0/scan/sensor_msgs::msg::dds_::LaserScan_/" + PUBLISHED[SCAN]
    assert style.key("vesc/odom", ODOM) == "0/vesc/odom/nav_msgs::msg::dds_::Odometry_/" + PUBLISHED[ODOM]
    humble = make_style("rmw_zenoh", ros_domain=3, distro="humble", namespace="car1")
    assert humble.key("scan", SCAN) == "3/car1/scan/sensor_msgs::msg::dds_::LaserScan_/" + HUMBLE_HASH
    assert humble.key("/scan", SCAN) == "3/scan/sensor_msgs::msg::dds_::LaserScan_/" + HUMBLE_HASH  # absolute
    assert style.subscribe_key("scan", SCAN) == "0/scan/sensor_msgs::msg::dds_::LaserScan_/*"
    assert make_style("ros2dds").key("/vesc/odom", ODOM) == "vesc/odom"


def test_bad_style_options():
    with pytest.raises(ValueError, match="unknown key style"):
        make_style("fastdds")
    with pytest.raises(ValueError, match="unknown options"):
        make_style("rmw_zenoh", colour="red")
    with pytest.raises(ValueError, match="domain"):
        make_style("rmw_zenoh", domain=-1)
    with pytest.raises(ValueError, match="not a ROS topic"):
        RmwZenohStyle().key("//", SCAN)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(seq=st.integers(-(2**63), 2**63 - 1), ts=st.integers(-(2**63), 2**63 - 1), gid=st.binary(min_size=16, max_size=16))
def test_attachment_is_z_serialize(seq, ts, gid):
    ours = rmw_attachment(seq, ts, gid)
    assert ours == z_serialize((Int64(seq), Int64(ts), gid)).to_bytes()
    assert len(ours) == 33
    assert parse_rmw_attachment(ours) == (seq, ts, gid)


def test_attachment_rejects_bad_input():
    with pytest.raises(ValueError, match="16 bytes"):
        rmw_attachment(1, 2, b"short")
    with pytest.raises(ValueError, match="not an rmw_zenoh attachment"):
        parse_rmw_attachment(b"\x00" * 32)


# --- live sessions on loopback --------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(mode: str, endpoint: str, namespace: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router":
        conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    else:
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    if namespace:
        conf.insert_json5("namespace", f'"{namespace}"')
    return conf


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = zenoh.open(_config("router", endpoint))
    opened = []

    def client(namespace=None):
        s = zenoh.open(_config("client", endpoint, namespace))
        opened.append(s)
        return s

    yield router, client
    for s in opened:
        s.close()
    router.close()


def _wait(predicate, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_rmw_publisher_sends_what_an_rmw_zenoh_subscriber_reads(sessions):
    car, client = sessions  # the car side listens on the exact typed key, as rmw_zenoh does
    got = []
    car.declare_subscriber(RmwZenohStyle().key("/drive", DRIVE),
                           lambda s: got.append((s.payload.to_bytes(), s.attachment)))
    racetree = client()
    pub = make_style("rmw_zenoh").publisher(racetree, "drive", DRIVE)
    time.sleep(0.3)
    payload = cdr.DRIVE.encode(Drive(1.0, 2.0, 0.1))
    before = time.time_ns()
    for _ in range(3):
        pub.put(payload)
    assert _wait(lambda: len(got) == 3)
    seqs = []
    for body, attachment in got:
        assert body == payload and len(attachment.to_bytes()) == 33
        seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], attachment)  # the layout rmw_zenoh reads
        assert 0 <= ts - before < 5e9 and gid == pub.gid
        seqs.append(seq)
    assert seqs == [1, 2, 3]
    assert cdr.DRIVE.decode(got[0][0]).speed == 2.0


def _parse_token(key: str) -> dict:
    """Parse like rmw_zenoh's liveliness::Entity::make: 9 parts for nodes, 13 for endpoints."""
    parts = key.split("/")
    assert parts[0] == "@ros2_lv" and all(parts), key
    entity = {"domain": int(parts[1]), "zid": parts[2], "kind": parts[5], "ns": parts[7].replace("%", "/"),
              "node": parts[8].replace("%", "/")}
    if parts[5] == "NN":
        assert len(parts) == 9, key
    else:
        assert len(parts) == 13, key
        qos = parts[12].split(":")
        assert len(qos) == 6 and len(qos[2].split(",")) == 2 and len(qos[5].split(",")) == 3, qos
        entity.update(topic=parts[9].replace("%", "/"), type=parts[10], hash=parts[11])
    return entity


def test_graph_tokens_show_racetree_in_the_ros_graph(sessions):
    car, client = sessions
    racetree = client()
    style = make_style("rmw_zenoh", namespace="car1")
    pub = style.publisher(racetree, "vesc/input/navigation", DRIVE)
    sub = style.subscriber(racetree, "/scan", SCAN, lambda b: None)
    time.sleep(0.3)
    entities = [_parse_token(str(r.ok.key_expr)) for r in car.liveliness().get("@ros2_lv/0/**", timeout=2)]
    zid = str(racetree.info.zid())
    assert {(e["kind"], e.get("topic"), e.get("type")) for e in entities} == {
        ("NN", None, None),
        ("MP", "/car1/vesc/input/navigation", "ackermann_msgs::msg::dds_::AckermannDriveStamped_"),
        ("MS", "/scan", "sensor_msgs::msg::dds_::LaserScan_"),
    }
    assert all(e["zid"] == zid and e["node"] == "racetree" and e["ns"] == "/car1" for e in entities)
    assert {e.get("hash") for e in entities} == {None, PUBLISHED[DRIVE], PUBLISHED[SCAN]}

    changes = []
    car.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: changes.append((s.kind, str(s.key_expr))))
    time.sleep(0.2)
    pub.undeclare()
    sub.undeclare()
    assert _wait(lambda: len(changes) == 2)
    assert all(k == zenoh.SampleKind.DELETE for k, _ in changes)


def test_rmw_subscriber_matches_any_type_hash(sessions):
    car, client = sessions
    got = []
    lock = threading.Lock()

    def on_scan(payload: bytes):
        with lock:
            got.append(payload)

    make_style("rmw_zenoh").subscriber(client(), "scan", SCAN, on_scan)
    time.sleep(0.3)
    jazzy_key = RmwZenohStyle().key("/scan", SCAN)
    humble_key = RmwZenohStyle(distro="humble").key("/scan", SCAN)
    attachment = rmw_attachment(1, time.time_ns(), bytes(16))
    car.put(jazzy_key, b"jazzy", attachment=attachment)
    car.put(humble_key, b"humble", attachment=attachment)
    car.put("0/scan/sensor_msgs::msg::dds_::Imu_/" + PUBLISHED[SCAN], b"other type")
    assert _wait(lambda: len(got) >= 2)
    time.sleep(0.1)
    assert sorted(got) == [b"humble", b"jazzy"]


def test_ros2dds_style_with_session_namespace(sessions):
    car, client = sessions
    got = []
    car.declare_subscriber("car1/vesc/input/navigation", lambda s: got.append(s))
    pub = Ros2ddsStyle().publisher(client("car1"), "/vesc/input/navigation", DRIVE)
    time.sleep(0.3)
    pub.put(b"\x00\x01\x00\x00cdr")
    assert _wait(lambda: len(got) == 1)
    assert got[0].payload.to_bytes() == b"\x00\x01\x00\x00cdr" and got[0].attachment is None


def test_in_order_keeps_the_receive_threads_python_state(sessions):
    """The callbacks of a direct subscriber run on Zenoh's receive threads; each such thread keeps
    one Python thread state across samples (bridges.keystyle._keep_thread_state), so a
    ``threading.local`` set by one sample is still there for the next one on that thread (with
    a fresh state per sample, as zenoh-python makes it, every sample would find it empty)."""
    router, client = sessions
    seen = threading.local()
    counts: list[tuple[int, int]] = []  # (native thread id, samples this thread's state has seen)

    def on_payload(payload: bytes) -> None:
        seen.n = getattr(seen, "n", 0) + 1
        counts.append((threading.get_native_id(), seen.n))

    sub = Ros2ddsStyle().subscriber(router, "drive", DRIVE, on_payload)
    pub = client().declare_publisher("drive")
    time.sleep(0.3)
    for k in range(20):
        pub.put(cdr.DRIVE.encode(Drive(k * 0.02, 1.0, 0.0)))
        time.sleep(0.005)
    assert _wait(lambda: len(counts) == 20)
    assert threading.get_native_id() not in {tid for tid, _ in counts}  # on Zenoh's threads, not this one
    per_thread: dict[int, int] = {}
    for tid, _ in counts:
        per_thread[tid] = per_thread.get(tid, 0) + 1
    assert max(n for _, n in counts) > 1
    assert {tid: max(n for t, n in counts if t == tid) for tid in per_thread} == per_thread
    sub.undeclare()
