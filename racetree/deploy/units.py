"""The systemd units of a car: the router (zenohd + ros2dds, or the car's zenoh-bridge-ros2dds), the
service and the deadman.

Every path in a unit goes through ``<root>/current``, so switching that link and restarting is an
upgrade or a rollback. ``WorkingDirectory`` is ``<root>/current`` too: a running process's cwd
then resolves to the release it was started from, which is how ``status`` tells what runs.

Without systemd as PID 1 the same files drive :mod:`racetree.deploy.supervise`, which reads only
what it needs (``ExecStart``, ``WorkingDirectory``, ``Environment``, ``Restart``, ``RestartSec``).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROUTER, SERVICE, DEADMAN = "racetree-zenohd", "racetree", "racetree-deadman"
ORDER = (ROUTER, DEADMAN, SERVICE)  # start order; stop in reverse
# The stop path (router -> deadman -> router -> mux) must not wait behind the service or the
# drivers when the car's CPUs are saturated: bench/deadman.py measures the difference.
DEADMAN_NICE, ROUTER_NICE = -10, -5


@dataclass
class Unit:
    name: str
    description: str
    exec_start: list[str]
    working_directory: str
    environment: dict[str, str] = field(default_factory=dict)
    after: list[str] = field(default_factory=list)
    wants: list[str] = field(default_factory=list)
    restart: str = "on-failure"
    restart_sec: float = 1.0
    user: str | None = None
    nice: int = 0  # below 0: scheduled ahead of the rest when the car's CPUs are busy

    def text(self) -> str:
        lines = ["[Unit]", f"Description={self.description}", "StartLimitIntervalSec=0"]
        if self.after:
            lines.append(f"After={' '.join(f'{a}.service' for a in self.after)}")
        if self.wants:
            lines.append(f"Wants={' '.join(f'{w}.service' for w in self.wants)}")
        lines += ["", "[Service]", "Type=simple", f"ExecStart={' '.join(map(_word, self.exec_start))}",
                  f"WorkingDirectory={self.working_directory}"]
        lines += [f"Environment={_quote(f'{k}={v}')}" for k, v in sorted(self.environment.items())]
        if self.user:
            lines.append(f"User={self.user}")
        if self.nice:
            lines.append(f"Nice={self.nice}")
        lines += [f"Restart={self.restart}", f"RestartSec={self.restart_sec:g}", "KillSignal=SIGTERM",
                  "TimeoutStopSec=5", "StandardOutput=journal", "StandardError=journal",
                  f"SyslogIdentifier={self.name}", "", "[Install]", "WantedBy=multi-user.target", ""]
        return "\n".join(lines)


def _word(word: str) -> str:
    if "$" in word:  # systemd would expand it
        raise ValueError(f"a unit's command may not contain '$': {word!r}")
    return _quote(word) if any(c in word for c in " \\'\";%") else word


def _quote(word: str) -> str:
    """One word in systemd's syntax: double quotes with C escapes (which shlex.split reads back);
    ``%`` doubled, or systemd would take it for a specifier."""
    return '"' + word.replace("\\", "\\\\").replace('"', '\\"').replace("%", "%%") + '"'


def parse(path: Path) -> Unit:
    """The fields the supervisor uses, from a unit file this module wrote."""
    values: dict[str, list[str]] = {}
    for raw in Path(path).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";", "[")) or "=" not in line:
            continue
        key, _, value = line.partition("=")
        values.setdefault(key.strip(), []).append(value.strip().replace("%%", "%"))

    def one(key: str, default: str = "") -> str:
        return values.get(key, [default])[-1]

    env = {}
    for item in values.get("Environment", []):
        for word in shlex.split(item):
            k, _, v = word.partition("=")
            env[k] = v
    return Unit(name=Path(path).stem, description=one("Description"), exec_start=shlex.split(one("ExecStart")),
                working_directory=one("WorkingDirectory", "/"), environment=env, restart=one("Restart", "no"),
                restart_sec=float(one("RestartSec", "1").rstrip("s")), nice=int(one("Nice", "0")))


def car_units(root: str, tree: str, router: list[str] | None, router_env: dict[str, str],
              deadman_config: str | None, name: str = "racetree",
              user: str | None = None) -> list[Unit]:
    """The three units (two when the car's router is not ours to run: ``router`` None). The service
    finds its Zenoh config through profile.yaml (``zenoh.config_file``); the deadman, whose
    credentials differ, is given its own."""
    cur = f"{root}/current"
    racetree = f"{cur}/bin/racetree"
    env = {"PYTHONUNBUFFERED": "1"}
    units = []
    after = []
    if router is not None:
        units.append(Unit(ROUTER, "Zenoh router with the ROS 2 bridge (racetree)", router, cur,
                          {"RUST_LOG": "info", **router_env}, user=user, nice=ROUTER_NICE))
        after = [ROUTER]
    deadman = [racetree, "deadman", "--profile", f"{cur}/profile.yaml", "--name", name]
    if deadman_config:
        deadman += ["--zenoh-config", deadman_config]
    units.append(Unit(DEADMAN, "racetree deadman: stops the car when the service is not driving it", deadman, cur,
                      env, after=after, wants=after, restart_sec=0.5, user=user, nice=DEADMAN_NICE))
    service = [racetree, "run", f"{cur}/trees/{tree}", "--profile", f"{cur}/profile.yaml", "--name", name, "--quiet"]
    units.append(Unit(SERVICE, "racetree behaviour-tree service", service, cur, env,
                      after=[*after, DEADMAN], wants=[*after, DEADMAN], user=user))
    return units
