source "$(dirname "$0")/lib.sh"
# The node reads the bag itself (--replay), through the same handlers as the subscription.
"$bin/safemargin_node" --replay "$root/bags/phantom_swab" --rate 4 --ros-args --params-file "$root/config/node.yaml" \
  -p journal_dir:="$work/journal" -p gate_topic:=/console/coag > "$work/replay.log" 2>&1 &
pids+=($!)
sleep 4
result compute "$("$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 400 --method variable --timeout 300)"
