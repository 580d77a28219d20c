//! `safemargin validate`: does the margin keep its promise?
//!
//! * **Simulated surgeries (ground truth).** On the built-in phantom (one kidney, one tumor),
//!   each surgery draws a new swab as surgery would — a new true robot↔image transform, a new
//!   patch, fresh tool-tip noise, a perturbed initial guess — and runs the whole pipeline
//!   (nominal registration, ensemble, margins for every requested α and both methods). The
//!   truth then decides: under the actual error E of that nominal registration (a point truly
//!   at y is displayed at E y), does any voxel of the final shell (the cut surface) truly lie
//!   inside the tumor? Over M surgeries the positive-margin rate, with its Clopper–Pearson
//!   95 % interval, is compared with α.
//! * **Ensemble calibration at the tumor.** The true displayed-vs-true offset of the tumor
//!   centre, as a squared Mahalanobis distance under the ensemble's covariance there: χ²₃
//!   (mean 3) if the ensemble model states the true registration error correctly, larger if
//!   it understates it.
//! * **Out of sample.** The margins of the first surgery under K fresh ensembles (new seeds,
//!   same model): mean and max risk, and how many exceed α.

use std::path::Path;

use serde::{Deserialize, Serialize};
use statrs::distribution::{Beta, ContinuousCDF};

use crate::config::Config;
use crate::error::{OutputError, Result};
use crate::margin::grow::{grow, risk_of_margin, Method};
use crate::margin::risk::{count_hits_brute_force, Criterion, RiskModel};
use crate::margin::Roi;
use crate::math::Iso3;
use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::{Case, Plan};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateOptions {
    /// Simulated surgeries M.
    pub surgeries: usize,
    /// Nr per surgery (reduced for speed; the configuration's Nr is not used).
    pub n_registrations: usize,
    pub alphas: Vec<f64>,
    /// Fresh ensembles for the out-of-sample check.
    pub out_of_sample: usize,
    pub swab: SwabOptions,
    /// Seed of the phantom case; surgery s uses swab seed `seed + 1 + s`.
    pub seed: u64,
}

impl ValidateOptions {
    pub fn full() -> Self {
        Self { surgeries: 200, n_registrations: 2000, alphas: vec![0.1, 0.05, 0.01], out_of_sample: 10, swab: SwabOptions::default(), seed: 1 }
    }

    /// A reduced run (minutes): 40 surgeries, Nr 2000, α ∈ {0.1, 0.05, 0.01}.
    pub fn quick() -> Self {
        Self { surgeries: 40, out_of_sample: 3, ..Self::full() }
    }
}

/// One surgery, one method, one α.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurgeryOutcome {
    pub surgery: usize,
    pub method: Method,
    pub alpha: f64,
    /// Under the true registration error, a final-shell voxel lies inside the tumor.
    pub positive: bool,
    /// Risk under the ensemble the margin was grown from.
    pub risk: f64,
    pub volume_cm3: f64,
}

