//! Configuration: serde structs with defaults in code that reject unknown keys; a YAML file
//! → CLI overrides → [`Config::validate`] → a checked config reaching the core.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::margin::grow::{GrowOptions, TransferBase};
use crate::margin::risk::Criterion;
use crate::margin::NearestRule;
use crate::registration::{EnsembleOptions, IcpMetric, IcpOptions, NominalOptions};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridConfig {
    /// Isotropic spacing of the working grid around the tumor (mm).
    pub spacing_mm: f64,
    /// Margin of the working grid around the tumor's bounding box (mm).
    pub roi_padding_mm: f64,
    /// The segmentation's resolution in the model (default): a segmentation says only that
    /// the true tumor boundary lies somewhere within its boundary voxels, so the risk treats
    /// as tumor every segmented voxel grown by half its own spacing along each of its axes (out
    /// to the neighbouring voxel centres). `false`: the segmented voxel cubes are the tumor.
    pub tumor_partial_volume: bool,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self { spacing_mm: 0.4, roi_padding_mm: 15.0, tumor_partial_volume: true }
    }
}

impl GridConfig {
    /// How far the tumor's voxels are grown, in their own voxels (0.5 with the
    /// partial-volume extent, else 0).
    pub fn tumor_grow_voxels(&self) -> f64 {
        if self.tumor_partial_volume {
            0.5
        } else {
            0.0
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceConfig {
    /// Taubin smoothing iterations applied to the extracted kidney surface.
    pub smoothing_iterations: usize,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        Self { smoothing_iterations: 10 }
    }
}

/// Which surface vertices are the point-to-point target: all (both `None`), a count, or a
/// fraction, chosen randomly and reproducibly.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetPoints {
    pub count: Option<usize>,
    pub fraction: Option<f64>,
}

impl TargetPoints {
    pub const ALL: TargetPoints = TargetPoints { count: None, fraction: None };
    pub fn count(n: usize) -> Self {
        TargetPoints { count: Some(n), fraction: None }
    }
    /// How many of `available` vertices to keep (`None` = all).
    pub fn resolve(&self, available: usize) -> Option<usize> {
        match (self.count, self.fraction) {
            (Some(n), _) => Some(n.min(available)),
            (None, Some(f)) => Some(((available as f64 * f).round() as usize).clamp(1, available)),
            (None, None) => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegistrationConfig {
    pub icp: IcpOptions,
    pub nominal: NominalOptions,
    /// The coarse pose search whose best poses join the nominal registration's starts.
    pub global_search: crate::registration::global::GlobalSearchOptions,
    /// Point-to-point only: the target vertices (randomly downsampled, reproducibly).
    pub target_points: TargetPoints,
    /// Point-to-plane ensemble: cell size (mm) of the O(1) signed-distance grid around the
    /// swab (≈ 40× faster ICP; default 1 mm), calibrated by `ensemble_grid_calibration` exact
    /// registrations. `null` registers every member with the exact closest point on the mesh
    /// (the bit-for-bit reference; 25 000 members take about a minute). The raw grid's members
    /// differ by ~0.07 mm RMS at the tumor and its spread is ~2 % smaller, which under-reports
    /// the risk (6–31 % in our measurements) unless calibrated.
    pub ensemble_grid_mm: Option<f64>,
    /// With `ensemble_grid_mm`: this many members are also registered with the exact search
    /// and kept, and every other member carries one of their exact-minus-grid differences
    /// (`registration::ensemble::calibrate`), so the grid's risk agrees with the exact
    /// ensemble's within Monte-Carlo error. 0 gives the raw grid (not for planning).
    pub ensemble_grid_calibration: usize,
    /// The model check of the nominal registration's residuals
    /// ([`crate::registration::check`]): white noise, or structure the model does not have.
    pub model_check: crate::registration::check::CheckOptions,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            icp: IcpOptions::default(),
            nominal: NominalOptions::default(),
            global_search: Default::default(),
            target_points: TargetPoints::ALL,
            ensemble_grid_mm: Some(1.0),
            ensemble_grid_calibration: 250,
            model_check: Default::default(),
        }
    }
}

/// σ of the tool-tip measurement noise: estimated from the data (`auto`), or a value in mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NoiseSd {
    Auto,
    Mm(f64),
}

impl Serialize for NoiseSd {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            NoiseSd::Auto => s.serialize_str("auto"),
            NoiseSd::Mm(v) => s.serialize_f64(*v),
        }
    }
}

