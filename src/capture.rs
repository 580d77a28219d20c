//! The capture range of the nominal registration: how often it finds the right basin, against
//! the error of the initial guess.
//!
//! A trial simulates a swab of the organ's *true* surface (the procedural kidney's implicit
//! shape, or the 0.5 level of the real segmentation's trilinear interpolation) over a patch
//! that need not cover the tumor, with a guess whose error at the swab centroid is a given
//! rotation (about a random axis) and translation (in a random direction). The reference is
//! the registration started from the true pose: the minimum of the basin the truth lies in.
//! A trial is
//! * **correct** when the nominal registration is planned and lands in that basin (within
//!   [`SAME_BASIN_MM`] of the reference at the tumor and the swab),
//! * **refused** when the registration reports that it cannot be trusted (no fit, rival
//!   minima, residuals the tool cannot produce): a failure the surgeon is told about,
//! * **wrong** when it is planned in another basin: a silent failure, which must not happen.

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::Result;
use crate::math::{Iso3, Point3};
use crate::phantom::{simulate_swab_with, AnalyticTumor, SwabOptions, SwabReality, TrueSurface, TumorPlacement};
use crate::pipeline::{Case, CaseSource, Plan};
use crate::volume::Mask;

/// Two registrations are in the same basin when they place the tumor and the swab within this
/// distance of each other (mm); distinct minima of ICP lie millimetres apart, one minimum
/// reached from two starts within a few hundredths.
pub const SAME_BASIN_MM: f64 = 1.0;

/// The tumor site of the far-tumor case on the real kidney (a direction from its centroid, LPS):
/// the superior pole, posterolateral, about 56 mm and 70° from the default swab patch.
pub const OUTSIDE_PATCH_SITE: [f64; 3] = [-0.4, 0.3, 0.85];

/// The kidney the trials run on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CaptureKidney {
    Procedural,
    /// A kidney segmentation (`.seg.nrrd` and segment name), with the tumor implanted.
    Real { path: std::path::PathBuf, segment: String },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaptureOptions {
    pub kidney: CaptureKidney,
    pub placement: TumorPlacement,
    /// The swab: points, noise, patch coverage and centre direction (its guess error is set
    /// per cell).
    pub swab: SwabOptions,
    pub translation_errors_mm: Vec<f64>,
    pub rotation_errors_deg: Vec<f64>,
    /// Trials per (translation, rotation) cell.
    pub trials: usize,
    pub seed: u64,
}

impl CaptureOptions {
    /// The case of issue 22: the real kidney, a 22 × 18 × 16 mm tumor 8 mm deep on the
    /// superior pole, posterolateral (56 mm and 70° from the swab), a 1 mm tool swabbing a third of the exposed anterolateral surface
    /// (the tumor outside the patch); guess errors 5–30 mm and 2–15°.
    pub fn far_tumor(kidney: CaptureKidney) -> Self {
        Self {
            kidney,
            placement: TumorPlacement { shape: crate::phantom::TumorShape::Ellipsoid { diameters_mm: [22.0, 18.0, 16.0] }, depth_mm: 8.0, site_direction: OUTSIDE_PATCH_SITE },
            swab: SwabOptions { n_points: 400, noise_sd_mm: 1.0, coverage: 0.33, ..SwabOptions::default() },
            translation_errors_mm: vec![5.0, 10.0, 15.0, 20.0, 25.0, 30.0],
            rotation_errors_deg: vec![2.0, 5.0, 10.0, 15.0],
            trials: 25,
            seed: 1,
        }
    }
}

