"""`racetree deploy` against a real sshd on 127.0.0.1 (Debian's openssh-server, throwaway keys).

The "car" is this machine reached over ssh: install, upgrade, rollback, each followed by
`racetree deploy --status` and by checks of what actually runs, independent of the status: the
processes' command lines, the running service's own `racetree/status` (its tree's name) and
the drive commands on the car's drive key, read through the secured router as an operator.
Here systemd is not PID 1, so the units run as supervised processes through the same ExecStart
lines; `systemd-analyze verify` checks the unit files. The bundle's wheels come from the
wheelhouse scripts/deploy_test_deps.sh fills (no network in the test); the router is the zenohd
(and ros2dds plugin) scripts/build_zenoh_bridge.sh built.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bridges import cdr
from racetree.profile import load_profile
from racetree.security import Layout, init
from tests.conftest import REPO, free_port
from tests.conftest_bridge import bridge_binaries, bridge_cache_dir
from tests.conftest_ssh import sshd_car  # noqa: F401 (fixture)
from tests.standin_car import cyclone_config

pytestmark = pytest.mark.slow
WHEELHOUSE = Path(os.environ.get("RACETREE_CACHE") or Path.home() / ".cache" / "racetree") / "wheelhouse"
PROFILE = load_profile("course_car")
TREE = "name: {name}\nroot:\n  type: ConstantDrive\n  speed: {speed}\n"


@pytest.fixture(scope="module")
def rig(sshd_car, tmp_path_factory, dds_domain):  # noqa: F811
    if not any(WHEELHOUSE.glob(".stamp-*")):
        pytest.skip(f"no wheelhouse in {WHEELHOUSE}; run scripts/deploy_test_deps.sh (make test does)")
    zenohd = bridge_cache_dir() / "zenohd"
    if not zenohd.is_file():
        pytest.skip(f"zenohd not cached in {bridge_cache_dir()}; run scripts/build_zenoh_bridge.sh")
    d = tmp_path_factory.mktemp("deploy")
    init(d / "sec", car="car", operators=["alice"], keys=PROFILE.keys)
    for name, speed in (("drive_a", 1.0), ("drive_b", 1.5)):
        (d / f"{name}.yaml").write_text(TREE.format(name=name, speed=speed))
    port = free_port()
    # The bundled zenohd + plugin when the plugin is built; else zenohd stands in for the car's
    # own zenoh-bridge-ros2dds (`--bridge PATH`, which takes the same -c config).
    bridge = "bundled" if bridge_binaries() else str(zenohd)
    args = ["--host", sshd_car.host, "--ssh-config", str(sshd_car.config), "--root", str(d / "car"),
            "--profile", "course_car", "--security", str(d / "sec"), "--wheelhouse", str(WHEELHOUSE),
            "--bridge", bridge, "--zenoh-port", str(port), "--listen-host", "127.0.0.1",
            "--ros-domain", str(dds_domain), "--router-env", f"CYCLONEDDS_URI={cyclone_config(dds_domain)}"]
    yield {"dir": d, "args": args, "root": d / "car", "endpoint": f"tls/localhost:{port}", "car": sshd_car}
    # leave nothing running: stop the units through the car's agent
    agent = d / "car" / "current" / "bin" / "python"
    if agent.exists():
        subprocess.run([str(agent), "-m", "racetree.deploy.agent", "stop", "--root", str(d / "car")],
                       capture_output=True, timeout=60)


def deploy(rig, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "racetree", "deploy", *rig["args"], *extra], capture_output=True,
                            text=True, cwd=REPO, timeout=400)
    if check:
        assert result.returncode == 0, result.stderr[-4000:]
    return result


def status_of(result: subprocess.CompletedProcess) -> dict:
    return json.loads(result.stdout)


class Operator:
    """alice on the secured router: reads the service's status and the drive key."""

    def __init__(self, rig):
        layout = Layout((rig["dir"] / "sec").resolve())
        conf = json.loads(layout.client_config("operator-alice").read_text())
        conf["connect"]["endpoints"] = [rig["endpoint"]]
        conf["connect"]["timeout_ms"] = -1
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        self.lock = threading.Lock()
        self.drives: list[tuple[float, str, float]] = []
        for key in (PROFILE.key("drive"), PROFILE.key("safety")):
            self.session.declare_subscriber(key, lambda s, key=key: self._on(key, s))

    def _on(self, key, sample) -> None:
        with self.lock:
            self.drives.append((time.monotonic(), key, cdr.DRIVE.decode(sample.payload.to_bytes()).speed))

    def service_tree(self, timeout: float = 30) -> str | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for reply in self.session.get("racetree/status", timeout=1):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())["tree"]
            time.sleep(0.2)
        return None

    def speeds_since(self, t: float, key: str) -> list[float]:
        with self.lock:
            return [v for at, k, v in self.drives if at >= t and k == key]

    def close(self) -> None:
        self.session.close()


