#!/usr/bin/env bash
# The Python client's test suite against a real daemon on the simulated
# machine: a virtual environment with the locked packages
# (requirements-test.lock, every file's hash checked), the client installed
# into it as a user would (`pip install ./clients/python`), the daemon
# built (unless RECOATER_BIN names one), then pytest. Extra arguments go to
# pytest.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"
venv="${RECOATER_PY_VENV:-$target/py-venv}"
lock="$here/requirements-test.lock"

# Packages come from PyPI as locked, never from a local wheel directory.
pip_() { env -u PIP_FIND_LINKS "$venv/bin/pip" --disable-pip-version-check "$@"; }

if [ ! -x "$venv/bin/python" ] || ! cmp -s "$lock" "$venv/requirements-test.lock"; then
  rm -rf "$venv"
  python3 -m venv "$venv"
  pip_ install --quiet --require-hashes --no-deps -r "$lock"
  cp "$lock" "$venv/requirements-test.lock"
fi
pip_ install --quiet --no-deps --no-build-isolation --force-reinstall "$here"
pip_ check

# The daemon: $RECOATER_BIN as given (.ci/run passes the one its test run
# built), else built here.
if [ -z "${RECOATER_BIN:-}" ]; then
  (cd "$repo" && cargo build --bin recoater)
  RECOATER_BIN="$target/debug/recoater"
fi
export RECOATER_BIN
cd "$here"
# The package is typed (py.typed): its annotations are checked.
"$venv/bin/python" -m mypy
"$venv/bin/python" -m pytest tests "$@"