impl<'de> Deserialize<'de> for NoiseSd {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = NoiseSd;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("`auto` or a number of mm")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<NoiseSd, E> {
                if v == "auto" {
                    Ok(NoiseSd::Auto)
                } else {
                    Err(E::invalid_value(serde::de::Unexpected::Str(v), &self))
                }
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<NoiseSd, E> {
                Ok(NoiseSd::Mm(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<NoiseSd, E> {
                Ok(NoiseSd::Mm(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<NoiseSd, E> {
                Ok(NoiseSd::Mm(v as f64))
            }
        }
        d.deserialize_any(V)
    }
}

impl std::fmt::Display for NoiseSd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NoiseSd::Auto => f.write_str("auto"),
            NoiseSd::Mm(v) => write!(f, "{v} mm"),
        }
    }
}

/// Error sources beyond the measurement noise that the swab cannot show, drawn afresh for
/// every ensemble member (the paper's remedy: put them in the model). Zero by default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ErrorSources {
    /// σ (mm, per axis) of a constant tool-tip offset added to all points of a member
    /// (tool-tip calibration error, or a constant robot kinematic error at the tip).
    pub tool_offset_sd_mm: f64,
    /// σ (mm) of an offset of the segmented surface along its normals (segmented too large or
    /// too small), one per member.
    pub segmentation_offset_sd_mm: f64,
    /// σ (mm, per axis) of a smooth random displacement of the tissue around the tumor that
    /// a rigid registration cannot follow (deformation between CT and surgery), one field per
    /// member ([`crate::margin::deform`]). 0: off.
    pub deformation_sd_mm: f64,
    /// The deformation's correlation length ℓ (mm; squared-exponential kernel: points ℓ apart
    /// move with correlation e^−½).
    pub deformation_length_mm: f64,
}

impl Default for ErrorSources {
    fn default() -> Self {
        Self { tool_offset_sd_mm: 0.0, segmentation_offset_sd_mm: 0.0, deformation_sd_mm: 0.0, deformation_length_mm: 20.0 }
    }
}

impl ErrorSources {
    /// The deformation prior, when it is on.
    pub fn deformation(&self) -> Option<crate::margin::deform::Deformation> {
        (self.deformation_sd_mm > 0.0).then_some(crate::margin::deform::Deformation { sd_mm: self.deformation_sd_mm, length_mm: self.deformation_length_mm })
    }
}

/// The registration ensemble (II-B), as configured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// Nr, the number of registrations.
    pub n_registrations: usize,
    /// σ of the tool-tip measurement noise: `auto` (default) estimates it from the nominal
    /// registration's residuals; a number is the configured σ, which the estimate may raise
    /// (`noise_sd_from_residuals: true`, default: the configured value is a floor) or which is
    /// used as given (`false`).
    pub noise_sd_mm: NoiseSd,
    pub noise_sd_from_residuals: bool,
    /// Resample the swab points with replacement for each member.
    pub bootstrap: bool,
    /// Perturbation half-ranges: rotation vector components (deg) about the swab centroid.
    pub perturb_rotation_deg: [f64; 3],
    /// Perturbation half-ranges: translation (mm).
    pub perturb_translation_mm: [f64; 3],
    /// A member is a wrong fit when its RMSE exceeds this factor times √(nominal² + σ²).
    pub wrong_fit_factor: f64,
    pub error_sources: ErrorSources,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        let o = EnsembleOptions::default();
        Self {
            n_registrations: o.n_registrations,
            noise_sd_mm: NoiseSd::Auto,
            noise_sd_from_residuals: true,
            bootstrap: o.bootstrap,
            perturb_rotation_deg: o.perturb_rotation_deg,
            perturb_translation_mm: o.perturb_translation_mm,
            wrong_fit_factor: o.wrong_fit_factor,
            error_sources: ErrorSources::default(),
        }
    }
}

