//! Typed errors: one enum per area, wrapped by the crate [`Error`]. Every variant says what
//! was wrong and where (file, field, value).

use std::path::PathBuf;

/// Errors reading or writing voxel volumes (NRRD, .seg.nrrd, NIfTI).
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a NRRD file (missing 'NRRD000x' magic line)")]
    NotNrrd { path: PathBuf },
    #[error("{path}: header field '{field}': {msg}")]
    Header { path: PathBuf, field: String, msg: String },
    #[error("{path}: payload: {msg}")]
    Payload { path: PathBuf, msg: String },
    #[error("{path}: NIfTI: {msg}")]
    Nifti { path: PathBuf, msg: String },
    #[error("{path}: no segment named or labelled '{wanted}' (available: {available})")]
    MissingSegment { path: PathBuf, wanted: String, available: String },
    #[error("{what} is empty (no voxel with label {label}) in {path}")]
    EmptySegment { path: PathBuf, what: String, label: u32 },
    #[error("{path}: unsupported file type (expected .seg.nrrd, .nrrd, .nii or .nii.gz)")]
    UnknownFormat { path: PathBuf },
    #[error("{0}")]
    Geometry(String),
}

/// Errors reading inputs other than volumes (swab CSV, transforms, STL).
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {msg}")]
    Parse { path: PathBuf, line: usize, msg: String },
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

/// Registration failures.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    #[error("too few swab points: {got} (need at least {need})")]
    TooFewPoints { got: usize, need: usize },
    #[error("the swab does not fit the kidney surface: best RMSE {rmse_mm:.2} mm over {starts} starts exceeds the limit {limit_mm:.2} mm (check the initial registration guess and that the swab was taken on this kidney)")]
    NoFit { rmse_mm: f64, limit_mm: f64, starts: usize },
    #[error("the swab's residuals are larger than the tool's noise can explain: σ̂ = {estimated_mm:.2} mm over {points} points, above the noise prior's {:.2} mm (registration.nominal.noise_prior_mm). The registration may have converged to a wrong pose, or the organ moved or deformed since the CT: check the initial guess and swab again, with more points spread over the exposed surface", prior_mm[1])]
    ImplausibleNoise { estimated_mm: f64, prior_mm: [f64; 2], points: usize },
    #[error("the swab does not determine the pose: {minima} distinct fits among {starts} starts; two of them {distance_mm:.1} mm apart at the tumor, {how}, explain it almost equally well (RMSE {rmse_best_mm:.2} and {rmse_rival_mm:.2} mm: noise alone makes the truth look the worse fit with probability {probability:.1e}). Swab more of the surface, spread wider and nearer the tumor, and register again")]
    RivalMinima { distance_mm: f64, rmse_best_mm: f64, rmse_rival_mm: f64, probability: f64, minima: usize, starts: usize, how: &'static str },
    #[error("{NOT_A_GUARANTEE_TITLE}: {summary}. Planning was refused (registration.model_check.on_inconsistent: refuse). Check the tool-tip calibration and the segmentation, swab again, or set on_inconsistent: warn to plan with the warning", NOT_A_GUARANTEE_TITLE = "the swab is not explained by the error model")]
    InconsistentModel { summary: String },
    #[error("target surface has no points")]
    EmptyTarget,
    #[error("ICP diverged (non-finite transform)")]
    Diverged,
    #[error("the ensemble was cancelled")]
    Cancelled,
    #[error("{0}")]
    Invalid(String),
}

/// Margin-growth failures.
#[derive(Debug, thiserror::Error)]
pub enum MarginError {
    #[error("the tumor touches the image edge ({axis} axis, index {index}); the margin could extend outside the image: pad the segmentation")]
    TumorAtEdge { axis: char, index: usize },
    #[error("the margin reached the edge of the region of interest after {iterations} iterations (risk still {risk:.4}); increase roi_padding_mm (now {padding_mm} mm)")]
    RoiExhausted { iterations: usize, risk: f64, padding_mm: f64 },
    #[error("the margin reached the edge of the region of interest ({padding_mm} mm around the tumor) after {iterations} iterations (risk still {risk:.4}) because the registration is too uncertain at the tumor: the ensemble's error there is {error_rms_mm:.1} mm RMS, up to {error_max_mm:.1} mm. The swab does not pin the pose down near the tumor: swab more of the surface, nearer the tumor, and register again")]
    UncertainRegistration { iterations: usize, risk: f64, padding_mm: f64, error_rms_mm: f64, error_max_mm: f64 },
    #[error("margin growth did not reach the tolerance after {iterations} iterations (risk {risk:.4} > {alpha})")]
    NoConvergence { iterations: usize, risk: f64, alpha: f64 },
    #[error("the margin growth was cancelled after {iterations} iterations")]
    Cancelled { iterations: usize },
    #[error("the registration is too uncertain at the tumor for a margin here: the ensemble's error there is {error_rms_mm:.1} mm RMS (at most {limit_mm:.1} mm); swab more of the surface, nearer the tumor")]
    TooUncertain { error_rms_mm: f64, limit_mm: f64 },
    #[error("{0}")]
    Invalid(String),
}

/// Configuration errors: the field and the value at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config {path}: {msg}")]
    File { path: PathBuf, msg: String },
    #[error("config field '{field}' = {value}: {msg}")]
    Field { field: String, value: String, msg: String },
}

/// Output errors.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: cannot write: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {msg}")]
    Other { path: PathBuf, msg: String },
}

/// Bag (rosbag2 MCAP) errors.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: MCAP: {msg}")]
    Mcap { path: PathBuf, msg: String },
    #[error("{path}: metadata.yaml: {msg}")]
    Metadata { path: PathBuf, msg: String },
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

/// The crate error.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Volume(#[from] VolumeError),
    #[error(transparent)]
    Input(#[from] InputError),
    #[error(transparent)]
    Registration(#[from] RegistrationError),
    #[error(transparent)]
    Margin(#[from] MarginError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Bag(#[from] BagError),
    /// The caller asked to stop ([`crate::pipeline::Progress::cancelled`]).
    #[error("cancelled")]
    Cancelled,
}

impl Error {
    /// Whether the computation stopped because it was asked to (at any stage).
    pub fn is_cancelled(&self) -> bool {
        matches!(self, Error::Cancelled | Error::Registration(RegistrationError::Cancelled) | Error::Margin(MarginError::Cancelled { .. }))
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl ConfigError {
    pub fn field(field: &str, value: impl std::fmt::Display, msg: impl Into<String>) -> Self {
        ConfigError::Field { field: field.to_string(), value: value.to_string(), msg: msg.into() }
    }
}

impl OutputError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        OutputError::Io { path: path.into(), source }
    }
}
