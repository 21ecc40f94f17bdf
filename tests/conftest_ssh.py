"""A real OpenSSH server on 127.0.0.1 for the deploy tests: Debian's sshd with a throwaway host key
and a throwaway user key, on a free port, logging in as the user running the tests.

``sshd_car`` yields a :class:`SshCar` with an ssh config file (``Host car``) that pins the host key
(``StrictHostKeyChecking yes`` against a known_hosts holding only it), so ``racetree deploy --host
car --ssh-config FILE`` runs exactly as against a car. Skipped, with the command that fixes it,
when sshd is not installed (``make test`` installs it: scripts/deploy_test_deps.sh).
"""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

SSHD = Path("/usr/sbin/sshd")


@dataclass
class SshCar:
    host: str
    config: Path
    port: int

    def run(self, command: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(["ssh", "-F", str(self.config), self.host, command], capture_output=True, text=True,
                              check=check, timeout=120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sshd_car(tmp_path_factory):
    if not SSHD.exists() or shutil.which("ssh") is None or shutil.which("ssh-keygen") is None:
        pytest.skip("openssh-server is not installed; run scripts/deploy_test_deps.sh (make test does)")
    d = tmp_path_factory.mktemp("sshd")
    os.chmod(d, 0o700)
    for name in ("host_key", "user_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / name)], check=True)
    (d / "authorized_keys").write_text((d / "user_key.pub").read_text())
    os.chmod(d / "authorized_keys", 0o600)
    port = _free_port()
    user = getpass.getuser()
    (d / "sshd_config").write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {d / 'host_key'}
PidFile {d / 'sshd.pid'}
AuthorizedKeysFile {d / 'authorized_keys'}
PasswordAuthentication no
KbdInteractiveAuthentication no
PubkeyAuthentication yes
PermitRootLogin prohibit-password
UsePAM no
StrictModes no
AllowUsers {user}
Subsystem sftp internal-sftp
""")
    Path("/run/sshd").mkdir(exist_ok=True)  # sshd's privilege separation directory
    host_pub = (d / "host_key.pub").read_text().split()
    (d / "known_hosts").write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
    (d / "ssh_config").write_text(f"""Host car
    HostName 127.0.0.1
    Port {port}
    User {user}
    IdentityFile {d / 'user_key'}
    IdentitiesOnly yes
    UserKnownHostsFile {d / 'known_hosts'}
    StrictHostKeyChecking yes
    BatchMode yes
""")
    log = open(d / "sshd.log", "wb")  # noqa: SIM115 (sshd writes it until the end of the module)
    proc = subprocess.Popen([str(SSHD), "-D", "-e", "-f", str(d / "sshd_config")], stdout=log, stderr=subprocess.STDOUT)
    car = SshCar("car", d / "ssh_config", port)
    try:
        end = time.monotonic() + 15
        while True:
            if proc.poll() is not None:
                pytest.fail(f"sshd exited {proc.returncode}: {(d / 'sshd.log').read_text()[-2000:]}")
            if car.run("true", check=False).returncode == 0:
                break
            if time.monotonic() > end:
                pytest.fail(f"cannot ssh to the test sshd: {(d / 'sshd.log').read_text()[-2000:]}")
            time.sleep(0.2)
        yield car
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()