/// One cell of the table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaptureCell {
    pub translation_mm: f64,
    pub rotation_deg: f64,
    pub trials: usize,
    pub correct: usize,
    pub refused: usize,
    /// Planned in another basin than the truth's.
    pub wrong: usize,
    /// The largest distance (mm, at the tumor) of a wrong registration from the reference.
    pub worst_wrong_mm: f64,
    /// Why trials were refused (the first words of each distinct message, with counts).
    pub refusals: Vec<(String, usize)>,
    /// Mean wall time of one nominal registration (s).
    pub mean_registration_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaptureReport {
    pub options: CaptureOptions,
    /// Whether the global search ran before the multi-start (`registration.global_search.enabled`).
    pub global_search: bool,
    /// Distance (mm) from the tumor centre to the swab patch's centroid, and the angle (deg)
    /// between them seen from the kidney's centre, for the first trial.
    pub tumor_to_patch_mm: f64,
    pub tumor_to_patch_deg: f64,
    pub cells: Vec<CaptureCell>,
    pub seconds: f64,
}

/// The organ's true surface as an inside test, and the case planned from its segmentation.
struct World {
    case: Case,
    inside: Box<dyn Fn(&Point3) -> bool + Sync>,
}

fn world(opts: &CaptureOptions, config: &Config) -> Result<World> {
    let smoothing = config.surface.smoothing_iterations;
    let source = CaseSource::Phantom { seed: opts.seed, placement: opts.placement };
    match &opts.kidney {
        CaptureKidney::Procedural => {
            let c = crate::phantom::procedural_kidney(&opts.placement, opts.seed)?;
            let (k, t) = (c.kidney_shape.clone(), c.tumor_shape.clone());
            let case = Case::from_masks(source, c.kidney, c.tumor, smoothing)?;
            Ok(World { case, inside: Box::new(move |p: &Point3| k.inside(p) || t.inside(p)) })
        }
        CaptureKidney::Real { path, segment } => {
            let seg = crate::volume::seg::Segmentation::load(path)?;
            let k = seg.mask(&crate::volume::seg::SegmentSelector::parse(segment))?;
            let (t_mask, t): (Mask, AnalyticTumor) = crate::phantom::implant_tumor(&k, &opts.placement, opts.seed)?;
            let organ = Mask { geometry: k.geometry.clone(), data: k.data.iter().zip(&t_mask.data).map(|(&a, &b)| a | b).collect() };
            let kidney = Mask { geometry: k.geometry.clone(), data: k.data.iter().zip(&t_mask.data).map(|(&a, &b)| a & (b ^ 1)).collect() };
            let (lo, hi) = organ.bbox().ok_or_else(|| crate::error::VolumeError::Geometry("empty kidney".into()))?;
            let lo = lo.map(|v| v.saturating_sub(2));
            let hi = [0, 1, 2].map(|a| (hi[a] + 2).min(organ.geometry.dims[a]));
            let organ = organ.crop(lo, hi)?;
            let case = Case::from_masks(source, kidney, t_mask, smoothing)?;
            Ok(World { case, inside: Box::new(move |p: &Point3| t.inside(p) || organ.interpolate(p) >= 0.5) })
        }
    }
}

/// Largest displacement between two registrations (image_from_robot) over `points` (image
/// frame): where the same robot point is displayed by one and by the other.
pub fn basin_distance(a: &Iso3, b: &Iso3, points: &[Point3]) -> f64 {
    let d = a * b.inverse();
    points.iter().map(|p| (d * p - p).norm()).fold(0.0, f64::max)
}

