//! `safemargin validate`: does the margin keep its promise, and where does it break?
//!
//! Simulated surgeries with a truth that does not share the model's assumptions:
//! * **the swab** touches the organ's *true* surface: each point sampled on the mesh is moved
//!   onto the continuous surface (the procedural kidney's implicit shape and the analytic
//!   tumor; for the shipped real kidney the 0.5 level of its segmentation's trilinear
//!   interpolation), never the mesh ICP registers to; its noise, tool offset and tissue
//!   deformation are the scenario's, not what the ensemble is told;
//! * **the tumor** is judged at its own resolution: the boundary faces of the source
//!   segmentation's voxels (0.7 × 0.7 × 1 mm for the phantom, not the 0.4 mm working grid),
//!   6 × 6 samples each, or the analytic tumor's surface (scenario `analytic-tumor`);
//! * **a positive margin** is a true tumor point, moved by the true error of the nominal
//!   registration (and the deformation), that is not strictly inside the displayed cut
//!   surface: the exported margin mesh. (The mesh encloses the scored voxels, so a point in
//!   their interior is inside it; only the rest is tested against the mesh itself.)
//!
//! Each scenario runs M surgeries (a new true robot ↔ image transform, patch, noise and
//! guess each), grows both margins at every α, and reports the positive-margin rate with its
//! Clopper–Pearson 95 % interval: **refuted** where the interval lies above α. A scenario is
//! either expected to keep the promise (a refuted row is a failure: `validate` exits 3) or
//! run to show how far a misspecified model breaks.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use statrs::distribution::{Beta, ContinuousCDF};

use crate::config::{Config, NoiseSd};
use crate::error::{OutputError, Result};
use crate::margin::grow::{grow_with, risk_of_margin, GrowCache, Method};
use crate::margin::risk::RiskModel;
use crate::margin::Roi;
use crate::math::{Iso3, Point3, Vector3};
use crate::mesh::TriMesh;
use crate::phantom::{simulate_swab_with, AnalyticTumor, Deformation, SwabOptions, SwabReality, TrueSurface, TumorPlacement, TumorShape, DEFAULT_EXPOSED_DIRECTION};
use crate::pipeline::{Case, CaseSource, Plan};
use crate::registration::target::Target;
use crate::volume::Mask;

/// The kidney a scenario's surgeries happen on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kidney {
    /// The built-in procedural kidney.
    Procedural,
    /// The shipped real kidney segmentation (`../shared/data/kidney_phantom`, segment "right
    /// kidney"), with implanted tumors.
    Real,
}

/// What stands for the true tumor when a margin is judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TumorTruth {
    /// The segmentation at its own resolution: the union of its voxel cubes.
    Segmentation,
    /// The continuous tumor the segmentation was voxelised from (its partial-volume error
    /// becomes an error the model does not know).
    Analytic,
}

/// One way the world departs (or not) from the model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    /// The promise should hold: a refuted row fails the run.
    pub expect_kept: bool,
    pub kidney: Kidney,
    /// Tumors, one per case; surgeries cycle through them.
    pub placements: Vec<TumorPlacement>,
    /// The simulated swab's noise σ (mm, across the tool axis).
    pub swab_noise_mm: f64,
    pub reality: SwabReality,
    /// Deformation between CT and surgery: peak (mm) and wavelength (mm), crest at the tumor.
    pub deformation: Option<(f64, f64)>,
    /// The segmented organ surface ICP registers to is off the true one by this much along
    /// its normals (mm; positive: segmented too large); alternating signs with `alternate`.
    pub segmentation_offset_mm: f64,
    pub alternate_offset_sign: bool,
    /// Draw the patch's centre direction (within 25° of the default) and coverage (0.25–0.6)
    /// per surgery.
    pub random_patch: bool,
    pub truth: TumorTruth,
    /// Model settings the scenario runs with (the remedy, where there is one).
    pub tool_offset_sd_mm: f64,
    pub segmentation_offset_sd_mm: f64,
    /// The ensemble's σ as given (1 mm), not estimated from the residuals.
    pub sigma_as_given: Option<f64>,
}

