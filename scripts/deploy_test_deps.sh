#!/usr/bin/env bash
# What the deploy tests need from outside Python, made once per machine (like build_zenoh_bridge.sh):
#  * Debian's openssh-server (the tests start their own sshd on 127.0.0.1 with throwaway keys);
#  * a wheelhouse of the car's dependency wheels (the service's base dependencies and the build
#    backend), so the tests build a bundle with `racetree deploy --wheelhouse` and no network.
# Idempotent: a stamp with the hash of the requirement list skips the download when nothing changed.
# Output (last line, for scripts): WHEELHOUSE=<dir>. Environment: RACETREE_CACHE, PYTHON (default .venv/bin/python).
set -euo pipefail

log() { echo "[deploy_test_deps] $*" >&2; }
PYTHON="${PYTHON:-.venv/bin/python}"
WHEELHOUSE="${RACETREE_CACHE:-$HOME/.cache/racetree}/wheelhouse"

if [[ ! -x /usr/sbin/sshd ]]; then
    SUDO=()
    if [[ $(id -u) -ne 0 ]]; then SUDO=(sudo); fi
    log "installing openssh-server (the deploy tests run their own sshd on 127.0.0.1)"
    "${SUDO[@]}" apt-get update -q
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q --no-install-recommends openssh-server
fi

mapfile -t reqs < <("$PYTHON" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))')
reqs+=("setuptools>=68" "wheel")
stamp="$WHEELHOUSE/.stamp-$(printf '%s\n' "${reqs[@]}" "$("$PYTHON" -c 'import sys; print(sys.version_info[:2])')" | sha256sum | cut -c1-16)"
if [[ ! -f "$stamp" ]]; then
    log "downloading the car's dependency wheels into $WHEELHOUSE (pip's cache first)"
    mkdir -p "$WHEELHOUSE"
    "$PYTHON" -m pip download --quiet --disable-pip-version-check --dest "$WHEELHOUSE" "${reqs[@]}"
    rm -f "$WHEELHOUSE"/.stamp-*
    touch "$stamp"
fi
echo "WHEELHOUSE=$WHEELHOUSE"
