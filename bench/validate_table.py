#!/usr/bin/env python3
"""The scenario table of docs/validation.md from merged campaign outputs.

    bench/validate_table.py DIR [SCENARIO ...]

DIR holds one directory per scenario with its validate.json (bench/validate.sh writes them
under bench/results/validate/). Per scenario and α: the positives of both margins with their
Clopper-Pearson 95 % interval and verdict (kept: upper end < kept_factor * alpha; refuted:
lower end > alpha), the ensemble size, the mean volumes, the true error against the
ensemble's (RMS / RMS at the tumor centre and boundary) and sigma.
"""
import json
import os
import sys

out, names = sys.argv[1], sys.argv[2:]
if not names:
    names = sorted(d for d in os.listdir(out) if os.path.isfile(os.path.join(out, d, "validate.json")))
print("| scenario | expected | α | Nr | variable: positives / planned [95 % CI] verdict | uniform: positives / planned [95 % CI] verdict | mean cm³ var / uni | true / ensemble error, centre / boundary | σ used (estimated) mm | refused |")
print("|---|---|---|---|---|---|---|---|---|---|")
for n in names:
    r = json.load(open(os.path.join(out, n, "validate.json")))
    sc = r["scenario"]
    rows = {(c["method"], c["alpha"]): c for c in r["calibration"]}
    alphas = sorted({c["alpha"] for c in r["calibration"]}, reverse=True)
    for i, a in enumerate(alphas):
        v, u = rows[("variable", a)], rows[("uniform", a)]
        def num(x):
            # No planned surgery (every one refused): nothing to measure.
            return "–" if x is None else f"{x:.2f}"
        def cell(c):
            verdict = c.get("verdict", "")
            return f"{c['positives']}/{c['surgeries']} [{c['ci_low']:.3f}, {c['ci_high']:.3f}] " + (f"**{verdict}**" if verdict == "refuted" else verdict)
        first = i == 0
        print("| " + " | ".join([
            f"`{n}`" if first else "",
            ("keeps" if sc["expect_kept"] else "breaks") if first else "",
            f"{a}",
            f"{v.get('n_registrations', r['options']['n_registrations'])}",
            cell(v),
            cell(u),
            f"{num(v['mean_volume_cm3'] if v['surgeries'] else None)} / {num(u['mean_volume_cm3'] if u['surgeries'] else None)}",
            f"{num(r['error_ratio_centre']['ratio'])} / {num(r['error_ratio_boundary']['ratio'])}" if first else "",
            f"{num(r['mean_sigma_used_mm'] if v['surgeries'] else None)} ({num(r['mean_sigma_estimated_mm'] if v['surgeries'] else None)})" if first else "",
            f"{r.get('refused', 0)}" if first else "",
        ]) + " |")
