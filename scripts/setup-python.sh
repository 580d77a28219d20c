#!/usr/bin/env bash
# Creates the Python virtual environment the interop tests use (independent readers of our
# files): target/pyenv with pynrrd, nibabel and numpy from PyPI. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/target/pyenv"
stamp="$venv/.installed-v1"
if [ -f "$stamp" ]; then exit 0; fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check numpy pynrrd nibabel
touch "$stamp"
echo "python interop environment ready: $venv"
