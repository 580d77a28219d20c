#!/usr/bin/env bash
# The validation campaign in one command: every scenario (`safemargin validate
# --list-scenarios`) with N surgeries, each scenario in SHARDS slices run by GNU parallel
# (local cores, or SSH hosts with HOSTS), merged, then the tables of docs/validation.md. The
# merged outputs (calibration.csv, validate.json per scenario), the per-phase profiles, the
# command, the commit and the wall time are written under bench/results/validate/ (or OUT).
# Slices are journaled: a killed campaign started again with the same command resumes.
#
#   bench/validate.sh                        every scenario, N=200 (nominal NOMINAL_N=500)
#   N=20 bench/validate.sh nominal tumors    some scenarios, 20 surgeries each
#   bench/validate.sh --profile              the per-phase profile and the figure of merit
#                                            (surgeries per minute on this machine) of a small
#                                            run; with BEFORE=<commit> (built in a scratch
#                                            worktree) or BEFORE_BIN=<binary>, both figures
#                                            measured interleaved with the same settings
#
# Settings (environment): N, NOMINAL_N, ALPHAS (0.1,0.05; nominal NOMINAL_ALPHAS 0.1,0.05,0.01),
# NR (registrations per surgery, default 2000; per-alpha: --nr-per-alpha, ⌈20/α⌉ per α), SHARDS (default: the
# cores), HOSTS (GNU parallel --sshlogin list; the binary must be at the same path there),
# RUNS (slice directories, default target/validate-campaign), OUT (default
# bench/results/validate), EXTRA (more validate flags); with --profile, PROFILE_N (surgeries,
# default 6), CAMPAIGN_N (the campaign size the set-up is spread over, default 200),
# PAIR_ROUNDS (before/after rounds, default 2) and PAIR_OUT (the pair's JSON, default
# RUNS/pair.json).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
source "$root/bench/lib.sh"
runs="${RUNS:-$root/target/validate-campaign}"
out="${OUT:-$root/bench/results/validate}"
bench_binary "$runs"
# The scenarios on the real kidney find it through the data setting (SAFEMARGIN_DATA, else
# ../shared/data beside the repository).
export SAFEMARGIN_DATA="${SAFEMARGIN_DATA:-$root/../shared/data}"

if [ "${1:-}" = "--profile" ]; then
  # Figure of merit: a small nominal run (PROFILE_N surgeries, the campaign's settings, no
  # out-of-sample check: a campaign makes it once per scenario), one
  # surgery at a time for the per-phase profile, then with one surgery per core (how the
  # campaign runs) for surgeries per minute.
  n="${PROFILE_N:-6}"
  prof() { # prof BINARY LABEL ARGS...
    local b="$1" label="$2"; shift 2
    local d="$runs/profile-$label"
    rm -rf "$d"
    echo "== $label: $*" >&2
    local start; start=$(date +%s.%N)
    "$b" validate --quiet --overwrite --scenario nominal --surgeries "$n" --out "$d" "$@" >/dev/null || [ $? -eq 3 ]
    local end; end=$(date +%s.%N)
    if [ -f "$d/profile.json" ]; then
      python3 - "$d/profile.json" "${CAMPAIGN_N:-200}" <<'PY'
import json, sys
p = json.load(open(sys.argv[1]))
for x in p["setup"] + p["phases"]:
    print(f"  {x['name']:<38} wall {x['wall_s']:8.2f} s   CPU {x['cpu_s']:8.2f} s")
print(f"  {p['surgeries']} surgeries, {p['jobs']} at once, {p['threads']} threads: {p['surgeries_per_minute']:.2f} surgeries/min (wall), {p['surgeries_per_cpu_minute']:.2f} per minute of {p['threads']} dedicated cores (CPU)")
# The figure of merit of a campaign: the scenario's set-up (made once per scenario and
# process) spread over CAMPAIGN_N surgeries rather than over this short run's.
n, m = p["surgeries"], int(sys.argv[2])
setup = sum(x["cpu_s"] for x in p["setup"])
per = (p["cpu_s"] - setup) / max(n, 1) + setup / m
print(f"  with the set-up spread over {m} surgeries: {per:.2f} CPU s per surgery, {p['threads'] * 60 / per:.2f} surgeries per minute of {p['threads']} dedicated cores")
PY
    fi
    python3 -c "import sys; n, t = int(sys.argv[1]), float(sys.argv[2]) - float(sys.argv[3]); print(f'  wall {t:.1f} s for {n} surgeries: {60*n/t:.2f} surgeries per minute (load average {open(\"/proc/loadavg\").read().split()[0]})')" "$n" "$end" "$start"
  }
  before_bin="${BEFORE_BIN:-}"
  if [ -z "$before_bin" ] && [ -n "${BEFORE:-}" ]; then
    # The binary of commit BEFORE, built in a scratch worktree (its own target/).
    wt="$runs/before-src"
    [ -d "$wt" ] || git -C "$root" worktree add --detach "$wt" "$BEFORE" >/dev/null
    cargo build --release --quiet --manifest-path "$wt/Cargo.toml" --bin safemargin
    before_bin="$wt/target/release/safemargin"
  fi
  if [ "${NR:-2000}" = per-alpha ]; then nr=(--nr-per-alpha); else nr=(--registrations "${NR:-2000}"); fi
  settings=(--alphas "${ALPHAS:-0.1,0.05}" "${nr[@]}" --out-of-sample 0)
  prof "$bin" after-phases --jobs 1 "${settings[@]}"
  if [ -z "$before_bin" ]; then
    prof "$bin" after "${settings[@]}"
    exit 0
  fi
  # Before against after: the same settings, on the same host, interleaved (before, after,
  # before, after: PAIR_ROUNDS rounds), each binary as it runs by default. A round runs 1 and
  # 1 + PROFILE_N surgeries; their difference is the cost of PROFILE_N surgeries without the
  # set-up, which works for a binary that writes no profile.json. Only a pair measured this
  # way is a speed-up: the host's speed varies by half between days.
  echo "== before against after, interleaved: ${settings[*]}" >&2
  python3 - "$before_bin" "$bin" "$n" "${PAIR_ROUNDS:-2}" "${CAMPAIGN_N:-200}" "${PAIR_OUT:-$runs/pair.json}" "$runs/pair" "${BEFORE:-$before_bin}" "$(git -C "$root" rev-parse --short HEAD)$(git -C "$root" diff --quiet || echo '+dirty')" "${settings[@]}" <<'PY'
