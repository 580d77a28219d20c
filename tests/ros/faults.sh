source "$(dirname "$0")/lib.sh"
node n -p swab.frame_id:=PSM1_base -p gate_topic:=/console/coag >/dev/null
result start "$("$bin/safemargin_node" call start_swab --timeout 60)"
result inject "$("$bin/safemargin_node" inject --timeout 30)"
result status_after_inject "$("$bin/safemargin_node" status --timeout 10)"
result too_few "$("$bin/safemargin_node" call compute_margin --timeout 60)"
result bad_alpha "$("$bin/safemargin_node" call compute_margin --alpha 1.5 --timeout 60)"
result bad_method "$("$bin/safemargin_node" call compute_margin --method banana --timeout 60)"
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 8 >&2
"$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 3000 --method variable --timeout 300 > "$work/first.json" &
first=$!
sleep 1.5
result second "$("$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 400 --timeout 60)"
result stop_while_computing "$("$bin/safemargin_node" call stop_swab --timeout 60)"
wait $first
result first "$(cat "$work/first.json")"
