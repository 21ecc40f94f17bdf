"""Car profiles: which Zenoh keys, which session, which rates and limits one car (or the sim) uses.

A profile is YAML (see docs/keys.md); every field has a default, so a profile names only what
differs. ``racetree run --profile NAME`` looks in racetree/profiles/ first, then treats NAME as a path.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from racetree.diagnostics import Diagnostic, InputError, compose_yaml, mapping_items, to_python

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"

#: How often a session retries its ``connect`` endpoints after losing them (Zenoh re-declares
#: everything on the new link by itself; racetree/link.py). Zenoh's default waits 1 s, then 2 s,
#: then 4 s between tries, so a car whose router restarted could wait 4 s for its commands to
#: resume; this retries after 0.1 s and then at least every 0.5 s (a refused connection costs nothing).
RECONNECT_RETRY = '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}'

#: channel -> (default key, ROS 2 type or "json"); keys follow zenoh-bridge-ros2dds naming
CHANNELS: dict[str, tuple[str, str]] = {
    "scan": ("scan", "sensor_msgs/msg/LaserScan"),
    "image": ("zed/zed_node/rgb/image_rect_color", "sensor_msgs/msg/Image"),
    "odom": ("odom", "nav_msgs/msg/Odometry"),
    "pose": ("pf/pose/odom", "nav_msgs/msg/Odometry"),
    "drive": ("drive", "ackermann_msgs/msg/AckermannDriveStamped"),
    "safety": ("vesc/low_level/input/safety", "ackermann_msgs/msg/AckermannDriveStamped"),
    "clicked_goals": ("shell_points", "geometry_msgs/msg/PoseArray"),
    "initialpose": ("initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped"),  # RViz "2D Pose Estimate"
    "clock": ("clock", "rosgraph_msgs/msg/Clock"),
    "goals": ("racetree/goals", "json"),
    "mission": ("racetree/mission", "text"),  # a mission name (racetree/mission.py)
    "status": ("racetree/status", "json"),
    "tree": ("racetree/tree", "json"),
    "events": ("racetree/events", "json"),
    "alive": ("racetree/alive", "liveliness"),
}


@dataclass
class ZenohSettings:
    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    namespace: str | None = None
    config_file: str | None = None
    multicast_scouting: bool = False


#: Input watchdog deadlines, s (racetree.watchdog): 6-10 periods of each input's usual rate (LiDAR
#: 40 Hz, odometry 50 Hz, camera 15-30 Hz, particle filter 20-40 Hz), so a late or lost sample or
#: two is no stop; the LiDAR's short enough that the car stops within 0.3 s of its last scan (1.2 m
#: at 4 m/s). ``clock`` is wall seconds without a sample of the simulator's clock (sim clock only;
#: a simulator on a loaded host pauses for half a second now and then).
MAX_AGE_DEFAULTS: dict[str, float] = {"scan": 0.15, "image": 0.3, "odom": 0.2, "pose": 0.3, "clock": 1.0}


@dataclass
class Limits:
    max_speed: float = 4.0
    max_steering: float = 0.34
    proposal_timeout_s: float = 0.25
    sensor_timeout_s: float = 0.5
    max_goals: int = 100
    max_age: dict[str, float] = field(default_factory=lambda: dict(MAX_AGE_DEFAULTS))
    #: A leaf's update() longer than this (wall s) is reported and counted; None: half the tick period.
    leaf_budget_s: float | None = None
    #: Age a sensor sample by its header stamp too (no younger than now - stamp): only where the
    #: car's clock is the service's (the service runs on the car, or both are synchronised by
    #: chrony/PTP). Off, a stream delayed past its max age passes as fresh; on with clocks apart,
    #: every input reads stale (or none does). The sim clock always ages by stamp (its stamps are sim time).
    stamp_age: bool = False


@dataclass
class Profile:
    name: str = "default"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    key_style: str = "ros2dds"
    ros_domain: int = 0
    ros_distro: str = "jazzy"  # rmw_zenoh only: humble keys carry TypeHashNotSupported
    keys: dict[str, str] = field(default_factory=lambda: {c: k for c, (k, _) in CHANNELS.items()})
    clock: str = "wall"
    tick_hz: float = 50.0
    limits: Limits = field(default_factory=Limits)
    #: Command to wheels (bridge, mux, VESC), s: controllers that predict ahead use it (0: unknown).
    actuation_latency_s: float = 0.0
    source: str = "<defaults>"

    def key(self, channel: str) -> str:
        return self.keys[channel]

    @staticmethod
    def typename(channel: str) -> str:
        return CHANNELS[channel][1]


_SECTIONS: dict[str, dict[str, type | tuple]] = {
    "zenoh": {"mode": str, "connect": list, "listen": list, "namespace": (str, type(None)),
              "config_file": (str, type(None)), "multicast_scouting": bool},
    "limits": {"max_speed": float, "max_steering": float, "proposal_timeout_s": float,
               "sensor_timeout_s": float, "max_goals": int, "max_age": dict, "leaf_budget_s": float,
               "stamp_age": bool},
    "rates": {"tick_hz": float},
    "car": {"actuation_latency_s": float},
}
_TOP: dict[str, type | tuple] = {"name": str, "key_style": str, "ros_domain": int, "ros_distro": str, "clock": str,
                                 "zenoh": dict, "limits": dict, "rates": dict, "car": dict, "keys": dict}
_CHOICES = {"key_style": ("ros2dds", "rmw_zenoh"), "ros_distro": ("humble", "iron", "jazzy", "kilted", "rolling"), "clock": ("wall", "sim"), "mode": ("peer", "client", "router")}


def resolve(name_or_path: str) -> Path:
    candidate = PROFILE_DIR / f"{name_or_path}.yaml"
    return candidate if candidate.exists() else Path(name_or_path)


def available() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def load_profile(name_or_path: str) -> Profile:
    """Load and validate a profile; every problem is reported at once as an :class:`InputError`."""
    path = resolve(name_or_path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError([Diagnostic(str(path), 1, 1, f"cannot read profile ({exc.strerror or exc});"
                                     f" built-in profiles: {', '.join(available())}")]) from None
    file = str(path)
    doc = compose_yaml(file, text)
    problems: list[Diagnostic] = []
    profile = Profile(name=path.stem, source=file)
    if doc is None:
        return profile
    if not isinstance(doc, yaml.MappingNode):
        raise InputError([Diagnostic.at(file, doc, "a profile must be a mapping")])
    for key, key_node, value_node in mapping_items(file, doc, problems):
        if key not in _TOP:
            problems.append(Diagnostic.at(file, key_node, f"unknown profile field '{key}' (known: {', '.join(_TOP)})"))
            continue
        if key in _SECTIONS:
            _section(file, key, value_node, profile, problems)
        elif key == "keys":
            _keys(file, value_node, profile, problems)
        else:
            value = _typed(file, key, value_node, _TOP[key], problems)
            if value is not None:
                setattr(profile, key, value)
    if problems:
        raise InputError(problems)
    return profile


def _typed(file: str, key: str, node: yaml.Node, kind, problems: list[Diagnostic]) -> Any:
    value = to_python(node)
    ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, float))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        want = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        problems.append(Diagnostic.at(file, node, f"'{key}' must be {want}, got {value!r}"))
        return None
    if key in _CHOICES and value not in _CHOICES[key]:
        problems.append(Diagnostic.at(file, node, f"'{key}' must be one of {', '.join(_CHOICES[key])}, got {value!r}"))
        return None
    if isinstance(value, float) and not value > 0:
        problems.append(Diagnostic.at(file, node, f"'{key}' must be positive, got {value!r}"))
        return None
    if key in ("connect", "listen") and not all(isinstance(e, str) and "/" in e for e in value):
        problems.append(Diagnostic.at(file, node, f"'{key}' must be a list of endpoints like tcp/127.0.0.1:7447"))
        return None
    return value


def _section(file: str, section: str, node: yaml.Node, profile: Profile, problems: list[Diagnostic]) -> None:
    if not isinstance(node, yaml.MappingNode):
        problems.append(Diagnostic.at(file, node, f"'{section}' must be a mapping"))
        return
    fields = _SECTIONS[section]
    target = {"zenoh": profile.zenoh, "limits": profile.limits, "rates": profile, "car": profile}[section]
    for key, key_node, value_node in mapping_items(file, node, problems):
        if key not in fields:
            problems.append(Diagnostic.at(file, key_node, f"unknown field '{section}.{key}' (known: {', '.join(fields)})"))
            continue
        if key == "max_age":
            _max_age(file, value_node, profile, problems)
            continue
        value = _typed(file, key, value_node, fields[key], problems)
        if value is not None or fields[key] == (str, type(None)):
            setattr(target, key, value)


def _max_age(file: str, node: yaml.Node, profile: Profile, problems: list[Diagnostic]) -> None:
    """``limits.max_age: {scan: 0.15, ...}``: only the inputs named change from their defaults."""
    if not isinstance(node, yaml.MappingNode):
        problems.append(Diagnostic.at(file, node, "'limits.max_age' must map inputs to seconds, "
                                      f"e.g. {{scan: 0.15}} (inputs: {', '.join(MAX_AGE_DEFAULTS)})"))
        return
    for channel, key_node, value_node in mapping_items(file, node, problems):
        if channel not in MAX_AGE_DEFAULTS:
            problems.append(Diagnostic.at(file, key_node, f"unknown input 'limits.max_age.{channel}' "
                                          f"(inputs: {', '.join(MAX_AGE_DEFAULTS)})"))
            continue
        value = _typed(file, f"max_age.{channel}", value_node, float, problems)
        if value is not None:
            profile.limits.max_age[channel] = value


def _keys(file: str, node: yaml.Node, profile: Profile, problems: list[Diagnostic]) -> None:
    if not isinstance(node, yaml.MappingNode):
        problems.append(Diagnostic.at(file, node, "'keys' must map channels to Zenoh keys"))
        return
    for channel, key_node, value_node in mapping_items(file, node, problems):
        if channel not in CHANNELS:
            problems.append(Diagnostic.at(file, key_node, f"unknown channel '{channel}' (channels: {', '.join(CHANNELS)})"))
            continue
        key = to_python(value_node)
        if not isinstance(key, str) or not key.strip("/") or any(c in key for c in "*$?#"):
            problems.append(Diagnostic.at(file, value_node, f"key for '{channel}' must be a plain Zenoh key, got {key!r}"))
            continue
        profile.keys[channel] = key.strip("/")


def zenoh_config(profile: Profile, connect: list[str] | None = None, listen: list[str] | None = None,
                 mode: str | None = None):
    """The session config (a ``zenoh.Config``): the profile's Zenoh file (TLS, ACL, ...) first, then
    its settings on top. Here rather than in the service's bus so the deadman, which must not share
    the service's code path, builds its session the same way."""
    import zenoh  # only the processes that open a session pay for it

    z = profile.zenoh
    conf = zenoh.Config.from_file(z.config_file) if z.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode or z.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    if conf.get_json("connect/retry") == "null":  # unless the profile's Zenoh file chose its own
        conf.insert_json5("connect/retry", RECONNECT_RETRY)
    endpoints = connect if connect is not None else z.connect
    if endpoints:
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    endpoints = listen if listen is not None else z.listen
    if endpoints:
        conf.insert_json5("listen/endpoints", json.dumps(endpoints))
    if z.namespace and profile.key_style == "ros2dds":
        # ros2dds keys are plain names, so Zenoh's own namespace prefixes them (as the bridge's
        # `namespace` option does); rmw_zenoh keys start with the domain, so its style places the
        # namespace inside the key and the JSON keys get the prefix from the Bus.
        conf.insert_json5("namespace", json.dumps(z.namespace))
    return conf
