#!/usr/bin/env bash
# Fuzz every parser of untrusted bytes (cargo fuzz / libFuzzer, stable toolchain: no
# sanitizer instrumentation, `-s none`; Rust's own bounds and overflow checks are the
# oracle, with debug assertions on).
#
#   fuzz/run.sh [SECONDS_PER_TARGET] [TARGET...]     # default 60 s, every target
#
# FUZZ_JOBS targets run at once (default: one per core; libFuzzer uses one core each).
#
# FUZZ_PROFILE=dev builds without optimisation (about 2 min instead of 5 on 2 cores, fewer
# executions per second): what the CI smoke run uses, where the build is most of the cost.
#
# Seeds come from our own writers and the shipped bag (examples/fuzz_seeds.rs) into
# fuzz/corpus/<target>/ (ignored by git, grown by the runs). Crashes land in
# fuzz/artifacts/<target>/ and fail the script; each becomes a regression test in
# the module that parses it (see fuzz/regressions/README.md). Prints the executions per target.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
secs="${1:-60}"
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  targets=(nrrd seg_nrrd nifti stl swab_csv transform_json config_yaml node_params cdr bag)
fi
case "${FUZZ_PROFILE:-release}" in
  release) profile=(--release) ;;
  dev) profile=(--dev) ;;
  *) echo "fuzz/run.sh: FUZZ_PROFILE is release or dev, not ${FUZZ_PROFILE}" >&2; exit 2 ;;
esac
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --quiet
cd "$root"
cargo run --release --quiet --example fuzz_seeds -- fuzz/corpus
cd fuzz
# Every target built first (one cargo run, the dependencies shared), then run FUZZ_JOBS at a
# time (default: one per core; libFuzzer uses one).
cargo fuzz build -s none "${profile[@]}" --debug-assertions >/dev/null 2>&1 || true
jobs="${FUZZ_JOBS:-$(nproc)}"
fuzz_one() {
  local t="$1" log="$root/target/fuzz-$1.log"
  mkdir -p "$root/target" "artifacts/$t"
  if cargo fuzz run -s none "${profile[@]}" --debug-assertions "$t" "corpus/$t" -- -max_total_time="$secs" -rss_limit_mb=2048 -max_len=65536 -print_final_stats=1 >"$log" 2>&1; then
    execs=$(grep -E "^stat::number_of_executed_units" "$log" | awk '{print $2}')
    echo "$t: ${secs} s, ${execs:-?} executions, no crash" >"$log.result"
  else
    echo "$t: CRASH or error, see $log and fuzz/artifacts/$t/" >"$log.result"
    return 1
  fi
}
running=0
for t in "${targets[@]}"; do
  rm -f "$root/target/fuzz-$t.log.result"
  if [ "$running" -ge "$jobs" ]; then
    wait -n || true
    running=$((running - 1))
  fi
  fuzz_one "$t" &
  running=$((running + 1))
done
wait || true
status=0
for t in "${targets[@]}"; do
  r="$root/target/fuzz-$t.log.result"
  if [ -f "$r" ] && grep -q "no crash" "$r"; then
    cat "$r"
  else
    cat "$r" >&2 2>/dev/null || echo "$t: did not run, see $root/target/fuzz-$t.log" >&2
    status=1
  fi
done
exit $status
