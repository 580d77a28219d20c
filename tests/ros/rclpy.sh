# A real ROS 2 Jazzy graph (rclpy on rmw_fastrtps_cpp) against the node: the dVRK side
# publishes the bag's kinematics and pedal, calls the services and ComputeMargin, and two
# consoles (one from the start, one joining late) receive every output.
source "$(dirname "$0")/lib.sh"
run="$root/target/rosenv/run"
node n -p gate_topic:=/console/coag -p use_sim_time:=true >/dev/null
sleep 1
# The console's FastDDS profile (bench/delivery.sh also measures without it: none).
profile="${SAFEMARGIN_FASTDDS_PROFILE:-$root/config/fastdds_console.xml}"
if [ "$profile" = none ]; then unset FASTRTPS_DEFAULT_PROFILES_FILE; else export FASTRTPS_DEFAULT_PROFILES_FILE="$profile"; fi
out="$(client "rclpy console" n timeout 400 "$run" python "$root/tests/interop/rclpy_console.py" "$root/bags/phantom_swab" /safemargin)"
result rclpy "$out"
grep -E "console meshes|computed|margin" "$work/n.log" | tail -3 >&2 || true
# The same graph with a swab the model does not explain (bags/phantom_swab_deformed: the
# kidney deformed by 2 mm between CT and swab): the verdict reaches rclpy too. A fresh node
# with its own journal, so that nothing of the first swab is resumed, on a domain of its own,
# so that no participant of the first graph lingers in its discovery.
stop_nodes
export ROS_DOMAIN_ID=7
node n2 -p gate_topic:=/console/coag -p use_sim_time:=true -p journal_dir:="$work/journal-deformed" >/dev/null
sleep 1
out="$(client "rclpy console (deformed bag)" n2 timeout 400 "$run" python "$root/tests/interop/rclpy_console.py" "$root/bags/phantom_swab_deformed" /safemargin)"
result rclpy_deformed "$out"
