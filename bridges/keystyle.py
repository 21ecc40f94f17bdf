"""How a ROS 2 topic becomes a Zenoh key expression, and what rides along with each sample.

Two styles exist on real cars:

* ``ros2dds``: zenoh-bridge-ros2dds or zenohd with the ros2dds plugin in front of a DDS car. The key
  is the ROS name without its leading slash (the session's namespace adds the prefix), the payload
  is raw CDR, there is no attachment.
* ``rmw_zenoh``: the car's nodes run ROS 2 on the Zenoh middleware directly (see RmwZenohStyle):
  typed keys with a type hash, an attachment on every sample, and graph liveliness tokens.

The I/O layer only calls :func:`make_style`, ``style.publisher`` and ``style.subscriber``, so a car
profile switches styles without touching the service.
"""

from __future__ import annotations

import ctypes
import hashlib
import struct
import threading
import time
from collections.abc import Callable
from typing import Protocol

import zenoh

from bridges.cdr import dds_typename, type_hash


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...


class KeyStyle(Protocol):
    name: str

    def key(self, topic: str, typename: str) -> str: ...

    def publisher(self, session: zenoh.Session, topic: str, typename: str) -> Publisher: ...

    def subscriber(self, session: zenoh.Session, topic: str, typename: str,
                   callback: Callable[[bytes], None]) -> object: ...


def in_order(on_payload: Callable[[bytes], None]) -> zenoh.handlers.Callback:
    """A subscriber handler that runs on Zenoh's receive thread, in arrival order.

    zenoh-python hands each subscriber's samples to a thread of its own by default, so samples of
    two keys can be handled in another order than they were published in. Lockstep with the
    simulator needs "every sample published before clock t is seen by the tick at t", so every
    subscriber here is direct; callbacks only decode and store, which keeps the receive thread fast.
    """
    def handle(sample: zenoh.Sample) -> None:
        if threading.get_native_id() not in _KEPT:
            _keep_thread_state()
        on_payload(sample.payload.to_bytes())

    return zenoh.handlers.Callback(handle, indirect=False)


_KEPT: set[int] = set()  # native ids of Zenoh threads whose Python thread state is kept
_KEEPING = threading.Lock()


def _keep_thread_state() -> None:
    """Keep the calling Zenoh thread's Python thread state for its next callbacks.

    A Zenoh receive thread is not a Python thread: for each sample, zenoh-python (pyo3) takes the
    GIL with ``PyGILState_Ensure`` and gives it back with ``PyGILState_Release``, which, the count
    back at zero, deletes the thread state it had made, and with it the frame stack Python maps
    for the first call (mmap and munmap, every sample). One more ``Ensure``, never released, keeps
    the count above zero: the next callbacks reuse the state and only take and drop the GIL.
    The receive threads live as long as the session (each keeps one thread state, a few kB).
    """
    with _KEEPING:
        tid = threading.get_native_id()
        if tid not in _KEPT:
            ctypes.pythonapi.PyGILState_Ensure()
            _KEPT.add(tid)


def ros_name(topic: str) -> str:
    """``/vesc/odom`` or ``vesc/odom`` -> ``vesc/odom`` (a Zenoh key never starts with a slash)."""
    name = topic.strip("/")
    if not name or "//" in name:
        raise ValueError(f"not a ROS topic name: {topic!r}")
    return name


class _PlainPublisher:
    def __init__(self, session: zenoh.Session, key: str):
        self._pub = session.declare_publisher(key)

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def undeclare(self) -> None:
        self._pub.undeclare()


class Ros2ddsStyle:
    """zenoh-bridge-ros2dds keys: the ROS name, raw CDR, no attachment."""

    name = "ros2dds"

    def key(self, topic: str, typename: str) -> str:
        return ros_name(topic)

    def publisher(self, session: zenoh.Session, topic: str, typename: str) -> _PlainPublisher:
        return _PlainPublisher(session, self.key(topic, typename))

    def subscriber(self, session: zenoh.Session, topic: str, typename: str,
                   callback: Callable[[bytes], None]) -> object:
        return session.declare_subscriber(self.key(topic, typename), in_order(callback))


# --- rmw_zenoh ----------------------------------------------------------------------------------

