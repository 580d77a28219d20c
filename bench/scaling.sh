#!/usr/bin/env bash
# Scaling tables: end-to-end `safemargin bench` on the built-in phantom versus Nr (0.4 mm
# grid) and versus grid spacing (Nr 25 000), default configuration (the 1 mm ensemble grid
# calibrated by 250 exact registrations, the surface criterion).
# Prints Markdown tables; JSON per run under target/scaling/.
#
#   bench/scaling.sh            # Nr 1000 5000 25000 100000; spacing 0.8 0.6 0.4 0.3 0.2
#   NRS="1000 5000" SPACINGS="0.8 0.4" bench/scaling.sh
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/target/scaling"
source "$root/bench/lib.sh"
bench_binary "$out"
row() {
  python3 - "$1" "$2" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
m = {x["method"]: x for x in d["margins"]}
v, u = m["variable"], m["uniform"]
print(f"| {sys.argv[2]} | {d['ensemble_s']:.2f} | {d['registrations_per_s']:.0f} | {v['seconds']:.2f} ({v['iterations']} it) | {u['seconds']:.2f} ({u['iterations']} it) | {d['end_to_end_s']:.1f} | {d['peak_rss_mib']:.0f} | {v['margin_volume_cm3']:.2f} / {u['margin_volume_cm3']:.2f} |")
PY
}
header="| ensemble s | reg/s | growth variable s | growth uniform s | end to end s | peak MiB | volume var / uni cm³ |"
echo "Time vs Nr (0.4 mm grid, default configuration):"
echo "| Nr $header"
echo "|---|---|---|---|---|---|---|---|"
for nr in ${NRS:-1000 5000 25000 100000}; do
  "$bin" bench --quiet --json --nr "$nr" > "$out/nr_$nr.json"
  row "$out/nr_$nr.json" "$nr"
done
echo
echo "Time vs grid spacing (Nr 25000, default configuration):"
echo "| spacing mm $header"
echo "|---|---|---|---|---|---|---|---|"
for s in ${SPACINGS:-0.8 0.6 0.4 0.3 0.2}; do
  "$bin" bench --quiet --json --nr 25000 --spacing "$s" > "$out/spacing_$s.json"
  row "$out/spacing_$s.json" "$s"
done
