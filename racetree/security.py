"""``racetree security init DIR``: the CA, certificates, passwords and access-control policy that keep a
laptop on the car's Wi-Fi from driving it.

What it writes (docs/security.md has the threat model and key rotation):

* ``ca/ca.pem`` and ``ca/ca.key``: a CA that signs every certificate below. Keep the key off the car.
* ``certs/<identity>.pem|.key``: the car's router (CN = the car's name, SANs for ``--host``,
  localhost and 127.0.0.1) and one client certificate per identity: ``racetree-service``,
  ``racetree-deadman``, ``operator-<name>`` and ``observer-<name>``.
* ``car/passwords.txt``: the router's user/password dictionary (``transport/auth/usrpwd``).
* ``car/zenohd.json5``: the car's router: TLS listener with mTLS (a client must present a
  certificate the CA signed), user/password authentication, and the access-control policy:

  - the service (``racetree-service``) may put and declare anything: only it drives;
  - the deadman may put on the safety and events keys and watch drive commands and liveliness;
  - operators may put goals (``racetree/goals``, RViz ``shell_points``) and mission switches
    (``racetree/mission/**``) and read everything;
  - observers may read ``racetree/**`` (status, events, the tree) and nothing else, not the camera;
  - anyone else, and anything not listed, is refused (``default_permission: deny``).

  A subject is matched on its user name and its certificate's common name together, so a stolen
  password without the key (or the reverse) gets nothing.
* ``clients/<identity>.json5``: the Zenoh config each client loads (a profile's
  ``zenoh.config_file``, ``racetree goal --zenoh-config``, ``zenoh --config``).
* ``security.json``: what was generated (names, hosts, keys), so ``racetree deploy --security DIR``
  and ``--rotate`` find everything; passwords live only in the config files.

Certificates come from the ``openssl`` command (on every Ubuntu car and laptop): no Python
dependency, and docs/security.md can give the same commands for rotating a key by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from racetree.profile import CHANNELS

SERVICE, DEADMAN = "racetree-service", "racetree-deadman"
DEFAULT_PORT = 7447
ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
       "declare_liveliness_subscriber", "liveliness_query"]
READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
DELIVER = ["put", "delete", "reply", "liveliness_token", "declare_queryable", "declare_subscriber"]


class SecurityError(Exception):
    pass


@dataclass
class Layout:
    """Where each file of a security directory is, under some root (the laptop's DIR or the car's)."""

    root: Path

    def ca(self) -> Path:
        return self.root / "ca" / "ca.pem"

    def ca_key(self) -> Path:
        return self.root / "ca" / "ca.key"

    def cert(self, identity: str) -> Path:
        return self.root / "certs" / f"{identity}.pem"

    def key(self, identity: str) -> Path:
        return self.root / "certs" / f"{identity}.key"

    def passwords(self) -> Path:
        return self.root / "car" / "passwords.txt"

    def router_config(self) -> Path:
        return self.root / "car" / "zenohd.json5"

    def client_config(self, identity: str) -> Path:
        return self.root / "clients" / f"{identity}.json5"

    def manifest(self) -> Path:
        return self.root / "security.json"


# --- the policy ---------------------------------------------------------------------------------

def access_control(keys: dict[str, str], operators: list[str], observers: list[str]) -> dict:
    """The car router's ``access_control`` section for these identities and the profile's keys."""
    k = {c: keys.get(c, default) for c, (default, _) in CHANNELS.items()}
    rules = [
        {"id": "service_all", "messages": ALL, "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "deadman_put", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [k["safety"], k["events"]]},
        {"id": "deadman_watch", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "flows": ["ingress"], "permission": "allow", "key_exprs": [k["drive"], f"{k['alive']}/**"]},
        {"id": "deadman_deliver", "messages": DELIVER, "flows": ["egress"], "permission": "allow",
         "key_exprs": [k["drive"], f"{k['alive']}/**", k["safety"], k["events"]]},
        {"id": "operator_command", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [k["goals"], "racetree/mission/**", k["clicked_goals"], k["initialpose"]]},
        {"id": "read_all", "messages": READ, "flows": ["ingress"], "permission": "allow", "key_exprs": ["**"]},
        {"id": "deliver_all", "messages": DELIVER, "flows": ["egress"], "permission": "allow", "key_exprs": ["**"]},
        {"id": "read_racetree", "messages": READ, "flows": ["ingress"], "permission": "allow",
         "key_exprs": ["racetree/**"]},
        {"id": "deliver_racetree", "messages": DELIVER, "flows": ["egress"], "permission": "allow",
         "key_exprs": ["racetree/**"]},
    ]
    subjects = [_subject("service", [SERVICE]), _subject("deadman", [DEADMAN])]
    policies = [{"id": "service", "subjects": ["service"], "rules": ["service_all"]},
                {"id": "deadman", "subjects": ["deadman"], "rules": ["deadman_put", "deadman_watch", "deadman_deliver"]}]
    if operators:
        subjects.append(_subject("operators", [f"operator-{n}" for n in operators]))
        policies.append({"id": "operators", "subjects": ["operators"],
                         "rules": ["operator_command", "read_all", "deliver_all"]})
    if observers:
        subjects.append(_subject("observers", [f"observer-{n}" for n in observers]))
        policies.append({"id": "observers", "subjects": ["observers"], "rules": ["read_racetree", "deliver_racetree"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _subject(sid: str, identities: list[str]) -> dict:
    # usernames and cert_common_names in one subject must both match (Zenoh takes their product)
    return {"id": sid, "usernames": identities, "cert_common_names": identities}


# --- configs ------------------------------------------------------------------------------------

def router_config(layout: Layout, manifest: dict, listen: list[str] | None = None) -> dict:
    """The car router's security config; ``racetree deploy`` adds the ros2dds plugin to it."""
    port = manifest["port"]
    return {
        "mode": "router",
        "listen": {"endpoints": listen or [f"tls/0.0.0.0:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"root_ca_certificate": str(layout.ca()), "listen_private_key": str(layout.key(manifest["car"])),
                             "listen_certificate": str(layout.cert(manifest["car"])), "enable_mtls": True}},
            "auth": {"usrpwd": {"dictionary_file": str(layout.passwords())}},
        },
        "access_control": access_control(manifest.get("keys", {}), manifest["operators"], manifest["observers"]),
    }


