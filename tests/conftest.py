"""Shared fixtures: real Zenoh sessions on loopback, and the path to the course's test data."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import zenoh

from tests.conftest_bridge import dds_domain, ros2dds_bridge, standin_car  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_session(mode: str, connect: list[str] | None = None, listen: list[str] | None = None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return zenoh.open(conf)


@pytest.fixture
def router_endpoint():
    """A Zenoh router on a free loopback port (what zenohd or a bridge is on a car)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh_session("router", listen=[endpoint])
    yield endpoint
    session.close()


@pytest.fixture
def client(router_endpoint):
    session = zenoh_session("client", connect=[router_endpoint])
    yield session
    session.close()


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"course test data not found at {SHARED_DATA}")
    return SHARED_DATA
