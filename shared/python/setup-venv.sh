#!/usr/bin/env bash
# Creates a virtual environment with this package and its dependencies (iceoryx2 0.10.0, numpy)
# from PyPI: `shared/python/setup-venv.sh [VENV]` (default: target/pyenv in the workspace).
# The Rust test `services/r3dp/tests/python_client.rs` calls it when the environment is missing.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${1:-$root/target/pyenv}"
python="${PYTHON:-python3}"
# Installed from a copy, so that setuptools' build folders never land in the source tree.
src="$(mktemp -d)"
trap 'rm -rf "$src"' EXIT
cp -r "$here/pyproject.toml" "$here/r3dp_client" "$src/"
"$python" -m venv "$venv.tmp.$$"
"$venv.tmp.$$/bin/pip" install --quiet --disable-pip-version-check "$src"
rm -rf "$venv"
mv "$venv.tmp.$$" "$venv"
echo "r3dp-client environment ready: $venv/bin/python"
