# Helpers for the ROS scenario scripts (run inside launch_scripts/netns.sh by tests/ros.rs).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
bin="${SAFEMARGIN_BIN:-$root/target/release}"
work="$(mktemp -d)"
pids=()
# Nodes are started in command substitutions (pid=$(node …)), whose changes to variables
# are lost: their pids go to a file too, so that every node is killed on exit.
cleanup() { for p in "${pids[@]}" $(cat "$work/pids" 2>/dev/null); do kill -9 "$p" 2>/dev/null || true; done; rm -rf "$work"; }
trap cleanup EXIT
node() { # node LOGNAME [extra ros args...]
  local log="$1"; shift
  "$bin/safemargin_node" --ros-args --params-file "$root/config/node.yaml" -p journal_dir:="$work/journal" "$@" > "$work/$log.log" 2>&1 &
  pids+=($!)
  echo $! >> "$work/pids"
  echo $!
}
result() { echo "RESULT $1 $2"; }