def client_config(layout: Layout, identity: str, password: str, connect: list[str]) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(layout.ca()), "enable_mtls": True,
                             "connect_private_key": str(layout.key(identity)),
                             "connect_certificate": str(layout.cert(identity))}},
            "auth": {"usrpwd": {"user": identity, "password": password}},
        },
    }


ACL_CHANNELS = ("drive", "safety", "goals", "clicked_goals", "initialpose", "events", "alive")


def keys_mismatch(manifest: dict, keys: dict[str, str]) -> list[str]:
    """The channels whose key the access control was written for differs from ``keys`` (a profile's)."""
    written = manifest.get("keys", {})
    return [c for c in ACL_CHANNELS if written.get(c, CHANNELS[c][0]) != keys.get(c, CHANNELS[c][0])]


def identities(manifest: dict) -> list[str]:
    return [SERVICE, DEADMAN, *(f"operator-{n}" for n in manifest["operators"]),
            *(f"observer-{n}" for n in manifest["observers"])]


def read_passwords(layout: Layout) -> dict[str, str]:
    out = {}
    for line in layout.passwords().read_text().splitlines():
        user, _, password = line.partition(":")
        if user:
            out[user] = password
    return out


def load_manifest(directory: Path) -> dict:
    path = Layout(Path(directory)).manifest()
    try:
        return json.loads(path.read_text())
    except OSError:
        raise SecurityError(f"{path}: not a security directory (run `racetree security init {directory}`)") from None


def write_configs(layout: Layout, manifest: dict, passwords: dict[str, str], connect_host: str | None = None) -> None:
    """(Re)write the router and client configs under ``layout`` from the manifest and passwords."""
    host = connect_host or manifest["hosts"][0]
    connect = [f"tls/{host}:{manifest['port']}"]
    _write_json(layout.router_config(), router_config(layout, manifest))
    for identity in identities(manifest):
        _write_json(layout.client_config(identity), client_config(layout, identity, passwords[identity], connect), secret=True)


def _write_json(path: Path, data: dict, secret: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_private(path, json.dumps(data, indent=2) + "\n") if secret else path.write_text(json.dumps(data, indent=2) + "\n")


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


# --- certificates (openssl) ----------------------------------------------------------------------

def _openssl(*args: str) -> None:
    if shutil.which("openssl") is None:
        raise SecurityError("the openssl command is needed (apt install openssl)")
    result = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise SecurityError(f"openssl {args[0]} failed: {result.stderr.strip()}")


def make_ca(layout: Layout, name: str, days: int) -> None:
    layout.ca().parent.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-sha256",
             "-days", str(days), "-subj", f"/CN=racetree CA {name}", "-keyout", str(layout.ca_key()),
             "-out", str(layout.ca()), "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    os.chmod(layout.ca_key(), 0o600)


def issue(layout: Layout, identity: str, days: int, server_names: list[str] | None = None) -> None:
    """A certificate for ``identity`` (its CN) signed by the CA; with ``server_names``, a server one."""
    key, cert = layout.key(identity), layout.cert(identity)
    key.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-sha256",
                 "-subj", f"/CN={identity}", "-keyout", str(key), "-out", str(csr))
        os.chmod(key, 0o600)
        lines = ["basicConstraints=CA:FALSE", "keyUsage=critical,digitalSignature,keyEncipherment"]
        if server_names:
            sans = [f"IP:{n}" if _is_ip(n) else f"DNS:{n}" for n in server_names]
            lines += ["extendedKeyUsage=serverAuth,clientAuth", f"subjectAltName={','.join(sans)}"]
        else:
            lines += ["extendedKeyUsage=clientAuth", f"subjectAltName=DNS:{identity}"]
        ext.write_text("\n".join(lines) + "\n")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(layout.ca()), "-CAkey", str(layout.ca_key()),
                 "-CAcreateserial", "-CAserial", str(Path(tmp) / "ca.srl"), "-days", str(days), "-sha256",
                 "-extfile", str(ext), "-out", str(cert))


