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
# client LABEL NODELOG CMD…: run a client (its stdout is the result) with its stderr kept; on
# failure print the node's log tail and then the client's own error, last, where a truncated
# CI log still shows it.
client() {
  local label="$1" log="$2"; shift 2
  local err="$work/$label.err"
  if ! "$@" 2> "$err"; then
    { echo "$label failed; the node's log ($log) ends:"; tail -15 "$work/$log.log"; echo "--- $label's stderr ends:"; tail -25 "$err"; } >&2
    return 1
  fi
  cat "$err" >&2
}
# stop_nodes: SIGINT every node started so far and wait (≤ 15 s) until each has exited, so
# that a node started next does not meet the old one's endpoints in discovery.
stop_nodes() {
  local p
  for p in $(cat "$work/pids"); do kill -INT "$p" 2>/dev/null || true; done
  for _ in $(seq 150); do
    local alive=0
    for p in $(cat "$work/pids"); do kill -0 "$p" 2>/dev/null && alive=1; done
    [ "$alive" = 0 ] && return 0
    sleep 0.1
  done
  echo "stop_nodes: a node still runs 15 s after SIGINT" >&2
}