import json, os, resource, statistics, subprocess, sys, time
before, after, n, rounds, campaign, out, scratch, before_name, after_name = sys.argv[1:10]
n, rounds, campaign, flags = int(n), int(rounds), int(campaign), sys.argv[10:]
threads = os.cpu_count()
def run(binary, surgeries, d):
    r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic()
    p = subprocess.run([binary, "validate", "--quiet", "--overwrite", "--scenario", "nominal", "--surgeries", str(surgeries), "--out", d, *flags], stdout=subprocess.DEVNULL)
    wall, r1 = time.monotonic() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode not in (0, 3):
        sys.exit(f"{binary} validate failed (exit {p.returncode})")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
# The command as it was run: the settings it read from the environment, then the script.
env = [f"{k}={os.environ[k]}" for k in ("BEFORE", "BEFORE_BIN", "PROFILE_N", "NR", "ALPHAS", "PAIR_ROUNDS", "CAMPAIGN_N") if os.environ.get(k)]
result = {"command": " ".join(env + ["bench/validate.sh --profile"]), "scenario": "nominal", "flags": flags, "surgeries": n, "rounds": rounds, "threads": threads, "campaign_n": campaign, "before": before_name, "after": after_name, "load_average_before": os.getloadavg(), "runs": {"before": [], "after": []}}
for r in range(rounds):
    for label, binary in (("before", before), ("after", after)):
        w1, c1 = run(binary, 1, f"{scratch}/{label}-1")
        wn, cn = run(binary, 1 + n, f"{scratch}/{label}-{1 + n}")
        cpu, wall = (cn - c1) / n, (wn - w1) / n
        result["runs"][label].append({"one": {"wall_s": w1, "cpu_s": c1}, "more": {"surgeries": 1 + n, "wall_s": wn, "cpu_s": cn}, "cpu_per_surgery_s": cpu, "wall_per_surgery_s": wall, "setup_cpu_s": c1 - cpu})
        print(f"  {label} round {r + 1}: {cpu:.2f} CPU s and {wall:.2f} s wall per surgery, set-up {c1 - cpu:.2f} CPU s", file=sys.stderr)
result["load_average_after"] = os.getloadavg()
for label in ("before", "after"):
    rs = result["runs"][label]
    cpu = statistics.median(x["cpu_per_surgery_s"] for x in rs)
    setup = statistics.median(x["setup_cpu_s"] for x in rs)
    wall = statistics.median(x["wall_per_surgery_s"] for x in rs)
    per = cpu + setup / campaign
    result[label + "_summary"] = {"cpu_per_surgery_s": cpu, "setup_cpu_s": setup, "wall_per_surgery_s": wall, "surgeries_per_cpu_minute": threads * 60 / per, "surgeries_per_minute": 60 / wall}