/// How σ was settled for a run (reported in the terminal, report.json, report.html and the
/// node's reply).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseEstimate {
    /// σ̂ = RMSE · √(N / (N − 6)): the nominal registration's RMSE over its N points (the
    /// closest-point distances, which for a point off a smooth surface are its normal
    /// component) with the 6 degrees of freedom of the fitted pose removed. Isotropic noise of
    /// σ gives E[σ̂²] ≈ σ²; any other error the residuals show (mesh, deformation, tool
    /// misalignment) raises it.
    pub estimated_mm: f64,
    pub residual_points: usize,
    pub nominal_rmse_mm: f64,
    /// The configured σ, if any.
    pub configured_mm: Option<f64>,
    /// The σ the ensemble drew its noise with.
    pub used_mm: f64,
    /// Whether the estimate decided it (else the configured value did).
    pub from_residuals: bool,
}

/// A configured σ and the estimate disagree when they differ by more than this fraction (of
/// the configured value); the report warns.
pub const NOISE_DISAGREEMENT: f64 = 0.25;

impl NoiseEstimate {
    pub fn disagrees(&self) -> bool {
        self.configured_mm.is_some_and(|c| (self.estimated_mm - c).abs() > NOISE_DISAGREEMENT * c)
    }
}

impl EnsembleConfig {
    /// Settle σ from the nominal registration (`rmse_mm` over `points` points).
    pub fn noise(&self, rmse_mm: f64, points: usize) -> NoiseEstimate {
        let dof = points.saturating_sub(6).max(1) as f64;
        let estimated_mm = rmse_mm * (points as f64 / dof).sqrt();
        let configured_mm = match self.noise_sd_mm {
            NoiseSd::Auto => None,
            NoiseSd::Mm(v) => Some(v),
        };
        let (used_mm, from_residuals) = match (configured_mm, self.noise_sd_from_residuals) {
            (Some(c), false) => (c, false),
            (Some(c), true) if c >= estimated_mm => (c, false),
            _ => (estimated_mm, true),
        };
        NoiseEstimate { estimated_mm, residual_points: points, nominal_rmse_mm: rmse_mm, configured_mm, used_mm, from_residuals }
    }

    /// The ensemble's draws with σ settled (and the swab's surface normals, for the
    /// segmentation offset).
    pub fn options(&self, noise_sd_mm: f64, surface_normals: Vec<crate::math::Vector3>) -> EnsembleOptions {
        EnsembleOptions {
            n_registrations: self.n_registrations,
            noise_sd_mm,
            bootstrap: self.bootstrap,
            perturb_rotation_deg: self.perturb_rotation_deg,
            perturb_translation_mm: self.perturb_translation_mm,
            wrong_fit_factor: self.wrong_fit_factor,
            tool_offset_sd_mm: self.error_sources.tool_offset_sd_mm,
            segmentation_offset_sd_mm: self.error_sources.segmentation_offset_sd_mm,
            surface_normals,
            tool_axes: Vec::new(),
            rival_starts: Vec::new(),
        }
    }
}

/// Which margins to grow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Methods {
    Variable,
    Uniform,
    Both,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MarginConfig {
    /// Risk tolerance α (probability of a positive margin accepted).
    pub alpha: f64,
    pub f_max: f64,
    /// Stop on the one-sided 95 % Clopper–Pearson upper bound of the risk (default true).
    pub stop_on_upper_bound: bool,
    /// What counts as leaving tumor behind: `surface` (default, physical) or `centre`.
    pub criterion: Criterion,
    pub nearest_rule: NearestRule,
    pub transfer_base: TransferBase,
    pub max_iterations: usize,
    /// Leave wrong-fit members out of the risk (default: keep them, conservative).
    pub exclude_wrong_fits: bool,
    /// Add the voxel quantisation h²/12 to every axis of Σ(p) in the ranking (the rule of the
    /// centre criterion; default false: the surface criterion models the voxels exactly, and
    /// the ranking without it needed 3 % less margin at the same risk).
    pub quantisation_variance: bool,
    pub methods: Methods,
}

