"""How a ROS 2 topic becomes a Zenoh key expression, and what rides along with each sample.

Two styles exist on real cars:

* ``ros2dds``: zenoh-bridge-ros2dds or zenohd with the ros2dds plugin in front of a DDS car. The key
  is the ROS name without its leading slash (the session's namespace adds the prefix), the payload
  is raw CDR, there is no attachment.
* ``rmw_zenoh``: the car's nodes run ROS 2 on the Zenoh middleware directly (see RmwZenohStyle).

The I/O layer only calls :func:`make_style`, ``style.publisher`` and ``style.subscriber``, so a car
profile switches styles without touching the service.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import zenoh


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...


class KeyStyle(Protocol):
    name: str

    def key(self, topic: str, typename: str) -> str: ...

    def publisher(self, session: zenoh.Session, topic: str, typename: str) -> Publisher: ...

    def subscriber(self, session: zenoh.Session, topic: str, typename: str,
                   callback: Callable[[bytes], None]) -> object: ...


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
        return session.declare_subscriber(self.key(topic, typename),
                                          lambda sample: callback(sample.payload.to_bytes()))


def make_style(name: str, **options) -> KeyStyle:
    """The key style a car profile names (``ros2dds`` or ``rmw_zenoh``)."""
    if name == "ros2dds":
        return Ros2ddsStyle()
    raise ValueError(f"unknown key style {name!r} (expected ros2dds or rmw_zenoh)")
