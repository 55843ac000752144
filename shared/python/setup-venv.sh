#!/usr/bin/env bash
# Creates a virtual environment for the Python client: its dependencies from PyPI (iceoryx2 0.10.0,
# numpy) and r3dp_client itself from this folder, by a .pth path entry — so the environment always
# runs the working tree's code, and no build folders land in the source tree.
# `shared/python/setup-venv.sh [VENV]` (default: target/pyenv in the workspace). The Rust test
# `services/r3dp/tests/python_client.rs` calls it when the environment is missing.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${1:-$root/target/pyenv}"
python="${PYTHON:-python3}"
rm -rf "$venv"
# A half-made environment is removed, so the next run starts again (a venv cannot be moved into
# place: its scripts name their own path).
trap 'rm -rf "$venv"' ERR
"$python" -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check "iceoryx2==0.10.0" "numpy>=1.24"
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$here" > "$site/r3dp_client_source.pth"
"$venv/bin/python" -c 'import r3dp_client, iceoryx2'
echo "r3dp-client environment ready: $venv/bin/python"