HUMBLE_HASH = "TypeHashNotSupported"
"""What rmw_zenoh on Humble puts where later distros put the RIHS01 hash (Humble has no type hashes)."""

# QoS in rmw_zenoh's liveliness format (fields equal to rmw_zenoh's defaults - reliable, volatile,
# keep_last 42, infinite deadline/lifespan/lease - are left empty). Publishers: reliable, depth 10
# (rclcpp's default profile). Subscribers: best effort, depth 10, which matches every publisher,
# including the sensor-data (best-effort) QoS that LiDAR and camera drivers use.
PUBLISHER_QOS = "::,10:,:,:,,"
SUBSCRIBER_QOS = "2::,10:,:,:,,"

_ATTACHMENT = struct.Struct("<qqB16s")


def rmw_attachment(sequence_number: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh expects with each sample (its subscribers drop samples without it).

    Byte for byte what ``zenoh.ext.z_serialize((Int64(seq), Int64(ts), gid))`` writes: two
    little-endian int64, then the GID as a length-prefixed byte sequence (LEB128 length 16). Packed
    with struct because it runs on every put: 0.1 us against 1.4 us for z_serialize.
    """
    if len(gid) != 16:
        raise ValueError(f"a GID is 16 bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence_number, timestamp_ns, 16, gid)


def parse_rmw_attachment(attachment: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) from an rmw_zenoh attachment."""
    if len(attachment) != _ATTACHMENT.size or attachment[16] != 16:
        raise ValueError(f"not an rmw_zenoh attachment ({len(attachment)} bytes)")
    seq, ts, _, gid = _ATTACHMENT.unpack(attachment)
    return seq, ts, gid


def mangle(name: str) -> str:
    """rmw_zenoh's liveliness mangling: '/' inside a name becomes '%' (a key chunk has no '/')."""
    return name.replace("/", "%")


class _RmwPublisher:
    def __init__(self, session: zenoh.Session, key: str, token_key: str, token):
        self.key = key
        self.token_key = token_key
        self.gid = hashlib.blake2b(token_key.encode(), digest_size=16).digest()
        self._pub = session.declare_publisher(key)
        self._token = token  # undeclared when garbage-collected: keep it for the publisher's life
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, payload: bytes) -> None:
        with self._lock:  # sequence numbers must be unique and increasing per publisher
            self._seq += 1
            seq = self._seq
        self._pub.put(payload, attachment=rmw_attachment(seq, time.time_ns(), self.gid))

    def undeclare(self) -> None:
        self._pub.undeclare()
        self._token.undeclare()


class _RmwSubscriber:
    def __init__(self, subscriber, token, key: str, token_key: str):
        self.key = key
        self.token_key = token_key
        self._sub = subscriber
        self._token = token

    def undeclare(self) -> None:
        self._sub.undeclare()
        self._token.undeclare()


