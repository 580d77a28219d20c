//! The scenarios: one way each in which the world departs (or not) from the model.

use serde::{Deserialize, Serialize};

use crate::phantom::{SwabReality, TumorPlacement, TumorShape, DEFAULT_EXPOSED_DIRECTION};

/// The kidney a scenario's surgeries happen on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kidney {
    /// The built-in procedural kidney.
    Procedural,
    /// The real kidney segmentation found through the data setting ([`crate::data`], segment "right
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// The swab patch's centre direction and coverage when the scenario sets them (they then
    /// override `--coverage`); `None`: the run's swab options.
    #[serde(default)]
    pub patch: Option<([f64; 3], f64)>,
    pub truth: TumorTruth,
    /// Model settings the scenario runs with (the remedy, where there is one).
    pub tool_offset_sd_mm: f64,
    pub segmentation_offset_sd_mm: f64,
    /// The ensemble's σ as given (1 mm), not estimated from the residuals.
    pub sigma_as_given: Option<f64>,
    /// Plan without the partial-volume correction (`grid.tumor_partial_volume: false`).
    #[serde(default)]
    pub partial_volume_uncorrected: bool,
    /// The initial guess's error drawn per surgery (uniformly within these ranges) instead of
    /// the run's swab options.
    #[serde(default)]
    pub guess_error: Option<GuessError>,
    /// Swab points (`None`: the run's swab options).
    #[serde(default)]
    pub swab_points: Option<usize>,
    /// The surgeon articulates the tool's wrist while swabbing: the tip's axis turns from the
    /// shaft's by up to this angle (deg, [`crate::phantom::SwabOptions::wrist_tilt_deg`]).
    #[serde(default)]
    pub wrist_tilt_deg: f64,
    /// Model setting: estimate the tool-tip offset along the tool axis with the pose, under a
    /// prior of this σ (mm; `registration.icp.tool_offset_prior_mm`).
    #[serde(default)]
    pub tool_offset_prior_mm: Option<f64>,
    /// Model setting: the deformation prior, σ per axis and correlation length (mm;
    /// `ensemble.error_sources.deformation_sd_mm`, `deformation_length_mm`).
    #[serde(default)]
    pub deformation_prior: Option<(f64, f64)>,
}

/// Ranges of the initial guess's error at the swab: a translation of `mm[0]`–`mm[1]` in a
/// random direction and a rotation of `deg[0]`–`deg[1]` about a random axis through the swab
/// centroid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuessError {
    pub mm: [f64; 2],
    pub deg: [f64; 2],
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
            patch: None,
            truth: TumorTruth::Segmentation,
            tool_offset_sd_mm: 0.0,
            segmentation_offset_sd_mm: 0.0,
            deformation_prior: None,
            sigma_as_given: None,
            partial_volume_uncorrected: false,
            guess_error: None,
            swab_points: None,
            wrist_tilt_deg: 0.0,
            tool_offset_prior_mm: None,
        }
    }
}

/// The wrist's tilt of `tool-offset-1mm-estimated` (deg).
pub const TOOL_WRIST_TILT_DEG: f64 = 40.0;
/// The tool-tip offset prior of `tool-offset-1mm-estimated` (mm).
pub const TOOL_OFFSET_PRIOR_MM: f64 = 1.0;

/// `deformation-2mm-modelled`'s prior (σ per axis, correlation length; mm): what a planner
/// would state for "up to about 2 mm, smooth over a centimetre" (|u| has an RMS of σ√3 ≈ 2.1 mm),
/// not fitted to the scenario's wave.
pub const DEFORMATION_PRIOR: (f64, f64) = (1.2, 10.0);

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

/// The anterior swab of `far-from-swab`: the default exposed direction (right anterior in
/// LPS), over a fifth of the exposed surface.
pub const FAR_PATCH: ([f64; 3], f64) = (DEFAULT_EXPOSED_DIRECTION, 0.2);

/// Tumors on the side the anterior swab does not reach: a posterior one (LPS +y, 5 mm deep)
/// and an endophytic one (12 mm deep, posterior-medial), in turn.
pub fn far_tumors() -> Vec<TumorPlacement> {
    vec![
        TumorPlacement { shape: TumorShape::sphere(25.0), depth_mm: 5.0, site_direction: [0.0, 1.0, 0.0] },
        TumorPlacement { shape: TumorShape::sphere(20.0), depth_mm: 12.0, site_direction: [0.2, 0.95, -0.2] },
    ]
}

/// The tumor of the partial-volume scenarios: an ellipsoid of 22 × 18 × 16 mm whose centre lies
/// 8 mm under the surface, outside the default swab patch (the capture-range study's site,
/// [`crate::capture::OUTSIDE_PATCH_SITE`]), where a 0.3 mm swab errs by 0.03–0.2 mm and the
/// variable margin is about one working voxel thick; voxelised at the CT's own
/// 0.51 × 0.51 × 1 mm by the voxel-centre rule.
pub fn partial_volume_tumor() -> TumorPlacement {
    TumorPlacement { shape: TumorShape::Ellipsoid { diameters_mm: [22.0, 18.0, 16.0] }, depth_mm: 8.0, site_direction: crate::capture::OUTSIDE_PATCH_SITE }
}

