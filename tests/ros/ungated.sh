source "$(dirname "$0")/lib.sh"
# No pedal gating: recording from ~/start_swab takes every pose of the bag, the approach
# motion before the pedal too. The registration must refuse that swab, not fit it.
pid=$(node n)
sleep 2
# Idle: the node waits in epoll (CPU time of the whole process, DDS threads included).
cpu_ticks() { awk '{print $14 + $15}' "/proc/$pid/stat"; } # user + system
t0=$(cpu_ticks)
sleep 5
t1=$(cpu_ticks)
result idle_cpu "{\"ticks\": $((t1 - t0)), \"hz\": $(getconf CLK_TCK), \"seconds\": 5}"
# The first request after the idle period must still wake it.
result start "$("$bin/safemargin_node" call start_swab --timeout 20)"
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 4 >&2
# A refused computation exits non-zero; its answer is the result.
result compute "$("$bin/safemargin_node" call compute_margin --alpha 0.05 --nr 400 --method variable --timeout 120 || true)"
result status "$("$bin/safemargin_node" status --timeout 10)"
result latched "$("$bin/safemargin_node" latched --timeout 5 || echo null)"