impl Scenario {
    fn base(name: &str, description: &str) -> Self {
        Scenario {
            name: name.into(),
            description: description.into(),
            expect_kept: true,
            kidney: Kidney::Procedural,
            placements: vec![TumorPlacement::default()],
            swab_noise_mm: 1.0,
            reality: SwabReality::default(),
            deformation: None,
            segmentation_offset_mm: 0.0,
            alternate_offset_sign: false,
            random_patch: false,
            truth: TumorTruth::Segmentation,
            tool_offset_sd_mm: 0.0,
            segmentation_offset_sd_mm: 0.0,
            sigma_as_given: None,
        }
    }
}

/// Five tumors: sizes 15–30 mm, spheres, an ellipsoid and lobulated ones, endophytic to
/// mostly exophytic, at different sites of the exposed side.
pub fn five_tumors() -> Vec<TumorPlacement> {
    let d = DEFAULT_EXPOSED_DIRECTION;
    vec![
        TumorPlacement { shape: TumorShape::sphere(25.0), depth_mm: 5.0, site_direction: d },
        TumorPlacement { shape: TumorShape::sphere(15.0), depth_mm: 3.0, site_direction: [-0.8, -0.6, 0.25] },
        TumorPlacement { shape: TumorShape::Ellipsoid { diameters_mm: [30.0, 20.0, 16.0] }, depth_mm: 6.0, site_direction: [-0.5, -0.8, -0.3] },
        TumorPlacement { shape: TumorShape::Irregular { diameter_mm: 20.0, roughness: 0.2 }, depth_mm: 1.0, site_direction: [-0.3, -0.9, 0.3] },
        TumorPlacement { shape: TumorShape::Irregular { diameter_mm: 28.0, roughness: 0.15 }, depth_mm: 10.0, site_direction: [-0.7, -0.7, -0.1] },
    ]
}

