//! What the commands print on stdout, as text: the binary prints these strings as they are
//! (`--json` prints the summaries themselves). Every line ends with a newline.

use std::fmt::Write;
use std::path::Path;

use super::{CheckSummary, PhantomSummary, RunSummary};
use crate::bag::BagInfo;
use crate::config::NoiseEstimate;
use crate::validate::ValidateReport;

// `write!` into a `String` cannot fail: its results are dropped with `let _`.

/// How σ was settled, in words.
pub fn noise_line(n: &NoiseEstimate) -> String {
    let est = format!("estimated {:.2} mm from {} residuals (RMSE {:.2} mm × √(N/(N − 6)))", n.estimated_mm, n.residual_points, n.nominal_rmse_mm);
    match (n.configured_mm, n.from_residuals) {
        (None, _) => format!("{:.2} mm, {est}", n.used_mm),
        (Some(c), true) => format!("{:.2} mm, {est}; the configured {c} mm is a floor", n.used_mm),
        (Some(c), false) => format!("{:.2} mm (configured {c} mm); {est}", n.used_mm),
    }
}

impl RunSummary {
    /// `demo` and `plan`: the registration, σ, the comparison table, the notes, the timings
    /// (unless `quiet`) and where the outputs are.
    pub fn text(&self, quiet: bool) -> String {
        let mut s = String::new();
        let r = &self.registration;
        let _ = writeln!(
            s,
            "registration: {} to {} target points, nominal RMSE {:.2} mm ({} iterations, start {} of {}); ensemble of {} ({} converged, {} wrong fits), error at tumor {:.2} mm RMS, R² on start offset {:.2}",
            r.metric, r.target_points, r.nominal_rmse_mm, r.nominal_iterations, r.best_start, r.starts_tried, r.members, r.members_converged, r.wrong_fits, r.error_rms_at_tumor_mm, r.r2_error_on_perturbation
        );
        if r.minima.len() > 1 {
            let others: Vec<String> = r.minima[1..].iter().map(|m| format!("{:.1} mm away at the tumor, RMSE {:.2} mm, P(it is the truth) {:.1e}", m.distance_mm, m.rmse_mm, m.flip_probability)).collect();
            let _ = writeln!(s, "distinct fits: {} among {} starts; besides the best: {}", r.minima.len(), r.starts_tried, others.join("; "));
        }
        let _ = writeln!(s, "swab noise σ: {}", noise_line(&r.noise));
        if let Some(c) = &r.model_check {
            let _ = writeln!(s, "{}", c.summary());
        }
        if let Some(c) = r.grid_calibration {
            let _ = writeln!(
                s,
                "grid calibration: {} exact members; exact minus grid at the tumor {:.3} mm RMS; spread {:.3} mm exact vs {:.3} mm raw grid; exact variance not carried over {:.1} % over the tumor (warns above 5 %)",
                c.members,
                c.rms_difference_mm,
                c.exact_spread_mm,
                c.grid_spread_mm,
                100.0 * c.variance_missed_fraction
            );
        }
        if let Some(t) = r.true_error_at_tumor_mm {
            let _ = writeln!(s, "ground truth: the nominal registration is off by {t:.2} mm at the tumor centre");
        }
        s.push('\n');
        s.push_str(&self.table);
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        if !quiet {
            let _ = writeln!(
                s,
                "\ntimings: nominal {:.2} s, ensemble {:.2} s, distance fields {:.2} s, growth {}",
                self.timings.nominal_registration_s,
                self.timings.ensemble_s,
                self.timings.distance_fields_s,
                self.timings.growth_s.iter().map(|(m, t)| format!("{m} {t:.2} s")).collect::<Vec<_>>().join(", ")
            );
        }
        let _ = writeln!(s, "outputs: {}", self.out_dir.display());
        s
    }
}

impl PhantomSummary {
    pub fn text(&self) -> String {
        format!(
            "phantom written to {}: tumor {:.2} cm³, {} swab points over {:.0} of {:.0} mm² exposed surface ({})\n",
            self.out_dir.display(),
            self.tumor_volume_cm3,
            self.swab_points,
            self.patch_area_mm2,
            self.exposed_area_mm2,
            self.files.join(", ")
        )
    }
}

impl CheckSummary {
    pub fn text(&self) -> String {
        format!(
            "risk of '{}' in {} under {} ({} members{}, {} criterion): {:.4} (one-sided 95 % upper bound {:.4}){}\n",
            self.segment,
            self.run_dir.display(),
            self.ensemble.display(),
            self.members,
            self.deformation.map(|d| format!(", each with a deformation field of σ {} mm, ℓ {} mm as the run was planned", d.sd_mm, d.length_mm)).unwrap_or_default(),
            self.criterion,
            self.risk,
            self.risk_upper_95,
            self.alpha.map(|a| format!("; tolerance α = {a}")).unwrap_or_default()
        )
    }
}

/// `bag info`: the span, then one line per topic.
pub fn bag_info_text(bag: &Path, info: &BagInfo) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "bag {}: {} messages over {:.2} s{}",
        bag.display(),
        info.messages,
        (info.end_ns.saturating_sub(info.start_ns)) as f64 / 1e9,
        if info.truncated { " (cut short: no footer)" } else { "" }
    );
    for (t, ty, n) in &info.topics {
        let _ = writeln!(s, "  {t:<32} {ty:<36} {n}");
    }
    s
}

/// `validate`: the report as JSON without the per-surgery lists (`json`), or its summary.
pub fn validate_text(r: &ValidateReport, json: bool) -> serde_json::Result<String> {
    if json {
        let mut v = serde_json::to_value(r)?;
        if let Some(m) = v.as_object_mut() {
            m.remove("outcomes");
            m.remove("registrations");
        }
        return Ok(serde_json::to_string_pretty(&v)? + "\n");
    }
    Ok(crate::validate::summary(r).iter().map(|l| format!("{l}\n")).collect())
}
