# Shared by the launch scripts: where the binaries are.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bin="${SAFEMARGIN_BIN:-$root/target/release}"
if [ ! -x "$bin/safemargin_node" ]; then
  (cd "$root" && cargo build --release --bins >&2)
fi
