source "$(dirname "$0")/lib.sh"
"$bin/safemargin" bag record --out "$work/rec" --duration 9 /PSM1/measured_cp:geometry_msgs/msg/PoseStamped /console/coag:sensor_msgs/msg/Joy >&2 &
rec=$!
sleep 1
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 2 >&2
wait $rec
result recorded "$("$bin/safemargin" bag info "$work/rec" --json | tr -d '\n')"