def check_runs(rig, status: dict, tree: str, speed: float) -> None:
    """The status says release X runs tree T: check that against the processes and the service."""
    current = status["current"]["release"]
    assert set(status["units"]) == {"racetree-zenohd", "racetree-deadman", "racetree"}, status["units"]
    for unit, st in status["units"].items():
        assert st["state"] == "active" and st["release"] == current, (unit, st)
        assert Path(f"/proc/{st['pid']}").exists(), f"{unit}: pid {st['pid']} does not run"
        assert os.path.realpath(f"/proc/{st['pid']}/cwd") == str(rig["root"] / "releases" / current)
    cmdline = Path(f"/proc/{status['units']['racetree']['pid']}/cmdline").read_bytes().split(b"\0")
    assert f"{rig['root']}/current/trees/{tree}.yaml".encode() in cmdline, cmdline
    assert status["alive"] == ["racetree/alive/racetree"], status
    assert status["current"]["tree"] == f"{tree}.yaml"
    op = Operator(rig)
    try:
        assert op.service_tree() == tree
        t = time.monotonic()
        time.sleep(0.6)
        assert speed in op.speeds_since(t, PROFILE.key("drive")), "the service does not drive the car"
        assert not op.speeds_since(t + 0.3, PROFILE.key("safety")), "the deadman holds the car while the service drives"
    finally:
        op.close()


def test_dry_run_prints_every_step_and_writes_nothing(rig, tmp_path):
    result = deploy(rig, "--tree", str(rig["dir"] / "drive_a.yaml"), "--dry-run")
    for words in ("build the racetree", "dependency wheels", "access control", "systemd units", "copy the bundle",
                  "install.sh", "status"):
        assert words in result.stdout, (words, result.stdout)
    assert not rig["root"].exists()
    bundle = tmp_path / "usb"
    result = deploy(rig, "--tree", str(rig["dir"] / "drive_a.yaml"), "--bundle", str(bundle), "--dry-run")
    assert "would write the bundle" in result.stdout and not bundle.exists()
    bad = deploy(rig, "--tree", str(rig["dir"] / "missing.yaml"), "--dry-run", check=False)
    assert bad.returncode == 1 and "no tree file" in bad.stderr
    nothing = deploy(rig, "--status", check=False)
    assert nothing.returncode == 1 and "nothing is installed under" in nothing.stderr, nothing.stderr
    assert not rig["root"].exists()


def test_install_upgrade_rollback_and_restart_over_ssh(rig):
    # install
    a = deploy(rig, "--tree", str(rig["dir"] / "drive_a.yaml"))
    first = status_of(a)
    assert first["ready"] and first["previous"] is None and first["manager"] == "supervisor"
    check_runs(rig, first, "drive_a", 1.0)
    units = rig["root"] / "current" / "units"
    if shutil.which("systemd-analyze"):
        verify = subprocess.run(["systemd-analyze", "verify", *map(str, sorted(units.glob("*.service")))],
                                capture_output=True, text=True)
        assert verify.returncode == 0, verify.stderr
    reported = status_of(deploy(rig, "--status"))
    assert reported["current"] == first["current"] and reported["units"].keys() == first["units"].keys()

    # upgrade: a new release beside the old one, same dependency environment
    b = deploy(rig, "--tree", str(rig["dir"] / "drive_b.yaml"))
    second = status_of(b)
    assert "reusing" in b.stderr
    assert second["previous"]["release"] == first["current"]["release"]
    assert second["current"]["release"] != first["current"]["release"]
    assert sorted(second["releases"]) == sorted([first["current"]["release"], second["current"]["release"]])
    check_runs(rig, second, "drive_b", 1.5)

    # rollback
    back = status_of(deploy(rig, "--rollback"))
    assert back["current"]["release"] == first["current"]["release"]
    assert back["previous"]["release"] == second["current"]["release"]
    check_runs(rig, back, "drive_a", 1.0)

    # Restart=on-failure: SIGKILL the service; the deadman stops the car, the unit comes back
    op = Operator(rig)
    try:
        killed = back["units"]["racetree"]["pid"]
        t = time.monotonic()
        os.kill(killed, signal.SIGKILL)
        deadline = time.monotonic() + 3
        while 0.0 not in op.speeds_since(t, PROFILE.key("safety")) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert 0.0 in op.speeds_since(t, PROFILE.key("safety")), "no deadman stop after the service was killed"
        assert op.service_tree(timeout=60) == "drive_a"
    finally:
        op.close()
    after = status_of(deploy(rig, "--status"))
    service = after["units"]["racetree"]
    assert service["pid"] != killed and service["restarts"] == 1 and service["state"] == "active", service
