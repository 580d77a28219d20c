#!/usr/bin/env bash
# Run a command in a private network namespace that has only loopback, with multicast on
# (DDS discovery must never reach the machine's real network). Needs root (or unshare -r).
#   launch_scripts/netns.sh <command> [args...]
set -euo pipefail
if [ $# -eq 0 ]; then echo "usage: $0 <command> [args...]" >&2; exit 2; fi
exec unshare -n -- sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"' netns "$@"