impl Default for MarginConfig {
    fn default() -> Self {
        let g = GrowOptions::default();
        Self {
            alpha: g.alpha,
            f_max: g.f_max,
            stop_on_upper_bound: g.stop_on_upper_bound,
            criterion: g.criterion,
            nearest_rule: g.nearest_rule,
            transfer_base: g.transfer_base,
            max_iterations: g.max_iterations,
            exclude_wrong_fits: false,
            quantisation_variance: false,
            methods: Methods::Both,
        }
    }
}

impl MarginConfig {
    pub fn grow_options(&self) -> GrowOptions {
        GrowOptions {
            alpha: self.alpha,
            f_max: self.f_max,
            stop_on_upper_bound: self.stop_on_upper_bound,
            criterion: self.criterion,
            nearest_rule: self.nearest_rule,
            max_iterations: self.max_iterations,
            transfer_base: self.transfer_base,
        }
    }
}

/// The fewest expected positive members, α·Nr, an ensemble must have for its risk estimate
/// (and its 95 % upper bound) to mean something at the tolerance.
pub const MIN_EXPECTED_POSITIVES: f64 = 20.0;

/// Refuse an ensemble too small for the tolerance: α·Nr < 20 (at α = 0.01, Nr ≥ 2000; at
/// α = 0.001, Nr ≥ 20 000).
pub fn check_members_for_alpha(alpha: f64, n_registrations: usize) -> Result<(), ConfigError> {
    if alpha * n_registrations as f64 + 1e-9 < MIN_EXPECTED_POSITIVES {
        return Err(ConfigError::field(
            "ensemble.n_registrations",
            n_registrations,
            format!(
                "too few registrations for the risk tolerance α = {alpha}: α·Nr = {:.1} must be at least {MIN_EXPECTED_POSITIVES} (use Nr ≥ {})",
                alpha * n_registrations as f64,
                (MIN_EXPECTED_POSITIVES / alpha).ceil() as u64
            ),
        ));
    }
    Ok(())
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Master seed: every random draw derives from it.
    pub seed: u64,
    pub grid: GridConfig,
    pub surface: SurfaceConfig,
    pub registration: RegistrationConfig,
    pub ensemble: EnsembleConfig,
    pub margin: MarginConfig,
    /// Structures the cut must not enter (the collecting system, a vessel), each scored under
    /// the same ensemble as the tumor ([`crate::margin::structure`]).
    pub structures: Vec<StructureSpec>,
    pub report: ReportConfig,
}

/// The tolerance of a structure named without one (`--structure NAME`).
pub const DEFAULT_STRUCTURE_TOLERANCE: f64 = 0.05;

fn default_structure_tolerance() -> f64 {
    DEFAULT_STRUCTURE_TOLERANCE
}

/// A structure at risk: a segment, where to find it, and the probability of entering it that
/// the surgeon accepts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StructureSpec {
    /// The segment: its name (case-insensitive) or label value, as `--kidney-segment`.
    pub segment: String,
    /// Accepted probability that the cut enters it, (0, 1): the one-sided 95 % upper bound of
    /// its risk is compared with it.
    #[serde(default = "default_structure_tolerance")]
    pub tolerance: f64,
    /// The segmentation holding it (`null`: the case's own).
    #[serde(default)]
    pub file: Option<PathBuf>,
}

impl StructureSpec {
    /// `SEGMENT[:TOLERANCE]` (the command line's form): the tolerance after the last `:`
    /// when that parses as a number.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (segment, tolerance) = match s.rsplit_once(':') {
            Some((name, t)) if t.trim().parse::<f64>().is_ok() => (name.trim(), t.trim().parse::<f64>().unwrap_or(DEFAULT_STRUCTURE_TOLERANCE)),
            _ => (s.trim(), DEFAULT_STRUCTURE_TOLERANCE),
        };
        if segment.is_empty() {
            return Err(format!("'{s}': a structure needs a segment name (SEGMENT[:TOLERANCE])"));
        }
        if !(tolerance > 0.0 && tolerance < 1.0) {
            return Err(format!("'{s}': the tolerance {tolerance} must be in (0, 1)"));
        }
        Ok(Self { segment: segment.to_string(), tolerance, file: None })
    }
}

