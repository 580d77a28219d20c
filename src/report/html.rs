//! `report.html`: one self-contained planning page (figures inlined as data URIs, no
//! scripts, no external resources) for the surgeon and the planner.

use std::path::Path;

use base64::Engine;

use crate::config::Config;
use crate::error::OutputError;
use crate::pipeline::{CaseSource, PlanResult};
use crate::report::MarginMetrics;

/// Escape text for HTML element content and attribute values.
pub fn escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn img(path: &Path, alt: &str) -> Result<String, OutputError> {
    let bytes = std::fs::read(path).map_err(|e| OutputError::io(path.to_path_buf(), e))?;
    Ok(format!("<figure><img alt=\"{}\" src=\"data:image/png;base64,{}\"><figcaption>{}</figcaption></figure>", escape(alt), base64::engine::general_purpose::STANDARD.encode(bytes), escape(alt)))
}

fn f(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "–".into()
    }
}

/// Everything the page shows besides the run itself.
pub struct PageInputs<'a> {
    pub command: &'a str,
    pub case: &'a CaseSource,
    pub config: &'a Config,
    pub plan: &'a PlanResult,
    pub metrics: &'a [MarginMetrics],
    /// Every structure at risk under every margin.
    pub structures: &'a [crate::report::StructureMetrics],
    pub notes: &'a [String],
    pub tumor_volume_cm3: f64,
    /// PNG figures to inline, with captions.
    pub figures: Vec<(&'a Path, &'a str)>,
    /// Calibration evidence (a `safemargin validate` summary), when available.
    pub calibration: Option<&'a crate::validate::ValidateReport>,
}

