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
}

impl Default for GridConfig {
    fn default() -> Self {
        Self { spacing_mm: 0.4, roi_padding_mm: 15.0 }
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
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self { icp: IcpOptions::default(), nominal: NominalOptions::default(), target_points: TargetPoints::ALL, ensemble_grid_mm: Some(1.0), ensemble_grid_calibration: 250 }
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
    pub ensemble: EnsembleOptions,
    pub margin: MarginConfig,
    pub report: ReportConfig,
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
            ensemble: EnsembleOptions::default(),
            margin: MarginConfig::default(),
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
            c.ensemble.noise_sd_mm = 1.0;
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
        serde_yaml_ng::from_str(text).map_err(|e| ConfigError::File { path: path.to_path_buf(), msg: e.to_string() })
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
        if !(e.noise_sd_mm >= 0.0 && e.noise_sd_mm <= 20.0) {
            return Err(ConfigError::field("ensemble.noise_sd_mm", e.noise_sd_mm, "must be in [0, 20] mm"));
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
        if !(self.surface.smoothing_iterations <= 200) {
            return Err(ConfigError::field("surface.smoothing_iterations", self.surface.smoothing_iterations, "must be at most 200"));
        }
        Ok(())
    }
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
    fn invalid_values_name_the_field() {
        let mut c = Config::default();
        c.margin.alpha = 1.5;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("margin.alpha") && e.contains("1.5"), "{e}");
        let mut c = Config::default();
        c.ensemble.n_registrations = 0;
        assert!(c.validate().unwrap_err().to_string().contains("ensemble.n_registrations"));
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
    }
}
