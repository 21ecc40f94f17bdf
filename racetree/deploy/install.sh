#!/bin/sh
# Install this racetree bundle on a car, offline: every wheel it needs is in wheels/.
#   sh install.sh               (installs under @ROOT@, the root the bundle was built for: its
#                                configs and units name paths under it)
# Creates ROOT/envs/<deps> (a venv of the dependency wheels) unless a release already made it,
# unpacks the racetree wheel, then hands over to the racetree agent in it, which installs the
# release, switches ROOT/current (keeping ROOT/previous) and (re)starts the units.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=@ROOT@
PY=${PYTHON:-python3}
ENV="$ROOT/envs/@DEPS@"
mkdir -p "$ROOT/envs" "$ROOT/releases"
if [ ! -f "$ENV/.complete" ]; then
    echo "[car] creating $ENV from the bundle's wheels (no network)" >&2
    rm -rf "$ENV"
    "$PY" -m venv "$ENV"
    "$ENV/bin/python" -m pip install --quiet --no-index --no-compile --disable-pip-version-check \
        --find-links "$HERE/wheels" -r "$HERE/requirements.txt"
    touch "$ENV/.complete"
else
    echo "[car] reusing $ENV (same dependency wheels)" >&2
fi
rm -rf "$HERE/site"
"$ENV/bin/python" -m pip install --quiet --no-index --no-deps --no-compile --disable-pip-version-check \
    --target "$HERE/site" "$HERE"/wheels/racetree-*.whl
PYTHONPATH="$HERE/site" exec "$ENV/bin/python" -m racetree.deploy.agent install --root "$ROOT" --bundle "$HERE"
