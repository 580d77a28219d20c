//! The `safemargin` commands as library functions; the binary (`src/bin/safemargin.rs`) is
//! a thin shell over them: it parses the arguments, starts logging, calls one function here
//! and prints what it returns ([`text`]).
//! * the configuration every planning command builds: preset, file, then the command line's
//!   [`Overrides`] ([`configure`]);
//! * `demo`, `plan`, `phantom`, `check` ([`check_methods`]), `validate` ([`validate`]);
//! * the terminal's progress bars ([`progress`]) and the log filter.

pub mod progress;
pub mod text;

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::config::{Config, Methods, NoiseSd, Preset};
use crate::error::{ConfigError, Error, InputError, Result};
use crate::margin::grow::risk_of_margin;
use crate::margin::risk::{upper_bound_95, Criterion};
use crate::margin::{NearestRule, Roi};
use crate::mesh::io as mesh_io;
use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::{Case, Plan, PlanResult, Progress, RegistrationSummary, Timings};
use crate::registration::io::{read_transform, write_swab, write_transform};
use crate::registration::{Ensemble, IcpMetric};
use crate::report::{comparison_table, write_run, MarginMetrics, OutputDir};
use crate::validate::{DirPolicy, Shard, SliceRun, ValidateOptions, ValidateReport};
use crate::volume::seg::{write_seg_nrrd, SegmentOut, SegmentSelector, Segmentation};

/// Build the configuration: preset, then the YAML file's keys on top, validated later.
pub fn load_config(preset: Preset, file: Option<&Path>) -> std::result::Result<Config, ConfigError> {
    let base = Config::preset(preset);
    let Some(path) = file else { return Ok(base) };
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File { path: path.to_path_buf(), msg: e.to_string() })?;
    let ferr = |msg: String| ConfigError::File { path: path.to_path_buf(), msg };
    let mut merged = serde_yaml_ng::to_value(&base).map_err(|e| ferr(e.to_string()))?;
    let over: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).map_err(|e| ferr(e.to_string()))?;
    if !over.is_null() {
        merge_yaml(&mut merged, over);
    }
    crate::config::with_key_path(merged).map_err(ferr)
}

/// What the command line sets over the configuration file (`demo`, `plan`, `validate`,
/// `bench`): each `Some` (or `true`) replaces the configured value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub seed: Option<u64>,
    pub n_registrations: Option<usize>,
    pub alpha: Option<f64>,
    /// The configured tool-tip noise σ (mm).
    pub sigma_mm: Option<f64>,
    /// Use σ as given instead of estimating it from the residuals.
    pub sigma_as_given: bool,
    pub spacing_mm: Option<f64>,
    pub metric: Option<IcpMetric>,
    pub nearest_rule: Option<NearestRule>,
    pub methods: Option<Methods>,
    /// Stop growing on the risk estimate instead of its one-sided 95 % upper bound.
    pub stop_on_estimate: bool,
    pub criterion: Option<Criterion>,
    pub exclude_wrong_fits: bool,
    pub bootstrap: bool,
    /// A `validate.json` to show in report.html.
    pub calibration: Option<PathBuf>,
}

impl Overrides {
    /// Set what was given on `c` (unchecked: [`configure`] validates).
    pub fn apply(&self, c: &mut Config) {
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = self.n_registrations {
            c.ensemble.n_registrations = v;
        }
        if let Some(v) = self.alpha {
            c.margin.alpha = v;
        }
        if let Some(v) = self.sigma_mm {
            c.ensemble.noise_sd_mm = NoiseSd::Mm(v);
        }
        if self.sigma_as_given {
            c.ensemble.noise_sd_from_residuals = false;
        }
        if let Some(v) = self.spacing_mm {
            c.grid.spacing_mm = v;
        }
        if let Some(m) = self.metric {
            c.registration.icp.metric = m;
        }
        if let Some(r) = self.nearest_rule {
            c.margin.nearest_rule = r;
        }
        if let Some(m) = self.methods {
            c.margin.methods = m;
        }
        if self.stop_on_estimate {
            c.margin.stop_on_upper_bound = false;
        }
        if let Some(k) = self.criterion {
            c.margin.criterion = k;
        }
        c.margin.exclude_wrong_fits |= self.exclude_wrong_fits;
        c.ensemble.bootstrap |= self.bootstrap;
        if let Some(p) = &self.calibration {
            c.report.calibration = Some(p.clone());
        }
    }
}