/// One simulated surgery's registration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurgeryRegistration {
    pub surgery: usize,
    pub nominal_rmse_mm: f64,
    /// |E c − c| at the tumor centre c.
    pub true_error_at_tumor_mm: f64,
    /// RMS over the ensemble of |E_i c − c|.
    pub ensemble_rms_at_tumor_mm: f64,
    /// Squared Mahalanobis distance of the truth under the ensemble at the tumor centre.
    pub truth_d2_at_tumor: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CalibrationRow {
    pub method: Method,
    pub alpha: f64,
    pub surgeries: usize,
    pub positives: usize,
    pub rate: f64,
    /// Clopper–Pearson 95 % interval of the positive-margin rate.
    pub ci_low: f64,
    pub ci_high: f64,
    pub mean_volume_cm3: f64,
    /// The interval does not lie above α (the promise is not refuted).
    pub consistent: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OutOfSample {
    pub method: Method,
    pub alpha: f64,
    pub ensembles: usize,
    pub mean_risk: f64,
    pub max_risk: f64,
    pub exceeding: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateReport {
    pub options: ValidateOptions,
    pub metric: String,
    pub calibration: Vec<CalibrationRow>,
    /// Mean of `truth_d2_at_tumor` (3 when the ensemble model is calibrated).
    pub mean_truth_d2_at_tumor: f64,
    /// √(mean d² / 3): how many times the true error exceeds what the ensemble states.
    pub error_ratio: f64,
    pub mean_true_error_at_tumor_mm: f64,
    pub mean_ensemble_rms_at_tumor_mm: f64,
    pub out_of_sample: Vec<OutOfSample>,
    pub registrations: Vec<SurgeryRegistration>,
    pub outcomes: Vec<SurgeryOutcome>,
    pub seconds: f64,
}

/// Clopper–Pearson (exact binomial) two-sided 95 % interval for k of n.
pub fn clopper_pearson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (kf, nf) = (k as f64, n as f64);
    let lo = if k == 0 { 0.0 } else { Beta::new(kf, nf - kf + 1.0).map_or(0.0, |b| b.inverse_cdf(0.025)) };
    let hi = if k == n { 1.0 } else { Beta::new(kf + 1.0, nf - kf).map_or(1.0, |b| b.inverse_cdf(0.975)) };
    (lo, hi)
}

/// Is the truth a positive margin: does a voxel of `shell` truly lie inside the tumor, when
/// a point truly at y is displayed at `displayed_from_true` · y?
fn truly_positive(roi: &Roi, shell: &[u32], displayed_from_true: &Iso3, criterion: Criterion) -> bool {
    let truth = RiskModel::new(vec![crate::registration::ensemble::affine12(&displayed_from_true.inverse())], 0.0);
    let pts: Vec<_> = shell.iter().map(|&i| roi.geometry.world_of(i as usize)).collect();
    count_hits_brute_force(&truth, &pts, criterion, &roi.tumor_lookup()) > 0
}

/// Run the validation. `progress(done, total)` is called after each surgery.
pub fn run(config: &Config, opts: &ValidateOptions, progress: &dyn Fn(usize, usize)) -> Result<ValidateReport> {
    config.validate()?;
    if opts.surgeries == 0 || opts.n_registrations < 10 || opts.alphas.iter().any(|a| !(*a > 0.0 && *a < 1.0)) {
        return Err(crate::error::MarginError::Invalid("validate needs ≥ 1 surgery, Nr ≥ 10 and every α in (0, 1)".into()).into());
    }
    for &a in &opts.alphas {
        crate::config::check_members_for_alpha(a, opts.n_registrations)?;
    }
    let start = std::time::Instant::now();
    let case = Case::phantom(&TumorPlacement::default(), opts.seed, config.surface.smoothing_iterations)?;
    let grid = &config.grid;
    let roi = Roi::new(&case.tumor, Some(&case.kidney), grid.spacing_mm, grid.roi_padding_mm)?;
    let c = case.tumor_centre();
    let mut cfg = config.clone();
    cfg.ensemble.n_registrations = opts.n_registrations;
    let criterion = cfg.margin.criterion;
    let mut plan = Plan { case, swab_robot: Vec::new(), guess: Iso3::identity(), config: cfg.clone(), truth: None };
    let (target, _) = plan.target()?;
    let mut registrations = Vec::new();
    let mut outcomes = Vec::new();
    // The first surgery's margins (method, α, mask), for the out-of-sample check.
    let mut first: Option<Vec<(Method, f64, Vec<u8>)>> = None;
    let mut first_nominal = None;
    for s in 0..opts.surgeries {
        let swab = simulate_swab(&plan.case.surface, &opts.swab, opts.seed + 1 + s as u64)?;
        plan.swab_robot = swab.points_robot;
        plan.guess = swab.initial_guess;
        plan.config.seed = cfg.seed.wrapping_add(7919 * s as u64);
        let truth_image_from_robot = swab.robot_from_image.inverse();
        plan.truth = Some(truth_image_from_robot);
        let nominal = plan.register(target.as_ref())?;
        let ens = plan.ensemble(target.as_ref(), &nominal, &())?.ensemble;
        let model = crate::pipeline::risk_model(&ens, cfg.margin.exclude_wrong_fits, grid.spacing_mm, cfg.margin.quantisation_variance);
        // Displayed position of a point truly at y: nominal · truth⁻¹ · y.
        let displayed_from_true = nominal.image_from_robot * truth_image_from_robot.inverse();
        let (mu, _, inv) = model.precision_at(&c);
        let dy = displayed_from_true.inverse() * c - mu;
        registrations.push(SurgeryRegistration {
            surgery: s,
            nominal_rmse_mm: nominal.fit.rmse_mm,
            true_error_at_tumor_mm: (displayed_from_true * c - c).norm(),
            ensemble_rms_at_tumor_mm: (ens.members.iter().map(|m| (m.error * c - c).norm_squared()).sum::<f64>() / ens.len().max(1) as f64).sqrt(),
            truth_d2_at_tumor: (dy.transpose() * inv * dy)[(0, 0)],
        });
        let mut margins = Vec::new();
        for method in [Method::Variable, Method::Uniform] {
            for &alpha in &opts.alphas {
                let mut g = cfg.margin.grow_options();
                g.alpha = alpha;
                let r = grow(&roi, &model, method, &g, None)?;
                let volume = r.margin.iter().filter(|&&v| v != 0).count() as f64 * roi.voxel_volume_mm3() / 1000.0;
                outcomes.push(SurgeryOutcome { surgery: s, method, alpha, positive: truly_positive(&roi, &r.shell, &displayed_from_true, criterion), risk: r.risk, volume_cm3: volume });
                margins.push((method, alpha, r.margin));
            }
        }
        if first.is_none() {
            first = Some(margins);
            first_nominal = Some((nominal, plan.swab_robot.clone(), plan.guess));
        }
        progress(s + 1, opts.surgeries);
    }
    // Out of sample: the first surgery's margins under fresh ensembles.
    let mut out_of_sample = Vec::new();
    if let (Some(margins), Some((nominal, swab_robot, guess))) = (first, first_nominal) {
        plan.swab_robot = swab_robot;
        plan.guess = guess;
        let mut risks: Vec<Vec<f64>> = vec![Vec::new(); margins.len()];
        for k in 0..opts.out_of_sample {
            plan.config.seed = cfg.seed.wrapping_add(1_000_003 * (k as u64 + 1));
            let ens = plan.ensemble(target.as_ref(), &nominal, &())?.ensemble;
            let model = crate::pipeline::risk_model(&ens, cfg.margin.exclude_wrong_fits, grid.spacing_mm, cfg.margin.quantisation_variance);
            for (j, (_, _, m)) in margins.iter().enumerate() {
                let (hits, n) = risk_of_margin(&roi, &model, m, criterion)?;
                risks[j].push(hits as f64 / n.max(1) as f64);
            }
        }
        for ((method, alpha, _), r) in margins.iter().zip(&risks) {
            if r.is_empty() {
                continue;
            }
            out_of_sample.push(OutOfSample {
                method: *method,
                alpha: *alpha,
                ensembles: r.len(),
                mean_risk: r.iter().sum::<f64>() / r.len() as f64,
                max_risk: r.iter().copied().fold(0.0, f64::max),
                exceeding: r.iter().filter(|&&x| x > *alpha).count(),
            });
        }
    }
    let mut calibration = Vec::new();
    for method in [Method::Variable, Method::Uniform] {
        for &alpha in &opts.alphas {
            let rows: Vec<&SurgeryOutcome> = outcomes.iter().filter(|o| o.method == method && o.alpha == alpha).collect();
            let n = rows.len();
            let k = rows.iter().filter(|o| o.positive).count();
            let (lo, hi) = clopper_pearson(k, n);
            calibration.push(CalibrationRow {
                method,
                alpha,
                surgeries: n,
                positives: k,
                rate: k as f64 / n.max(1) as f64,
                ci_low: lo,
                ci_high: hi,
                mean_volume_cm3: rows.iter().map(|o| o.volume_cm3).sum::<f64>() / n.max(1) as f64,
                consistent: lo <= alpha,
            });
        }
    }
    let m = registrations.len().max(1) as f64;
    let mean_d2 = registrations.iter().map(|r| r.truth_d2_at_tumor).sum::<f64>() / m;
    Ok(ValidateReport {
        options: opts.clone(),
        metric: cfg.registration.icp.metric.to_string(),
        calibration,
        mean_truth_d2_at_tumor: mean_d2,
        error_ratio: (mean_d2 / 3.0).sqrt(),
        mean_true_error_at_tumor_mm: registrations.iter().map(|r| r.true_error_at_tumor_mm).sum::<f64>() / m,
        mean_ensemble_rms_at_tumor_mm: registrations.iter().map(|r| r.ensemble_rms_at_tumor_mm).sum::<f64>() / m,
        out_of_sample,
        registrations,
        outcomes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Write calibration.csv, surgeries.csv, validate.json and calibration.png into `dir`.
pub fn write(dir: &Path, r: &ValidateReport) -> std::result::Result<(), OutputError> {
    std::fs::create_dir_all(dir).map_err(|e| OutputError::io(dir.to_path_buf(), e))?;
    let mut cal = String::from("method,alpha,surgeries,positives,rate,ci_low,ci_high,mean_volume_cm3,consistent\n");
    for c in &r.calibration {
        cal += &format!("{},{},{},{},{:.6},{:.6},{:.6},{:.4},{}\n", c.method, c.alpha, c.surgeries, c.positives, c.rate, c.ci_low, c.ci_high, c.mean_volume_cm3, c.consistent);
    }
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|e| OutputError::io(p, e))
    };
    write("calibration.csv", &cal)?;
    let mut s = String::from("surgery,method,alpha,positive,risk,volume_cm3\n");
    for o in &r.outcomes {
        s += &format!("{},{},{},{},{:.6},{:.4}\n", o.surgery, o.method, o.alpha, o.positive as u8, o.risk, o.volume_cm3);
    }
    write("surgeries.csv", &s)?;
    let mut g = String::from("surgery,nominal_rmse_mm,true_error_at_tumor_mm,ensemble_rms_at_tumor_mm,truth_d2_at_tumor\n");
    for x in &r.registrations {
        g += &format!("{},{:.5},{:.5},{:.5},{:.5}\n", x.surgery, x.nominal_rmse_mm, x.true_error_at_tumor_mm, x.ensemble_rms_at_tumor_mm, x.truth_d2_at_tumor);
    }
    write("registrations.csv", &g)?;
    let json = serde_json::to_string_pretty(r).map_err(|e| OutputError::io(dir.join("validate.json"), std::io::Error::other(e)))?;
    write("validate.json", &json)?;
    crate::report::figures::calibration_png(&dir.join("calibration.png"), &r.calibration)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clopper_pearson_brackets_the_rate() {
        let (lo, hi) = clopper_pearson(0, 40);
        assert_eq!(lo, 0.0);
        // 1 − 0.025^(1/40) = 0.0881
        assert!((hi - 0.0881).abs() < 1e-3, "{hi}");
        let (lo, hi) = clopper_pearson(10, 100);
        assert!(lo > 0.04 && lo < 0.06 && hi > 0.17 && hi < 0.18, "{lo} {hi}");
    }

    #[test]
    fn truth_under_identity_error_is_negative_and_under_a_big_shift_positive() {
        let case = Case::phantom(&TumorPlacement::default(), 1, 10).unwrap();
        let roi = Roi::new(&case.tumor, Some(&case.kidney), 0.8, 8.0).unwrap();
        let solid: Vec<u8> = roi.dist_mm.iter().map(|&d| (d <= 2.0) as u8).collect();
        let shell = crate::margin::grow::shell_of(&roi, &solid).unwrap();
        for c in [Criterion::Surface, Criterion::Centre] {
            assert!(!truly_positive(&roi, &shell, &Iso3::identity(), c));
            let shift = Iso3::translation(3.5, 0.0, 0.0);
            assert!(truly_positive(&roi, &shell, &shift, c));
            let small = Iso3::translation(1.0, 0.0, 0.0);
            assert!(!truly_positive(&roi, &shell, &small, c));
        }
        // A margin one voxel short of the tumor: the cut surface touches it (surface
        // criterion) although no voxel centre is inside it.
        let bare = crate::margin::grow::shell_of(&roi, &roi.tumor).unwrap();
        assert!(truly_positive(&roi, &bare, &Iso3::identity(), Criterion::Surface));
        assert!(!truly_positive(&roi, &bare, &Iso3::identity(), Criterion::Centre));
    }
}