/// What `report.html` includes beyond the run itself.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReportConfig {
    /// A `safemargin validate` summary (`validate.json`) to show as the calibration evidence.
    pub calibration: Option<PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            seed: 1,
            grid: GridConfig::default(),
            surface: SurfaceConfig::default(),
            registration: RegistrationConfig::default(),
            ensemble: EnsembleConfig::default(),
            margin: MarginConfig::default(),
            structures: Vec::new(),
            report: ReportConfig::default(),
        }
    }
}

/// Named parameter sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Our defaults.
    Default,
    /// The paper's: Nr 25000, α 0.01, f_max 0.8, σ 1 mm, point-to-point ICP to 2 500
    /// randomly downsampled vertices, Euclidean-nearest tumor point, f of the whole shell
    /// (and a 30 mm working-grid padding, which its thicker margins need).
    Paper,
}

impl Config {
    pub fn preset(p: Preset) -> Self {
        let mut c = Config::default();
        if p == Preset::Paper {
            c.ensemble.n_registrations = 25_000;
            c.ensemble.noise_sd_mm = NoiseSd::Mm(1.0);
            c.ensemble.noise_sd_from_residuals = false;
            c.margin.alpha = 0.01;
            c.margin.f_max = 0.8;
            c.margin.nearest_rule = NearestRule::Euclidean;
            c.margin.transfer_base = TransferBase::Shell;
            c.registration.icp.metric = IcpMetric::PointToPoint;
            c.registration.target_points = TargetPoints::count(2500);
            // The paper's rules grow much thicker margins (see README): room for them.
            c.grid.roi_padding_mm = 30.0;
        }
        c
    }