/// The checked configuration of a command: `preset`, the YAML `file`'s keys on top, then the
/// command line's `overrides`, validated.
pub fn configure(preset: Preset, file: Option<&Path>, overrides: &Overrides) -> std::result::Result<Config, ConfigError> {
    let mut c = load_config(preset, file)?;
    overrides.apply(&mut c);
    c.validate()?;
    Ok(c)
}

/// Merge `over` into `base`: mappings key by key (recursively), anything else replaced.
pub fn merge_yaml(base: &mut serde_yaml_ng::Value, over: serde_yaml_ng::Value) {
    use serde_yaml_ng::Value;
    match (base, over) {
        (Value::Mapping(b), Value::Mapping(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge_yaml(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// What a planning run reports on stdout (`--json`).
#[derive(Debug, Serialize)]
pub struct RunSummary {
    pub out_dir: PathBuf,
    pub alpha: f64,
    pub registration: RegistrationSummary,
    pub timings: Timings,
    pub margins: Vec<MarginMetrics>,
    /// Every structure at risk under every margin.
    pub structures: Vec<crate::report::StructureMetrics>,
    pub notes: Vec<String>,
    pub files: Vec<String>,
    #[serde(skip)]
    pub table: String,
}

fn finish(plan: &Plan, result: PlanResult, out: &Path, overwrite: bool, command: &str) -> Result<RunSummary> {
    let dir = OutputDir::create(out, overwrite)?;
    let out = write_run(&dir, &plan.case, &result, &plan.config, command)?;
    let out_dir = dir.commit()?;
    Ok(RunSummary {
        out_dir,
        alpha: plan.config.margin.alpha,
        table: comparison_table(&out.metrics, plan.config.margin.alpha) + &crate::report::structure_table(&out.structures),
        notes: out.notes,
        registration: result.registration,
        timings: result.timings,
        margins: out.metrics,
        structures: out.structures,
        files: out.files,
    })
}

/// The built-in phantom end to end: procedural kidney with a 25 mm tumor, a simulated
/// 553-point swab over half the exposed surface, registration, ensemble, both margins.
///
/// `case_seed` makes the phantom and its swab; `config.seed` the ensemble, so two runs with
/// the same case seed and different seeds give independent ensembles of the same case.
pub fn demo(config: Config, case_seed: u64, out: &Path, overwrite: bool, progress: &dyn Progress, command: &str) -> Result<RunSummary> {
    config.validate()?;
    let placement = TumorPlacement::default();
    let mut case = Case::phantom(&placement, case_seed, config.surface.smoothing_iterations)?;
    case.set_structures(&config.structures, None)?;
    let swab = simulate_swab(&case.surface, &SwabOptions::default(), case_seed)?;
    let plan = Plan { case, swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config, truth: Some(swab.robot_from_image.inverse()) };
    // Validate output location before the expensive part.
    drop(OutputDir::create(out, overwrite)?);
    let result = plan.run(progress)?;
    finish(&plan, result, out, overwrite, command)
}

/// Inputs of `plan`.
pub struct PlanInputs<'a> {
    pub segmentation: &'a Path,
    pub kidney_segment: SegmentSelector,
    pub tumor_file: Option<&'a Path>,
    pub tumor_segment: SegmentSelector,
    pub surface_stl: Option<&'a Path>,
    pub swab_csv: &'a Path,
    pub guess: &'a Path,
    pub truth: Option<&'a Path>,
}

pub fn plan(inputs: &PlanInputs, config: Config, out: &Path, overwrite: bool, progress: &dyn Progress, command: &str) -> Result<RunSummary> {
    config.validate()?;
    let read = crate::registration::io::read_swab(inputs.swab_csv)?;
    let axes = read.tool_axes();
    let swab = read.points;
    if swab.len() < config.registration.nominal.min_points {
        return Err(crate::error::RegistrationError::TooFewPoints { got: swab.len(), need: config.registration.nominal.min_points }.into());
    }
    let guess = read_transform(inputs.guess)?;
    let truth = inputs.truth.map(read_transform).transpose()?;
    drop(OutputDir::create(out, overwrite)?);
    let mut case = Case::from_files(inputs.segmentation, &inputs.kidney_segment, inputs.tumor_file, &inputs.tumor_segment, inputs.surface_stl, config.surface.smoothing_iterations)?;
    case.set_structures(&config.structures, Some(inputs.segmentation))?;
    let plan = Plan { case, swab_robot: swab, swab_axes: axes, guess, config, truth };
    let result = plan.run(progress)?;
    finish(&plan, result, out, overwrite, command)
}

/// Inputs of `phantom`.
pub struct PhantomInputs<'a> {
    /// Implant into this kidney segmentation instead of generating one.
    pub kidney_from: Option<(&'a Path, SegmentSelector)>,
    pub placement: TumorPlacement,
    pub swab: SwabOptions,
    pub seed: u64,
    pub smoothing: usize,
}

#[derive(Debug, Serialize)]
pub struct PhantomSummary {
    pub out_dir: PathBuf,
    pub files: Vec<String>,
    pub tumor_volume_cm3: f64,
    pub swab_points: usize,
    pub patch_area_mm2: f64,
    pub exposed_area_mm2: f64,
}

/// Generate a case: `phantom.seg.nrrd` (kidney, tumor and, for the procedural kidney, its
/// collecting system), `swab.csv` (robot mm),
/// `initial_guess.json` and `ground_truth.json` (`image_from_robot`).
pub fn phantom(inputs: &PhantomInputs, out: &Path, overwrite: bool) -> Result<PhantomSummary> {
    let (kidney, tumor, collecting_system) = match &inputs.kidney_from {
        None => {
            let c = crate::phantom::procedural_kidney(&inputs.placement, inputs.seed)?;
            (c.kidney, c.tumor, Some(c.collecting_system))
        }
        Some((path, sel)) => {
            let seg = Segmentation::load(path)?;
            let k = seg.mask(sel)?;
            let (t, _) = crate::phantom::implant_tumor(&k, &inputs.placement, inputs.seed)?;
            (k, t, None)
        }
    };
    crate::pipeline::check_tumor_not_at_edge(&tumor)?;
    let kidney_only: Vec<u8> = kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| k & (t ^ 1)).collect();
    let organ = crate::volume::Mask { geometry: kidney.geometry.clone(), data: kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| k | t).collect() };
    let surface = crate::mesh::extract_surface(&organ, inputs.smoothing);
    let swab = simulate_swab(&surface, &inputs.swab, inputs.seed)?;
    let dir = OutputDir::create(out, overwrite)?;
    write_seg_nrrd(
        &dir.path("phantom.seg.nrrd"),
        &kidney.geometry,
        &[SegmentOut { name: "kidney", color: [0.85, 0.55, 0.45], mask: &kidney_only }, SegmentOut { name: "tumor", color: [0.9, 0.15, 0.15], mask: &tumor.data }]
            .into_iter()
            .chain(collecting_system.as_ref().map(|c| SegmentOut { name: crate::pipeline::COLLECTING_SYSTEM, color: [0.95, 0.85, 0.25], mask: &c.data }))
            .collect::<Vec<_>>(),
    )?;
    write_swab(&dir.path("swab.csv"), &crate::registration::io::Swab::with_axes(swab.points_robot.clone(), &swab.tool_axes_robot))?;
    write_transform(&dir.path("initial_guess.json"), &swab.initial_guess, "image_from_robot")?;
    write_transform(&dir.path("ground_truth.json"), &swab.robot_from_image.inverse(), "image_from_robot")?;
    mesh_io::write_stl(&dir.path("kidney_surface.stl"), &surface)?;
    let files = ["phantom.seg.nrrd", "swab.csv", "initial_guess.json", "ground_truth.json", "kidney_surface.stl"].map(String::from).to_vec();
    let out_dir = dir.commit()?;
    Ok(PhantomSummary {
        out_dir,
        files,
        tumor_volume_cm3: tumor.volume_mm3() / 1000.0,
        swab_points: swab.points_robot.len(),
        patch_area_mm2: swab.patch_area_mm2,
        exposed_area_mm2: swab.exposed_area_mm2,
    })
}

#[derive(Debug, Serialize)]
pub struct CheckSummary {
    pub run_dir: PathBuf,
    pub segment: String,
    pub ensemble: PathBuf,
    pub members: usize,
    pub hits: usize,
    pub risk: f64,
    pub risk_upper_95: f64,
    pub criterion: Criterion,
    pub alpha: Option<f64>,
    /// The deformation prior the run was planned with, under which it is scored too.
    pub deformation: Option<crate::margin::deform::Deformation>,
}

/// Seed of the deformation fields `check` draws (independent of any plan's: a plan draws from
/// its own seed).
pub const CHECK_DEFORMATION_SEED: u64 = 0x0063_6865_636b;

/// The risk of an existing margin (`<run>/margin.seg.nrrd`, segment `segment`) under another
/// ensemble (`ensemble.csv` format).
/// Scored by `criterion` (the physical surface criterion unless asked otherwise, whatever
/// the run was grown with).
pub fn check(run_dir: &Path, ensemble_csv: &Path, segment: &str, criterion: Criterion) -> Result<CheckSummary> {
    let seg_path = run_dir.join("margin.seg.nrrd");
    let seg = Segmentation::load(&seg_path)?;
    let mut tumor = seg.mask(&SegmentSelector::Name("tumor".into()))?;
    let mut margin = seg.mask(&SegmentSelector::Name(segment.into()))?;
    // The partial-volume band, when the plan had one: tumor for the risk, not grown margin
    // (the displayed margin includes it), as the plan scored it.
    if seg.segments.iter().any(|s| s.name == crate::report::BAND_SEGMENT) {
        let band = seg.mask(&SegmentSelector::Name(crate::report::BAND_SEGMENT.into()))?;
        for ((t, m), &b) in tumor.data.iter_mut().zip(margin.data.iter_mut()).zip(&band.data) {
            if b != 0 {
                *t = 1;
                *m = 0;
            }
        }
    }
    let g = tumor.geometry.clone();
    let sp = g.spacing_mm();
    let d = g.directions();
    let axis_aligned = (0..3).all(|r| (0..3).all(|c| r == c || d[(r, c)] == 0.0)) && (0..3).all(|a| d[(a, a)] > 0.0);
    if !axis_aligned || (sp[0] - sp[1]).abs() > 1e-9 || (sp[0] - sp[2]).abs() > 1e-9 {
        return Err(Error::Input(InputError::Invalid { path: seg_path, msg: "not a safemargin output (grid must be isotropic and LPS-aligned)".into() }));
    }
    let report: Option<serde_json::Value> = std::fs::read_to_string(run_dir.join("report.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let alpha = report.as_ref().and_then(|r| r.pointer("/config/margin/alpha")).and_then(|v| v.as_f64());
    let ens = Ensemble::read_csv(ensemble_csv)?;
    let mut model = crate::pipeline::risk_model(&ens, false, sp[0], false);
    // A plan grown with a deformation source is scored with one too: the run's prior, fields
    // of a seed of their own (not the plan's fields).
    let num = |p: &str| report.as_ref().and_then(|r| r.pointer(p)).and_then(|v| v.as_f64());
    let deformation = match (num("/config/ensemble/error_sources/deformation_sd_mm"), num("/config/ensemble/error_sources/deformation_length_mm")) {
        (Some(sd_mm), Some(length_mm)) if sd_mm > 0.0 && sd_mm.is_finite() && (2.0..=500.0).contains(&length_mm) => Some(crate::margin::deform::Deformation { sd_mm, length_mm }),
        _ => None,
    };
    if let Some(d) = &deformation {
        model = model.with_deformation(d, CHECK_DEFORMATION_SEED);
    }
    let roi = Roi::from_grid(g, tumor.data, vec![0; margin.data.len()], 0.0);
    let (hits, n) = risk_of_margin(&roi, &model, &margin.data, criterion)?;
    Ok(CheckSummary {
        run_dir: run_dir.to_path_buf(),
        segment: segment.into(),
        ensemble: ensemble_csv.to_path_buf(),
        members: n,
        hits,
        risk: hits as f64 / n as f64,
        risk_upper_95: upper_bound_95(hits, n),
        criterion,
        alpha,
        deformation,
    })
}

/// `check` of the margins `methods` names, the variable margin first.
pub fn check_methods(run_dir: &Path, ensemble_csv: &Path, methods: Methods, criterion: Criterion) -> Result<Vec<CheckSummary>> {
    let segments: &[&str] = match methods {
        Methods::Variable => &["margin"],
        Methods::Uniform => &["uniform margin"],
        Methods::Both => &["margin", "uniform margin"],
    };
    segments.iter().map(|seg| check(run_dir, ensemble_csv, seg, criterion)).collect()
}

/// `validate`'s options as the command line gives them: the full run (or the quick one), each
/// part replaced when given.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ValidateRequest {
    pub quick: bool,
    pub scenario: String,
    pub surgeries: Option<usize>,
    pub registrations: Option<usize>,
    /// Grow each α's margin from the first ⌈20/α⌉ members; the ensemble is then as large as
    /// the smallest α needs.
    pub nr_per_alpha: bool,
    pub alphas: Option<Vec<f64>>,
    pub out_of_sample: Option<usize>,
    pub swab_points: Option<usize>,
    pub coverage: Option<f64>,
    /// The real kidney segmentation of the scenarios on it (default: found through the data
    /// setting, [`crate::data`]).
    pub real_kidney: Option<PathBuf>,
}

impl ValidateRequest {
    pub fn options(&self) -> ValidateOptions {
        let mut o = if self.quick { ValidateOptions::quick() } else { ValidateOptions::full() };
        o.scenario = self.scenario.clone();
        o.surgeries = self.surgeries.unwrap_or(o.surgeries);
        o.n_registrations = self.registrations.unwrap_or(o.n_registrations);
        o.nr_per_alpha = self.nr_per_alpha;
        o.alphas = self.alphas.clone().unwrap_or(o.alphas);
        o.out_of_sample = self.out_of_sample.unwrap_or(o.out_of_sample);
        o.swab.n_points = self.swab_points.unwrap_or(o.swab.n_points);
        o.swab.coverage = self.coverage.unwrap_or(o.swab.coverage);
        o.real_kidney = self.real_kidney.clone();
        if self.nr_per_alpha {
            o.n_registrations = o.ensemble_size();
        }
        o
    }
}

/// Where `validate` writes when no `--out` is given (replaced, or resumed).
pub const VALIDATE_DIR: &str = "safemargin-validate";

/// A `validate` run: where it went, and the report when the run held every surgery (a
/// slice of a campaign has none: its slices are merged later).
pub struct ValidateRun {
    pub out: PathBuf,
    pub slice: SliceRun,
    pub report: Option<ValidateReport>,
}

/// `validate` into `out`: an explicit directory is resumed when it holds the same campaign's
/// journal (replaced with `overwrite`); the default [`VALIDATE_DIR`] is resumed or replaced.
/// `progress(done, total)` is told of every finished surgery.
pub fn validate(config: &Config, request: &ValidateRequest, shard: Option<Shard>, out: Option<PathBuf>, overwrite: bool, jobs: usize, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<ValidateRun> {
    let (out, policy) = match out {
        Some(o) if overwrite => (o, DirPolicy::Replace),
        Some(o) => (o, DirPolicy::Resume),
        None => (PathBuf::from(VALIDATE_DIR), DirPolicy::ResumeOrReplace),
    };
    let shard = shard.unwrap_or(Shard::WHOLE);
    let (slice, report) = crate::validate::run_in_dir(config, &request.options(), shard, &out, policy, jobs, progress)?;
    Ok(ValidateRun { out, slice, report })
}

/// The log filter: `SAFEMARGIN_LOG`, else `RUST_LOG`, else `default` (tracing's
/// `EnvFilter` syntax, e.g. `safemargin=debug`).
pub fn log_filter(default: impl AsRef<str>) -> tracing_subscriber::EnvFilter {
    tracing_subscriber::EnvFilter::try_from_env("SAFEMARGIN_LOG")
        .or_else(|_| tracing_subscriber::EnvFilter::try_from_env("RUST_LOG"))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default.as_ref()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nothing given changes nothing; each option lands on its own key; the result is checked.
    #[test]
    fn overrides_set_what_was_given_and_configure_checks_it() {
        let base = Config::preset(Preset::Default);
        let summary = tempfile::NamedTempFile::new().unwrap();
        assert_eq!(configure(Preset::Default, None, &Overrides::default()).unwrap(), base);
        let o = Overrides {
            seed: Some(7),
            n_registrations: Some(4000),
            alpha: Some(0.02),
            sigma_mm: Some(0.8),
            sigma_as_given: true,
            spacing_mm: Some(0.5),
            metric: Some(IcpMetric::PointToPoint),
            nearest_rule: Some(NearestRule::Euclidean),
            methods: Some(Methods::Variable),
            stop_on_estimate: true,
            criterion: Some(Criterion::Centre),
            exclude_wrong_fits: true,
            bootstrap: true,
            calibration: Some(summary.path().to_path_buf()),
        };
        let c = configure(Preset::Default, None, &o).unwrap();
        assert_eq!((c.seed, c.ensemble.n_registrations, c.margin.alpha, c.grid.spacing_mm), (7, 4000, 0.02, 0.5));
        assert_eq!(c.ensemble.noise_sd_mm, NoiseSd::Mm(0.8));
        assert!(!c.ensemble.noise_sd_from_residuals && !c.margin.stop_on_upper_bound && c.margin.exclude_wrong_fits && c.ensemble.bootstrap);
        assert_eq!((c.registration.icp.metric, c.margin.nearest_rule, c.margin.methods, c.margin.criterion), (IcpMetric::PointToPoint, NearestRule::Euclidean, Methods::Variable, Criterion::Centre));
        assert_eq!(c.report.calibration.as_deref(), Some(summary.path()));
        // Only the key given moves.
        let mut one = base.clone();
        Overrides { seed: Some(7), ..Overrides::default() }.apply(&mut one);
        assert_eq!(Config { seed: base.seed, ..one }, base);
        // α·Nr below 20 is refused by the check, with the key at fault.
        let e = configure(Preset::Default, None, &Overrides { alpha: Some(0.01), n_registrations: Some(1000), ..Overrides::default() }).unwrap_err();
        assert!(e.to_string().contains("ensemble.n_registrations"), "{e}");
    }

    /// The full run, the quick one, each part replaced, and ⌈20/α⌉ members for the smallest α.
    #[test]
    fn a_validate_request_gives_the_options_it_names() {
        let full = ValidateRequest { scenario: "nominal".into(), ..ValidateRequest::default() };
        assert_eq!(full.options(), ValidateOptions::full());
        let quick = ValidateRequest { quick: true, ..full.clone() };
        assert_eq!(quick.options(), ValidateOptions::quick());
        let o = ValidateRequest { scenario: "noise-x2".into(), surgeries: Some(12), alphas: Some(vec![0.1, 0.04]), swab_points: Some(300), coverage: Some(0.3), out_of_sample: Some(1), real_kidney: Some("k.seg.nrrd".into()), ..quick.clone() }.options();
        assert_eq!((o.scenario.as_str(), o.surgeries, o.alphas.as_slice(), o.swab.n_points, o.swab.coverage, o.out_of_sample), ("noise-x2", 12, &[0.1, 0.04][..], 300, 0.3, 1));
        assert_eq!(o.real_kidney.as_deref(), Some(Path::new("k.seg.nrrd")));
        assert_eq!(o.n_registrations, ValidateOptions::quick().n_registrations);
        let per_alpha = ValidateRequest { nr_per_alpha: true, alphas: Some(vec![0.1, 0.04]), ..quick }.options();
        assert!(per_alpha.nr_per_alpha);
        assert_eq!(per_alpha.n_registrations, 500);
    }
}

/// What `safemargin preview` wrote.
#[derive(Debug, serde::Serialize)]
pub struct PreviewSummary {
    pub command: String,
    pub case_seed: u64,
    pub every_points: usize,
    pub n_registrations: usize,
    pub alpha: f64,
    pub limit_mm: f64,
    pub steps: Vec<crate::report::PreviewStep>,
    pub out: PathBuf,
}

/// `safemargin preview`: the node's live preview replayed on the built-in phantom's traced
/// swab (the shipped bag's path), every `every` points: `preview.json` (each step's error at
/// the tumor, risk bound, volume and time), `preview.png` (the error against the swab points
/// beside an axial slice with every preview margin, the tumor and the collecting system) and
/// `preview-guidance.png` (where to swab next, after the first step).
#[allow(clippy::too_many_arguments)]
pub fn preview_replay(config: Config, case_seed: u64, every: usize, nr: usize, alpha: f64, out: &Path, overwrite: bool, command: &str) -> Result<PreviewSummary> {
    if every == 0 {
        return Err(crate::error::ConfigError::field("--every", every, "at least 1").into());
    }
    let config = crate::preview::preview_config(&config, alpha, nr, config.seed)?;
    let dir = OutputDir::create(out, overwrite)?;
    let mut case = Case::phantom(&TumorPlacement::default(), case_seed, config.surface.smoothing_iterations)?;
    let structures = vec![crate::config::StructureSpec { segment: crate::pipeline::COLLECTING_SYSTEM.into(), tolerance: crate::config::DEFAULT_STRUCTURE_TOLERANCE, file: None }];
    case.set_structures(&structures, None)?;
    let swab = crate::phantom::traced_swab(&case.surface, case_seed)?;
    let cache = crate::preview::PreviewCache::default();
    let n_all = swab.points_robot.len();
    let mut counts: Vec<usize> = (every..n_all).step_by(every).collect();
    counts.push(n_all);
    let mut steps = Vec::new();
    let mut margins: Vec<(usize, Vec<u8>)> = Vec::new();
    let mut roi_shown = None;
    let mut first_guidance = None;
    let limit_mm = crate::preview::PREVIEW_MAX_ERROR_OF_PADDING * config.grid.roi_padding_mm;
    for &n in &counts {
        let p = crate::preview::run(&case, crate::preview::SwabSoFar { points: &swab.points_robot[..n], axes: &swab.tool_axes_robot[..n] }, swab.initial_guess, &config, &cache, &())?;
        let step = match &p.of {
            crate::preview::PreviewOf::Refused { reason } => crate::report::PreviewStep { swab_points: n, margin: false, error_rms_at_tumor_mm: None, predicted_error_rms_mm: f64::NAN, stopped_at_error_rms_mm: None, refused: Some(reason.clone()), overall_risk_upper: None, margin_volume_cm3: None, compute_s: p.total_s },
            crate::preview::PreviewOf::SwabMore { guidance, error_rms_mm, .. } => {
                first_guidance.get_or_insert_with(|| guidance.clone());
                crate::report::PreviewStep { swab_points: n, margin: false, error_rms_at_tumor_mm: None, predicted_error_rms_mm: guidance.error_rms_mm, stopped_at_error_rms_mm: Some(*error_rms_mm), refused: None, overall_risk_upper: None, margin_volume_cm3: None, compute_s: p.total_s }
            }
            crate::preview::PreviewOf::Margin { result, metrics, .. } => {
                first_guidance.get_or_insert_with(|| result.guidance.clone());
                let shown = crate::displayed::margin_voxels(&result.roi, &result.margins[0].margin);
                margins.push((n, shown.iter().zip(&result.roi.tumor).map(|(&m, &t)| m | t).collect()));
                if roi_shown.is_none() {
                    roi_shown = Some((result.roi.geometry.clone(), result.roi.kidney.clone(), result.roi.segmented_tumor.clone()));
                }
                crate::report::PreviewStep {
                    swab_points: n,
                    margin: true,
                    error_rms_at_tumor_mm: Some(result.registration.error_rms_at_tumor_mm),
                    predicted_error_rms_mm: result.guidance.error_rms_mm,
                    stopped_at_error_rms_mm: None,
                    refused: None,
                    overall_risk_upper: Some(metrics.risk_upper_95),
                    margin_volume_cm3: Some(metrics.margin_volume_cm3),
                    compute_s: p.total_s,
                }
            }
        };
        tracing::info!("preview at {n} swab points: {}", if let Some(r) = &step.refused { format!("registration refused ({r})") } else if step.margin { format!("margin {:.2} cm³, error at the tumor {:.3} mm RMS, {:.2} s", step.margin_volume_cm3.unwrap_or(f64::NAN), step.error_rms_at_tumor_mm.unwrap_or(f64::NAN), step.compute_s) } else { format!("no margin yet (error {:.1} mm RMS), {:.2} s", step.stopped_at_error_rms_mm.unwrap_or(f64::NAN), step.compute_s) });
        steps.push(step);
    }
    if let Some((geometry, kidney, tumor)) = &roi_shown {
        let structure = case.structures.first().map(|s| &s.mask);
        crate::report::figures::preview_png(&dir.path("preview.png"), &steps, limit_mm, geometry, kidney, tumor, structure, &margins, &case.tumor_centre())?;
    }
    if let Some(g) = &first_guidance {
        crate::report::figures::guidance_png(&dir.path("preview-guidance.png"), &case.surface, g, &case.tumor_centre())?;
    }
    let summary = PreviewSummary { command: command.to_string(), case_seed, every_points: every, n_registrations: nr, alpha, limit_mm, steps, out: out.to_path_buf() };
    let json = serde_json::to_string_pretty(&summary).map_err(|e| crate::error::OutputError::io(dir.path("preview.json"), std::io::Error::other(e)))?;
    std::fs::write(dir.path("preview.json"), json).map_err(|e| crate::error::OutputError::io(dir.path("preview.json"), e))?;
    dir.commit()?;
    Ok(summary)
}
