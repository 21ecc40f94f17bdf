"""ssh to the car: probe it, stream a bundle to it, run the agent there. Plain OpenSSH client
(``ssh``, ``tar``): whatever the user's ~/.ssh/config and agent say applies."""

from __future__ import annotations

import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path


class RemoteError(Exception):
    def __init__(self, message: str, stdout: str = ""):
        super().__init__(message)
        self.stdout = stdout


@dataclass
class Car:
    host: str  # user@car, or a Host alias from the ssh config
    ssh_config: str | None = None
    port: int | None = None
    identity: str | None = None
    options: list[str] = field(default_factory=list)

    def ssh(self) -> list[str]:
        cmd = ["ssh", "-o", "BatchMode=yes"]
        if self.ssh_config:
            cmd += ["-F", self.ssh_config]
        if self.port:
            cmd += ["-p", str(self.port)]
        if self.identity:
            cmd += ["-i", self.identity]
        for option in self.options:
            cmd += ["-o", option]
        return [*cmd, self.host]

    def command(self, argv: list[str]) -> list[str]:
        return [*self.ssh(), "--", shlex.join(argv)]

    def run(self, argv: list[str], stream: bool = False, stdin=None) -> str:
        """Run ``argv`` on the car; its stderr goes to ours (progress), stdout is returned."""
        result = subprocess.run(self.command(argv), stdout=subprocess.PIPE, stderr=None if stream else subprocess.PIPE,
                                stdin=stdin, text=True)
        if result.returncode:
            detail = " (its output is above)" if stream else f": {(result.stderr or '').strip()}"
            raise RemoteError(f"on {self.host}: `{shlex.join(argv)}` exited {result.returncode}{detail}", result.stdout)
        return result.stdout

    def probe(self) -> dict[str, str]:
        script = ("uname -m; python3 -c 'import sys; print(\"%d.%d\" % sys.version_info[:2])'; "
                  "if [ -d /run/systemd/system ]; then echo systemd; else echo supervisor; fi")
        out = self.run(["sh", "-c", script]).split()
        if len(out) != 3:
            raise RemoteError(f"{self.host}: cannot tell its CPU and Python 3 (got {out!r}); is python3 installed?")
        return {"machine": out[0], "python": out[1], "init": out[2]}

    def send(self, local: Path, remote: str) -> None:
        """Copy a directory's contents to ``remote`` on the car (one tar stream over one connection)."""
        tar = subprocess.Popen(["tar", "-C", str(local), "-cf", "-", "."], stdout=subprocess.PIPE)
        try:
            self.run(["sh", "-c", f"rm -rf {shlex.quote(remote)} && mkdir -p {shlex.quote(remote)} && "
                                  f"tar -C {shlex.quote(remote)} -xf -"], stdin=tar.stdout)
        finally:
            assert tar.stdout is not None
            tar.stdout.close()
            if tar.wait():
                print(f"racetree deploy: tar of {local} failed", file=sys.stderr)
