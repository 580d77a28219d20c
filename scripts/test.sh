#!/usr/bin/env bash
# The one command that runs all tests. First the Debian packages that are missing
# (scripts/setup-debian.sh says which; a no-op when none is) and the docs check
# (scripts/check-docs.py, seconds); then the rest of the set-up, each step a no-op when done:
# the pinned Python interop environment (target/pyenv) and real ROS 2 Jazzy with our msg/
# built by rosidl (target/rosenv), in the background while the cargo-deny license / source
# check and clippy with warnings as errors run; then every Rust test (unit, integration,
# doc) in release mode (the end-to-end tests run the real pipeline; the DDS ones in private
# network namespaces, which needs root); then a short cargo-fuzz smoke run of every parser.
set -euo pipefail
cd "$(dirname "$0")/.."
# Each step's end and the time so far (CI allows 90 min; we aim well under 30).
step() { echo "scripts/test.sh: $1 done at $((SECONDS / 60)) min $((SECONDS % 60)) s" >&2; }
# Data we do not ship (the real kidney phantom) through one setting: SAFEMARGIN_DATA, else
# ../shared/data beside the repository. Without it the tests that need it are skipped and say
# so; SAFEMARGIN_REQUIRE_DATA=1 (what .ci/run sets) makes its absence a failure instead.
data_file="${SAFEMARGIN_DATA:-$(pwd)/../shared/data}/kidney_phantom/Kidney_Segmentation.seg.nrrd"
if [ ! -f "$data_file" ]; then
  if [ "${SAFEMARGIN_REQUIRE_DATA:-}" = 1 ]; then
    echo "scripts/test.sh: the real kidney phantom is required (SAFEMARGIN_REQUIRE_DATA=1) and not found at $data_file; set SAFEMARGIN_DATA=DIR, the folder holding kidney_phantom/" >&2
    exit 1
  fi
  echo "scripts/test.sh: the real kidney phantom is not at $data_file: the tests that need it will be skipped (set SAFEMARGIN_DATA=DIR to run them)" >&2
fi
./scripts/setup-debian.sh
# Every temporary file of the tests (tempfile, mktemp, pip, the fuzz runs) under target/, on
# the build's disk, not in a system /tmp that may be small.
export TMPDIR="$(pwd)/target/tmp"
mkdir -p "$TMPDIR"
# The docs (a second, plain python3, which setup-debian.sh makes sure of): every figure
# matches the JSON it was rendered from, every relative link and #anchor resolves, no
# narration; the checker's self-test first.
python3 scripts/check-docs.py --self-test
python3 scripts/check-docs.py
step docs
# The two Python environments (mostly pip, one core) in the background while the supply-chain
# check and clippy use both cores; their output is shown, and a failure stops here, before
# the tests (a failure before that stops them too).
envs_log="$(pwd)/target/setup-envs.log"
# (Its own process group, so that an early failure stops pip too.)
setsid bash -c './scripts/setup-python.sh && ./scripts/setup-ros.sh' >"$envs_log" 2>&1 &
envs=$!
trap 'kill -- "-$envs" 2>/dev/null || true' EXIT
./scripts/supply-chain.sh
# Lint gate: clippy on every target, warnings are errors (skipped, and said so, where the
# clippy component is not installed).
if cargo clippy --version >/dev/null 2>&1; then
  cargo clippy --release --all-targets -- -D warnings
else
  echo "scripts/test.sh: cargo clippy is not installed; lint gate skipped" >&2
fi
step "supply chain and clippy"
envs_ok=0
wait "$envs" || envs_ok=$?
trap - EXIT
cat "$envs_log" >&2
if [ "$envs_ok" -ne 0 ]; then
  echo "scripts/test.sh: setting up the Python environments failed (above)" >&2
  exit 1
fi
step "set-up (Python environments)"
cargo test --release
step tests
# The same tests without the data: they must skip, and say which and why (what a clone of
# the repository alone sees).
nowhere="$(pwd)/target/no-such-data"
skipped="$(SAFEMARGIN_DATA="$nowhere" SAFEMARGIN_REQUIRE_DATA=0 cargo test --release --quiet --test cli -- shipped_segmentation real_kidney 2>&1)" || { echo "$skipped" >&2; echo "scripts/test.sh: the data tests failed without the data instead of skipping" >&2; exit 1; }
for t in shipped_segmentation_geometry_matches_pynrrd real_kidney_with_implanted_tumor_end_to_end; do
  if ! grep -q "SKIPPED $t: needs the real kidney phantom, not found at $nowhere" <<<"$skipped"; then
    echo "$skipped" >&2
    echo "scripts/test.sh: without the data, $t did not print its skip message" >&2
    exit 1
  fi
done
step "skip without the data"
# Fuzz smoke: every parser target for 5 s, built unoptimised (about 2 min instead of 5 on 2
# cores, 10-30x fewer executions; the documented run: fuzz/run.sh 60, optimised).
FUZZ_PROFILE=dev ./fuzz/run.sh 5
step "fuzz smoke"
if [ ! -f "$data_file" ]; then
  echo "scripts/test.sh: skipped the tests that need the real kidney phantom (not found at $data_file; SKIPPED lines above)" >&2
fi
