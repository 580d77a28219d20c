//! The live preview while swabbing: the variable margin on the swab so far, with a small
//! ensemble at a looser risk tolerance, cheap enough to recompute every hundred points or so.
//! The ROS node runs it in the background as the swab is recorded (`preview.*` parameters,
//! `~/preview/…` topics); `safemargin bench` times it. It is a preview, not a plan: the model
//! check and the structures at risk are left to the final computation, the distance-grid
//! ensemble is calibrated by fewer exact registrations, and the margin mesh is simplified
//! more. What it shows still encloses what it scored, and its risk is the one-sided bound at
//! its own α.

use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use crate::config::{Config, Methods};
use crate::displayed::MarginSurface;
use crate::error::Result;
use crate::math::{Iso3, Point3, Vector3};
use crate::pipeline::{Case, Plan, PlanResult, Progress, RunCache};
use crate::registration::target::MeshTarget;
use crate::report::MarginMetrics;

/// Exact registrations calibrating a preview's distance-grid ensemble (a plan's default is
/// 250): one lockstep batch, registered beside the grid members. They carry the grid's bias
/// and its missing spread (the exact-minus-grid difference at the tumor, about 0.07 mm RMS
/// against a 0.3 mm spread on the phantom, i.e. some 5 % of the variance) back into every
/// member, which 32 differences resample as well as 50 did, at the preview's looser α.
pub const PREVIEW_CALIBRATION: usize = 32;

/// How far (mm) the preview's margin mesh may depart from the voxels' smoothed surface before
/// it is made to enclose them again: a preview is refreshed every second or so, and its bytes
/// share the console's link with the kinematics.
pub const PREVIEW_MESH_ERROR_MM: f64 = 0.25;

/// The engine configuration of a preview at `alpha` and `n_registrations`: the plan's, with
/// the variable margin only, no model check, and at most [`PREVIEW_CALIBRATION`] exact
/// registrations calibrating the grid.
pub fn preview_config(base: &Config, alpha: f64, n_registrations: usize, seed: u64) -> Result<Config> {
    let mut config = base.clone();
    config.margin.alpha = alpha;
    config.ensemble.n_registrations = n_registrations;
    config.margin.methods = Methods::Variable;
    config.seed = seed;
    config.registration.model_check.enabled = false;
    let r = &mut config.registration;
    if r.ensemble_grid_mm.is_some() && r.ensemble_grid_calibration > 0 {
        r.ensemble_grid_calibration = r.ensemble_grid_calibration.min(PREVIEW_CALIBRATION);
    }
    config.validate()?;
    Ok(config)
}

/// A preview's margin is grown only once the swab pins the pose down near the tumor: while
/// the RMS registration error there exceeds this fraction of the working grid's padding
/// (2.5 mm of the default 15), the preview shows only the error and where to swab next.
/// Checked twice: linearised from the swab's point-to-plane information
/// ([`crate::pipeline::Guidance`]) before the ensemble, and the ensemble's own before the
/// growth (a short stroke's ensemble has wrong fits the linearisation does not see). A
/// margin that thick would take tens of seconds to grow (43 s at 3.4 mm RMS, 200 points of
/// the shipped bag), if it fits in the grid at all.
pub const PREVIEW_MAX_ERROR_OF_PADDING: f64 = 1.0 / 6.0;

/// What a preview shows: the margin, or, while the swab is too short for one, the error at the
/// tumor and the guidance map only.
pub enum PreviewOf {
    Margin { result: Box<PlanResult>, surface: MarginSurface, metrics: MarginMetrics },
    /// The nominal registration and the guidance map of a swab that does not yet pin the pose
    /// down near the tumor: `error_rms_mm` is the error found above the limit (mm), the
    /// linearised one (`guidance.error_rms_mm`) or, when that passed, the ensemble's.
    SwabMore { nominal: crate::registration::Nominal, guidance: crate::pipeline::Guidance, error_rms_mm: f64, limit_mm: f64 },
    /// The registration refused the swab so far (too few points, rival fits along a single
    /// stroke, …): the reason.
    Refused { reason: String },
}

/// One preview, and where the time went.
pub struct Preview {
    pub of: PreviewOf,
    /// Registration, ensemble and growth (s).
    pub plan_s: f64,
    /// Of which the nominal registration (the target made once per case: not counted).
    pub register_s: f64,
    /// The simplified, enclosing margin surface and its per-vertex values (s).
    pub surface_s: f64,
    pub total_s: f64,
}

/// What every preview of one case shares, made by the first preview: the registration
/// target, working grid and ensemble distance grid ([`RunCache`]), and the tumor surface of
/// the working grid (for the margin's thickness); and the pose the last preview of this swab
/// registered.
#[derive(Default)]
pub struct PreviewCache {
    run: RunCache,
    tumor: OnceLock<MeshTarget>,
    pose: Mutex<Option<Iso3>>,
}

impl PreviewCache {
    /// Forget the last preview's pose (a new swab, or one split at a camera motion, starts
    /// from the global search again).
    pub fn forget_pose(&self) {
        *self.pose.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }

    fn last_pose(&self) -> Option<Iso3> {
        *self.pose.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A swab as far as it goes: points and tool axes (robot frame, mm; axes empty when some
/// sample had no orientation).
pub struct SwabSoFar<'a> {
    pub points: &'a [Point3],
    pub axes: &'a [Vector3],
}

/// Run one preview of `case` (its structures are not scored) from `guess`, with `config`
/// from [`preview_config`]. A cancel through `progress` ends the plan early (its error).
pub fn run(case: &Case, swab: SwabSoFar, guess: Iso3, config: &Config, cache: &PreviewCache, progress: &dyn Progress) -> Result<Preview> {
    let start = Instant::now();
    let mut case = case.clone();
    case.structures.clear();
    let plan = Plan { case, swab_robot: swab.points.to_vec(), swab_axes: swab.axes.to_vec(), guess, config: config.clone(), truth: None };
    // Registered first: is the swab long enough for a margin yet?
    let (target, _) = plan.cached_target(&cache.run)?;
    let t_reg = Instant::now();
    // The swab grows between previews: the last preview's pose is the start the global
    // search would look for (the multi-start around the guess still runs, and still finds
    // rival fits).
    let starts = match cache.last_pose() {
        Some(pose) => Ok(vec![pose]),
        None => plan.global_starts(),
    };
    let nominal = match starts.and_then(|starts| plan.register_from(target, &starts)) {
        Ok(n) => {
            // Not from a preview cancelled by a new swab (which forgot the pose already).
            if !progress.cancelled() {
                *cache.pose.lock().unwrap_or_else(|e| e.into_inner()) = Some(n.image_from_robot);
            }
            n
        }
        Err(crate::error::Error::Registration(e)) => {
            let total_s = start.elapsed().as_secs_f64();
            return Ok(Preview { of: PreviewOf::Refused { reason: e.to_string() }, plan_s: total_s, register_s: total_s, surface_s: 0.0, total_s });
        }
        Err(e) => return Err(e),
    };
    let register_s = t_reg.elapsed().as_secs_f64();
    // σ: the configured noise or the fit's residual RMS, whichever is larger.
    let sigma = match config.ensemble.noise_sd_mm {
        crate::config::NoiseSd::Mm(v) => v.max(nominal.fit.rmse_mm),
        crate::config::NoiseSd::Auto => nominal.fit.rmse_mm,
    };
    let guidance = plan.guidance(target, &nominal, sigma)?;
    let limit_mm = PREVIEW_MAX_ERROR_OF_PADDING * config.grid.roi_padding_mm;
    if !(guidance.error_rms_mm <= limit_mm) {
        let total_s = start.elapsed().as_secs_f64();
        let error_rms_mm = guidance.error_rms_mm;
        return Ok(Preview { of: PreviewOf::SwabMore { nominal, guidance, error_rms_mm, limit_mm }, plan_s: total_s, register_s, surface_s: 0.0, total_s });
    }
    let nominal_pose = nominal.clone();
    let result = match plan.run_gated(progress, Some(&cache.run), Some(nominal), Some(limit_mm)) {
        Err(crate::error::Error::Margin(crate::error::MarginError::TooUncertain { error_rms_mm, .. })) => {
            let total_s = start.elapsed().as_secs_f64();
            return Ok(Preview { of: PreviewOf::SwabMore { nominal: nominal_pose, guidance, error_rms_mm, limit_mm }, plan_s: total_s, register_s, surface_s: 0.0, total_s });
        }
        r => r?,
    };
    let plan_s = start.elapsed().as_secs_f64();
    let t = Instant::now();
    let none = || crate::error::MarginError::Invalid("a preview grows the variable margin, and none was grown".into());
    let tumor = match cache.tumor.get() {
        Some(t) => t,
        None => {
            let t = MeshTarget::new(&crate::displayed::tumor_surface(&result.roi))?;
            cache.tumor.get_or_init(|| t)
        }
    };
    let surface = crate::displayed::preview_margin(&result, config, PREVIEW_MESH_ERROR_MM, tumor).ok_or_else(none)?;
    let grown = result.margins.first().ok_or_else(none)?;
    let metrics = crate::report::metrics(&result.roi, grown, &surface);
    let surface_s = t.elapsed().as_secs_f64();
    Ok(Preview { of: PreviewOf::Margin { result: Box::new(result), surface, metrics }, plan_s, register_s, surface_s, total_s: start.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};

    /// A preview that starts from the last preview's pose (no global search) registers the
    /// same pose as one that searched; the pose is kept only after a registration, and
    /// `forget_pose` makes the next preview search again.
    #[test]
    fn a_preview_from_the_last_pose_registers_as_one_that_searched() {
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let config = preview_config(&Config::default(), 0.05, 400, 1).unwrap();
        let cache = PreviewCache::default();
        let n = swab.points_robot.len();
        let preview = |k: usize| run(&case, SwabSoFar { points: &swab.points_robot[..k], axes: &swab.tool_axes_robot[..k] }, swab.initial_guess, &config, &cache, &()).unwrap();
        let pose = |p: &Preview| match &p.of {
            PreviewOf::Margin { result, .. } => Some(result.nominal.image_from_robot),
            PreviewOf::SwabMore { nominal, .. } => Some(nominal.image_from_robot),
            PreviewOf::Refused { .. } => None,
        };
        assert!(cache.last_pose().is_none());
        let first = preview(2 * n / 3);
        assert_eq!(cache.last_pose(), pose(&first), "kept after a registration");
        assert!(cache.last_pose().is_some());
        let warm = pose(&preview(n)).expect("registered from the last pose");
        cache.forget_pose();
        assert!(cache.last_pose().is_none());
        let cold = pose(&preview(n)).expect("registered after a global search");
        let c = case.tumor_centre();
        // The same minimum: point-to-plane ICP stops within a few of its ~0.01 mm tangential
        // steps of it (IcpOptions::tol_rmse_relative), against a registration error at the
        // tumor of about 0.3 mm RMS.
        let apart = (warm * c - cold * c).norm();
        assert!(apart < 0.05, "the two registrations are {apart} mm apart at the tumor");
    }
}