/// The swab of `poor-initial-guess`: a third of the exposed surface around the default
/// direction.
pub const THIRD_PATCH: ([f64; 3], f64) = (DEFAULT_EXPOSED_DIRECTION, 1.0 / 3.0);

/// The tumor of `poor-initial-guess`: the same ellipsoid outside the swab patch, about 56 mm
/// from its centre and 70° around the real kidney (the capture-range study's site).
pub fn outside_patch_tumor() -> TumorPlacement {
    partial_volume_tumor()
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
        Scenario {
            reality: SwabReality { tool_offset_mm: 1.0, ..Default::default() },
            wrist_tilt_deg: TOOL_WRIST_TILT_DEG,
            tool_offset_prior_mm: Some(TOOL_OFFSET_PRIOR_MM),
            ..b("tool-offset-1mm-estimated", "the same 1 mm tool-tip error, a swab with the wrist articulated (the tip's axis within 40° of the shaft's), the offset estimated with the pose from the orientations (registration.icp.tool_offset_prior_mm: 1.0)")
        },
        Scenario { deformation: Some((2.0, 40.0)), expect_kept: false, ..b("deformation-2mm", "tissue deformed between CT and surgery: a 2 mm, 40 mm-wavelength wave with its crest at the tumor") },
        Scenario {
            deformation: Some((2.0, 40.0)),
            deformation_prior: Some(DEFORMATION_PRIOR),
            ..b("deformation-2mm-modelled", "the same deformation, with ensemble.error_sources.deformation_sd_mm: 1.2 and deformation_length_mm: 10 (a smooth random field per member)")
        },
        Scenario { segmentation_offset_mm: 0.5, expect_kept: false, ..b("segmentation-dilated", "the segmented organ surface 0.5 mm outside the true one") },
        Scenario { segmentation_offset_mm: -0.5, expect_kept: false, ..b("segmentation-eroded", "the segmented organ surface 0.5 mm inside the true one") },
        Scenario { segmentation_offset_mm: 0.5, alternate_offset_sign: true, segmentation_offset_sd_mm: 0.5, ..b("segmentation-modelled", "0.5 mm dilated and eroded in turn, with ensemble.error_sources.segmentation_offset_sd_mm: 0.5") },
        Scenario { random_patch: true, ..b("random-patch", "the swab patch's position (within 25°) and coverage (25–60 % of the exposed surface) drawn per surgery") },
        Scenario {
            placements: far_tumors(),
            patch: Some(FAR_PATCH),
            ..b("far-from-swab", "the tumor on the side the swab does not reach: posterior (5 mm deep) or endophytic (12 mm deep, posterior-medial) in turn, an anterior swab over 20 % of the exposed surface")
        },
        Scenario { placements: five_tumors(), ..b("tumors", "five tumors on the procedural kidney: 15–30 mm, sphere, ellipsoid, lobulated, 1–10 mm deep") },
        Scenario { kidney: Kidney::Real, placements: five_tumors(), ..b("real-kidney", "the same five tumors implanted in the shipped real kidney segmentation") },
        Scenario { truth: TumorTruth::Analytic, ..b("analytic-tumor", "the true tumor is the continuous one the segmentation was voxelised from (its partial-volume error, in the model by default)") },
        Scenario {
            kidney: Kidney::Real,
            placements: vec![partial_volume_tumor()],
            swab_noise_mm: 0.3,
            swab_points: Some(300),
            truth: TumorTruth::Analytic,
            ..b("partial-volume", "the real kidney at its own 0.51 × 0.51 × 1 mm, a 22 × 18 × 16 mm ellipsoid 8 mm deep outside the patch, segmented by the voxel-centre rule, judged as the continuous solid; a 300-point swab with 0.3 mm noise (a thin margin)")
        },
        Scenario {
            kidney: Kidney::Real,
            placements: vec![partial_volume_tumor()],
            swab_noise_mm: 0.3,
            swab_points: Some(300),
            truth: TumorTruth::Analytic,
            partial_volume_uncorrected: true,
            expect_kept: false,
            ..b("partial-volume-uncorrected", "the same, planned with grid.tumor_partial_volume: false (the segmented voxels taken as the tumor; not promised: the segmentation's excess is outside the model)")
        },
        Scenario {
            kidney: Kidney::Real,
            placements: vec![outside_patch_tumor()],
            patch: Some(THIRD_PATCH),
            swab_points: Some(400),
            guess_error: Some(GuessError { mm: [15.0, 25.0], deg: [5.0, 10.0] }),
            ..b("poor-initial-guess", "the real kidney, a swab over a third of the exposed surface, the tumor outside it (56 mm, 70° away), an initial guess 15–25 mm and 5–10° off at the swab: each surgery planned or refused")
        },
    ]
}

/// The scenario named `name`, or an error that lists the known ones.
pub fn scenario(name: &str) -> Result<Scenario, crate::error::MarginError> {
    scenarios().into_iter().find(|s| s.name == name).ok_or_else(|| {
        crate::error::MarginError::Invalid(format!("unknown scenario '{name}' (known: {})", scenarios().iter().map(|s| s.name.clone()).collect::<Vec<_>>().join(", ")))
    })
}