    /// Parse YAML text (unknown keys are errors).
    pub fn from_yaml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        with_key_path(serde_yaml_ng::Deserializer::from_str(text)).map_err(|msg| ConfigError::File { path: path.to_path_buf(), msg })
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File { path: path.to_path_buf(), msg: e.to_string() })?;
        Self::from_yaml(&text, path)
    }

    pub fn to_yaml(&self) -> String {
        serde_yaml_ng::to_string(self).unwrap_or_default()
    }

    /// Check every field; the error names the field and the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (i, st) in self.structures.iter().enumerate() {
            if st.segment.trim().is_empty() {
                return Err(ConfigError::field(&format!("structures[{i}].segment"), "\"\"", "must name a segment"));
            }
            if !(st.tolerance > 0.0 && st.tolerance < 1.0) {
                return Err(ConfigError::field(&format!("structures[{i}].tolerance"), st.tolerance, "must be in (0, 1)"));
            }
        }
        if let Some(p) = &self.report.calibration {
            if !p.is_file() {
                return Err(ConfigError::field("report.calibration", p.display(), "no such file (a `safemargin validate` validate.json)"));
            }
        }
        let g = &self.grid;
        if !(g.spacing_mm >= 0.05 && g.spacing_mm <= 5.0) {
            return Err(ConfigError::field("grid.spacing_mm", g.spacing_mm, "must be in [0.05, 5] mm"));
        }
        if !(g.roi_padding_mm > 0.0 && g.roi_padding_mm <= 100.0) {
            return Err(ConfigError::field("grid.roi_padding_mm", g.roi_padding_mm, "must be in (0, 100] mm"));
        }
        let m = &self.margin;
        if !(m.alpha > 0.0 && m.alpha < 1.0) {
            return Err(ConfigError::field("margin.alpha", m.alpha, "the risk tolerance must be in (0, 1)"));
        }
        if !(m.f_max > 0.0 && m.f_max <= 1.0) {
            return Err(ConfigError::field("margin.f_max", m.f_max, "must be in (0, 1]"));
        }
        if m.max_iterations == 0 {
            return Err(ConfigError::field("margin.max_iterations", 0, "must be at least 1"));
        }
        let e = &self.ensemble;
        if e.n_registrations == 0 || e.n_registrations > 1_000_000 {
            return Err(ConfigError::field("ensemble.n_registrations", e.n_registrations, "Nr must be in [1, 1000000]"));
        }
        check_members_for_alpha(m.alpha, e.n_registrations)?;
        match e.noise_sd_mm {
            NoiseSd::Mm(v) if !(0.0..=20.0).contains(&v) => return Err(ConfigError::field("ensemble.noise_sd_mm", v, "must be `auto` or in [0, 20] mm")),
            NoiseSd::Auto if !e.noise_sd_from_residuals => {
                return Err(ConfigError::field("ensemble.noise_sd_from_residuals", false, "needs a number for ensemble.noise_sd_mm (with `auto` σ comes from the residuals)"))
            }
            _ => {}
        }
        let es = &e.error_sources;
        for (name, v) in [
            ("ensemble.error_sources.tool_offset_sd_mm", es.tool_offset_sd_mm),
            ("ensemble.error_sources.segmentation_offset_sd_mm", es.segmentation_offset_sd_mm),
            ("ensemble.error_sources.deformation_sd_mm", es.deformation_sd_mm),
        ] {
            if !(0.0..=10.0).contains(&v) {
                return Err(ConfigError::field(name, v, "must be in [0, 10] mm"));
            }
        }
        if !(es.deformation_length_mm >= 2.0 && es.deformation_length_mm <= 500.0) {
            return Err(ConfigError::field("ensemble.error_sources.deformation_length_mm", es.deformation_length_mm, "must be in [2, 500] mm"));
        }
        for a in 0..3 {
            if !(e.perturb_rotation_deg[a] >= 0.0 && e.perturb_rotation_deg[a] <= 45.0) {
                return Err(ConfigError::field("ensemble.perturb_rotation_deg", format!("{:?}", e.perturb_rotation_deg), "each must be in [0, 45] deg"));
            }
            if !(e.perturb_translation_mm[a] >= 0.0 && e.perturb_translation_mm[a] <= 50.0) {
                return Err(ConfigError::field("ensemble.perturb_translation_mm", format!("{:?}", e.perturb_translation_mm), "each must be in [0, 50] mm"));
            }
        }
        if !(e.wrong_fit_factor > 1.0 && e.wrong_fit_factor.is_finite()) {
            return Err(ConfigError::field("ensemble.wrong_fit_factor", e.wrong_fit_factor, "must be > 1"));
        }
        let icp = &self.registration.icp;
        if icp.max_iterations == 0 || icp.max_iterations > 10_000 {
            return Err(ConfigError::field("registration.icp.max_iterations", icp.max_iterations, "must be in [1, 10000]"));
        }
        if !(icp.tol_rotation_rad > 0.0 && icp.tol_translation_mm > 0.0 && icp.tol_rmse_relative.is_none_or(|t| t >= 0.0 && t.is_finite())) {
            return Err(ConfigError::field("registration.icp.tol_*", format!("{} rad, {} mm, relative {:?}", icp.tol_rotation_rad, icp.tol_translation_mm, icp.tol_rmse_relative), "tolerances must be positive"));
        }
        if let Some(d) = icp.max_correspondence_mm {
            if !(d > 0.0) {
                return Err(ConfigError::field("registration.icp.max_correspondence_mm", d, "must be positive"));
            }
        }
        if let Some(tau) = icp.surface_offset_prior_mm {
            if !(tau > 0.0 && tau <= 20.0) {
                return Err(ConfigError::field("registration.icp.surface_offset_prior_mm", tau, "must be in (0, 20] mm, or null"));
            }
            if icp.metric != IcpMetric::PointToPlane {
                return Err(ConfigError::field("registration.icp.surface_offset_prior_mm", tau, "needs metric: point_to_plane (a point-to-point fit has no normals to offset along)"));
            }
        }
        if let Some(tau) = icp.tool_offset_prior_mm {
            if !(tau > 0.0 && tau <= 20.0) {
                return Err(ConfigError::field("registration.icp.tool_offset_prior_mm", tau, "must be in (0, 20] mm, or null"));
            }
            if icp.metric != IcpMetric::PointToPlane {
                return Err(ConfigError::field("registration.icp.tool_offset_prior_mm", tau, "needs metric: point_to_plane"));
            }
        }
        let tp = self.registration.target_points;
        if tp.count.is_some() && tp.fraction.is_some() {
            return Err(ConfigError::field("registration.target_points", format!("{tp:?}"), "give count or fraction, not both"));
        }
        if let Some(n) = tp.count.filter(|&n| n < 10) {
            return Err(ConfigError::field("registration.target_points.count", n, "must be at least 10"));
        }
        if let Some(x) = tp.fraction.filter(|&x| !(x > 0.0 && x <= 1.0)) {
            return Err(ConfigError::field("registration.target_points.fraction", x, "must be in (0, 1]"));
        }
        if let Some(h) = self.registration.ensemble_grid_mm {
            if !(0.1..=5.0).contains(&h) {
                return Err(ConfigError::field("registration.ensemble_grid_mm", h, "must be in [0.1, 5] mm (or null)"));
            }
        }
        let n = &self.registration.nominal;
        if n.min_points < 6 {
            return Err(ConfigError::field("registration.nominal.min_points", n.min_points, "must be at least 6"));
        }
        if !(n.max_fit_rmse_mm > 0.0) {
            return Err(ConfigError::field("registration.nominal.max_fit_rmse_mm", n.max_fit_rmse_mm, "must be positive"));
        }
        if let Err(msg) = n.validate() {
            return Err(ConfigError::field("registration.nominal", format!("{n:?}"), msg));
        }
        if let Err(msg) = self.registration.global_search.validate() {
            return Err(ConfigError::field("registration.global_search", format!("{:?}", self.registration.global_search), msg));
        }
        if let Err(msg) = self.registration.model_check.validate() {
            return Err(ConfigError::field("registration.model_check", format!("{:?}", self.registration.model_check), msg));
        }
        if !(self.surface.smoothing_iterations <= 200) {
            return Err(ConfigError::field("surface.smoothing_iterations", self.surface.smoothing_iterations, "must be at most 200"));
        }
        Ok(())
    }
}


