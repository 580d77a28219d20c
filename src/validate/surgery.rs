//! One simulated surgery: a pure function of the checked configuration, the options and the
//! surgery's index (its seeds derive from the index alone), so that any slice of a campaign,
//! on any machine and at any thread count, gives the same records bit for bit.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::Result;
use crate::margin::grow::{grow_with, GrowCache, Method};
use crate::margin::risk::RiskModel;
use crate::math::{Point3, Vector3};
use crate::phantom::{simulate_swab_with, Deformation, TrueSurface, DEFAULT_EXPOSED_DIRECTION};
use crate::pipeline::Plan;

use super::scenario::Scenario;
use super::truth::truly_positive;
use super::world::World;
use super::ValidateOptions;

/// One surgery, one method, one α.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurgeryOutcome {
    pub surgery: usize,
    pub method: Method,
    pub alpha: f64,
    /// The ensemble size the margin was grown from (the prefix of the surgery's ensemble).
    #[serde(default)]
    pub n_registrations: usize,
    /// A true tumor point is not strictly inside the displayed cut surface.
    pub positive: bool,
    /// Risk under the ensemble the margin was grown from.
    pub risk: f64,
    /// The displayed margin's volume (grown voxels and the partial-volume band, tumor excluded).
    pub volume_cm3: f64,
}

/// One simulated surgery's registration against the truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurgeryRegistration {
    pub surgery: usize,
    pub case: usize,
    pub nominal_rmse_mm: f64,
    /// The σ the ensemble used and the estimate from the residuals.
    pub sigma_used_mm: f64,
    pub sigma_estimated_mm: f64,
    /// |E_true(D(c)) − c| at the tumor centre, and its RMS over the six extreme tumor voxels.
    pub true_error_centre_mm: f64,
    pub true_error_boundary_mm: f64,
    /// RMS over the members of |E_i c − c| at the same points.
    pub ensemble_rms_centre_mm: f64,
    pub ensemble_rms_boundary_mm: f64,
    /// Squared Mahalanobis distance of the true displacement at the centre under the
    /// ensemble's unregularised covariance there.
    pub truth_d2_centre: f64,
    /// The model check's combined p-value (`None`: the check was off).
    #[serde(default)]
    pub model_check_p: Option<f64>,
    /// The model check said the swab is not explained by the error model.
    #[serde(default)]
    pub flagged: bool,
}

/// Whether the surgery was planned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum SurgeryStatus {
    /// Registered, margins grown and judged.
    Planned,
    /// The planner declined the case (it could tell it is outside the model); no margin was
    /// shown, so none is judged. Counted apart from the planned surgeries.
    Refused { reason: String },
}

/// One phase's time (s): wall and process CPU (every thread of the process; attributable to
/// the phase when surgeries run one at a time).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    pub name: String,
    pub wall_s: f64,
    pub cpu_s: f64,
}

/// Where one surgery's time went. Phases run one after the other (each parallel inside), so
/// they add up to the surgery's time.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SurgeryProfile {
    pub phases: Vec<Phase>,
    pub wall_s: f64,
    pub cpu_s: f64,
}

/// This process's CPU time (s, user + system, all threads; Linux `/proc/self/stat`, in the
/// kernel's 10 ms ticks; 0 elsewhere).
pub fn process_cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // Fields after the command name (which is in parentheses and may hold spaces).
    let Some(rest) = stat.rfind(')').map(|i| &stat[i + 1..]) else { return 0.0 };
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// A stopwatch of wall and CPU time that books laps into a profile.
pub(crate) struct Clock {
    wall: Instant,
    cpu: f64,
}

impl Clock {
    pub fn start() -> Self {
        Clock { wall: Instant::now(), cpu: process_cpu_s() }
    }

    /// Book the time since the last lap (or the start) as `name` (added to a phase of that
    /// name if there is one).
    pub fn lap(&mut self, prof: &mut SurgeryProfile, name: &str) {
        let (wall, cpu) = (self.wall.elapsed().as_secs_f64(), process_cpu_s());
        let p = Phase { name: name.to_string(), wall_s: wall, cpu_s: cpu - self.cpu };
        prof.wall_s += p.wall_s;
        prof.cpu_s += p.cpu_s;
        match prof.phases.iter_mut().find(|x| x.name == p.name) {
            Some(x) => {
                x.wall_s += p.wall_s;
                x.cpu_s += p.cpu_s;
            }
            None => prof.phases.push(p),
        }
        *self = Clock { wall: Instant::now(), cpu };
    }
}