class RmwZenohStyle:
    """Keys, attachments and graph tokens of rmw_zenoh, so racetree is one more node on the car.

    Data key ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01_hash>`` (``TypeHashNotSupported``
    on Humble). Subscribers use ``*`` in place of the hash so a car on another distro (or with a
    rebuilt message package) still matches. Each session gets one node token (``NN``) and each
    publisher/subscriber a ``MP``/``MS`` token in rmw_zenoh's graph format, which is what
    ``ros2 node list`` / ``ros2 topic list`` on the car read. GIDs are a 16-byte hash of the
    entity's token key, unique per entity as rmw_zenoh's are (it uses XXH3; nobody checks which).
    """

    name = "rmw_zenoh"

    def __init__(self, domain: int = 0, node: str = "racetree", namespace: str | None = None,
                 distro: str = "jazzy", enclave: str = "/"):
        if not isinstance(domain, int) or not 0 <= domain <= 232:
            raise ValueError(f"ROS domain id must be an integer 0..232, got {domain!r}")
        if not node or "/" in node:
            raise ValueError(f"not a ROS node name: {node!r}")
        self.domain = domain
        self.node = node
        self.namespace = "/" + ros_name(namespace) if namespace and namespace.strip("/") else "/"
        self.distro = distro.lower()
        self.enclave = enclave
        self._nodes: dict[str, tuple[object, list[int]]] = {}  # zid -> (node token, [next entity id])
        self._lock = threading.Lock()

    def topic_name(self, topic: str) -> str:
        """The fully qualified ROS name: relative names are resolved in the node's namespace."""
        if topic.startswith("/"):
            return "/" + ros_name(topic)
        base = "" if self.namespace == "/" else self.namespace
        return f"{base}/{ros_name(topic)}"

    def type_hash(self, typename: str) -> str:
        return HUMBLE_HASH if self.distro == "humble" else type_hash(typename)

    def key(self, topic: str, typename: str) -> str:
        return f"{self.domain}/{ros_name(self.topic_name(topic))}/{dds_typename(typename)}/{self.type_hash(typename)}"

    def subscribe_key(self, topic: str, typename: str) -> str:
        return f"{self.domain}/{ros_name(self.topic_name(topic))}/{dds_typename(typename)}/*"

    def _node_prefix(self, session: zenoh.Session) -> tuple[str, int]:
        """Declare this session's node token once; return (zid, a fresh entity id)."""
        zid = str(session.info.zid())
        with self._lock:
            if zid not in self._nodes:
                token = session.liveliness().declare_token(self._token_key(zid, 0, "NN"))
                self._nodes[zid] = (token, [1])
            counter = self._nodes[zid][1]
            eid = counter[0]
            counter[0] += 1
        return zid, eid

    def _token_key(self, zid: str, eid: int, kind: str, topic: str | None = None, typename: str | None = None,
                   qos: str | None = None) -> str:
        parts = ["@ros2_lv", str(self.domain), zid, "0", str(eid), kind, mangle(self.enclave), mangle(self.namespace),
                 mangle(self.node)]
        if topic is not None and typename is not None:
            parts += [mangle(self.topic_name(topic)), dds_typename(typename), self.type_hash(typename), qos or ""]
        return "/".join(parts)

    def publisher(self, session: zenoh.Session, topic: str, typename: str) -> _RmwPublisher:
        zid, eid = self._node_prefix(session)
        token_key = self._token_key(zid, eid, "MP", topic, typename, PUBLISHER_QOS)
        token = session.liveliness().declare_token(token_key)
        return _RmwPublisher(session, self.key(topic, typename), token_key, token)

    def subscriber(self, session: zenoh.Session, topic: str, typename: str,
                   callback: Callable[[bytes], None]) -> _RmwSubscriber:
        zid, eid = self._node_prefix(session)
        token_key = self._token_key(zid, eid, "MS", topic, typename, SUBSCRIBER_QOS)
        token = session.liveliness().declare_token(token_key)
        key = self.subscribe_key(topic, typename)
        sub = session.declare_subscriber(key, in_order(callback))
        return _RmwSubscriber(sub, token, key, token_key)


def make_style(name: str, **options) -> KeyStyle:
    """The key style a car profile names.

    ``ros2dds`` takes no options (the Zenoh session's namespace does the prefixing).
    ``rmw_zenoh`` takes ``domain`` (int, default 0; profiles spell it ``ros_domain``, accepted
    too), ``node`` (default racetree), ``namespace`` (ROS namespace for relative topics),
    ``distro`` (``humble`` puts TypeHashNotSupported in keys; anything else uses RIHS01 hashes).
    """
    if name == "ros2dds":
        unknown = {k for k, v in options.items() if v is not None} - {"namespace", "ros_domain", "domain", "distro"}
        if unknown:
            raise ValueError(f"key style ros2dds takes no options {sorted(unknown)}")
        return Ros2ddsStyle()
    if name == "rmw_zenoh":
        opts = {k: v for k, v in options.items() if v is not None}
        if "ros_domain" in opts:
            opts.setdefault("domain", opts.pop("ros_domain"))
        unknown = set(opts) - {"domain", "node", "namespace", "distro", "enclave"}
        if unknown:
            raise ValueError(f"key style rmw_zenoh: unknown options {sorted(unknown)} "
                             "(domain, node, namespace, distro, enclave)")
        return RmwZenohStyle(**opts)
    raise ValueError(f"unknown key style {name!r} (expected ros2dds or rmw_zenoh)")
