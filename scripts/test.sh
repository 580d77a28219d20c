#!/usr/bin/env bash
# The one command that runs all tests: installs the Python interop environment (pynrrd,
# nibabel, cyclonedds, rosbags, mcap) into target/pyenv and Debian's chromium (report.html
# screenshot test), then runs every Rust test (unit, integration, doc) in release mode (the
# end-to-end tests run the real pipeline), then a short cargo-fuzz smoke run of every parser; before the tests, the cargo-deny
# license / source check and clippy with warnings as errors.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-python.sh
./scripts/setup-chromium.sh
./scripts/supply-chain.sh
# Lint gate: clippy on every target, warnings are errors (skipped, and said so, where the
# clippy component is not installed).
if cargo clippy --version >/dev/null 2>&1; then
  cargo clippy --release --all-targets -- -D warnings
else
  echo "scripts/test.sh: cargo clippy is not installed; lint gate skipped" >&2
fi
cargo test --release
# Fuzz smoke: every parser target for 5 s (the documented run: fuzz/run.sh 60).
./fuzz/run.sh 5