/// Everything one surgery leaves in the journal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurgeryRecord {
    pub surgery: usize,
    pub case: usize,
    #[serde(flatten)]
    pub status: SurgeryStatus,
    pub registration: Option<SurgeryRegistration>,
    pub outcomes: Vec<SurgeryOutcome>,
    /// Timings: not part of the results (they differ between runs).
    pub profile: SurgeryProfile,
}

/// A surgery's margins (method, α, Nr, mask), its plan and nominal registration, kept for the
/// out-of-sample check of surgery 0.
pub(crate) struct Kept {
    pub margins: Vec<(Method, f64, usize, Vec<u8>)>,
    pub plan: Plan,
    pub nominal: crate::registration::Nominal,
}

/// RMS of |t(p) − p| over points, for a transform given as a closure.
fn rms_displacement(points: &[Point3], f: impl Fn(&Point3) -> Point3) -> f64 {
    (points.iter().map(|p| (f(p) - p).norm_squared()).sum::<f64>() / points.len().max(1) as f64).sqrt()
}

/// The ensemble size each α's margin is grown from.
pub(crate) fn members_for(opts: &ValidateOptions, alpha: f64) -> usize {
    if opts.nr_per_alpha {
        // The smallest Nr with α·Nr ≥ MIN_EXPECTED_POSITIVES (the configuration's own check).
        ((crate::config::MIN_EXPECTED_POSITIVES / alpha) - 1e-9).ceil() as usize
    } else {
        opts.n_registrations
    }
}

/// Why the planner declined a case, when the error is a refusal (it could tell the case is
/// outside the model: no fit, residuals beyond the tool's noise, rival minima, a registration
/// too uncertain at the tumor for any margin in the region); `None` for a failure.
pub fn refusal(e: &crate::Error) -> Option<String> {
    use crate::error::{MarginError, RegistrationError};
    match e {
        crate::Error::Registration(RegistrationError::NoFit { .. } | RegistrationError::ImplausibleNoise { .. } | RegistrationError::RivalMinima { .. } | RegistrationError::InconsistentModel { .. }) | crate::Error::Margin(MarginError::UncertainRegistration { .. }) => Some(e.to_string()),
        _ => None,
    }
}

