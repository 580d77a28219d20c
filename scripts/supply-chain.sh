#!/usr/bin/env bash
# Supply-chain check (run by scripts/test.sh): every dependency's license against the
# permissive allow-list in deny.toml, crates only from crates.io, no wildcard versions;
# duplicate versions are listed as warnings. Installs cargo-deny when missing.
# Advisories (RustSec) are not checked here: the database lives on GitHub, which this CI
# cannot reach; run `cargo deny check advisories` where it can.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo-deny >/dev/null || cargo install cargo-deny --locked --quiet
cargo deny --log-level error check licenses bans sources
echo "supply chain: licenses, bans, sources ok"
