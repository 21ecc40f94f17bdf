"""`racetree security init` and its configs, run by the real zenohd the project builds.

The car's router (zenohd 1.10.2, scripts/build_zenoh_bridge.sh) loads the generated
car/zenohd.json5 (listen endpoint moved to a free loopback port). A real `racetree run` service
connects with its own generated config, and clients of each kind try their luck, from Python and
from zenoh-cli (the `zenoh` command):

* an observer (authenticated, read-only) and an operator put drive commands: neither reaches the
  car's drive key; the observer's goals never reach the service; the operator's goals do;
* a stolen password without its certificate (another identity's certificate) gets nothing;
* a client without a certificate signed by the CA, without the CA, with a wrong password, or
  over plain TCP cannot connect at all.
"""

from __future__ import annotations

import base64
import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bridges import cdr
from bridges.types import Drive
from racetree.profile import load_profile
from racetree.security import DEADMAN, SERVICE, Layout, init, load_manifest, read_passwords
from tests.conftest import REPO, free_port
from tests.conftest_bridge import bridge_cache_dir

DRIVE_KEY = "vesc/input/navigation"  # the course car's drive key (its profile)
ZENOH_CLI = Path(sys.executable).with_name("zenoh")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "racetree", *args]


def test_init_writes_private_keys_and_refuses_to_overwrite(tmp_path):
    d = tmp_path / "sec"
    manifest = init(d, car="car1", hosts=["car1.local", "192.168.1.2"], operators=["alice"], observers=["bob"])
    layout = Layout(d.resolve())
    for path in (layout.ca_key(), layout.key(SERVICE), layout.passwords(), layout.client_config("operator-alice")):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    text = subprocess.run(["openssl", "x509", "-in", str(layout.cert("car1")), "-noout", "-subject", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert "CN=car1" in text.replace(" ", "") and "car1.local" in text and "192.168.1.2" in text and "127.0.0.1" in text
    subprocess.run(["openssl", "verify", "-CAfile", str(layout.ca()), str(layout.cert("operator-alice"))], check=True,
                   capture_output=True)
    assert manifest["operators"] == ["alice"] and set(read_passwords(layout)) >= {SERVICE, DEADMAN, "observer-bob"}
    again = subprocess.run(_cli("security", "init", str(d)), capture_output=True, text=True, cwd=REPO)
    assert again.returncode == 2 and "--rotate" in again.stderr
    bad = subprocess.run(_cli("security", "init", str(tmp_path / "x"), "--operator", "eve/../x"), capture_output=True,
                         text=True, cwd=REPO)
    assert bad.returncode == 2 and "names may use" in bad.stderr


def test_rotate_reissues_certificates_and_passwords_but_keeps_the_ca(tmp_path):
    d = tmp_path / "sec"
    init(d, operators=["alice"])
    layout = Layout(d.resolve())
    ca, cert, pw = layout.ca().read_bytes(), layout.cert(SERVICE).read_bytes(), read_passwords(layout)
    init(d, rotate=True)
    assert layout.ca().read_bytes() == ca
    assert layout.cert(SERVICE).read_bytes() != cert and read_passwords(layout)[SERVICE] != pw[SERVICE]
    assert load_manifest(d)["operators"] == ["alice"]
    init(d, rotate=True, new_ca=True)
    assert layout.ca().read_bytes() != ca


# --- against zenohd -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def secured_car(tmp_path_factory):
    zenohd = bridge_cache_dir() / "zenohd"
    if not zenohd.is_file():
        pytest.skip(f"zenohd not cached in {bridge_cache_dir()}; run scripts/build_zenoh_bridge.sh once")
    d = tmp_path_factory.mktemp("secured")
    init(d / "sec", car="car", operators=["alice"], observers=["bob"], keys=load_profile("course_car").keys)
    layout = Layout((d / "sec").resolve())
    port = free_port()
    conf = json.loads(layout.router_config().read_text())
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    (d / "zenohd.json5").write_text(json.dumps(conf))
    log = open(d / "zenohd.log", "wb")  # noqa: SIM115
    router = subprocess.Popen([str(zenohd), "-c", str(d / "zenohd.json5")], stdout=log, stderr=subprocess.STDOUT)
    endpoint = f"tls/localhost:{port}"
    # the service, as deployed: the course car profile with the generated config
    profile = (REPO / "racetree/profiles/course_car.yaml").read_text().replace(
        "  mode: client\n", f"  mode: client\n  config_file: {layout.client_config(SERVICE)}\n")
    (d / "profile.yaml").write_text(profile)
    (d / "tree.yaml").write_text("name: parked\nroot:\n  type: Stop\n  reason: parked\n")
    service = None
    try:
        _wait_open(layout, "operator-alice", endpoint)
        service = subprocess.Popen(_cli("run", str(d / "tree.yaml"), "--profile", str(d / "profile.yaml"),
                                        "--connect", endpoint, "--quiet"), cwd=REPO, stdout=subprocess.DEVNULL,
                                   stderr=open(d / "service.log", "wb"))  # noqa: SIM115
        with zenoh.open(_config(layout, "operator-alice", endpoint)) as operator:
            assert _wait_for(lambda: _service_status(operator) is not None, 30), (d / "service.log").read_text()
        yield {"layout": layout, "endpoint": endpoint, "dir": d, "service": service}
    finally:
        for proc in (service, router):
            if proc is not None:
                proc.terminate()
                proc.wait(10)
        log.close()


def _config(layout: Layout, identity: str, endpoint: str, mutate=None) -> zenoh.Config:
    conf = json.loads(layout.client_config(identity).read_text())
    conf["connect"]["endpoints"] = [endpoint]
    if mutate:
        mutate(conf)
    return zenoh.Config.from_json5(json.dumps(conf))


def _wait_open(layout: Layout, identity: str, endpoint: str, timeout: float = 20) -> None:
    end = time.monotonic() + timeout
    while True:
        try:
            zenoh.open(_config(layout, identity, endpoint)).close()
            return
        except zenoh.ZError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


class Recorder:
    def __init__(self, session: zenoh.Session, *keys: str):
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self, key: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.got if k == key]


def _wait_for(predicate, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def _drive(speed: float) -> bytes:
    return cdr.DRIVE.encode(Drive(time.time(), speed, 0.0))


@pytest.mark.slow
def test_only_the_service_drives_and_only_operators_send_goals(secured_car):
    layout, ep = secured_car["layout"], secured_car["endpoint"]
    car = zenoh.open(_config(layout, DEADMAN, ep))  # watches the drive key, as the car's mux input would
    operator = zenoh.open(_config(layout, "operator-alice", ep))
    observer = zenoh.open(_config(layout, "observer-bob", ep))
    # alice's certificate with the service's real password: a stolen password
    stolen = zenoh.open(_config(layout, "operator-alice", ep, lambda c: c["transport"]["auth"]["usrpwd"].update(
        user=SERVICE, password=read_passwords(layout)[SERVICE])))
    try:
        drive = Recorder(car, DRIVE_KEY)
        events = Recorder(operator, "racetree/events")
        bob_sees = Recorder(observer, "racetree/**")
        for session in (operator, observer, stolen):
            session.put(DRIVE_KEY, _drive(3.0))
        observer.put("racetree/goals", json.dumps({"goals": [[9, 9]]}))
        stolen.put("racetree/goals", json.dumps({"goals": [[8, 8]]}))
        operator.put("racetree/goals", json.dumps({"goals": [[1, 2]]}))
        assert _wait_for(lambda: any(json.loads(p)["type"] == "goal_accepted" for p in events.payloads("racetree/events")))
        time.sleep(0.5)
        accepted = [json.loads(p) for p in events.payloads("racetree/events")]
        accepted = [e["goals"] for e in accepted if e["type"] in ("goal_accepted", "goal_rejected")]
        assert accepted == [[[1, 2]]], accepted  # only alice's goal reached the service
        speeds = {cdr.DRIVE.decode(p).speed for p in drive.payloads(DRIVE_KEY)}
        assert 3.0 not in speeds, "an unauthorised drive command reached the car's drive key"
        assert speeds == {0.0}, speeds  # the service's own (parked) commands do arrive
        status = _service_status(operator)
        assert status and status["goals"] == [[1.0, 2.0]]
        # the observer reads racetree/** (it saw the service's events) but got nothing else
        assert bob_sees.payloads("racetree/events") and not _service_status(stolen)
    finally:
        for s in (car, operator, observer, stolen):
            s.close()


def _service_status(session: zenoh.Session) -> dict | None:
    for reply in session.get("racetree/status", timeout=2):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


@pytest.mark.slow
def test_clients_without_the_cas_certificate_or_credentials_cannot_connect(secured_car):
    layout, ep = secured_car["layout"], secured_car["endpoint"]
    init(secured_car["dir"] / "other_ca", operators=["mallory"])  # a CA of their own
    foreign = Layout((secured_car["dir"] / "other_ca").resolve())

    def no_cert(c):
        tls = c["transport"]["link"]["tls"]
        del tls["connect_certificate"], tls["connect_private_key"]

    def foreign_cert(c):
        c["transport"]["link"]["tls"].update(connect_certificate=str(foreign.cert("operator-mallory")),
                                             connect_private_key=str(foreign.key("operator-mallory")))

    def foreign_ca(c):  # trusts only its own CA, so it cannot verify the car either
        c["transport"]["link"]["tls"]["root_ca_certificate"] = str(foreign.ca())

    def wrong_password(c):
        c["transport"]["auth"]["usrpwd"]["password"] = "guess"

    def no_password(c):
        del c["transport"]["auth"]

    def plain_tcp(c):
        c["connect"]["endpoints"] = [ep.replace("tls/localhost", "tcp/127.0.0.1")]

    for mutate in (no_cert, foreign_cert, foreign_ca, wrong_password, no_password, plain_tcp):
        with pytest.raises(zenoh.ZError):
            zenoh.open(_config(layout, "operator-alice", ep, mutate)).close()
            pytest.fail(f"{mutate.__name__}: connected")


@pytest.mark.slow
def test_the_same_with_zenoh_cli_as_the_client(secured_car, tmp_path):
    if not ZENOH_CLI.exists():
        pytest.skip("zenoh-cli is not installed (the dev extra has it)")
    layout, ep = secured_car["layout"], secured_car["endpoint"]
    watcher = zenoh.open(_config(layout, DEADMAN, ep))
    operator = zenoh.open(_config(layout, "operator-alice", ep))
    try:
        drive = Recorder(watcher, DRIVE_KEY)
        events = Recorder(operator, "racetree/events")
        time.sleep(0.2)
        stop = base64.b64encode(_drive(3.0)).decode()

        def cli(identity: str, *args: str, conf: Path | None = None) -> subprocess.CompletedProcess:
            return subprocess.run([str(ZENOH_CLI), "--mode", "client", "--config", str(conf or layout.client_config(identity)),
                                   "--connect", ep,
                                   *args], capture_output=True, text=True, timeout=60)

        assert cli("observer-bob", "put", "-k", DRIVE_KEY, "--encoder", "base64", "-v", stop).returncode == 0
        assert cli("observer-bob", "put", "-k", "racetree/goals", "-v", '{"goals": [[7, 7]]}').returncode == 0
        assert cli("operator-alice", "put", "-k", DRIVE_KEY, "--encoder", "base64", "-v", stop).returncode == 0
        assert cli("operator-alice", "put", "-k", "racetree/goals", "-v", '{"goals": [[3, 4]]}').returncode == 0
        assert _wait_for(lambda: any(json.loads(p).get("goals") == [[3, 4]] for p in events.payloads("racetree/events")))
        time.sleep(0.3)
        goals = [json.loads(p).get("goals") for p in events.payloads("racetree/events")]
        assert [[7, 7]] not in goals, "zenoh-cli as observer got a goal through"
        assert 3.0 not in {cdr.DRIVE.decode(p).speed for p in drive.payloads(DRIVE_KEY)}
        # operators read everything, zenoh-cli included: the service's status
        got = cli("operator-alice", "get", "-s", "racetree/status", "--decoder", "text")
        assert got.returncode == 0 and '"goals"' in got.stdout, got.stdout + got.stderr
        # without a certificate from the CA, zenoh-cli does not get in
        conf = json.loads(layout.client_config("operator-alice").read_text())
        del conf["transport"]["link"]["tls"]["connect_certificate"], conf["transport"]["link"]["tls"]["connect_private_key"]
        (tmp_path / "nocert.json5").write_text(json.dumps(conf))
        denied = cli("operator-alice", "put", "-k", "racetree/goals", "-v", '{"goals": [[5, 5]]}',
                     conf=tmp_path / "nocert.json5")
        assert denied.returncode != 0, denied.stdout + denied.stderr
        time.sleep(0.3)
        assert [[5, 5]] not in [json.loads(p).get("goals") for p in events.payloads("racetree/events")]
    finally:
        watcher.close()
        operator.close()
    assert os.path.exists(secured_car["dir"] / "zenohd.log")


@pytest.mark.slow
def test_racetree_goal_with_an_operator_config_is_accepted_and_an_observer_is_not_heard(secured_car):
    layout, ep = secured_car["layout"], secured_car["endpoint"]

    def goal(identity: str) -> subprocess.CompletedProcess:
        return subprocess.run(_cli("goal", "6,7", "--zenoh-config", str(layout.client_config(identity)), "--connect", ep,
                                   "--wait", "3"), capture_output=True, text=True, cwd=REPO, timeout=60)

    ok = goal("operator-alice")
    assert ok.returncode == 0 and json.loads(ok.stdout)["type"] == "goal_accepted", ok.stdout + ok.stderr
    refused = goal("observer-bob")
    assert refused.returncode == 1 and "no service answered" in refused.stderr, refused.stdout + refused.stderr
