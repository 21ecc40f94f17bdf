"""Car profiles: built-ins load, errors are positioned, and a Zenoh config file is honoured."""

from __future__ import annotations

import json

import pytest

from racetree.bus import Bus
from racetree.diagnostics import InputError
from racetree.profile import CHANNELS, MAX_AGE_DEFAULTS, available, load_profile
from tests.conftest import free_port, zenoh_session


def test_builtin_profiles_load():
    assert {"sim", "local", "course_car"} <= set(available())
    sim = load_profile("sim")
    assert (sim.clock, sim.tick_hz, sim.key_style, sim.key("drive")) == ("sim", 50.0, "ros2dds", "drive")
    car = load_profile("course_car")
    assert car.key("drive") == "vesc/input/navigation" and car.key("odom") == "vesc/odom"
    assert car.key("goals") == "racetree/goals"  # unnamed channels keep their defaults
    assert set(car.keys) == set(CHANNELS)


def test_profile_errors_are_all_reported(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("key_style: dds\nclock: sim\nlimits:\n  max_sped: 2\n  max_speed: fast\nkeys:\n  drive: '/a/*'\n")
    with pytest.raises(InputError) as exc:
        load_profile(str(path))
    assert [f"{d.line}:{d.col}: {d.message}" for d in exc.value.diagnostics] == [
        "1:12: 'key_style' must be one of ros2dds, rmw_zenoh, got 'dds'",
        "4:3: unknown field 'limits.max_sped' (known: max_speed, max_steering, proposal_timeout_s, "
        "sensor_timeout_s, max_goals, max_age, leaf_budget_s, stamp_age)",
        "5:14: 'max_speed' must be float, got 'fast'",
        "7:10: key for 'drive' must be a plain Zenoh key, got '/a/*'",
    ]


def test_watchdog_deadlines_default_per_input_and_a_profile_changes_only_those_it_names(tmp_path):
    assert load_profile("course_car").limits.max_age == MAX_AGE_DEFAULTS
    assert MAX_AGE_DEFAULTS["scan"] + 0.1 + 1 / 40 <= 0.3  # deadline + reaction + a tick: the 0.3 s goal
    path = tmp_path / "p.yaml"
    path.write_text("limits:\n  max_age: {scan: 0.1, clock: 2}\n  leaf_budget_s: 0.004\n")
    limits = load_profile(str(path)).limits
    assert limits.max_age == {**MAX_AGE_DEFAULTS, "scan": 0.1, "clock": 2.0} and limits.leaf_budget_s == 0.004
    path.write_text("limits:\n  max_age: {lidar: 0.1, odom: -1}\n")
    with pytest.raises(InputError) as exc:
        load_profile(str(path))
    assert [f"{d.line}:{d.col}: {d.message}" for d in exc.value.diagnostics] == [
        "2:13: unknown input 'limits.max_age.lidar' (inputs: scan, image, odom, pose, clock)",
        "2:31: 'max_age.odom' must be positive, got -1.0"]


def test_missing_profile_names_the_builtins(tmp_path):
    with pytest.raises(InputError) as exc:
        load_profile(str(tmp_path / "nope.yaml"))
    assert "built-in profiles: " in str(exc.value) and "course_car" in str(exc.value)


def test_zenoh_config_file_is_applied_under_the_profile(tmp_path):
    """A user's Zenoh JSON5 file (TLS, ACL, ... in practice) is the base; here it sets the listen
    endpoint, and a client reaching the service there proves the file was used."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = tmp_path / "zenoh.json5"
    conf.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))
    profile_path = tmp_path / "p.yaml"
    profile_path.write_text(f"zenoh:\n  mode: router\n  config_file: {conf}\n")
    bus = Bus(load_profile(str(profile_path)))
    try:
        bus.json_queryable("status", lambda: {"ok": True})
        client = zenoh_session("client", connect=[endpoint])
        try:
            replies = [r for r in client.get("racetree/status", timeout=2.0) if r.ok]
            assert json.loads(replies[0].ok.payload.to_bytes()) == {"ok": True}
        finally:
            client.close()
    finally:
        bus.close()


def test_actuation_latency_is_the_car_section(tmp_path):
    assert load_profile("sim").actuation_latency_s == 0.04  # what sim.car.CarParams models
    assert load_profile("local").actuation_latency_s == 0.0  # unknown: nothing is predicted
    path = tmp_path / "p.yaml"
    path.write_text("car:\n  actuation_latency_s: -0.1\n  latency: 1\n")
    with pytest.raises(InputError) as exc:
        load_profile(str(path))
    assert [f"{d.line}:{d.col}: {d.message}" for d in exc.value.diagnostics] == [
        "2:24: 'actuation_latency_s' must be positive, got -0.1",
        "3:3: unknown field 'car.latency' (known: actuation_latency_s)",
    ]
