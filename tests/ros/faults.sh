source "$(dirname "$0")/lib.sh"
py="${SAFEMARGIN_PYTHON:-$root/target/pyenv/bin/python}"
client="$root/tests/interop/dds_client.py"
# Cyclone's service mapping: bad requests come from the independent CycloneDDS client
# (safemargin_node's own tool refuses them before sending).
node n -p swab.frame_id:=PSM1_base -p gate_topic:=/console/coag -p service_mapping:=cyclone >/dev/null
export RMW_IMPLEMENTATION=rmw_cyclonedds_cpp
result start "$("$bin/safemargin_node" call start_swab --timeout 60)"
result inject "$("$bin/safemargin_node" inject --timeout 30)"
result status_after_inject "$("$bin/safemargin_node" status --timeout 10)"
result too_few "$("$bin/safemargin_node" call compute_margin --timeout 60)"
result bad_alpha "$("$py" "$client" compute 1.5 0)"
result bad_method "$("$py" "$client" compute 0 0 banana)"
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 8 >&2
"$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 3000 --method variable --timeout 300 > "$work/first.json" &
first=$!
# The second request must arrive while the first computes: wait until the node says it does
# (a fixed 1.5 s raced the first call's discovery on a loaded host, and the second call then
# started the computation itself).
for _ in $(seq 240); do
  "$bin/safemargin_node" status --timeout 10 2>/dev/null | "$py" -c 'import json, sys; sys.exit(json.load(sys.stdin).get("state") != "computing")' && break
  sleep 0.25
done
second="$(client second n "$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 400 --timeout 60)"
result second "$second"
result stop_while_computing "$("$bin/safemargin_node" call stop_swab --timeout 60)"
wait $first
result first "$(cat "$work/first.json")"
