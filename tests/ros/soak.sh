# Soak and faults together: kinematics at 1 kHz (the phantom bag at 10×, back to back) for
# SOAK_SECONDS (CI: 40; full: SOAK_SECONDS=600) while ~/compute_margin is called again and
# again; meanwhile a garbage publisher (wrong type on the topic, NaN/inf, stamp 0, wrong
# frame, one 4 MB message), a client that disconnects mid-call, and the plan files removed
# and then replaced with garbage. The swab is capped at 1500 points (the rest count as
# 'swab full'). Reports what the node counted and its memory.
source "$(dirname "$0")/lib.sh"
secs="${SOAK_SECONDS:-40}"
# A plan from files (the built-in phantom written out), so there are files to remove.
"$bin/safemargin" phantom --out "$work/case" --seed 1 >/dev/null
# The node runs with a fixed mmap threshold: blocks above 64 KiB go back to the system when
# freed, so RSS after a computation is live memory, not what glibc keeps cached from the peak.
export GLIBC_TUNABLES=glibc.malloc.mmap_threshold=65536
# Live previews off: the memory is judged per computation, and a preview's caches (its
# distance grid, working grid and target, ~35 MB, made once) and the CPU it takes between
# the computations would confound that slope (tests/ros/preview.sh covers the previews).
pid=$(node n -p gate_topic:=/console/coag -p n_registrations:=200 -p risk_tolerance:=0.1 -p method:=variable -p swab.max_points:=1500 -p preview.enabled:=false \
  -p plan.segmentation:="$work/case/phantom.seg.nrrd" -p plan.initial_guess:="$work/case/initial_guess.json")
rss() { awk '/VmRSS/ {print $2}' "/proc/$pid/status"; }
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 10 --for "$secs" --json > "$work/played.json" &
player=$!
sleep 3
rss_early=$(rss)
# A client that gives up mid-call: the node must finish, drop the reply and keep serving.
"$bin/safemargin_node" call compute_margin --nr 200 --timeout 300 > /dev/null 2>&1 &
quitter=$!
sleep 1.0
kill -9 "$quitter" 2>/dev/null || true
"$bin/safemargin_node" inject --oversized --timeout 30 > "$work/injected.json"
rm -f "$work/case/phantom.seg.nrrd" "$work/case/initial_guess.json"
calls=0; answered=0; succeeded=0; refused=0; rss_after=(); unanswered=()
while kill -0 "$player" 2>/dev/null; do
  calls=$((calls + 1))
  if out=$("$bin/safemargin_node" call compute_margin --timeout 120 2>"$work/call.err"); then
    answered=$((answered + 1))
    if echo "$out" | grep -q '"success":true'; then
      succeeded=$((succeeded + 1))
      rss_after+=("$(rss)")
    fi
    echo "$out" | grep -q 'already running' && { refused=$((refused + 1)); sleep 0.5; }
  else
    # Why a call went unanswered, for the test's message.
    unanswered+=("$(tr '\n' ' ' < "$work/call.err" | tr -cd '[:alnum:] .,:;_/()=-' | tail -c 300)")
  fi
  [ $calls -eq 2 ] && echo "garbage" > "$work/case/phantom.seg.nrrd"
done
wait "$player"
sleep 1.5
rss_end=$(rss)
alive=0; kill -0 "$pid" 2>/dev/null && alive=1
result played "$(cat "$work/played.json")"
result injected "$(cat "$work/injected.json")"
why=$(printf '"%s",' "${unanswered[@]}"); why="[${why%,}]"; [ ${#unanswered[@]} -eq 0 ] && why="[]"
result calls "{\"calls\":$calls,\"answered\":$answered,\"succeeded\":$succeeded,\"refused_busy\":$refused,\"unanswered\":$why}"
after=$(IFS=,; echo "${rss_after[*]}")
result memory "{\"rss_early_kib\":$rss_early,\"rss_end_kib\":$rss_end,\"rss_after_each_success_kib\":[${after}]}"
result alive "$alive"
result status "$("$bin/safemargin_node" status --timeout 10)"
result final_compute "$("$bin/safemargin_node" call compute_margin --timeout 120)"
