"""Fixtures for tests against a real ROS 2 <-> Zenoh bridge (tests/conftest.py imports them).

* ``dds_domain``: a DDS domain id for this pytest process, so parallel runs do not see each other.
* ``standin_car``: a started :class:`standin_car.StandinCar` on that domain (module scope).
* ``ros2dds_bridge``: zenohd 1.10.2 with the zenoh-plugin-ros2dds cdylib on that domain, listening
  on a free loopback port (module scope). Skipped, with the command that fixes it, when the
  binaries are not cached (``scripts/build_zenoh_bridge.sh`` builds them once per machine).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.standin_car import StandinCar, cyclone_config

ZENOH_VERSION = "1.10.2"


def bridge_cache_dir() -> Path:
    root = os.environ.get("RACETREE_CACHE") or str(Path.home() / ".cache" / "racetree")
    return Path(root) / f"zenoh-{ZENOH_VERSION}"


def bridge_binaries() -> tuple[Path, Path] | None:
    """(zenohd, libzenoh_plugin_ros2dds.so) when both are cached, else None."""
    d = bridge_cache_dir()
    zenohd, plugin = d / "zenohd", d / "libzenoh_plugin_ros2dds.so"
    return (zenohd, plugin) if zenohd.is_file() and plugin.is_file() else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Ros2ddsBridge:
    endpoint: str
    domain_id: int
    log_path: Path
    process: subprocess.Popen

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.log():
                return True
            if self.process.poll() is not None:
                return False
            time.sleep(0.05)
        return text in self.log()


@pytest.fixture(scope="session")
def dds_domain() -> int:
    # 100..199: clear of ROS' default 0 and of anything a developer runs by hand on low ids.
    return 100 + os.getpid() % 100


@pytest.fixture(scope="module")
def standin_car(dds_domain):
    with StandinCar(dds_domain, image_hz=15.0) as car:
        yield car


def require_bridge_binaries() -> tuple[Path, Path]:
    binaries = bridge_binaries()
    if binaries is None:
        pytest.skip(f"zenohd + ros2dds plugin {ZENOH_VERSION} not cached in {bridge_cache_dir()}; "
                    "run scripts/build_zenoh_bridge.sh once (about 11 minutes)")
    return binaries


@contextlib.contextmanager
def launch_ros2dds_bridge(domain_id: int, workdir: Path, ros_distro: str = "humble"):
    """zenohd + the ros2dds plugin on ``domain_id``, for a car of ``ros_distro``; yields a Ros2ddsBridge."""
    zenohd, plugin = require_bridge_binaries()
    plugin_dir = workdir / "plugins"
    plugin_dir.mkdir(parents=True)
    # Only this plugin in the search dir: zenohd must not pick up another build of it.
    os.symlink(plugin, plugin_dir / plugin.name)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "plugins": {"ros2dds": {"domain": domain_id}},
    }
    conf = workdir / "zenohd.json5"
    conf.write_text(json.dumps(config))
    # ROS_DISTRO picks the ros_discovery_info layout (Gid of 24 bytes up to Humble, 16 after).
    env = dict(os.environ, ROS_DISTRO=ros_distro, CYCLONEDDS_URI=cyclone_config(domain_id),
               RUST_LOG="info,zenoh_plugin_ros2dds=debug")
    log_path = workdir / "zenohd.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([str(zenohd), "-c", str(conf), "-P", "ros2dds", "--plugin-search-dir",
                                 str(plugin_dir)], stdout=log, stderr=subprocess.STDOUT, env=env)
    bridge = Ros2ddsBridge(endpoint, domain_id, log_path, proc)
    try:
        port = int(endpoint.rsplit(":", 1)[1])
        end = time.monotonic() + 20
        while time.monotonic() < end and proc.poll() is None:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        if proc.poll() is not None:
            pytest.fail(f"zenohd exited with {proc.returncode}:\n{bridge.log()[-3000:]}")
        yield bridge
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        keep = os.environ.get("RACETREE_KEEP_BRIDGE_LOG")
        if keep:
            shutil.copy(log_path, keep)


@pytest.fixture(scope="module")
def ros2dds_bridge(dds_domain, tmp_path_factory):
    """A Humble-layout bridge on ``dds_domain`` (the stand-in car's default)."""
    require_bridge_binaries()  # skip before anything starts
    with launch_ros2dds_bridge(dds_domain, tmp_path_factory.mktemp("ros2dds_bridge")) as bridge:
        yield bridge
