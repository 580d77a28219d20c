#!/usr/bin/env bash
# Creates the Python virtual environment the interop tests use (independent readers of our
# files and a DDS peer): target/pyenv with the versions pinned in
# scripts/requirements-interop.txt (numpy, pynrrd, nibabel, cyclonedds, rosbags, mcap,
# mcap-ros2-support). Rebuilt when the pins change; otherwise a no-op.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/target/pyenv"
req="$root/scripts/requirements-interop.txt"
want="$(sha256sum "$req" | cut -d' ' -f1)"
stamp="$venv/.requirements.sha256"
source "$root/scripts/lib.sh"
up_to_date "$stamp" "$want" "$root/target/.pyenv.lock"
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req"
echo "$want" > "$stamp"
echo "python interop environment ready: $venv" >&2