/// Run the capture-range table. `progress(done, total)` after each trial.
pub fn run(config: &Config, opts: &CaptureOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<CaptureReport> {
    config.validate()?;
    let start = std::time::Instant::now();
    let w = world(opts, config)?;
    let plan0 = Plan { case: w.case.clone(), swab_robot: Vec::new(), swab_axes: Vec::new(), guess: Iso3::identity(), config: config.clone(), truth: None };
    let (target, _) = plan0.target()?;
    let tumor = w.case.tumor_centre();
    let truth_surface = TrueSurface { inside: w.inside.as_ref(), reality: SwabReality::default() };
    let total = opts.translation_errors_mm.len() * opts.rotation_errors_deg.len() * opts.trials;
    let mut done = 0;
    let mut cells = Vec::new();
    let mut geometry = (f64::NAN, f64::NAN);
    for &tr in &opts.translation_errors_mm {
        for &rot in &opts.rotation_errors_deg {
            let mut cell = CaptureCell { translation_mm: tr, rotation_deg: rot, trials: opts.trials, correct: 0, refused: 0, wrong: 0, worst_wrong_mm: 0.0, refusals: Vec::new(), mean_registration_s: 0.0 };
            let mut time = 0.0;
            for k in 0..opts.trials {
                // The same swabs in every cell (seeded by the trial), only the guess differs.
                let seed = opts.seed.wrapping_mul(1_000_003).wrapping_add(k as u64 + 1);
                let swab_opts = SwabOptions { guess_error_deg: rot, guess_error_mm: tr, ..opts.swab };
                let swab = simulate_swab_with(&w.case.surface, &swab_opts, seed, Some(&truth_surface))?;
                let truth = swab.robot_from_image.inverse();
                let swab_image: Vec<Point3> = swab.points_robot.iter().map(|p| truth * p).collect();
                let centroid = crate::registration::centroid(&swab_image);
                if geometry.0.is_nan() {
                    let kc = w.case.kidney.centroid().unwrap_or(tumor);
                    geometry = ((tumor - centroid).norm(), (tumor - kc).angle(&(centroid - kc)).to_degrees());
                }
                let mut cfg = config.clone();
                cfg.seed = seed;
                let plan = Plan { case: w.case.clone(), swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config: cfg, truth: Some(truth) };
                let reference = crate::registration::icp(&plan.swab_robot, target.as_ref(), &truth, &config.registration.icp)?;
                let t = std::time::Instant::now();
                let r = plan.register(target.as_ref());
                time += t.elapsed().as_secs_f64();
                match r {
                    Ok(nominal) => {
                        let d = basin_distance(&nominal.image_from_robot, &reference.transform, &[tumor, centroid]);
                        if d <= SAME_BASIN_MM {
                            cell.correct += 1;
                        } else {
                            cell.wrong += 1;
                            cell.worst_wrong_mm = cell.worst_wrong_mm.max(d);
                        }
                    }
                    Err(e) => {
                        cell.refused += 1;
                        let why: String = e.to_string().split([':', '(']).next().unwrap_or("").trim().to_string();
                        match cell.refusals.iter_mut().find(|(m, _)| *m == why) {
                            Some((_, n)) => *n += 1,
                            None => cell.refusals.push((why, 1)),
                        }
                    }
                }
                done += 1;
                progress(done, total);
            }
            cell.mean_registration_s = time / opts.trials.max(1) as f64;
            cells.push(cell);
        }
    }
    Ok(CaptureReport { options: opts.clone(), global_search: config.registration.global_search.enabled, tumor_to_patch_mm: geometry.0, tumor_to_patch_deg: geometry.1, cells, seconds: start.elapsed().as_secs_f64() })
}

/// The table as Markdown: success rate (correct / trials) per cell, with refused and wrong
/// counts.
pub fn markdown(r: &CaptureReport) -> String {
    let rots = &r.options.rotation_errors_deg;
    let mut s = String::from("| guess error at the swab |");
    for d in rots {
        s += &format!(" {d}° |");
    }
    s += "\n|---|";
    s += &"---|".repeat(rots.len());
    s += "\n";
    for &tr in &r.options.translation_errors_mm {
        s += &format!("| {tr} mm |");
        for &rot in rots {
            if let Some(c) = r.cells.iter().find(|c| c.translation_mm == tr && c.rotation_deg == rot) {
                s += &format!(" {}/{} ({} refused, {} wrong) |", c.correct, c.trials, c.refused, c.wrong);
            }
        }
        s += "\n";
    }
    s
}
