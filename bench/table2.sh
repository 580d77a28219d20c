#!/usr/bin/env bash
# The paper's Table II, reproduced and made fair (issue 5). Prints Markdown:
#   1. both methods at the paper's settings (--preset paper) and at our defaults, on the
#      built-in phantom and on the shipped real kidney with an implanted 25 mm tumor
#      (Nr 25 000 each);
#   2. equal risk: the variable margin regrown until its risk estimate is at most the risk the
#      uniform margin achieved (same seed, same ensemble), volumes compared;
#   3. voxel size: 0.4 vs 0.2 mm (our defaults).
# Runs go to target/table2/ (kept; delete to rerun). About 30 minutes on 2 cores (the paper's
# settings register every member exactly).
#   bench/table2.sh            NR=5000 bench/table2.sh   (quicker, noisier)
# Also writes target/table2/table2.json (every number of the tables, the command, the
# commit); KEEP=1 copies it and the Markdown to bench/results/table2.{json,md}.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/target/table2"
nr="${NR:-25000}"
source "$root/bench/lib.sh"
bench_binary "$out"
real_kidney
if [ ! -d "$out/real-case" ]; then
  "$bin" phantom --kidney-from "$real_seg" --kidney-segment "right kidney" --tumor-diameter 25 --out "$out/real-case" >/dev/null
fi
demo() { "$bin" demo --quiet --overwrite --nr "$nr" --out "$@" >/dev/null; }
plan() {
  local dir="$1"; shift
  "$bin" plan --quiet --overwrite --nr "$nr" --segmentation "$out/real-case/phantom.seg.nrrd" --swab "$out/real-case/swab.csv" \
    --guess "$out/real-case/initial_guess.json" --truth "$out/real-case/ground_truth.json" --out "$dir" "$@" >/dev/null
}
# The paper's rows keep a registration our rival check would refuse (it did not have one:
# config/no_rival_refusal.yaml says why).
paper=(--preset paper --config "$root/config/no_rival_refusal.yaml")
[ -f "$out/phantom-paper/report.json" ] || demo "$out/phantom-paper" "${paper[@]}"
[ -f "$out/phantom-default/report.json" ] || demo "$out/phantom-default"
[ -f "$out/real-paper/report.json" ] || plan "$out/real-paper" "${paper[@]}"
[ -f "$out/real-default/report.json" ] || plan "$out/real-default"
# Equal risk: the variable margin at the uniform margin's achieved risk.
for c in phantom-default real-default phantom-paper real-paper; do
  a=$(python3 -c "import json,sys; m={x['method']:x for x in json.load(open(sys.argv[1]))['margins']}; print(max(m['uniform']['risk'], 1e-9))" "$out/$c/report.json")
  if [ ! -f "$out/$c-equal/report.json" ]; then
    extra=(); [[ $c == *paper ]] && extra=("${paper[@]}")
    if [[ $c == phantom* ]]; then demo "$out/$c-equal" "${extra[@]}" --methods variable --stop-on-estimate --alpha "$a"; else plan "$out/$c-equal" "${extra[@]}" --methods variable --stop-on-estimate --alpha "$a"; fi
  fi
done
[ -f "$out/voxel-0.4/report.json" ] || demo "$out/voxel-0.4"
[ -f "$out/voxel-0.2/report.json" ] || demo "$out/voxel-0.2" --spacing 0.2
commit="$(git -C "$root" rev-parse HEAD)$(git -C "$root" diff --quiet || echo '+dirty')"
python3 - "$out" "$nr" "$commit" <<'PY' | tee "$out/table2.md"
import json, os, sys
out, nr, commit = sys.argv[1], int(sys.argv[2]), sys.argv[3]
kept = {"command": ("" if nr == 25000 else f"NR={nr} ") + "bench/table2.sh", "commit": commit, "n_registrations": nr, "runs": {}}
def keep(name):
    r = json.load(open(os.path.join(out, name, "report.json")))
    margin_keys = ["method", "margin_volume_cm3", "risk", "shell_mahalanobis_mean", "shell_mahalanobis_std", "kidney_in_margin_cm3", "thickness_min_mm", "thickness_mean_mm", "thickness_max_mm", "iterations", "growth_seconds"]
    reg_keys = ["metric", "target_points", "nominal_rmse_mm", "members", "members_converged", "error_rms_at_tumor_mm", "true_error_at_tumor_mm", "r2_error_on_perturbation"]
    kept["runs"][name] = {"command": r.get("command"), "margins": [{k: m.get(k) for k in margin_keys} for m in r["margins"]], "registration": {k: r["registration"].get(k) for k in reg_keys}, "ensemble_s": r["timings"]["ensemble_s"]}
def rep(name):
    keep(name)
    return json.load(open(os.path.join(out, name, "report.json")))
def t2(title, runs):
    print(f"\n{title}\n")
    cols = []
    for label, name in runs:
        r = rep(name)
        for m in r["margins"]:
            cols.append((f"{label} {m['method']}", m, r))
    print("| metric | " + " | ".join(c[0] for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    rows = [
        ("margin volume (cm³)", lambda m, r: f"{m['margin_volume_cm3']:.2f}"),
        ("final positive-margin probability", lambda m, r: f"{m['risk']:.4f}"),
        ("final-shell Mahalanobis distance, mean ± std", lambda m, r: f"{m['shell_mahalanobis_mean']:.2f} ± {m['shell_mahalanobis_std']:.2f}"),
        ("kidney tissue in margin (cm³)", lambda m, r: f"{m['kidney_in_margin_cm3']:.2f}"),
        ("thickness min / mean / max (mm)", lambda m, r: f"{m['thickness_min_mm']:.1f} / {m['thickness_mean_mm']:.1f} / {m['thickness_max_mm']:.1f}"),
        ("growth iterations", lambda m, r: str(m["iterations"])),
        ("growth time (s)", lambda m, r: f"{m['growth_seconds']:.1f}"),
        ("ensemble time (s)", lambda m, r: f"{r['timings']['ensemble_s']:.1f}"),
    ]
    for name, f in rows:
        print(f"| {name} | " + " | ".join(f(m, r) for _, m, r in cols) + " |")
t2("Table II at the paper's settings (--preset paper)", [("phantom", "phantom-paper"), ("real kidney", "real-paper")])
t2("The same with our defaults", [("phantom", "phantom-default"), ("real kidney", "real-default")])
print("\nEqual risk: the variable margin regrown to the risk the uniform margin achieved\n")
print("| case | uniform risk | uniform cm³ | variable at that risk: risk | variable cm³ | variable / uniform |")
print("|---|---|---|---|---|---|")
for c in ["phantom-default", "real-default", "phantom-paper", "real-paper"]:
    u = {m["method"]: m for m in rep(c)["margins"]}["uniform"]
    v = rep(c + "-equal")["margins"][0]
    print(f"| {c} | {u['risk']:.4f} | {u['margin_volume_cm3']:.2f} | {v['risk']:.4f} | {v['margin_volume_cm3']:.2f} | {v['margin_volume_cm3'] / u['margin_volume_cm3']:.2f} |")
t2("Voxel size (phantom, our defaults)", [("0.4 mm", "voxel-0.4"), ("0.2 mm", "voxel-0.2")])
json.dump(kept, open(os.path.join(out, "table2.json"), "w"), indent=2)
PY
if [ -n "${KEEP:-}" ]; then
  cp "$out/table2.json" "$out/table2.md" "$root/bench/results/"
  echo "kept bench/results/table2.json and table2.md" >&2
fi