/// Surgery `s` of the campaign in `worlds` (`cfg` is the scenario's checked configuration).
/// `keep`: return the margins too (for the out-of-sample check).
pub(crate) fn run_surgery(sc: &Scenario, worlds: &[World], cfg: &Config, opts: &ValidateOptions, s: usize, keep: bool) -> Result<(SurgeryRecord, Option<Kept>)> {
    let mut prof = SurgeryProfile::default();
    let mut clock = Clock::start();
    let case = s % worlds.len();
    let w = &worlds[case];
    let swab_seed = opts.seed + 1 + s as u64;
    let mut swab_opts = opts.swab;
    swab_opts.noise_sd_mm = sc.swab_noise_mm;
    if let Some((direction, coverage)) = sc.patch {
        swab_opts.exposed_direction = direction;
        swab_opts.coverage = coverage;
    }
    if let Some(n) = sc.swab_points {
        swab_opts.n_points = n;
    }
    swab_opts.wrist_tilt_deg = sc.wrist_tilt_deg;
    if let Some(g) = sc.guess_error {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(swab_seed ^ 0x6775_6573);
        swab_opts.guess_error_mm = g.mm[0] + (g.mm[1] - g.mm[0]) * rng.random::<f64>();
        swab_opts.guess_error_deg = g.deg[0] + (g.deg[1] - g.deg[0]) * rng.random::<f64>();
    }
    if sc.random_patch {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(swab_seed ^ 0x7061_7463);
        let d = Vector3::from(DEFAULT_EXPOSED_DIRECTION).normalize();
        let axis = d.cross(&Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5)).normalize();
        let turned = crate::math::UnitQuat::from_scaled_axis(axis * (rng.random::<f64>() * 25f64.to_radians())) * d;
        swab_opts.exposed_direction = turned.into();
        swab_opts.coverage = 0.25 + 0.35 * rng.random::<f64>();
    }
    let centre = w.plan_case.tumor_centre();
    let mut reality = sc.reality;
    reality.deformation = sc.deformation.map(|(peak, lambda)| Deformation::seeded(peak, lambda, centre, swab_seed));
    let truth_surface = TrueSurface { inside: w.organ.as_ref(), reality };
    let swab = simulate_swab_with(&w.true_mesh, &swab_opts, swab_seed, Some(&truth_surface))?;
    let truth_image_from_robot = swab.robot_from_image.inverse();
    let mut plan_cfg = cfg.clone();
    plan_cfg.seed = cfg.seed.wrapping_add(7919 * s as u64);
    let plan = Plan { case: w.plan_case.clone(), swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config: plan_cfg, truth: Some(truth_image_from_robot) };
    clock.lap(&mut prof, "swab");

    let refused = |reason: String, mut prof: SurgeryProfile, mut clock: Clock, phase: &str| {
        clock.lap(&mut prof, phase);
        Ok((SurgeryRecord { surgery: s, case, status: SurgeryStatus::Refused { reason }, registration: None, outcomes: Vec::new(), profile: prof }, None))
    };
    let nominal = match plan.register(w.target.as_ref()) {
        Ok(n) => n,
        Err(e) => match refusal(&e) {
            Some(reason) => return refused(reason, prof, clock, "nominal registration"),
            None => return Err(e),
        },
    };
    clock.lap(&mut prof, "nominal registration");
    let check = match plan.model_check(w.target.as_ref(), &nominal) {
        Ok(c) => c,
        Err(e) => match refusal(&e) {
            Some(reason) => return refused(reason, prof, clock, "model check"),
            None => return Err(e),
        },
    };
    clock.lap(&mut prof, "model check");

    let run = plan.ensemble_on(w.target.as_ref(), &nominal, &(), w.grid.as_ref())?;
    clock.lap(&mut prof, "ensemble");

    let model = crate::pipeline::risk_model_of(&run.ensemble, &plan.config);
    // A point truly at y (CT frame) is, during surgery, at D(y), and is displayed at
    // E_true D(y) with E_true = nominal · truth⁻¹.
    let e_true = nominal.image_from_robot * truth_image_from_robot.inverse();
    let moved = |y: &Point3| e_true * reality.deformation.map_or(*y, |d| d.apply(y));
    let probes = w.plan_case.tumor_probe_points();
    let (c, boundary) = (probes[0], &probes[1..]);
    // The members' deformation fields (independent of their registrations) add in quadrature.
    let field_ms = |pts: &[Point3]| model.fields.iter().map(|f| pts.iter().map(|p| f.at(p).norm_squared()).sum::<f64>() / pts.len().max(1) as f64).sum::<f64>() / model.fields.len().max(1) as f64;
    let ens_rms = |pts: &[Point3]| (run.ensemble.members.iter().map(|m| rms_displacement(pts, |p| m.error * p).powi(2)).sum::<f64>() / run.ensemble.len().max(1) as f64 + field_ms(pts)).sqrt();
    let unreg = RiskModel::new(model.affines.clone(), 0.0);
    let (mu, mut cov) = unreg.position_stats(&c);
    for a in 0..3 {
        cov[(a, a)] += model.field_var_mm2;
    }
    // Where the point displayed at c truly is (the deformation inverted to first order).
    let y = e_true.inverse() * c;
    let y = reality.deformation.map_or(y, |d| y - (d.apply(&y) - y));
    let dy = y - mu;
    let d2 = cov.try_inverse().map_or(f64::NAN, |inv| (dy.transpose() * inv * dy)[(0, 0)]);
    let registration = SurgeryRegistration {
        surgery: s,
        case,
        nominal_rmse_mm: nominal.fit.rmse_mm,
        sigma_used_mm: run.noise.used_mm,
        sigma_estimated_mm: run.noise.estimated_mm,
        true_error_centre_mm: (moved(&c) - c).norm(),
        true_error_boundary_mm: rms_displacement(boundary, moved),
        ensemble_rms_centre_mm: ens_rms(&[c]),
        ensemble_rms_boundary_mm: ens_rms(boundary),
        truth_d2_centre: d2,
        model_check_p: check.as_ref().map(|c| c.p_value),
        flagged: check.as_ref().is_some_and(|c| !c.consistent),
    };
    let displayed: Vec<Point3> = w.tumor_samples.par_iter().map(moved).collect();
    // One model (and growth cache) per ensemble size: every α of one size shares them.
    let mut sizes: Vec<usize> = opts.alphas.iter().map(|&a| members_for(opts, a)).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut full = Some(model);
    let mut models: Vec<(usize, RiskModel)> = Vec::new();
    for &n in &sizes {
        let m = match full.take_if(|_| n >= run.ensemble.len()) {
            Some(m) => m,
            None => {
                let prefix = crate::registration::Ensemble { members: run.ensemble.members[..n.min(run.ensemble.len())].to_vec() };
                crate::pipeline::risk_model_of(&prefix, &plan.config)
            }
        };
        models.push((n, m));
    }
    clock.lap(&mut prof, "risk models, error diagnostics");

    let caches: Vec<GrowCache> = models.iter().map(|_| GrowCache::new(&w.roi, &cfg.margin.grow_options())).collect();
    let mut outcomes = Vec::new();
    let mut margins = Vec::new();
    for method in [Method::Variable, Method::Uniform] {
        for &alpha in &opts.alphas {
            let nr = members_for(opts, alpha);
            let k = models.iter().position(|(n, _)| *n == nr).unwrap_or(0);
            let mut g = cfg.margin.grow_options();
            g.alpha = alpha;
            let r = match grow_with(&w.roi, &models[k].1, method, &g, None, &caches[k]) {
                Ok(r) => r,
                Err(e) => {
                    let e = crate::Error::from(crate::pipeline::explain_roi_edge(e, &run.ensemble, &probes));
                    match refusal(&e) {
                        Some(reason) => return refused(reason, prof, clock, &format!("growth {method} α {alpha} (Nr {})", models[k].1.len())),
                        None => return Err(e),
                    }
                }
            };
            clock.lap(&mut prof, &format!("growth {method} α {alpha} (Nr {})", models[k].1.len()));
            // The volume resected as displayed: the grown voxels and the partial-volume band.
            let volume = crate::displayed::margin_voxels(&w.roi, &r.margin).iter().filter(|&&v| v != 0).count() as f64 * w.roi.voxel_volume_mm3() / 1000.0;
            let positive = truly_positive(&w.roi, &r.margin, &displayed, &mut |name| clock.lap(&mut prof, name));
            outcomes.push(SurgeryOutcome { surgery: s, method, alpha, n_registrations: models[k].1.len(), positive, risk: r.risk, volume_cm3: volume });
            if keep {
                margins.push((method, alpha, nr, r.margin));
            }
        }
    }
    let record = SurgeryRecord { surgery: s, case, status: SurgeryStatus::Planned, registration: Some(registration), outcomes, profile: prof };
    let kept = if keep { Some(Kept { margins, plan, nominal }) } else { None };
    Ok((record, kept))
}

