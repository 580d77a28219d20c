#!/usr/bin/env bash
# Peer comparison (issue 4): the same ensemble problem — same swab, target surface,
# perturbations and noise draws, exported by `safemargin bench --export-peers` — through
# small_gicp (ICP, PLANE_ICP) and Open3D (point-to-point, point-to-plane), against our exact
# point-to-plane search and our opt-in distance grid, on this machine, in one run.
#
#   bench/peers/run.sh [MEMBERS] [extra safemargin bench options...]
#
# Installs its own Python environment (target/peerenv: numpy, small_gicp, open3d-cpu) and
# Open3D's one system library (Debian's libusb-1.0-0) when missing.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
members="${1:-1000}"
shift || true
venv="$root/target/peerenv"
stamp="$venv/.installed-v1"
if [ ! -f "$stamp" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check numpy small_gicp open3d-cpu
  touch "$stamp"
fi
if ! ldconfig -p | grep -q libusb-1.0.so.0; then
  if [ "$(id -u)" = 0 ]; then
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "Open3D needs libusb-1.0-0 (apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi
cargo build --release --quiet --manifest-path "$root/Cargo.toml" --bin safemargin
out="$root/target/peers"
rm -rf "$out"
"$root/target/release/safemargin" bench --quiet --export-peers "$out" --peer-members "$members" "$@" >/dev/null
"$venv/bin/python" "$root/bench/peers/compare.py" "$out"