/// Deserialise with the key path of the first error in its message (`margin.alpha: invalid
/// type …`), also from a merged [`serde_yaml_ng::Value`], whose own errors name no key.
pub fn with_key_path<'de, T: serde::Deserialize<'de>, D: serde::Deserializer<'de>>(de: D) -> Result<T, String>
where
    D::Error: std::fmt::Display,
{
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        if path == "." || path.is_empty() {
            e.inner().to_string()
        } else {
            format!("{path}: {}", e.inner())
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip_through_yaml() {
        let c = Config::default();
        c.validate().unwrap();
        let back = Config::from_yaml(&c.to_yaml(), Path::new("x.yaml")).unwrap();
        assert_eq!(back, c);
        let p = Config::preset(Preset::Paper);
        p.validate().unwrap();
        assert_eq!(p.ensemble.n_registrations, 25_000);
    }

    #[test]
    fn partial_yaml_keeps_defaults_and_unknown_keys_fail() {
        let c = Config::from_yaml("margin:\n  alpha: 0.05\nensemble:\n  n_registrations: 300\n", Path::new("a.yaml")).unwrap();
        assert_eq!(c.margin.alpha, 0.05);
        assert_eq!(c.ensemble.n_registrations, 300);
        assert_eq!(c.grid, GridConfig::default());
        let e = Config::from_yaml("margin:\n  alpah: 0.05\n", Path::new("b.yaml")).unwrap_err().to_string();
        assert!(e.contains("alpah") && e.contains("b.yaml"), "{e}");
        let c = Config::from_yaml("registration:\n  target_points: {count: 2500}\n", Path::new("c.yaml")).unwrap();
        assert_eq!(c.registration.target_points, TargetPoints::count(2500));
    }

    #[test]
    fn sigma_comes_from_the_residuals_with_the_configured_value_as_a_floor() {
        let mut e = EnsembleConfig::default();
        assert_eq!(e.noise_sd_mm, NoiseSd::Auto);
        // 553 residuals of RMSE 1.0 mm: σ̂ = √(553/547) = 1.0055 mm.
        let n = e.noise(1.0, 553);
        assert!((n.estimated_mm - (553.0f64 / 547.0).sqrt()).abs() < 1e-12);
        assert_eq!((n.used_mm, n.from_residuals, n.configured_mm), (n.estimated_mm, true, None));
        e.noise_sd_mm = NoiseSd::Mm(0.5);
        let n = e.noise(1.0, 553);
        assert_eq!((n.used_mm, n.from_residuals), (n.estimated_mm, true));
        assert!(n.disagrees());
        e.noise_sd_mm = NoiseSd::Mm(2.0);
        assert_eq!(e.noise(1.0, 553).used_mm, 2.0, "a configured σ above the estimate is kept");
        e.noise_sd_from_residuals = false;
        e.noise_sd_mm = NoiseSd::Mm(0.5);
        assert_eq!(e.noise(1.0, 553).used_mm, 0.5);
        // YAML: `auto` or a number; anything else names the key.
        let c = Config::from_yaml("ensemble:\n  noise_sd_mm: 0.7\n", Path::new("n.yaml")).unwrap();
        assert_eq!(c.ensemble.noise_sd_mm, NoiseSd::Mm(0.7));
        let c = Config::from_yaml("ensemble:\n  noise_sd_mm: auto\n", Path::new("n.yaml")).unwrap();
        assert_eq!(c.ensemble.noise_sd_mm, NoiseSd::Auto);
        let err = Config::from_yaml("ensemble:\n  noise_sd_mm: big\n", Path::new("n.yaml")).unwrap_err().to_string();
        assert!(err.contains("noise_sd_mm") && err.contains("auto"), "{err}");
        let mut c = Config::default();
        c.ensemble.noise_sd_from_residuals = false;
        assert!(c.validate().unwrap_err().to_string().contains("noise_sd_from_residuals"));
    }

    #[test]
    fn invalid_values_name_the_field() {
        let mut c = Config::default();
        c.margin.alpha = 1.5;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("margin.alpha") && e.contains("1.5"), "{e}");
        let mut c = Config::default();
        c.ensemble.n_registrations = 0;
        assert!(c.validate().unwrap_err().to_string().contains("ensemble.n_registrations"));
        for (sd, length, key) in [(-0.5, 20.0, "deformation_sd_mm"), (f64::NAN, 20.0, "deformation_sd_mm"), (1.0, 0.5, "deformation_length_mm"), (1.0, f64::INFINITY, "deformation_length_mm")] {
            let mut c = Config::default();
            (c.ensemble.error_sources.deformation_sd_mm, c.ensemble.error_sources.deformation_length_mm) = (sd, length);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(&format!("ensemble.error_sources.{key}")), "{e}");
        }
        // Off by default; on, it is the prior as given.
        assert_eq!(Config::default().ensemble.error_sources.deformation(), None);
        let mut c = Config::default();
        c.ensemble.error_sources.deformation_sd_mm = 1.2;
        c.validate().unwrap();
        assert_eq!(c.ensemble.error_sources.deformation(), Some(crate::margin::deform::Deformation { sd_mm: 1.2, length_mm: 20.0 }));
    }
}

