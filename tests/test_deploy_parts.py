"""The deploy's parts without a car: units round-trip, the supervisor restarts like systemd, bad
input gets a clear error (tests/test_deploy.py runs the whole thing through a real sshd)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from racetree.deploy import agent
from racetree.deploy.units import Unit, car_units, parse
from racetree.security import init
from tests.conftest import REPO


def _racetree(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "racetree", *args], capture_output=True, text=True, cwd=REPO, timeout=120)


def test_units_round_trip_through_systemd_syntax(tmp_path):
    xml = '<CycloneDDS><Domain id="5"><General><AllowMulticast>false</AllowMulticast></General></Domain></CycloneDDS>'
    units = car_units(str(tmp_path), "city driving.yaml", [str(tmp_path / "bin" / "zenohd"), "-c", "a b.json5"],
                      {"CYCLONEDDS_URI": xml, "PCT": "50%"}, "/x/deadman.json5")
    assert [u.name for u in units] == ["racetree-zenohd", "racetree-deadman", "racetree"]
    for unit in units:
        path = tmp_path / f"{unit.name}.service"
        path.write_text(unit.text())
        back = parse(path)
        assert (back.exec_start, back.environment, back.restart) == (unit.exec_start, unit.environment, "on-failure")
        assert "StandardOutput=journal" in unit.text()
    with pytest.raises(ValueError, match=r"\$"):
        Unit("x", "x", ["echo", "$HOME"], "/").text()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_accepts_the_units(tmp_path):
    for name in ("zenohd", "racetree"):
        exe = tmp_path / "current" / "bin" / name
        exe.parent.mkdir(parents=True, exist_ok=True)
        exe.write_text("#!/bin/sh\n")
        exe.chmod(0o755)
    paths = []
    for unit in car_units(str(tmp_path), "t.yaml", [str(tmp_path / "current" / "bin" / "zenohd")], {}, None):
        paths.append(tmp_path / f"{unit.name}.service")
        paths[-1].write_text(unit.text())
    result = subprocess.run(["systemd-analyze", "verify", *map(str, paths)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_the_supervisor_restarts_on_failure_and_stops_on_sigterm(tmp_path):
    counter = tmp_path / "runs"
    script = tmp_path / "flaky.sh"
    script.write_text(f"#!/bin/sh\necho run >> {counter}\nn=$(wc -l < {counter})\n"
                      "if [ $n -lt 3 ]; then exit 3; fi\nexec sleep 60\n")
    script.chmod(0o755)
    unit = tmp_path / "flaky.service"
    unit.write_text(Unit("flaky", "flaky", [str(script)], str(tmp_path), restart_sec=0.1).text())
    state = tmp_path / "run"
    sup = subprocess.Popen([sys.executable, "-m", "racetree.deploy.supervise", str(unit), "--state", str(state)], cwd=REPO)
    try:
        end = time.monotonic() + 20
        while time.monotonic() < end:
            st = json.loads((state / "flaky.json").read_text()) if (state / "flaky.json").exists() else {}
            if st.get("restarts") == 2 and st.get("state") == "active":
                break
            time.sleep(0.05)
        assert st.get("restarts") == 2 and counter.read_text().count("run") == 3, st
        child = st["pid"]
        assert agent._alive(child)
        sup.terminate()
        t = time.monotonic()
        assert sup.wait(10) == 0
        assert time.monotonic() - t < 4.0  # at once: not after the 5 s SIGKILL timeout its child did not need
        assert not agent._alive(child) and json.loads((state / "flaky.json").read_text())["state"] == "inactive"
    finally:
        if sup.poll() is None:
            sup.kill()


def test_rollback_without_a_previous_release_says_so(tmp_path):
    with pytest.raises(agent.AgentError, match="no previous release"):
        agent.rollback(tmp_path)


def test_bad_deploy_input_gets_a_clear_error(tmp_path):
    no_host = _racetree("deploy", "--status")
    assert no_host.returncode == 1 and "--host USER@CAR is needed" in no_host.stderr
    env = _racetree("deploy", "--host", "car", "--router-env", "NOEQUALS", "--dry-run")
    assert env.returncode == 1 and "KEY=VALUE" in env.stderr
    not_secured = _racetree("deploy", "--host", "car", "--security", str(tmp_path), "--dry-run")
    assert not_secured.returncode == 1 and "racetree security init" in not_secured.stderr
    init(tmp_path / "sec")  # written for the default keys, not the course car's
    wrong_keys = _racetree("deploy", "--host", "car", "--security", str(tmp_path / "sec"), "--profile", "course_car",
                           "--dry-run")
    assert wrong_keys.returncode == 1 and "drive" in wrong_keys.stderr and "--rotate" in wrong_keys.stderr
    bad_profile = tmp_path / "bad.yaml"
    bad_profile.write_text("zenoh: {mode: warp}\n")
    profile = _racetree("deploy", "--host", "car", "--profile", str(bad_profile), "--dry-run")
    assert profile.returncode == 2 and f"{bad_profile}:1:" in profile.stderr and "Traceback" not in profile.stderr
    bad_tree = tmp_path / "bad_tree.yaml"
    bad_tree.write_text("name: t\nroot:\n  type: NoSuchLeaf\n")
    tree = _racetree("deploy", "--host", "car", "--tree", str(bad_tree), "--dry-run")
    assert tree.returncode == 2 and f"{bad_tree}:3:" in tree.stderr and "Traceback" not in tree.stderr, tree.stderr
    dead = _racetree("deadman", "--stale-ms", "-5")
    assert dead.returncode == 2 and "positive" in dead.stderr
    bundle = tmp_path / "full"
    bundle.mkdir()
    (bundle / "x").write_text("")
    busy = _racetree("deploy", "--bundle", str(bundle), "--dry-run")
    assert busy.returncode == 1 and "not empty" in busy.stderr
