#!/usr/bin/env bash
# Play a bag into the graph with its original timing; returns when it has been played.
#   launch_scripts/replay.sh BAG [--rate R]
set -euo pipefail
source "$(dirname "$0")/common.sh"
[ $# -ge 1 ] || { echo "usage: $0 BAG [--rate R]" >&2; exit 2; }
exec "$bin/safemargin" bag play "$@"
