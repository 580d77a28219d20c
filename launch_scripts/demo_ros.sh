#!/usr/bin/env bash
# The whole loop in a private network namespace: node + replay of the phantom bag (the coag
# pedal in the bag gates the recording) + compute + the risk message a late console receives.
#   launch_scripts/demo_ros.sh [--alpha A] [--nr N] [--rate R]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
if [ -z "${SAFEMARGIN_IN_NETNS:-}" ]; then
  SAFEMARGIN_IN_NETNS=1 exec "$here/netns.sh" env SAFEMARGIN_IN_NETNS=1 bash "$here/demo_ros.sh" "$@"
fi
source "$here/common.sh"
alpha=0.05; nr=400; rate=4
while [ $# -gt 0 ]; do
  case "$1" in
    --alpha) alpha="$2"; shift 2;;
    --nr) nr="$2"; shift 2;;
    --rate) rate="$2"; shift 2;;
    *) echo "unknown option $1" >&2; exit 2;;
  esac
done
work="$(mktemp -d)"
trap 'kill $node_pid 2>/dev/null || true; rm -rf "$work"' EXIT
"$bin/safemargin_node" --ros-args --params-file "$root/config/node.yaml" \
  -p journal_dir:="$work/journal" -p gate_topic:=/console/coag -p n_registrations:="$nr" > "$work/node.log" 2>&1 &
node_pid=$!
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate "$rate" >&2
echo "compute:" >&2
"$bin/safemargin_node" call compute_margin --alpha "$alpha" --nr "$nr" --method variable --timeout 300
echo "late console receives:" >&2
"$bin/safemargin_node" latched --timeout 30
