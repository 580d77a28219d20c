source "$(dirname "$0")/lib.sh"
py="${SAFEMARGIN_PYTHON:-$root/target/pyenv/bin/python}"
client="$root/tests/interop/dds_client.py"
node n -p service_mapping:=cyclone -p gate_topic:=/console/coag >/dev/null
result start "$("$py" "$client" start_swab)"
"$bin/safemargin" bag play "$root/bags/phantom_swab" --rate 4 >&2
result stop "$("$py" "$client" stop_swab)"
result compute "$("$py" "$client" compute 0.05 400)"
result late "$("$py" "$client" late)"
