# Shared by the bench scripts: `bench_binary OUT` builds the CLI (unless SAFEMARGIN_BIN names
# a binary to measure instead), creates OUT and copies the binary into it, so that a rebuild
# while a benchmark runs does not change what it measures; sets $bin to the copy.
bench_binary() {
  [ -n "${SAFEMARGIN_BIN:-}" ] || cargo build --release --quiet --manifest-path "$root/Cargo.toml" --bin safemargin
  mkdir -p "$1"
  cp "${SAFEMARGIN_BIN:-$root/target/release/safemargin}" "$1/safemargin"
  bin="$1/safemargin"
}
