#!/usr/bin/env bash
# Creates the Python virtual environment the interop tests use (independent readers of our
# files and a DDS peer): target/pyenv with numpy, pynrrd, nibabel, cyclonedds, rosbags,
# mcap and mcap-ros2-support from PyPI. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/target/pyenv"
stamp="$venv/.installed-v2"
if [ -f "$stamp" ]; then exit 0; fi
mkdir -p "$root/target"
exec 9>"$root/target/.pyenv.lock"
flock 9
if [ -f "$stamp" ]; then exit 0; fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check numpy pynrrd nibabel cyclonedds rosbags mcap mcap-ros2-support
touch "$stamp"
echo "python interop environment ready: $venv"