/// Every scenario `validate --scenario` knows.
pub fn scenarios() -> Vec<Scenario> {
    let b = Scenario::base;
    vec![
        b("nominal", "the model's own assumptions, but a swab of the true surface and the tumor at the segmentation's resolution"),
        Scenario { swab_noise_mm: 2.0, ..b("noise-2x", "swab noise 2 mm, twice the 1 mm of nominal; σ from the residuals (default)") },
        Scenario { swab_noise_mm: 2.0, sigma_as_given: Some(1.0), expect_kept: false, ..b("noise-2x-as-given", "swab noise 2 mm, the ensemble told 1 mm (σ as given)") },
        Scenario { reality: SwabReality { axial_noise_factor: 3.0, ..Default::default() }, ..b("anisotropic-3x", "swab noise 3× larger along the tool axis (3 mm) than across it (1 mm); σ from the residuals") },
        Scenario { reality: SwabReality { tool_offset_mm: 1.0, ..Default::default() }, expect_kept: false, ..b("tool-offset-1mm", "a constant 1 mm tool-tip calibration error along the tool axis, not in the model") },
        Scenario { reality: SwabReality { tool_offset_mm: 1.0, ..Default::default() }, tool_offset_sd_mm: 1.0, ..b("tool-offset-1mm-modelled", "the same, with ensemble.error_sources.tool_offset_sd_mm: 1.0") },
        Scenario { deformation: Some((2.0, 40.0)), expect_kept: false, ..b("deformation-2mm", "tissue deformed between CT and surgery: a 2 mm, 40 mm-wavelength wave with its crest at the tumor") },
        Scenario { segmentation_offset_mm: 0.5, expect_kept: false, ..b("segmentation-dilated", "the segmented organ surface 0.5 mm outside the true one") },
        Scenario { segmentation_offset_mm: -0.5, expect_kept: false, ..b("segmentation-eroded", "the segmented organ surface 0.5 mm inside the true one") },
        Scenario { segmentation_offset_mm: 0.5, alternate_offset_sign: true, segmentation_offset_sd_mm: 0.5, ..b("segmentation-modelled", "0.5 mm dilated and eroded in turn, with ensemble.error_sources.segmentation_offset_sd_mm: 0.5") },
        Scenario { random_patch: true, ..b("random-patch", "the swab patch's position (within 25°) and coverage (25–60 % of the exposed surface) drawn per surgery") },
        Scenario { placements: five_tumors(), ..b("tumors", "five tumors on the procedural kidney: 15–30 mm, sphere, ellipsoid, lobulated, 1–10 mm deep") },
        Scenario { kidney: Kidney::Real, placements: five_tumors(), ..b("real-kidney", "the same five tumors implanted in the shipped real kidney segmentation") },
        Scenario { truth: TumorTruth::Analytic, expect_kept: false, ..b("analytic-tumor", "the true tumor is the continuous one the segmentation was voxelised from (its partial-volume error, not in the model)") },
    ]
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateOptions {
    /// Simulated surgeries M.
    pub surgeries: usize,
    /// Nr per surgery.
    pub n_registrations: usize,
    pub alphas: Vec<f64>,
    /// Fresh ensembles for the out-of-sample check of the first surgery.
    pub out_of_sample: usize,
    pub swab: SwabOptions,
    /// Seed of the cases; surgery s uses swab seed `seed + 1 + s`.
    pub seed: u64,
    pub scenario: String,
}

impl ValidateOptions {
    pub fn full() -> Self {
        Self { surgeries: 200, n_registrations: 2000, alphas: vec![0.1, 0.05, 0.01], out_of_sample: 10, swab: SwabOptions::default(), seed: 1, scenario: "nominal".into() }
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
    /// A true tumor point is not strictly inside the displayed cut surface.
    pub positive: bool,
    /// Risk under the ensemble the margin was grown from.
    pub risk: f64,
    pub volume_cm3: f64,
}

/// One simulated surgery's registration against the truth.
#[derive(Debug, Clone, Serialize, Deserialize)]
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

/// The ensemble's stated error against the true error: RMS against RMS.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct ErrorRatio {
    pub true_rms_mm: f64,
    pub ensemble_rms_mm: f64,
    /// true / ensemble: above 1 the ensemble understates the error.
    pub ratio: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateReport {
    pub options: ValidateOptions,
    pub scenario: Scenario,
    pub metric: String,
    pub calibration: Vec<CalibrationRow>,
    /// Whether every row is consistent with the promise.
    pub kept: bool,
    /// Rows refuted in a scenario expected to keep the promise.
    pub failed: bool,
    pub error_ratio_centre: ErrorRatio,
    pub error_ratio_boundary: ErrorRatio,
    /// Mean of `truth_d2_centre` (3 when the ensemble's error model is calibrated).
    pub mean_truth_d2_centre: f64,
    pub mean_sigma_used_mm: f64,
    pub mean_sigma_estimated_mm: f64,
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

/// Samples of a mask's boundary: `m` × `m` points on every face between a voxel in the mask
/// and one outside it (edges and corners included), in world mm.
pub fn boundary_face_samples(mask: &Mask, m: usize) -> Vec<Point3> {
    let g = &mask.geometry;
    let d = g.dims;
    let mut out = Vec::new();
    let m = m.max(2);
    for idx in 0..mask.data.len() {
        if mask.data[idx] == 0 {
            continue;
        }
        let c = g.unlinear(idx);
        for axis in 0..3 {
            for side in [-1i64, 1] {
                let n = c[axis] as i64 + side;
                let outside = n < 0 || n as usize >= d[axis] || {
                    let mut q = c;
                    q[axis] = n as usize;
                    mask.data[g.linear(q[0], q[1], q[2])] == 0
                };
                if !outside {
                    continue;
                }
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                for a in 0..m {
                    for b in 0..m {
                        let mut f = [c[0] as f64, c[1] as f64, c[2] as f64];
                        f[axis] += side as f64 * 0.5;
                        f[u] += a as f64 / (m - 1) as f64 - 0.5;
                        f[v] += b as f64 / (m - 1) as f64 - 0.5;
                        out.push(g.world(f));
                    }
                }
            }
        }
    }
    out
}

/// Is `p` strictly inside the closed surface `mesh` (a consistently oriented, closed mesh)?
/// The winding number, by solid angles (exact up to rounding; slow, so used only for the few
/// points the voxel test cannot decide).
fn inside_mesh(mesh: &TriMesh, p: &Point3) -> bool {
    let w: f64 = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.triangle(t);
            let (a, b, c) = (a - p, b - p, c - p);
            let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
            2.0 * a.dot(&b.cross(&c)).atan2(la * lb * lc + a.dot(&b) * lc + a.dot(&c) * lb + b.dot(&c) * la)
        })
        .sum::<f64>()
        / (4.0 * std::f64::consts::PI);
    w > 0.5
}

/// The truth's verdict on one margin: is some displayed true-tumor point not strictly inside
/// the displayed cut surface? Points strictly inside a voxel cube of tumor ∪ margin are inside
/// the surface (it encloses them); the others are tested against the surface itself, which is
/// made (as the export makes it) only when one is needed.
fn truly_positive(roi: &Roi, margin: &[u8], displayed: &[Point3]) -> bool {
    let g = &roi.geometry;
    let h = roi.spacing_mm;
    let region: Vec<u8> = roi.tumor.iter().zip(margin).map(|(&t, &m)| t | m).collect();
    let undecided: Vec<&Point3> = displayed
        .par_iter()
        .filter(|z| match g.nearest_voxel(z) {
            Some(v) if region[v] != 0 => (*z - g.world_of(v)).abs().max() >= h / 2.0 - 1e-9,
            _ => true,
        })
        .collect();
    if undecided.is_empty() {
        return false;
    }
    let (mesh, _) = crate::report::displayed_surface(&Mask { geometry: g.clone(), data: region });
    undecided.par_iter().any(|z| !inside_mesh(&mesh, z))
}

/// A continuous solid as an inside test.
type Solid = Box<dyn Fn(&Point3) -> bool + Sync>;

/// The first surgery's margins (method, α, mask), its plan and nominal registration, for the
/// out-of-sample check.
type FirstSurgery = (Vec<(Method, f64, Vec<u8>)>, Plan, crate::registration::Nominal);

/// One case a scenario's surgeries run on: the plan (segmentation, possibly offset surface),
/// its working grid and registration target, the organ's true surface, the mesh to sample it
/// from, and the true tumor.
struct World {
    plan_case: Case,
    /// The organ surface extracted from the true masks (where swab samples start).
    true_mesh: TriMesh,
    organ: Solid,
    tumor_samples: Vec<Point3>,
    roi: Roi,
    target: Box<dyn Target>,
}

/// Trilinear interpolation of a mask's values (0 or 1) at world point `p`; 0 outside.
fn trilinear(mask: &Mask, p: &Point3) -> f64 {
    let f = mask.geometry.index_of(p);
    let d = mask.geometry.dims;
    let base = [f[0].floor(), f[1].floor(), f[2].floor()];
    let mut acc = 0.0;
    for corner in 0..8 {
        let o = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
        let mut w = 1.0;
        let mut idx = [0usize; 3];
        let mut ok = true;
        for a in 0..3 {
            let i = base[a] + o[a] as f64;
            let t = f[a] - base[a];
            w *= if o[a] == 1 { t } else { 1.0 - t };
            if i < 0.0 || i >= d[a] as f64 {
                ok = false;
            }
            idx[a] = i as usize;
        }
        if ok && w > 0.0 {
            acc += w * mask.data[mask.geometry.linear(idx[0], idx[1], idx[2])] as f64;
        }
    }
    acc
}

fn build_world(sc: &Scenario, placement: &TumorPlacement, config: &Config, seed: u64, offset_mm: f64) -> Result<World> {
    let smoothing = config.surface.smoothing_iterations;
    let (kidney, tumor_mask, tumor, organ): (Mask, Mask, AnalyticTumor, Solid) = match sc.kidney {
        Kidney::Procedural => {
            let c = crate::phantom::procedural_kidney(placement, seed)?;
            let (k, t) = (c.kidney_shape.clone(), c.tumor_shape.clone());
            (c.kidney, c.tumor, c.tumor_shape, Box::new(move |p: &Point3| k.inside(p) || t.inside(p)))
        }
        Kidney::Real => {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kidney_phantom/Kidney_Segmentation.seg.nrrd");
            let seg = crate::volume::seg::Segmentation::load(&path)?;
            let k = seg.mask(&crate::volume::seg::SegmentSelector::Name("right kidney".into()))?;
            let (t_mask, t) = crate::phantom::implant_tumor(&k, placement, seed)?;
            let mut kidney = k.clone();
            for (v, &tv) in kidney.data.iter_mut().zip(&t_mask.data) {
                if tv != 0 {
                    *v = 0;
                }
            }
            // Crop to the organ (the shipped volume is 512 × 512 × 324).
            let organ_mask = Mask { geometry: k.geometry.clone(), data: k.data.iter().zip(&t_mask.data).map(|(&a, &b)| a | b).collect() };
            let (lo, hi) = organ_mask.bbox().ok_or_else(|| crate::error::VolumeError::Geometry("empty kidney".into()))?;
            let pad = 12;
            let lo = [lo[0].saturating_sub(pad), lo[1].saturating_sub(pad), lo[2].saturating_sub(pad)];
            let hi = [(hi[0] + pad).min(k.geometry.dims[0]), (hi[1] + pad).min(k.geometry.dims[1]), (hi[2] + pad).min(k.geometry.dims[2])];
            let (kc, tc, oc) = (kidney.crop(lo, hi)?, t_mask.crop(lo, hi)?, organ_mask.crop(lo, hi)?);
            let t2 = t.clone();
            (kc, tc, t, Box::new(move |p: &Point3| t2.inside(p) || trilinear(&oc, p) >= 0.5))
        }
    };
    let source = CaseSource::Phantom { seed, placement: *placement };
    let mut plan_case = Case::from_masks(source, kidney, tumor_mask.clone(), smoothing)?;
    let true_mesh = plan_case.surface.clone();
    if offset_mm != 0.0 {
        let normals = plan_case.surface.vertex_normals();
        for (v, n) in plan_case.surface.vertices.iter_mut().zip(normals) {
            *v += n * offset_mm;
        }
    }
    let tumor_samples = match sc.truth {
        TumorTruth::Segmentation => boundary_face_samples(&tumor_mask, 6),
        TumorTruth::Analytic => tumor.surface_points(150_000),
    };
    let grid = &config.grid;
    let roi = Roi::new(&plan_case.tumor, Some(&plan_case.kidney), grid.spacing_mm, grid.roi_padding_mm)?;
    let plan = Plan { case: plan_case.clone(), swab_robot: Vec::new(), guess: Iso3::identity(), config: config.clone(), truth: None };
    let (target, _) = plan.target()?;
    Ok(World { plan_case, true_mesh, organ, tumor_samples, roi, target })
}

/// RMS of |t(p) − p| over points, for a transform given as a closure.
fn rms_displacement(points: &[Point3], f: impl Fn(&Point3) -> Point3) -> f64 {
    (points.iter().map(|p| (f(p) - p).norm_squared()).sum::<f64>() / points.len().max(1) as f64).sqrt()
}

/// Run scenario `opts.scenario`. `progress(done, total)` is called after each surgery.
pub fn run(config: &Config, opts: &ValidateOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<ValidateReport> {
    config.validate()?;
    let sc = scenarios().into_iter().find(|s| s.name == opts.scenario).ok_or_else(|| {
        crate::error::MarginError::Invalid(format!("unknown scenario '{}' (known: {})", opts.scenario, scenarios().iter().map(|s| s.name.clone()).collect::<Vec<_>>().join(", ")))
    })?;
    if opts.surgeries == 0 || opts.n_registrations < 10 || opts.alphas.iter().any(|a| !(*a > 0.0 && *a < 1.0)) {
        return Err(crate::error::MarginError::Invalid("validate needs ≥ 1 surgery, Nr ≥ 10 and every α in (0, 1)".into()).into());
    }
    for &a in &opts.alphas {
        crate::config::check_members_for_alpha(a, opts.n_registrations)?;
    }
    let start = std::time::Instant::now();
    let mut cfg = config.clone();
    cfg.ensemble.n_registrations = opts.n_registrations;
    // The configuration's α is not used (every α of `opts` is grown); the smallest stands for
    // them in the configuration's checks.
    cfg.margin.alpha = opts.alphas.iter().copied().fold(f64::INFINITY, f64::min);
    cfg.ensemble.error_sources.tool_offset_sd_mm = cfg.ensemble.error_sources.tool_offset_sd_mm.max(sc.tool_offset_sd_mm);
    cfg.ensemble.error_sources.segmentation_offset_sd_mm = cfg.ensemble.error_sources.segmentation_offset_sd_mm.max(sc.segmentation_offset_sd_mm);
    if let Some(s) = sc.sigma_as_given {
        cfg.ensemble.noise_sd_mm = NoiseSd::Mm(s);
        cfg.ensemble.noise_sd_from_residuals = false;
    }
    cfg.validate()?;
    // The cases: one per placement (and per offset sign when they alternate).
    let signs: Vec<f64> = if sc.alternate_offset_sign { vec![1.0, -1.0] } else { vec![1.0] };
    let mut worlds = Vec::new();
    for p in &sc.placements {
        for s in &signs {
            worlds.push(build_world(&sc, p, &cfg, opts.seed, s * sc.segmentation_offset_mm)?);
        }
    }
    let mut registrations = Vec::new();
    let mut outcomes = Vec::new();
    let mut first: Option<FirstSurgery> = None;
    for s in 0..opts.surgeries {
        let w = &worlds[s % worlds.len()];
        let swab_seed = opts.seed + 1 + s as u64;
        let mut swab_opts = opts.swab;
        swab_opts.noise_sd_mm = sc.swab_noise_mm;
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
        let plan = Plan { case: w.plan_case.clone(), swab_robot: swab.points_robot, guess: swab.initial_guess, config: plan_cfg, truth: Some(truth_image_from_robot) };
        let nominal = plan.register(w.target.as_ref())?;
        let run = plan.ensemble(w.target.as_ref(), &nominal, &())?;
        let model = crate::pipeline::risk_model(&run.ensemble, cfg.margin.exclude_wrong_fits, cfg.grid.spacing_mm, cfg.margin.quantisation_variance);
        // A point truly at y (CT frame) is, during surgery, at D(y), and is displayed at
        // E_true D(y) with E_true = nominal · truth⁻¹.
        let e_true = nominal.image_from_robot * truth_image_from_robot.inverse();
        let moved = |y: &Point3| e_true * reality.deformation.map_or(*y, |d| d.apply(y));
        let probes = w.plan_case.tumor_probe_points();
        let (c, boundary) = (probes[0], &probes[1..]);
        let ens_rms = |pts: &[Point3]| (run.ensemble.members.iter().map(|m| rms_displacement(pts, |p| m.error * p).powi(2)).sum::<f64>() / run.ensemble.len().max(1) as f64).sqrt();
        let unreg = RiskModel::new(model.affines.clone(), 0.0);
        let (mu, cov) = unreg.position_stats(&c);
        // Where the point displayed at c truly is (the deformation inverted to first order).
        let y = e_true.inverse() * c;
        let y = reality.deformation.map_or(y, |d| y - (d.apply(&y) - y));
        let dy = y - mu;
        let d2 = cov.try_inverse().map_or(f64::NAN, |inv| (dy.transpose() * inv * dy)[(0, 0)]);
        registrations.push(SurgeryRegistration {
            surgery: s,
            case: s % worlds.len(),
            nominal_rmse_mm: nominal.fit.rmse_mm,
            sigma_used_mm: run.noise.used_mm,
            sigma_estimated_mm: run.noise.estimated_mm,
            true_error_centre_mm: (moved(&c) - c).norm(),
            true_error_boundary_mm: rms_displacement(boundary, moved),
            ensemble_rms_centre_mm: ens_rms(&[c]),
            ensemble_rms_boundary_mm: ens_rms(boundary),
            truth_d2_centre: d2,
        });
        let displayed: Vec<Point3> = w.tumor_samples.par_iter().map(moved).collect();
        let mut margins = Vec::new();
        let cache = GrowCache::new(&w.roi, &cfg.margin.grow_options());
        for method in [Method::Variable, Method::Uniform] {
            for &alpha in &opts.alphas {
                let mut g = cfg.margin.grow_options();
                g.alpha = alpha;
                let r = grow_with(&w.roi, &model, method, &g, None, &cache)?;
                let volume = r.margin.iter().filter(|&&v| v != 0).count() as f64 * w.roi.voxel_volume_mm3() / 1000.0;
                outcomes.push(SurgeryOutcome { surgery: s, method, alpha, positive: truly_positive(&w.roi, &r.margin, &displayed), risk: r.risk, volume_cm3: volume });
                margins.push((method, alpha, r.margin));
            }
        }
        if first.is_none() {
            first = Some((margins, plan, nominal));
        }
        progress(s + 1, opts.surgeries);
    }
    // Out of sample: the first surgery's margins under fresh ensembles.
    let mut out_of_sample = Vec::new();
    if let Some((margins, mut plan, nominal)) = first {
        let w = &worlds[0];
        let mut risks: Vec<Vec<f64>> = vec![Vec::new(); margins.len()];
        for k in 0..opts.out_of_sample {
            plan.config.seed = cfg.seed.wrapping_add(1_000_003 * (k as u64 + 1));
            let ens = plan.ensemble(w.target.as_ref(), &nominal, &())?.ensemble;
            let model = crate::pipeline::risk_model(&ens, cfg.margin.exclude_wrong_fits, cfg.grid.spacing_mm, cfg.margin.quantisation_variance);
            for (j, (_, _, m)) in margins.iter().enumerate() {
                let (hits, n) = risk_of_margin(&w.roi, &model, m, cfg.margin.criterion)?;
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
    let kept = calibration.iter().all(|c| c.consistent);
    let m = registrations.len().max(1) as f64;
    let rms = |f: &dyn Fn(&SurgeryRegistration) -> f64| (registrations.iter().map(|r| f(r).powi(2)).sum::<f64>() / m).sqrt();
    let ratio = |t: f64, e: f64| ErrorRatio { true_rms_mm: t, ensemble_rms_mm: e, ratio: t / e };
    Ok(ValidateReport {
        options: opts.clone(),
        failed: sc.expect_kept && !kept,
        scenario: sc,
        metric: cfg.registration.icp.metric.to_string(),
        calibration,
        kept,
        error_ratio_centre: ratio(rms(&|r| r.true_error_centre_mm), rms(&|r| r.ensemble_rms_centre_mm)),
        error_ratio_boundary: ratio(rms(&|r| r.true_error_boundary_mm), rms(&|r| r.ensemble_rms_boundary_mm)),
        mean_truth_d2_centre: registrations.iter().map(|r| r.truth_d2_centre).sum::<f64>() / m,
        mean_sigma_used_mm: registrations.iter().map(|r| r.sigma_used_mm).sum::<f64>() / m,
        mean_sigma_estimated_mm: registrations.iter().map(|r| r.sigma_estimated_mm).sum::<f64>() / m,
        out_of_sample,
        registrations,
        outcomes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Write calibration.csv, surgeries.csv, registrations.csv, validate.json and
/// calibration.png into `dir` (an output directory the caller commits).
pub fn write(dir: &crate::report::OutputDir, r: &ValidateReport) -> std::result::Result<(), OutputError> {
    let mut cal = String::from("scenario,method,alpha,surgeries,positives,rate,ci_low,ci_high,mean_volume_cm3,consistent\n");
    for c in &r.calibration {
        cal += &format!("{},{},{},{},{},{:.6},{:.6},{:.6},{:.4},{}\n", r.scenario.name, c.method, c.alpha, c.surgeries, c.positives, c.rate, c.ci_low, c.ci_high, c.mean_volume_cm3, c.consistent);
    }
    let write = |name: &str, text: &str| {
        let p = dir.path(name);
        std::fs::write(&p, text).map_err(|e| OutputError::io(p, e))
    };
    write("calibration.csv", &cal)?;
    let mut s = String::from("surgery,method,alpha,positive,risk,volume_cm3\n");
    for o in &r.outcomes {
        s += &format!("{},{},{},{},{:.6},{:.4}\n", o.surgery, o.method, o.alpha, o.positive as u8, o.risk, o.volume_cm3);
    }
    write("surgeries.csv", &s)?;
    let mut g = String::from("surgery,case,nominal_rmse_mm,sigma_used_mm,sigma_estimated_mm,true_error_centre_mm,true_error_boundary_mm,ensemble_rms_centre_mm,ensemble_rms_boundary_mm,truth_d2_centre\n");
    for x in &r.registrations {
        g += &format!(
            "{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}\n",
            x.surgery, x.case, x.nominal_rmse_mm, x.sigma_used_mm, x.sigma_estimated_mm, x.true_error_centre_mm, x.true_error_boundary_mm, x.ensemble_rms_centre_mm, x.ensemble_rms_boundary_mm, x.truth_d2_centre
        );
    }
    write("registrations.csv", &g)?;
    let json = serde_json::to_string_pretty(r).map_err(|e| OutputError::io(dir.path("validate.json"), std::io::Error::other(e)))?;
    write("validate.json", &json)?;
    crate::report::figures::calibration_png(&dir.path("calibration.png"), &r.calibration)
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
    fn the_truth_sees_a_tumor_that_reaches_the_cut_surface_and_none_that_stays_inside() {
        let case = Case::phantom(&TumorPlacement::default(), 1, 10).unwrap();
        let roi = Roi::new(&case.tumor, Some(&case.kidney), 0.8, 8.0).unwrap();
        let samples = boundary_face_samples(&case.tumor, 4);
        // A 2 mm margin: the tumor inside it stays inside; shifted by 3.5 mm it leaves.
        let margin: Vec<u8> = roi.dist_mm.iter().zip(&roi.tumor).map(|(&d, &t)| (t == 0 && d <= 2.0) as u8).collect();
        assert!(!truly_positive(&roi, &margin, &samples));
        let shifted: Vec<Point3> = samples.iter().map(|p| p + Vector3::new(3.5, 0.0, 0.0)).collect();
        assert!(truly_positive(&roi, &margin, &shifted));
        let small: Vec<Point3> = samples.iter().map(|p| p + Vector3::new(0.5, 0.0, 0.0)).collect();
        assert!(!truly_positive(&roi, &margin, &small));
        // No margin at all: the working grid's tumor covers the tumor at its own resolution
        // (0.7 × 0.7 × 1 mm → 0.8 mm, every working voxel a source voxel overlaps), so at the
        // identity nothing is left behind; the covering's slack is under one working voxel, so a
        // 1 mm shift leaves tissue outside.
        let none = vec![0; roi.tumor.len()];
        assert!(!truly_positive(&roi, &none, &samples));
        let one: Vec<Point3> = samples.iter().map(|p| p + Vector3::new(1.0, 0.0, 0.0)).collect();
        assert!(truly_positive(&roi, &none, &one));
    }

    #[test]
    fn every_scenario_has_a_unique_name_and_the_remedies_are_expected_to_hold() {
        let s = scenarios();
        let mut names: Vec<&str> = s.iter().map(|x| x.name.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), s.len());
        for x in &s {
            if x.name.ends_with("-modelled") {
                assert!(x.expect_kept, "{}", x.name);
            }
        }
        assert!(s.iter().any(|x| x.kidney == Kidney::Real) && s.iter().any(|x| x.placements.len() >= 5));
    }
}
