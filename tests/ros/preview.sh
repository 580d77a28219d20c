# The live preview in a real ROS 2 Jazzy graph (rclpy on rmw_fastrtps_cpp): previews while the
# bag plays, ~/swab_guidance refreshed, and ComputeMargin served during a preview.
source "$(dirname "$0")/lib.sh"
run="$root/target/rosenv/run"
# A preview every 50 points: the bag at 0.2× brings 50 in about 3.4 s, more than a preview's
# 1–2 s. Slow enough that a slow preview (a swab just inside the preview's 2.5 mm gate: a
# 14 cm³ margin, 8–10 s, `safemargin preview --every 5` at 210–215 points; it gives up at
# 10 s under load) leaves the rest of the bag time for the previews and the ComputeMargin
# the test needs.
node n -p gate_topic:=/console/coag -p preview.every_points:=50 >/dev/null
sleep 1
export FASTRTPS_DEFAULT_PROFILES_FILE="$root/config/fastdds_console.xml"
out="$(timeout 400 "$run" python "$root/tests/interop/rclpy_preview.py" "$root/bags/phantom_swab" /safemargin)" \
  || { echo "rclpy preview console failed" >&2; tail -30 "$work/n.log" >&2; exit 1; }
result preview "$out"
# The node's own account of each preview (from the newest point to its outputs), and of
# the ones without a margin, given up (past the preview's time limit) or failed.
result preview_log "$(grep -oE '(live )?preview from [0-9]+ swab points.*' "$work/n.log" | python3 -c 'import json,sys; print(json.dumps([l.strip() for l in sys.stdin]))')"