b, a = result["before_summary"], result["after_summary"]
result["ratio_cpu"] = a["surgeries_per_cpu_minute"] / b["surgeries_per_cpu_minute"]
result["ratio_wall"] = a["surgeries_per_minute"] / b["surgeries_per_minute"]
json.dump(result, open(out, "w"), indent=2)
for label, x in (("before", b), ("after", a)):
    print(f"  {label}: {x['surgeries_per_cpu_minute']:.1f} surgeries per minute of {threads} dedicated cores (set-up spread over {campaign}), {x['surgeries_per_minute']:.1f} per minute of wall time")
print(f"  after / before: {result['ratio_cpu']:.2f}x (CPU), {result['ratio_wall']:.2f}x (wall); {out}")
PY
  exit 0
fi

command -v parallel >/dev/null || { echo "bench/validate.sh needs GNU parallel (scripts/setup-debian.sh installs it)" >&2; exit 1; }
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  mapfile -t names < <("$bin" validate --list-scenarios | awk '{print $1}')
fi
shards="${SHARDS:-$(nproc)}"
mkdir -p "$out"
start=$(date +%s)
commit="$(git -C "$root" rev-parse HEAD)$(git -C "$root" diff --quiet || echo '+dirty')"
for name in "${names[@]}"; do
  if [ "$name" = nominal ]; then m="${NOMINAL_N:-500}"; alphas="${NOMINAL_ALPHAS:-0.1,0.05,0.01}"; else m="${N:-200}"; alphas="${ALPHAS:-0.1,0.05}"; fi
  args=(validate --quiet --scenario "$name" --surgeries "$m" --alphas "$alphas" --jobs 1)
  if [ "${NR:-2000}" = per-alpha ]; then args+=(--nr-per-alpha); else args+=(--registrations "${NR:-2000}"); fi
  # shellcheck disable=SC2206
  args+=(${EXTRA:-})
  t0=$(date +%s)
  # One slice per core (each one surgery at a time, one thread): slice K of SHARDS writes
  # $runs/NAME/shard-K/journal.jsonl; with HOSTS, GNU parallel runs the slices over SSH.
  # Exit 3 (refuted where the promise should hold) is a result, not a failure here.
  RAYON_NUM_THREADS=1 parallel --halt now,fail=1 ${HOSTS:+--sshlogin "$HOSTS"} -j "$shards" \
    "$bin ${args[*]} --shard {}/$shards --out $runs/$name/shard-{} || [ \$? -eq 3 ]" ::: $(seq 1 "$shards")
  "$bin" validate merge --overwrite --out "$runs/$name/merged" "$runs/$name"/shard-* >/dev/null || [ $? -eq 3 ]
  mkdir -p "$out/$name"
  cp "$runs/$name/merged/calibration.csv" "$runs/$name/merged/validate.json" "$runs/$name/merged/profile.json" "$out/$name/"
  echo "$name: $m surgeries in $(( $(date +%s) - t0 )) s" >&2
done
wall=$(( $(date +%s) - start ))
python3 - "$out" "$wall" "$commit" "$shards" "$*" "${names[@]}" <<'PY'
import json, sys, datetime
out, wall, commit, shards, argv, names = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5], sys.argv[6:]
import os
env = {k: os.environ[k] for k in ["N", "NOMINAL_N", "ALPHAS", "NOMINAL_ALPHAS", "NR", "SHARDS", "HOSTS", "EXTRA"] if k in os.environ}
meta = {"command": " ".join(f"{k}={v}" for k, v in env.items()) + (" " if env else "") + "bench/validate.sh " + argv, "commit": commit, "wall_s": wall, "shards": int(shards), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "scenarios": names}
json.dump(meta, open(f"{out}/campaign.json", "w"), indent=2)
rows = ["scenario,expected,method,alpha,n_registrations,surgeries,refused,positives,rate,ci_low,ci_high,mean_volume_cm3,verdict"]
for n in names:
    r = json.load(open(f"{out}/{n}/validate.json"))
    for c in r["calibration"]:
        rows.append(",".join(str(x) for x in [n, "keeps" if r["scenario"]["expect_kept"] else "breaks", c["method"], c["alpha"], c["n_registrations"], c["surgeries"], c["refused"], c["positives"], f"{c['rate']:.6f}", f"{c['ci_low']:.6f}", f"{c['ci_high']:.6f}", f"{c['mean_volume_cm3']:.4f}", c["verdict"]]))
open(f"{out}/scenarios.csv", "w").write("\n".join(rows) + "\n")
PY
"$root/bench/validate_table.py" "$out" "${names[@]}"
echo "campaign: $wall s wall; outputs in $out (campaign.json: command, commit, wall time)" >&2
