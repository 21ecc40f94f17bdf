#!/usr/bin/env bash
# Debian's chromium for the viewer's browser test (tests/test_viewer_browser.py), installed with
# apt when it is missing, as build_zenoh_bridge.sh installs the bridge's build dependencies: CI on
# a fresh machine then runs that test instead of skipping it. Idempotent; prints CHROMIUM=<path>.
set -euo pipefail

log() { echo "[install_chromium] $*" >&2; }

if ! command -v chromium >/dev/null; then
    SUDO=()
    if [[ $(id -u) -ne 0 ]]; then SUDO=(sudo); fi
    log "installing apt package: chromium"
    # Other jobs on the machine may hold apt's lock for a while: wait for it rather than fail.
    "${SUDO[@]}" apt-get -o DPkg::Lock::Timeout=600 update -q
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get -o DPkg::Lock::Timeout=600 install -y -q chromium
fi
echo "CHROMIUM=$(command -v chromium)"
