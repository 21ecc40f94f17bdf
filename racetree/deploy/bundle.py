"""Build a bundle on the laptop: everything a car needs to run racetree, with no network on the car.

A bundle is a directory (``racetree deploy --bundle DIR`` writes it for a USB stick; a plain
deploy builds it in a temporary directory and streams it over ssh)::

    bundle.json        release id, version, commit, dependency hash, tree, root, bridge
    install.sh         run on the car: sh install.sh
    requirements.txt   the dependency wheels by name==version (install.sh installs exactly these)
    wheels/            racetree's wheel and every dependency wheel, for the car's Python and CPU
    release/           trees/, maps/, profile.yaml, zenoh/ (router and client configs),
                       security/ (certificates and passwords, with --security), bin/zenohd and
                       plugins/ (with --bridge bundled), units/*.service

Every path inside is where it will be on the car (``<root>/releases/<id>/...``), so the bundle
is built for one root. Each step is a :class:`Step`, so ``--dry-run`` prints the same list it
would run.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import yaml

from racetree import security
from racetree.deploy import units as unit_files
from racetree.loader import load as load_tree
from racetree.profile import load_profile

PROJECT = Path(__file__).resolve().parents[2]
ZENOH_VERSION = "1.10.2"


class DeployError(Exception):
    pass


@dataclass
class Options:
    root: str = "/opt/racetree"
    profile: str = "course_car"
    trees: list[str] = field(default_factory=lambda: [str(PROJECT / "trees" / "track_racing.yaml")])
    maps: list[str] = field(default_factory=lambda: [str(PROJECT / "maps")])
    security: Path | None = None
    bridge: str = "bundled"  # "bundled", "none" or the path of the car's zenoh-bridge-ros2dds
    port: int = 7447
    listen_host: str = "0.0.0.0"
    ros_domain: int = 0
    ros_distro: str = "humble"
    router_env: dict[str, str] = field(default_factory=dict)
    wheelhouse: Path | None = None
    python: str | None = None  # the car's "3.10", when it differs from this one
    machine: str | None = None  # the car's `uname -m`, when it differs
    name: str = "racetree"
    user: str | None = None


@dataclass
class Step:
    what: str
    run: Callable[[], None]


def base_requirements() -> list[str]:
    """racetree's own dependencies (no extras): what the service needs on the car. From the
    pyproject.toml the wheel is built from (an editable install's metadata can be stale)."""
    pyproject = PROJECT / "pyproject.toml"
    if pyproject.is_file():
        import tomllib

        return list(tomllib.loads(pyproject.read_text())["project"]["dependencies"])
    reqs = metadata.requires("racetree") or []
    return [r.split(";")[0].strip() for r in reqs if "extra ==" not in r]


def bridge_binaries() -> tuple[Path, Path]:
    cache = Path(os.environ.get("RACETREE_CACHE") or Path.home() / ".cache" / "racetree") / f"zenoh-{ZENOH_VERSION}"
    zenohd, plugin = cache / "zenohd", cache / "libzenoh_plugin_ros2dds.so"
    if not (zenohd.is_file() and plugin.is_file()):
        raise DeployError(f"zenohd and the ros2dds plugin are not in {cache}: run scripts/build_zenoh_bridge.sh, "
                          "or name the car's bridge with --bridge /usr/bin/zenoh-bridge-ros2dds")
    return zenohd, plugin


def _pip(*args: str) -> None:
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check", *args]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode:
        raise DeployError(f"{' '.join(cmd)} failed:\n{result.stderr.strip()[-2000:]}")


def _index_args(opts: Options) -> list[str]:
    return ["--no-index", "--find-links", str(opts.wheelhouse)] if opts.wheelhouse else []


def _platform_args(opts: Options) -> list[str]:
    here_py = f"{sys.version_info.major}.{sys.version_info.minor}"
    here_machine = os.uname().machine
    if (opts.python in (None, here_py)) and (opts.machine in (None, here_machine)):
        return []
    py = (opts.python or here_py).replace(".", "")
    machine = opts.machine or here_machine
    tags = [f"manylinux_2_{v}_{machine}" for v in (35, 31, 28, 27, 24, 17)] + [f"manylinux2014_{machine}"]
    return ["--only-binary=:all:", "--implementation", "cp", "--python-version", py,
            *(a for t in tags for a in ("--platform", t))]


def git_commit() -> str:
    try:
        sha = subprocess.run(["git", "-C", str(PROJECT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(PROJECT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def deps_hash(wheels: Path) -> str:
    names = sorted(p.name for p in wheels.glob("*.whl") if not p.name.startswith("racetree-"))
    return hashlib.sha256("\n".join(names).encode()).hexdigest()[:12]


_WHEEL = re.compile(r"^(?P<name>[^-]+)-(?P<version>[^-]+)-")


def requirements(wheels: Path) -> str:
    lines = []
    for p in sorted(wheels.glob("*.whl")):
        m = _WHEEL.match(p.name)
        if m and m["name"] != "racetree":
            lines.append(f"{m['name'].replace('_', '-')}=={m['version']}")
    return "\n".join(lines) + "\n"


def local_endpoint(opts: Options) -> str:
    return f"{'tls/localhost' if opts.security else 'tcp/127.0.0.1'}:{opts.port}"


def car_profile(opts: Options, release: str) -> dict:
    """The profile as the service on the car reads it: client of the car's router, with the
    service's credentials when the car is secured. Validated first, so a bad one fails here."""
    profile = load_profile(opts.profile)
    data = yaml.safe_load(Path(profile.source).read_text()) if profile.source != "<defaults>" else {}
    data = data or {}
    z = data.setdefault("zenoh", {})
    z.update(mode="client", connect=[local_endpoint(opts)], listen=[])
    z["config_file"] = (f"{release}/security/clients/{security.SERVICE}.json5" if opts.security else None)
    data["name"] = profile.name
    return data


def router_config(opts: Options, release: str) -> dict:
    listen = [f"{'tls' if opts.security else 'tcp'}/{opts.listen_host}:{opts.port}"]
    if opts.security:
        manifest = security.load_manifest(opts.security)
        conf = security.router_config(security.Layout(Path(release) / "security"), manifest, listen)
    else:
        conf = {"mode": "router", "listen": {"endpoints": listen},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    if opts.bridge != "none":
        conf["plugins"] = {"ros2dds": {"domain": opts.ros_domain}}
    return conf


def copy_security(opts: Options, dest: Path, release: str) -> None:
    """The car's share of the security directory: the CA certificate (not its key), the router's
    and the car-side clients' keys, the password dictionary; configs rewritten for the car's paths."""
    src = security.Layout(Path(opts.security).resolve())
    manifest = security.load_manifest(opts.security)
    out = security.Layout(dest)
    car = security.Layout(Path(release) / "security")
    files = [(src.ca(), out.ca()), (src.passwords(), out.passwords())]
    for identity in (manifest["car"], security.SERVICE, security.DEADMAN):
        files += [(src.cert(identity), out.cert(identity)), (src.key(identity), out.key(identity))]
    for a, b in files:
        b.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(a, b)
    passwords = security.read_passwords(src)
    for identity in (security.SERVICE, security.DEADMAN):
        conf = security.client_config(car, identity, passwords[identity], [local_endpoint(opts)])
        security._write_json(out.client_config(identity), conf, secret=True)


def plan(opts: Options, out: Path) -> tuple[dict, list[Step]]:
    """The bundle's metadata and the steps that write it into ``out`` (which must not exist yet)."""
    version = metadata.version("racetree")
    commit = git_commit()
    release_id = f"{version}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{commit.split('-')[0]}-{secrets.token_hex(2)}"
    release = f"{opts.root}/releases/{release_id}"
    trees = [Path(t) for t in opts.trees]
    for t in trees:
        if not t.is_file():
            raise DeployError(f"no tree file {t}")
        load_tree(t).build()  # a tree with errors stops here (FILE:LINE:COL), not on the car
    if opts.security:  # fail now, not half-way
        wrong = security.keys_mismatch(security.load_manifest(opts.security), load_profile(opts.profile).keys)
        if wrong:
            raise DeployError(f"{opts.security}'s access control names other keys than profile {opts.profile} for "
                              f"{', '.join(wrong)}: run `racetree security init {opts.security} --rotate "
                              f"--profile {opts.profile}`")
    car_profile(opts, release)
    wheels, rel = out / "wheels", out / "release"
    meta = {"release": release_id, "version": version, "commit": commit, "built": time.time(),
            "root": opts.root, "tree": trees[0].name, "trees": [t.name for t in trees], "profile": opts.profile,
            "name": opts.name, "bridge": opts.bridge, "secured": bool(opts.security), "endpoint": local_endpoint(opts),
            "deadman_config": f"{release}/security/clients/{security.DEADMAN}.json5" if opts.security else None,
            "deps": "(hash of the dependency wheels)"}
    target = f" for Python {opts.python} on {opts.machine}" if _platform_args(opts) else ""
    source = f" from {opts.wheelhouse} (no index)" if opts.wheelhouse else " from the package index (pip's cache first)"

    def build_wheel() -> None:
        # From a clean copy of the sources: an in-tree build/ keeps files of deleted modules.
        with tempfile.TemporaryDirectory(prefix="racetree-src-") as tmp:
            src = Path(tmp) / "src"
            shutil.copytree(PROJECT, src, ignore=shutil.ignore_patterns(
                ".git", ".venv", "build", "out", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"))
            args = ["wheel", "--quiet", "--no-deps", *_index_args(opts), "--wheel-dir", str(wheels), str(src)]
            try:  # with this environment's setuptools when it has a recent one: no build env to set up
                _pip(*args[:3], "--no-build-isolation", *args[3:])
            except DeployError:
                _pip(*args)

    def collect() -> None:
        _pip("download", "--quiet", *_index_args(opts), *_platform_args(opts), "--dest", str(wheels),
             *base_requirements())
        (out / "requirements.txt").write_text(requirements(wheels))
        meta["deps"] = deps_hash(wheels)

    def release_files() -> None:
        (rel / "trees").mkdir(parents=True)
        for t in trees:
            shutil.copy2(t, rel / "trees" / t.name)
        for m in opts.maps:
            shutil.copytree(m, rel / "maps", dirs_exist_ok=True, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
        (rel / "profile.yaml").write_text("# Written by racetree deploy for this car; edit the source profile and redeploy.\n"
                                          + yaml.safe_dump(car_profile(opts, release), sort_keys=False))

    def zenoh_files() -> None:
        (rel / "zenoh").mkdir(parents=True)
        if opts.security:
            copy_security(opts, rel / "security", release)
        (rel / "zenoh" / "zenohd.json5").write_text(json.dumps(router_config(opts, release), indent=2) + "\n")

    def bridge() -> None:
        zenohd, plugin = bridge_binaries()
        (rel / "bin").mkdir(exist_ok=True)
        (rel / "plugins").mkdir()
        shutil.copy2(zenohd, rel / "bin" / "zenohd")
        shutil.copy2(plugin, rel / "plugins" / plugin.name)

    def write_units() -> None:
        (rel / "units").mkdir()
        cur = f"{opts.root}/current"
        router = None
        if opts.bridge == "bundled":
            router = [f"{cur}/bin/zenohd", "-c", f"{cur}/zenoh/zenohd.json5", "-P", "ros2dds",
                      "--plugin-search-dir", f"{cur}/plugins"]
        elif opts.bridge != "none":
            router = [opts.bridge, "-c", f"{cur}/zenoh/zenohd.json5"]
        env = {"ROS_DISTRO": opts.ros_distro, **opts.router_env}
        for unit in unit_files.car_units(opts.root, trees[0].name, router, env, meta["deadman_config"], opts.name,
                                         opts.user):
            (rel / "units" / f"{unit.name}.service").write_text(unit.text())

    def finish() -> None:
        script = (Path(__file__).parent / "install.sh").read_text()
        (out / "install.sh").write_text(script.replace("@ROOT@", opts.root).replace("@DEPS@", meta["deps"]))
        (out / "install.sh").chmod(0o755)
        (out / "bundle.json").write_text(json.dumps(meta, indent=2) + "\n")

    steps = [
        Step(f"build the racetree {version} wheel ({commit}){source}", build_wheel),
        Step(f"collect the dependency wheels{target}{source}: {', '.join(base_requirements())}", collect),
        Step(f"copy the trees ({', '.join(t.name for t in trees)}; the service runs {trees[0].name}), the maps "
             f"and the profile {opts.profile} (client of {local_endpoint(opts)})", release_files),
        Step("write the router config" + (f" with TLS, mTLS, passwords and access control from {opts.security}"
                                          if opts.security else " (plain TCP: no --security given)"), zenoh_files),
    ]
    if opts.bridge == "bundled":
        steps.append(Step("bundle zenohd and the ros2dds plugin built by scripts/build_zenoh_bridge.sh", bridge))
    steps += [
        Step("write the systemd units: " + ", ".join(
            [*([unit_files.ROUTER] if opts.bridge != "none" else []), unit_files.DEADMAN, unit_files.SERVICE])
            + " (Restart=on-failure, journald)", write_units),
        Step(f"write install.sh and bundle.json (release {release_id}, root {opts.root})", finish),
    ]
    return meta, steps
