# SIGKILL at seeded random points, repeated: during the swab (the phantom bag looped at 2×,
# the pedal pressed and released every loop), right after a restart (while the journal is
# being re-recorded) and during computations. Before each restart the newest complete
# journal is read offline; after it, the node's ~/status must hold exactly those points.
source "$(dirname "$0")/lib.sh"
RANDOM="${KILL_SEED:-7}"
args=(-p gate_topic:=/console/coag -p n_registrations:=300 -p risk_tolerance:=0.1)
# Points in the newest journal that is not still being re-recorded (what a restart resumes).
journaled() {
  local newest
  newest=$(for d in "$work/journal"/swab_*; do [ -e "$d/COPYING" ] || echo "$d"; done | sort | tail -1)
  if [ -z "$newest" ]; then echo 0; return; fi
  "$bin/safemargin" bag info "$newest" --json | python3 -c 'import json,sys; print(json.load(sys.stdin)["messages"])'
}
restarts=()
n=0
pid=$(node "n$n" "${args[@]}")
# What the restarted node said it resumed (0 when it found nothing to resume).
resumed() { grep -o 'resumed [0-9]* swab points' "$work/n$n.log" | awk '{print $2}' | tail -1 | grep . || echo 0; }
kill_and_restart() { # WHEN [quick]: with quick, the new node is killed again at once, while it re-records the journal
  local computing=false
  grep -q "computing (" "$work/n$n.log" && ! grep -q "risk .* from .* swab points" "$work/n$n.log" && computing=true
  kill -9 "$pid"
  while kill -0 "$pid" 2>/dev/null; do sleep 0.05; done
  local before; before=$(journaled)
  n=$((n + 1))
  pid=$(node "n$n" "${args[@]}")
  if [ "${2:-}" = quick ]; then
    sleep "0.$(( RANDOM % 3 ))$(( RANDOM % 10 ))"
    kill -9 "$pid"
    while kill -0 "$pid" 2>/dev/null; do sleep 0.05; done
    local copying; copying=$(find "$work/journal" -name COPYING | wc -l)
    before=$(journaled)
    n=$((n + 1))
    pid=$(node "n$n" "${args[@]}")
  fi
  # ~/status answers once the node is up; by then the resume is logged.
  local st; st=$("$bin/safemargin_node" status --timeout 20)
  local points; points=$(echo "$st" | python3 -c 'import json,sys; print(json.load(sys.stdin)["points"])')
  restarts+=("{\"when\":\"$1\",\"journaled\":$before,\"resumed\":$(resumed),\"status_points\":$points,\"copying_left\":${copying:-0},\"killed_computing\":$computing}")
}
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 2 --for 30 --json > "$work/played.json" &
player=$!
sleep 1
for k in 1 2 3 4 5; do
  sleep "$(( 1 + RANDOM % 3 )).$(( RANDOM % 10 ))"
  if [ "$k" -eq 3 ]; then kill_and_restart swab quick; else kill_and_restart swab; fi
done
wait "$player"
for k in 1 2 3; do
  "$bin/safemargin_node" call compute_margin --nr 3000 --timeout 60 > /dev/null 2>&1 &
  client=$!
  # Wait until the node has started computing, then kill it at a random point of the run
  # (Nr 3000 takes about 6 s here).
  for _ in $(seq 200); do grep -q "computing (" "$work/n$n.log" && break; sleep 0.05; done
  sleep "$(( RANDOM % 4 )).$(( RANDOM % 10 ))"
  kill_and_restart compute
  kill "$client" 2>/dev/null || true   # its node is gone; it would wait for its timeout
  wait "$client" 2>/dev/null || true
done
result played "$(cat "$work/played.json")"
result restarts "[$(IFS=,; echo "${restarts[*]}")]"
result journals "$(ls "$work/journal" | wc -l)"
result final_journaled "$(journaled)"
result final_compute "$("$bin/safemargin_node" call compute_margin --nr 200 --timeout 300)"