/// The out-of-sample check: surgery 0's margins under `n` fresh ensembles (each of the size
/// the margin was grown from).
pub(crate) fn out_of_sample(worlds: &[World], cfg: &Config, kept: Kept, n: usize) -> Result<Vec<super::OutOfSample>> {
    let Kept { margins, mut plan, nominal } = kept;
    let w = &worlds[0];
    let mut risks: Vec<Vec<f64>> = vec![Vec::new(); margins.len()];
    for k in 0..n {
        plan.config.seed = cfg.seed.wrapping_add(1_000_003 * (k as u64 + 1));
        let ens = plan.ensemble_on(w.target.as_ref(), &nominal, &(), w.grid.as_ref())?.ensemble;
        let model = crate::pipeline::risk_model_of(&ens, &plan.config);
        for (j, (_, _, _, m)) in margins.iter().enumerate() {
            let (hits, n) = crate::margin::grow::risk_of_margin(&w.roi, &model, m, cfg.margin.criterion)?;
            risks[j].push(hits as f64 / n.max(1) as f64);
        }
    }
    let mut out = Vec::new();
    for ((method, alpha, _, _), r) in margins.iter().zip(&risks) {
        if r.is_empty() {
            continue;
        }
        out.push(super::OutOfSample {
            method: *method,
            alpha: *alpha,
            ensembles: r.len(),
            mean_risk: r.iter().sum::<f64>() / r.len() as f64,
            max_risk: r.iter().copied().fold(0.0, f64::max),
            exceeding: r.iter().filter(|&&x| x > *alpha).count(),
        });
    }
    Ok(out)
}
