#!/usr/bin/env bash
# The one command that runs all tests: installs the Python interop environment (pynrrd,
# nibabel, cyclonedds, rosbags, mcap) into target/pyenv and Debian's chromium (report.html
# screenshot test), then runs every Rust test (unit, integration, doc) in release mode (the
# end-to-end tests run the real pipeline), then a short cargo-fuzz smoke run of every parser; before the tests, the cargo-deny
# license / source check.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-python.sh
./scripts/setup-chromium.sh
./scripts/supply-chain.sh
cargo test --release
# Fuzz smoke: every parser target for 5 s (the documented run: fuzz/run.sh 60).
./fuzz/run.sh 5