pub fn write(path: &Path, p: &PageInputs) -> Result<(), OutputError> {
    let r = &p.plan.registration;
    let mut h = String::new();
    h += "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>safemargin planning report</title>\n<style>\n";
    h += "body{font-family:sans-serif;max-width:1250px;margin:1em auto;padding:0 1em;color:#222}table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}td:first-child,th:first-child{text-align:left}figure{margin:1em 0}img{max-width:100%;border:1px solid #ddd}pre{background:#f6f6f6;padding:.6em;overflow:auto;font-size:85%}.warn{color:#a40}\n";
    h += "</style></head><body>\n<h1>safemargin planning report</h1>\n";
    h += &format!("<p>Command: <code>{}</code> · safemargin {} · seed {}</p>\n", escape(p.command), env!("CARGO_PKG_VERSION"), p.config.seed);
    let case = match p.case {
        CaseSource::Phantom { seed, .. } => format!("built-in procedural kidney phantom (case seed {seed})"),
        CaseSource::Files { segmentation, kidney_segment, tumor_file, tumor_segment, .. } => {
            format!("kidney '{}' from {}; tumor '{}' from {}", kidney_segment, segmentation.display(), tumor_segment, tumor_file.display())
        }
    };
    h += &format!("<h2>Case</h2><p>{}. Tumor volume {} cm³. Risk tolerance α = {} ({} % sure no tumor is left behind, under the registration ensemble).</p>\n", escape(&case), f(p.tumor_volume_cm3, 2), p.config.margin.alpha, f(100.0 * (1.0 - p.config.margin.alpha), 2));
    match &r.model_check {
        Some(c) if !c.consistent => {
            h += &format!("<p class=\"warn\" id=\"model-check\"><strong>Model check: {}.</strong> {}</p>\n", escape(crate::registration::check::NOT_A_GUARANTEE), escape(&c.summary()));
        }
        Some(c) => h += &format!("<p id=\"model-check\">{}</p>\n", escape(&c.summary())),
        None => h += "<p id=\"model-check\">model check: off (registration.model_check.enabled: false); the swab was not tested against the error model.</p>\n",
    }
    h += "<h2>Registration quality</h2><table>\n";
    let rows: Vec<(&str, String)> = vec![
        ("ICP metric", r.metric.to_string()),
        ("swab points / target points", format!("{} / {}", r.swab_points, r.target_points)),
        ("nominal RMSE (mm)", f(r.nominal_rmse_mm, 3)),
        (
            "swab noise σ used by the ensemble (mm): estimated from the residuals, RMSE·√(N/(N − 6)); configured",
            format!(
                "{} ({}): {}; {}",
                f(r.noise.used_mm, 3),
                if r.noise.from_residuals { "the estimate" } else { "the configured value" },
                f(r.noise.estimated_mm, 3),
                r.noise.configured_mm.map_or("none (auto)".to_string(), |c| format!("{c}"))
            ),
        ),
        ("nominal ICP iterations, converged", format!("{}, {}", r.nominal_iterations, if r.nominal_converged { "yes" } else { "NO" })),
        ("starts tried (winner)", format!("{} ({})", r.starts_tried, r.best_start)),
        ("ensemble members (converged, wrong fits)", format!("{} ({}, {}{})", r.members, r.members_converged, r.wrong_fits, if r.wrong_fits_excluded { ", excluded" } else { "" })),
        ("median member RMSE (mm)", f(r.member_rmse_median_mm, 3)),
        ("ensemble RMS error at tumor centre (mm)", f(r.error_rms_at_tumor_mm, 3)),
        ("R² of the error at the tumor on the starting offset", f(r.r2_error_on_perturbation, 3)),
    ];
    for (k, v) in rows {
        h += &format!("<tr><td>{}</td><td>{}</td></tr>\n", escape(k), escape(&v));
    }
    if let Some(c) = r.grid_calibration {
        h += &format!(
            "<tr><td>grid calibration: exact members, exact minus grid at the tumor centre (mm RMS), spread exact / raw grid (mm), share of the exact variance not carried over, largest over the tumor centre and extremes (warns above 5 %)</td><td>{}, {}, {} / {}, {} %</td></tr>\n",
            c.members,
            f(c.rms_difference_mm, 3),
            f(c.exact_spread_mm, 3),
            f(c.grid_spread_mm, 3),
            f(100.0 * c.variance_missed_fraction, 1)
        );
    }
    if let Some(t) = r.true_error_at_tumor_mm {
        h += &format!("<tr><td>true error of the nominal registration at the tumor centre (mm, simulated truth)</td><td>{}</td></tr>\n", f(t, 3));
    }
    h += "</table>\n";
    for n in p.notes {
        h += &format!("<p class=\"warn\">{}</p>\n", escape(n));
    }
    h += "<h2>Margins (the paper's Table II, extended)</h2>\n<table><tr><th>metric</th>";
    for m in p.metrics {
        h += &format!("<th>{} margin</th>", m.method);
    }
    h += "</tr>\n";
    type Row<'r> = (&'r str, Box<dyn Fn(&MarginMetrics) -> String>);
    let metric_rows: Vec<Row> = vec![
        ("margin volume (cm³)", Box::new(|m| f(m.margin_volume_cm3, 3))),
        ("final positive-margin probability (members hitting / Nr)", Box::new(|m| format!("{} ({} / {})", f(m.risk, 4), m.hits, m.members))),
        ("one-sided 95 % upper bound of that probability (Clopper–Pearson)", Box::new(|m| f(m.risk_upper_95, 4))),
        ("final-shell Mahalanobis distance: mean ± std", Box::new(|m| format!("{} ± {}", f(m.shell_mahalanobis_mean, 2), f(m.shell_mahalanobis_std, 2)))),
        ("kidney tissue in margin (cm³)", Box::new(|m| f(m.kidney_in_margin_cm3, 3))),
        ("thickness min / mean / max (mm)", Box::new(|m| format!("{} / {} / {}", f(m.thickness_min_mm, 2), f(m.thickness_mean_mm, 2), f(m.thickness_max_mm, 2)))),
        ("growth iterations", Box::new(|m| m.iterations.to_string())),
        ("growth time (s)", Box::new(|m| f(m.growth_seconds, 2))),
    ];
    for (name, get) in &metric_rows {
        h += &format!("<tr><td>{}</td>", escape(name));
        for m in p.metrics {
            h += &format!("<td>{}</td>", escape(&get(m)));
        }
        h += "</tr>\n";
    }
    h += "</table>\n<p>Definitions: the positive-margin probability is the fraction of ensemble members under which some voxel of the final analysed shell (the cut surface) truly lies inside the tumor. The Mahalanobis distance of a shell voxel is √d², d² = (μ − t)ᵀ Σ⁻¹ (μ − t), with μ and Σ the mean and covariance of the voxel's true position over the ensemble and t the nearest tumor point (rule: ";
    h += &escape(&format!("{:?}", p.config.margin.nearest_rule).to_lowercase());
    h += "); its point risk is 1 − F<sub>χ²₃</sub>(d²). Thickness: per vertex of the margin surface, its distance to the tumor.</p>\n";
    if !p.structures.is_empty() {
        h += "<h2 id=\"structures\">Structures at risk</h2>\n<p>The probability that the cut enters a structure: the fraction of ensemble members under which a voxel of the displayed tumor ∪ margin, moved by the member's error, meets a voxel of the structure (the tumor's criterion, with the structure in the tumor's place). A structure conflicts when the one-sided 95 % upper bound exceeds its tolerance: the margin that keeps the tumor's α cannot also keep the structure's, and the voxels where both meet are shown as their own segment in margin.seg.nrrd.</p>\n<table><tr><th>structure</th><th>margin</th><th>tolerance</th><th>risk (members / Nr)</th><th>95 % upper bound</th><th>displayed clearance (mm)</th><th>verdict</th></tr>\n";
        for m in p.structures {
            let verdict = if m.conflict { format!("CONFLICT: {} margin voxels ({} cm³) and {} tumor voxels meet it", m.conflict_margin_voxels, f(m.conflict_margin_cm3, 3), m.conflict_tumor_voxels) } else { "within tolerance".to_string() };
            h += &format!(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{} ({} / {})</td><td>{}</td><td>{}</td><td{}>{}</td></tr>\n",
                escape(&m.name),
                m.method,
                m.tolerance,
                f(m.risk, 4),
                m.hits,
                m.members,
                f(m.risk_upper_95, 4),
                m.clearance_mm.map_or("–".to_string(), |c| f(c, 1)),
                if m.conflict { " class=\"warn\"" } else { "" },
                escape(&verdict)
            );
        }
        h += "</table>\n";
    }
    for (path, caption) in &p.figures {
        h += &img(path, caption)?;
        h += "\n";
    }
    match p.calibration {
        Some(c) => {
            h += &format!("<h2>Calibration evidence</h2><p>{} simulated surgeries, scenario '{}' ({}; Nr {} each): the true error of the nominal registration, RMS over the surgeries, is {}× the ensemble's RMS at the tumor centre and {}× at its boundary (mean truth d² {} against 3).</p><table><tr><th>method</th><th>α</th><th>positives</th><th>rate</th><th>95 % CI</th></tr>\n",
                c.options.surgeries, escape(&c.scenario.name), escape(&c.scenario.description), c.options.n_registrations, f(c.error_ratio_centre.ratio, 2), f(c.error_ratio_boundary.ratio, 2), f(c.mean_truth_d2_centre, 2));
            for row in &c.calibration {
                h += &format!("<tr><td>{}</td><td>{}</td><td>{} / {}</td><td>{}</td><td>[{}, {}]</td></tr>\n", row.method, row.alpha, row.positives, row.surgeries, f(row.rate, 4), f(row.ci_low, 4), f(row.ci_high, 4));
            }
            h += "</table>\n";
        }
        None => h += "<h2>Calibration evidence</h2><p>Not included in this run. <code>safemargin validate</code> measures, over simulated surgeries with a known truth, how often the promise holds; pass its <code>validate.json</code> with <code>--calibration</code> (or <code>report.calibration</code> in the configuration) to show it here.</p>\n",
    }
    let yaml = serde_yaml_ng::to_string(p.config).unwrap_or_default();
    h += &format!("<h2>Parameters</h2><pre>{}</pre>\n</body></html>\n", escape(&yaml));
    std::fs::write(path, h).map_err(|e| OutputError::io(path.to_path_buf(), e))
}

#[cfg(test)]
mod tests {
    use super::escape;

    #[test]
    fn escapes_markup() {
        assert_eq!(escape("<a href=\"x\">&'</a>"), "&lt;a href=&quot;x&quot;&gt;&amp;&#39;&lt;/a&gt;");
    }
}
