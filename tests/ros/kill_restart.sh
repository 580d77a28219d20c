source "$(dirname "$0")/lib.sh"
pid=$(node a -p gate_topic:=/console/coag)
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 1 >&2 &
player=$!
sleep 5.5   # mid-swab: the pedal is pressed at 1 s, the swab lasts 5.5 s
kill -9 "$pid"
wait "$player" || true
before=$("$bin/safemargin" bag info "$work/journal/swab_000000" --json | tr -d "\n")
result journal_before "$before"
node b >/dev/null
result compute_after_restart "$("$bin/safemargin_node" call compute_margin --alpha 0.1 --nr 200 --method variable --timeout 300)"
result status_after_restart "$("$bin/safemargin_node" status --timeout 10)"
