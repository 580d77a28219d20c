#!/usr/bin/env bash
# Every validation scenario (`safemargin validate --list-scenarios`), M surgeries each, then
# the Markdown table of docs/validation.md: per scenario and α the positives with their
# Clopper-Pearson 95 % interval for both margins, the verdict, the mean volumes, the true
# error against the ensemble's (RMS / RMS at the tumor centre and boundary) and σ.
# Runs go to target/validate/NAME/ (kept; delete one to rerun it).
#   bench/validate.sh                 all scenarios, 200 surgeries each (about 15 min each on 2 cores)
#   SURGERIES=40 bench/validate.sh    quicker
#   bench/validate.sh nominal tumors  some scenarios
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/target/validate"
source "$root/bench/lib.sh"
bench_binary "$out"
m="${SURGERIES:-200}"
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  mapfile -t names < <("$bin" validate --list-scenarios | awk '{print $1}')
fi
for n in "${names[@]}"; do
  if [ ! -f "$out/$n/validate.json" ]; then
    start=$(date +%s)
    # Exit 3 (a refuted row where the promise should hold) is a result, not a failure here.
    "$bin" validate --quiet --overwrite --scenario "$n" --surgeries "$m" --out "$out/$n" >/dev/null || [ $? -eq 3 ]
    echo "$n: $(( $(date +%s) - start )) s" >&2
  fi
done
python3 - "$out" "${names[@]}" <<'PY'
import json, sys
out, names = sys.argv[1], sys.argv[2:]
print("| scenario | expected | α | variable: positives [95 % CI] | uniform: positives [95 % CI] | mean cm³ var / uni | true / ensemble error, centre / boundary | σ used (estimated) mm |")
print("|---|---|---|---|---|---|---|---|")
for n in names:
    r = json.load(open(f"{out}/{n}/validate.json"))
    sc = r["scenario"]
    rows = {(c["method"], c["alpha"]): c for c in r["calibration"]}
    alphas = sorted({c["alpha"] for c in r["calibration"]}, reverse=True)
    for i, a in enumerate(alphas):
        v, u = rows[("variable", a)], rows[("uniform", a)]
        cell = lambda c: f"{c['positives']}/{c['surgeries']} [{c['ci_low']:.3f}, {c['ci_high']:.3f}]" + ("" if c["consistent"] else " **refuted**")
        head = f"`{n}`" if i == 0 else ""
        exp = ("keeps" if sc["expect_kept"] else "breaks") if i == 0 else ""
        ratio = f"{r['error_ratio_centre']['ratio']:.2f} / {r['error_ratio_boundary']['ratio']:.2f}" if i == 0 else ""
        sigma = f"{r['mean_sigma_used_mm']:.2f} ({r['mean_sigma_estimated_mm']:.2f})" if i == 0 else ""
        print(f"| {head} | {exp} | {a} | {cell(v)} | {cell(u)} | {v['mean_volume_cm3']:.2f} / {u['mean_volume_cm3']:.2f} | {ratio} | {sigma} |")
PY