def _is_ip(name: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


# --- init / rotate -------------------------------------------------------------------------------

def init(directory: Path, car: str = "car", hosts: list[str] | None = None, operators: list[str] | None = None,
         observers: list[str] | None = None, port: int = DEFAULT_PORT, days: int = 365, rotate: bool = False,
         new_ca: bool = False, keys: dict[str, str] | None = None) -> dict:
    """Generate (or with ``rotate``, reissue) everything; returns the manifest."""
    directory = Path(directory).resolve()
    layout = Layout(directory)
    if rotate:
        old = load_manifest(directory)
        car, port = old["car"], old["port"]
        hosts = hosts or old["hosts"]
        operators = old["operators"] if operators is None else operators
        observers = old["observers"] if observers is None else observers
        keys = old.get("keys", {}) if keys is None else keys
    elif layout.manifest().exists():
        raise SecurityError(f"{directory} already holds a security setup; use --rotate to reissue keys")
    for name in [car, *(operators or []), *(observers or [])]:
        if not name or not all(c.isalnum() or c in "-_." for c in name):
            raise SecurityError(f"names may use letters, digits, '-', '_' and '.': {name!r}")
    hosts = list(dict.fromkeys([*(hosts or []), "localhost", "127.0.0.1"]))
    manifest = {"car": car, "hosts": hosts, "port": port, "operators": list(operators or []),
                "observers": list(observers or []), "keys": dict(keys or {}), "days": days}
    if new_ca or not layout.ca().exists():
        make_ca(layout, car, days * 5)
    issue(layout, car, days, server_names=hosts)
    passwords = {identity: secrets.token_urlsafe(18) for identity in identities(manifest)}
    for identity in identities(manifest):
        issue(layout, identity, days)
    layout.passwords().parent.mkdir(parents=True, exist_ok=True)
    _write_private(layout.passwords(), "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    write_configs(layout, manifest, passwords)
    layout.manifest().write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="security_command", required=True, metavar="ACTION")
    q = sub.add_parser("init", help="generate a CA, certificates, passwords and the car's ACL into DIR")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--car", default="car", help="the car's name: its router certificate's CN (default car)")
    q.add_argument("--host", action="append", metavar="NAME_OR_IP",
                   help="how clients reach the car (its certificate's SANs; the first goes in the client configs); repeatable")
    q.add_argument("--operator", action="append", default=None, metavar="NAME",
                   help="an operator who may send goals and read everything; repeatable")
    q.add_argument("--observer", action="append", default=None, metavar="NAME",
                   help="someone who may read racetree/** (status, events) only; repeatable")
    q.add_argument("--port", type=int, default=DEFAULT_PORT)
    q.add_argument("--days", type=int, default=365, help="certificate lifetime (the CA's is five times this)")
    q.add_argument("--profile", help="take the drive/safety/goal keys from this car profile (default: the defaults)")
    q.add_argument("--rotate", action="store_true",
                   help="reissue every certificate and password in an existing DIR (keeps the CA unless --new-ca)")
    q.add_argument("--new-ca", action="store_true", help="with --rotate: a new CA too (every client needs the new files)")


def run(args: argparse.Namespace) -> int:
    keys = None
    if args.profile:
        from racetree.diagnostics import InputError
        from racetree.profile import load_profile

        try:
            keys = load_profile(args.profile).keys
        except InputError as exc:
            print(exc, file=sys.stderr)
            return 2
    try:
        manifest = init(Path(args.dir), args.car, args.host, args.operator, args.observer, args.port, args.days,
                        args.rotate, args.new_ca, keys)
    except SecurityError as exc:
        print(f"racetree security: {exc}", file=sys.stderr)
        return 2
    layout = Layout(Path(args.dir).resolve())
    print(f"racetree security: {'reissued' if args.rotate else 'wrote'} {layout.root}")
    print(f"  car router config:  {layout.router_config()}  (racetree deploy --security {args.dir} installs it)")
    for identity in identities(manifest):
        print(f"  client config:      {layout.client_config(identity)}")
    print(f"  e.g. racetree goal 1,2 --zenoh-config {layout.client_config(identities(manifest)[-1])}")
    print("  keep ca/ca.key off the car; hand each person only their clients/<name>.json5 and certs/<name>.*")
    return 0
