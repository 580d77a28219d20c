source "$(dirname "$0")/lib.sh"
node n -p gate_topic:=/console/coag >/dev/null
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 4 >&2
result compute "$("$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 400 --method variable --timeout 300)"
result latched "$("$bin/safemargin_node" latched --timeout 30)"
result status "$("$bin/safemargin_node" status --timeout 10)"
# The same computation as an action from our own client: run to the end, then a long goal
# cancelled after 2 s (that one exits 1: it did not succeed).
result action "$("$bin/safemargin_node" action compute_margin --alpha 0.05 --nr 400 --method variable --timeout 300 2>/dev/null)"
result action_cancel "$("$bin/safemargin_node" action compute_margin --alpha 0.01 --nr 200000 --cancel-after 2 --timeout 120 2>/dev/null || true)"
# The node's own log: no ERROR (ros2-client logs one per silent latched topic and poll if
# the node asks a writer that never matched a reader for its count).
grep ERROR "$work/n.log" >&2 || true
result node_errors "$(grep -c ERROR "$work/n.log" || true)"
