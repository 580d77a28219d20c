#!/usr/bin/env bash
# Delivery of the results to a real ROS 2 console: rclpy on rmw_fastrtps_cpp (the ROS 2
# default), from the moment ComputeMargin replies (the computation has ended and the results
# are published) to the first arrival of each output at a console subscribed from the start
# ("early") and at one that joins after the reply ("late"). Times are the subscription
# callback's (raw, before rclpy deserialises the message). RUNS runs each, with the console
# profile config/fastdds_console.xml (4 MB socket buffers) and with FastDDS's defaults (what
# a lab's RViz runs). Each run's output and log are kept in target/delivery.
# Inside a private network namespace (launch_scripts/netns.sh).
# KEEP=NAME also writes every run's raw result, with the command and commit, to
# bench/results/NAME.json (docs figures are rendered from such files).
#   bench/delivery.sh            RUNS=5 bench/delivery.sh      PROFILES=default RUNS=5 KEEP=delivery bench/delivery.sh
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
[ -n "${SAFEMARGIN_BIN:-}" ] || cargo build --release --quiet --manifest-path "$root/Cargo.toml" --bin safemargin --bin safemargin_node
"$root/scripts/setup-ros.sh"
runs="${RUNS:-3}"
out="$root/target/delivery"
mkdir -p "$out"
profiles="${PROFILES:-console default}"
for profile in $profiles; do
  for i in $(seq 1 "$runs"); do
    f="$out/$profile-$i.txt"
    if [ "$profile" = console ]; then
      SAFEMARGIN_BIN="${SAFEMARGIN_BIN:-$root/target/release}" "$root/launch_scripts/netns.sh" bash "$root/tests/ros/rclpy.sh" > "$f" 2> "${f%.txt}.err" \
        || { echo "bench/delivery.sh: run $profile-$i failed (${f%.txt}.err):" >&2; tail -15 "${f%.txt}.err" >&2; exit 1; }
    else
      SAFEMARGIN_BIN="${SAFEMARGIN_BIN:-$root/target/release}" SAFEMARGIN_FASTDDS_PROFILE=none "$root/launch_scripts/netns.sh" bash "$root/tests/ros/rclpy.sh" > "$f" 2> "${f%.txt}.err" \
        || { echo "bench/delivery.sh: run $profile-$i failed (${f%.txt}.err):" >&2; tail -15 "${f%.txt}.err" >&2; exit 1; }
    fi
  done
done
python3 - "$out" "$runs" "$profiles" "${KEEP:-}" "$root" <<'PY'
import json, subprocess, sys
out, runs, profiles, keep, root = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(), sys.argv[4], sys.argv[5]
topics = ["registration", "margin_risk", "margin_mesh", "tumor_mesh", "overlay", "swab_guidance"]
print(f"| console profile | console | " + " | ".join(f"`~/{t}` s" for t in topics) + " |")
print("|---|---|" + "---|" * len(topics))
cancels = []
for profile in profiles:
    res = []
    for i in range(1, runs + 1):
        line = [l for l in open(f"{out}/{profile}-{i}.txt") if l.startswith("RESULT rclpy ")][0]
        res.append(json.loads(line[len("RESULT rclpy "):]))
    for who in ["early", "late"]:
        cells = []
        for t in topics:
            v = sorted(max(r[who][t]["after_s"], 0.0) for r in res if t in r[who])
            cells.append(" / ".join(f"{x:.2f}" for x in v) if v else "not received")
        print(f"| {profile} | {who} | " + " | ".join(cells) + " |")
    c = sorted(r["cancel"]["cancel_to_result_s"] for r in res)
    m = sorted(r["cancel"]["feedback_at_cancel"][2] for r in res)
    cancels.append(f"| {profile} | " + " / ".join(f"{x:.3f}" for x in c) + " | " + " / ".join(str(x) for x in m) + f" of {res[0]['cancel']['feedback_at_cancel'][3]} |")
pts = res[0]["early"]["margin_mesh"]["points"], res[0]["early"]["tumor_mesh"]["points"]
print(f"\nEach cell: the {runs} runs, sorted (s); margin mesh {pts[0]} points, tumor mesh {pts[1]} points; early times are after the reply (arrived before it: 0).")
print("\nThe action: a goal of Nr 200 000 cancelled once its ensemble runs, from rclpy's cancel request to its cancelled result.\n")
print("| console profile | cancel → result s | members done at the cancel |")
print("|---|---|---|")
print("\n".join(cancels))
if keep:
    # The figures of docs/ros.md are rendered from this file (scripts/check-docs.py).
    git = lambda *a: subprocess.run(["git", "--no-optional-locks", *a], cwd=root, capture_output=True, text=True).stdout.strip()
    doc = {"command": f"KEEP={keep} PROFILES='{' '.join(profiles)}' RUNS={runs} bench/delivery.sh", "commit": git("rev-parse", "--short=12", "HEAD"),
           "dirty": bool(git("status", "--porcelain", "--untracked-files=no")), "runs": runs, "profiles": {}}
    for profile in profiles:
        res = [json.loads([l for l in open(f"{out}/{profile}-{i}.txt") if l.startswith("RESULT rclpy ")][0][len("RESULT rclpy "):]) for i in range(1, runs + 1)]
        # The same layout as the printed table: per console and topic the runs sorted.
        cell = lambda who, tp: sorted(max(r[who][tp]["after_s"], 0.0) for r in res if tp in r[who])
        doc["profiles"][profile] = {
            **{who: {tp: cell(who, tp) for tp in topics} for who in ["early", "late"]},
            "cancel_to_result_s": sorted(r["cancel"]["cancel_to_result_s"] for r in res),
            "members_done_at_cancel": sorted(r["cancel"]["feedback_at_cancel"][2] for r in res),
            "members_total": res[0]["cancel"]["feedback_at_cancel"][3],
            "runs": res,
        }
    doc["margin_mesh_points"], doc["tumor_mesh_points"] = pts
    with open(f"{root}/bench/results/{keep}.json", "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print(f"bench/delivery.sh: kept bench/results/{keep}.json (list it in bench/results/README.md)", file=sys.stderr)
PY
