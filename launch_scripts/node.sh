#!/usr/bin/env bash
# Start the node. With no argument it uses config/node.yaml (the built-in phantom the bags
# in bags/ were recorded on). Extra arguments go to the node (e.g. --replay BAG, --ros-args …).
#   launch_scripts/node.sh [PARAMS.yaml] [node args...]
set -euo pipefail
source "$(dirname "$0")/common.sh"
params="$root/config/node.yaml"
if [ $# -gt 0 ] && [ -f "$1" ]; then params="$1"; shift; fi
exec "$bin/safemargin_node" "$@" --ros-args --params-file "$params"
