#!/usr/bin/env bash
# Build zenohd and the zenoh-plugin-ros2dds cdylib (both 1.10.2) from crates.io and cache them
# outside the repository. The plugin only loads into a zenohd built by the same rustc and with the
# same zenoh version, so both are built here, by this script, with one toolchain.
#
# Idempotent: when both binaries are cached and zenohd runs, it only prints their paths.
# Output (last two lines, for scripts): ZENOHD=<path> and ROS2DDS_PLUGIN=<path>.
# Environment: RACETREE_CACHE (default ~/.cache/racetree), NICE (default 10), JOBS (default: cargo's),
# RACETREE_KEEP_BUILD=1 keeps the 1.3 GB build directory.
set -euo pipefail

VERSION=1.10.2
CACHE="${RACETREE_CACHE:-$HOME/.cache/racetree}/zenoh-${VERSION}"
ZENOHD="$CACHE/zenohd"
PLUGIN="$CACHE/libzenoh_plugin_ros2dds.so"
BUILD="$CACHE/build"
NICE_CMD=(nice -n "${NICE:-10}")
JOBS_ARG=()
if [[ -n "${JOBS:-}" ]]; then JOBS_ARG=(--jobs "$JOBS"); fi

log() { echo "[build_zenoh_bridge] $*" >&2; }

print_paths() {
    echo "ZENOHD=$ZENOHD"
    echo "ROS2DDS_PLUGIN=$PLUGIN"
}

if [[ -x "$ZENOHD" && -f "$PLUGIN" ]] && "$ZENOHD" --version >/dev/null 2>&1; then
    log "cached: nothing to do"
    print_paths
    exit 0
fi

command -v cargo >/dev/null || { log "cargo not found (install a Rust toolchain, e.g. rustup)"; exit 1; }

# apt needs: cmake (cyclors builds Cyclone DDS) and libclang-dev (bindgen).
need_apt=()
command -v cmake >/dev/null || need_apt+=(cmake)
dpkg -s libclang-dev >/dev/null 2>&1 || need_apt+=(libclang-dev)
if ((${#need_apt[@]})); then
    SUDO=()
    if [[ $(id -u) -ne 0 ]]; then SUDO=(sudo); fi
    log "installing apt packages: ${need_apt[*]}"
    "${SUDO[@]}" apt-get update -q
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q "${need_apt[@]}"
fi

mkdir -p "$BUILD"
# One target directory for both builds so shared dependencies compile once when features agree.
export CARGO_TARGET_DIR="$BUILD/target"
start=$(date +%s)

if ! { [[ -x "$ZENOHD" ]] && "$ZENOHD" --version >/dev/null 2>&1; }; then
    log "building zenohd $VERSION (cargo install --locked)"
    "${NICE_CMD[@]}" cargo install zenohd --version "$VERSION" --locked --root "$BUILD/zenohd-root" "${JOBS_ARG[@]}"
    install -m 0755 "$BUILD/zenohd-root/bin/zenohd" "$ZENOHD.tmp"
    mv "$ZENOHD.tmp" "$ZENOHD"
fi

if [[ ! -f "$PLUGIN" ]]; then
    # cargo has no "download a crate" command: a throwaway project depending on the exact version
    # makes cargo fetch and unpack it into the registry source cache.
    fetcher="$BUILD/fetch"
    mkdir -p "$fetcher/src"
    cat >"$fetcher/Cargo.toml" <<TOML
[package]
name = "racetree-fetch-ros2dds"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
zenoh-plugin-ros2dds = "=$VERSION"
TOML
    : >"$fetcher/src/lib.rs"
    log "fetching zenoh-plugin-ros2dds $VERSION"
    (cd "$fetcher" && cargo fetch -q)
    src=$(find "${CARGO_HOME:-$HOME/.cargo}/registry/src" -maxdepth 2 -type d \
        -name "zenoh-plugin-ros2dds-$VERSION" | head -n1)
    [[ -n "$src" ]] || { log "zenoh-plugin-ros2dds-$VERSION not found in the cargo registry cache"; exit 1; }
    rm -rf "$BUILD/zenoh-plugin-ros2dds"
    cp -r "$src" "$BUILD/zenoh-plugin-ros2dds"
    locked=()
    if [[ -f "$BUILD/zenoh-plugin-ros2dds/Cargo.lock" ]]; then locked=(--locked); fi
    log "building the plugin from $src"
    (cd "$BUILD/zenoh-plugin-ros2dds" && "${NICE_CMD[@]}" cargo build --release "${locked[@]}" "${JOBS_ARG[@]}")
    install -m 0644 "$CARGO_TARGET_DIR/release/libzenoh_plugin_ros2dds.so" "$PLUGIN.tmp"
    mv "$PLUGIN.tmp" "$PLUGIN"
fi

log "built in $(( $(date +%s) - start )) s"
# The sources and target directory (about 1.3 GB) are only needed to rebuild.
if [[ -z "${RACETREE_KEEP_BUILD:-}" ]]; then rm -rf "$BUILD"; fi
print_paths