#[cfg(test)]
mod file_tests {
    use super::*;

    #[test]
    fn shipped_config_files_parse_and_advanced_equals_the_defaults() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        let adv = Config::load(&dir.join("advanced.yaml")).unwrap();
        assert_eq!(adv, Config::default(), "config/advanced.yaml must list the defaults");
        let d = Config::load(&dir.join("default.yaml")).unwrap();
        d.validate().unwrap();
        // The dVRK error budget: valid, and it sets what it says (the priors the swab cannot
        // show), nothing else.
        let b = Config::load(&dir.join("dvrk.yaml")).unwrap();
        b.validate().unwrap();
        let e = &b.ensemble.error_sources;
        assert_eq!((e.tool_offset_sd_mm, e.segmentation_offset_sd_mm, b.registration.nominal.noise_prior_mm), (1.9, 1.0, [0.0, 4.5]));
        let mut rest = b.clone();
        rest.ensemble.error_sources = Config::default().ensemble.error_sources;
        rest.registration.nominal.noise_prior_mm = Config::default().registration.nominal.noise_prior_mm;
        assert_eq!(rest, Config::default());
        // Table II's paper rows: the rival check relaxed, nothing else.
        let r = Config::load(&dir.join("no_rival_refusal.yaml")).unwrap();
        r.validate().unwrap();
        assert_eq!(r.registration.nominal.rival_probability, 0.999);
        let mut rest = r.clone();
        rest.registration.nominal.rival_probability = Config::default().registration.nominal.rival_probability;
        assert_eq!(rest, Config::default());
    }
}
