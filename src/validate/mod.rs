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
//!   surface: the exported margin mesh ([`truth`]).
//!
//! Each scenario runs M surgeries (a new true robot ↔ image transform, patch, noise and
//! guess each), grows both margins at every α, and reports the positive-margin rate with its
//! Clopper–Pearson 95 % interval and a [`Verdict`]: **kept** when the interval's upper end is
//! below [`KEPT_FACTOR`] · α, **refuted** when its lower end is above α, **inconclusive**
//! otherwise. A scenario is either expected to keep the promise (a refuted row is a failure:
//! `validate` exits 3) or run to show how far a misspecified model breaks.
//!
//! A campaign runs in slices ([`Shard`], `--shard K/N`) on any number of machines; each run
//! appends every finished surgery to its directory's journal ([`journal`]), so a killed run
//! resumes where it stopped, and [`merge_dirs`] combines the slices into the same outputs as
//! one run.

mod figure;
pub mod journal;
pub mod scenario;
mod surgery;
pub mod truth;
mod world;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use statrs::distribution::{Beta, ContinuousCDF};

use crate::config::{Config, NoiseSd};
use crate::error::{MarginError, OutputError, Result};
use crate::margin::grow::Method;
use crate::phantom::SwabOptions;

pub use journal::{Campaign, Shard};
pub use scenario::{five_tumors, scenario, scenarios, Kidney, Scenario, TumorTruth};
pub use surgery::{refusal, SurgeryOutcome, SurgeryProfile, SurgeryRecord, SurgeryRegistration, SurgeryStatus};
pub use truth::boundary_face_samples;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateOptions {
    /// Simulated surgeries M.
    pub surgeries: usize,
    /// Nr per surgery.
    pub n_registrations: usize,
    /// Grow each α's margin from the first ⌈20/α⌉ members (the fewest that α·Nr ≥ 20
    /// allows) instead of all `n_registrations`; the ensemble is then as large as the
    /// smallest α needs.
    #[serde(default)]
    pub nr_per_alpha: bool,
    pub alphas: Vec<f64>,
    /// Fresh ensembles for the out-of-sample check of the first surgery.
    pub out_of_sample: usize,
    pub swab: SwabOptions,
    /// Seed of the cases; surgery s uses swab seed `seed + 1 + s`.
    pub seed: u64,
    pub scenario: String,
    /// The real kidney segmentation for the scenarios on it (`None`: the data setting,
    /// [`crate::data`]). Not part of the campaign's identity: slices run on machines that
    /// keep the file in different places.
    #[serde(skip)]
    pub real_kidney: Option<std::path::PathBuf>,
}

/// Equal when they describe the same campaign: every field but where the real kidney's file is.
impl PartialEq for ValidateOptions {
    fn eq(&self, o: &Self) -> bool {
        let Self { surgeries, n_registrations, nr_per_alpha, alphas, out_of_sample, swab, seed, scenario, real_kidney: _ } = self;
        (*surgeries, *n_registrations, *nr_per_alpha, alphas, *out_of_sample, swab, *seed, scenario) == (o.surgeries, o.n_registrations, o.nr_per_alpha, &o.alphas, o.out_of_sample, &o.swab, o.seed, &o.scenario)
    }
}

impl ValidateOptions {
    pub fn full() -> Self {
        Self { surgeries: 200, n_registrations: 2000, nr_per_alpha: false, alphas: vec![0.1, 0.05, 0.01], out_of_sample: 10, swab: SwabOptions::default(), seed: 1, scenario: "nominal".into(), real_kidney: None }
    }

    /// A reduced run (minutes): 40 surgeries, Nr 2000, α ∈ {0.1, 0.05, 0.01}.
    pub fn quick() -> Self {
        Self { surgeries: 40, out_of_sample: 3, ..Self::full() }
    }

    /// The ensemble each surgery runs: Nr, or with `nr_per_alpha` the largest ⌈20/α⌉.
    pub fn ensemble_size(&self) -> usize {
        self.alphas.iter().map(|&a| surgery::members_for(self, a)).max().unwrap_or(self.n_registrations)
    }
}

/// A row is kept only when its interval's upper end lies below this multiple of α: the data
/// then show, at 95 %, that the rate is less than twice the promised one. (With 200 surgeries
/// a rate of exactly α is kept at α = 0.1 and 0.05: its upper ends are 0.150 and 0.090.)
pub const KEPT_FACTOR: f64 = 2.0;

/// What a row's interval says about the promise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Upper end < [`KEPT_FACTOR`] · α.
    Kept,
    /// Neither kept nor refuted: too few surgeries to tell.
    #[default]
    Inconclusive,
    /// Lower end > α.
    Refuted,
}

impl Verdict {
    /// The verdict on an interval [lo, hi] for tolerance α.
    pub fn of(lo: f64, hi: f64, alpha: f64) -> Self {
        if lo > alpha {
            Verdict::Refuted
        } else if hi < KEPT_FACTOR * alpha {
            Verdict::Kept
        } else {
            Verdict::Inconclusive
        }
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Kept => "kept",
            Verdict::Inconclusive => "inconclusive",
            Verdict::Refuted => "refuted",
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRow {
    pub method: Method,
    pub alpha: f64,
    /// Ensemble size the margins were grown from.
    #[serde(default)]
    pub n_registrations: usize,
    /// Planned surgeries (the rate's denominator).
    pub surgeries: usize,
    /// Surgeries the planner refused (not in the rate).
    #[serde(default)]
    pub refused: usize,
    pub positives: usize,
    pub rate: f64,
    /// Clopper–Pearson 95 % interval of the positive-margin rate.
    pub ci_low: f64,
    pub ci_high: f64,
    pub mean_volume_cm3: f64,
    #[serde(default)]
    pub verdict: Verdict,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutOfSample {
    pub method: Method,
    pub alpha: f64,
    pub ensembles: usize,
    pub mean_risk: f64,
    pub max_risk: f64,
    pub exceeding: usize,
}

/// How often the model check flagged a planned surgery, and how the flagged and the unflagged
/// ones fared (the promise the planner makes is for the unflagged).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlagRate {
    /// The check's level (flagged when its p-value is at most this).
    pub level: f64,
    pub checked: usize,
    pub flagged: usize,
    pub rate: f64,
    /// Clopper–Pearson 95 % interval of the flag rate.
    pub ci_low: f64,
    pub ci_high: f64,
    /// Per calibration row (same order): positives among the unflagged surgeries, of how many.
    pub unflagged_positives: Vec<(usize, usize)>,
}

/// The ensemble's stated error against the true error: RMS against RMS.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorRatio {
    pub true_rms_mm: f64,
    pub ensemble_rms_mm: f64,
    /// true / ensemble: above 1 the ensemble understates the error.
    pub ratio: f64,
}

/// A campaign's results. Made only from the surgeries' records (never from timings), so one
/// run and the merge of its slices give the same report, byte for byte.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidateReport {
    pub options: ValidateOptions,
    pub scenario: Scenario,
    pub metric: String,
    /// The rule: kept when the upper end < `kept_factor` · α, refuted when the lower end > α.
    #[serde(default)]
    pub kept_factor: f64,
    pub calibration: Vec<CalibrationRow>,
    /// Every row kept.
    pub kept: bool,
    /// Some row refuted.
    #[serde(default)]
    pub refuted: bool,
    /// Rows refuted in a scenario expected to keep the promise.
    pub failed: bool,
    /// Surgeries the planner refused.
    #[serde(default)]
    pub refused: usize,
    pub error_ratio_centre: ErrorRatio,
    pub error_ratio_boundary: ErrorRatio,
    /// Mean of `truth_d2_centre` (3 when the ensemble's error model is calibrated).
    pub mean_truth_d2_centre: f64,
    pub mean_sigma_used_mm: f64,
    pub mean_sigma_estimated_mm: f64,
    pub out_of_sample: Vec<OutOfSample>,
    /// The model check over the planned surgeries (`None`: it was off).
    #[serde(default)]
    pub model_check: Option<FlagRate>,
    pub registrations: Vec<SurgeryRegistration>,
    pub outcomes: Vec<SurgeryOutcome>,
}

/// Where a campaign's time went: per phase, summed over the surgeries, and the figure of
/// merit.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Profile {
    pub surgeries: usize,
    /// Surgeries run at once (1: the per-phase CPU times are the phases' own).
    pub jobs: usize,
    pub threads: usize,
    /// Building the scenario's cases (kidney, surfaces, working grid, target), per process,
    /// and the out-of-sample check (surgery 0).
    pub setup: Vec<Phase>,
    /// Per phase, summed over the surgeries, in the order they run.
    pub phases: Vec<Phase>,
    /// Sums over the surgeries.
    pub surgeries_wall_s: f64,
    pub surgeries_cpu_s: f64,
    /// This process's wall and CPU time, when it ran them (a merge: none).
    pub wall_s: Option<f64>,
    pub cpu_s: Option<f64>,
    /// Surgeries per minute: of this process's wall time (a merge: of the summed surgery
    /// and set-up times, as if run one after another).
    pub surgeries_per_minute: f64,
    /// Surgeries per minute on `threads` cores if they did nothing else: `threads` · 60 / CPU
    /// seconds per surgery (the process's CPU time, set-up included; a merge: the surgeries'
    /// and set-ups' summed CPU). On a shared host this is the fair figure.
    pub surgeries_per_cpu_minute: f64,
}

pub use surgery::{process_cpu_s, Phase};

impl Profile {
    fn of(records: &[SurgeryRecord], setup: Vec<Phase>, jobs: usize, threads: usize, wall_s: Option<f64>, cpu_s: Option<f64>) -> Self {
        let mut p = Profile { surgeries: records.len(), jobs, threads, setup, wall_s, cpu_s, ..Default::default() };
        for r in records {
            p.surgeries_wall_s += r.profile.wall_s;
            p.surgeries_cpu_s += r.profile.cpu_s;
            for f in &r.profile.phases {
                match p.phases.iter_mut().find(|g| g.name == f.name) {
                    Some(g) => {
                        g.wall_s += f.wall_s;
                        g.cpu_s += f.cpu_s;
                    }
                    None => p.phases.push(f.clone()),
                }
            }
        }
        let (setup_wall, setup_cpu) = p.setup.iter().fold((0.0, 0.0), |a, x| (a.0 + x.wall_s, a.1 + x.cpu_s));
        let minutes = wall_s.unwrap_or(p.surgeries_wall_s + setup_wall) / 60.0;
        p.surgeries_per_minute = if minutes > 0.0 { p.surgeries as f64 / minutes } else { 0.0 };
        let cpu = cpu_s.unwrap_or(p.surgeries_cpu_s + setup_cpu);
        p.surgeries_per_cpu_minute = if cpu > 0.0 { p.surgeries as f64 * p.threads.max(1) as f64 * 60.0 / cpu } else { 0.0 };
        p
    }

    /// The breakdown as text lines: phase, wall and CPU seconds, CPU share, per surgery.
    pub fn lines(&self) -> Vec<String> {
        let total_cpu: f64 = self.cpu_s.unwrap_or_else(|| self.setup.iter().chain(&self.phases).map(|p| p.cpu_s).sum());
        let n = self.surgeries.max(1) as f64;
        let mut out = vec![format!("{:<36} {:>10} {:>10} {:>7} {:>12}", "phase", "wall s", "CPU s", "CPU %", "CPU s/surgery")];
        for p in self.setup.iter().chain(&self.phases) {
            out.push(format!("{:<36} {:>10.2} {:>10.2} {:>6.1} % {:>12.3}", p.name, p.wall_s, p.cpu_s, 100.0 * p.cpu_s / total_cpu.max(1e-12), p.cpu_s / n));
        }
        if self.jobs > 1 {
            out.push(format!("({} surgeries at once: a phase's CPU time includes the others' running beside it)", self.jobs));
        }
        out.push(format!(
            "{} surgeries, {} at once, {} threads: {:.1} s {}, {:.1} CPU s; {:.2} surgeries per minute, {:.2} per minute of {} dedicated cores",
            self.surgeries,
            self.jobs,
            self.threads,
            self.wall_s.unwrap_or(self.surgeries_wall_s),
            if self.wall_s.is_some() { "wall" } else { "summed" },
            total_cpu,
            self.surgeries_per_minute,
            self.surgeries_per_cpu_minute,
            self.threads
        ));
        out
    }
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

/// The scenario's checked configuration: `config` with the options' Nr and the scenario's
/// model settings.
fn scenario_config(config: &Config, opts: &ValidateOptions, sc: &Scenario) -> Result<Config> {
    config.validate()?;
    if opts.surgeries == 0 || opts.n_registrations < 10 || opts.alphas.is_empty() || opts.alphas.iter().any(|a| !(*a > 0.0 && *a < 1.0)) {
        return Err(MarginError::Invalid("validate needs ≥ 1 surgery, Nr ≥ 10 and every α in (0, 1)".into()).into());
    }
    for &a in &opts.alphas {
        crate::config::check_members_for_alpha(a, surgery::members_for(opts, a))?;
    }
    let mut cfg = config.clone();
    cfg.ensemble.n_registrations = opts.ensemble_size();
    // The configuration's α is not used (every α of `opts` is grown); the smallest stands for
    // them in the configuration's checks.
    cfg.margin.alpha = opts.alphas.iter().copied().fold(f64::INFINITY, f64::min);
    cfg.ensemble.error_sources.tool_offset_sd_mm = cfg.ensemble.error_sources.tool_offset_sd_mm.max(sc.tool_offset_sd_mm);
    cfg.ensemble.error_sources.segmentation_offset_sd_mm = cfg.ensemble.error_sources.segmentation_offset_sd_mm.max(sc.segmentation_offset_sd_mm);
    if sc.partial_volume_uncorrected {
        cfg.grid.tumor_partial_volume = false;
    }
    if let Some(tau) = sc.tool_offset_prior_mm {
        cfg.registration.icp.tool_offset_prior_mm = Some(tau);
    }
    if let Some((sd, length)) = sc.deformation_prior {
        cfg.ensemble.error_sources.deformation_sd_mm = sd;
        cfg.ensemble.error_sources.deformation_length_mm = length;
    }
    if let Some(s) = sc.sigma_as_given {
        cfg.ensemble.noise_sd_mm = NoiseSd::Mm(s);
        cfg.ensemble.noise_sd_from_residuals = false;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// The campaign `opts` describes under `config`: what every slice must agree on.
pub fn campaign(config: &Config, opts: &ValidateOptions) -> Result<Campaign> {
    let sc = scenario(&opts.scenario)?;
    let cfg = scenario_config(config, opts, &sc)?;
    Ok(Campaign { version: journal::VERSION, scenario: sc, options: opts.clone(), config: cfg })
}

/// The cases of a scenario: one per placement (and per offset sign when they alternate).
fn build_worlds(c: &Campaign) -> Result<Vec<world::World>> {
    let sc = &c.scenario;
    let signs: Vec<f64> = if sc.alternate_offset_sign { vec![1.0, -1.0] } else { vec![1.0] };
    let mut worlds = Vec::new();
    for p in &sc.placements {
        for s in &signs {
            worlds.push(world::build_world(sc, p, &c.config, c.options.seed, s * sc.segmentation_offset_mm, c.options.real_kidney.as_deref())?);
        }
    }
    Ok(worlds)
}

/// What one process did for a slice.
pub struct SliceRun {
    pub campaign: Campaign,
    pub shard: Shard,
    /// Every surgery of the slice (resumed ones included), by index.
    pub records: Vec<SurgeryRecord>,
    pub out_of_sample: Option<Vec<OutOfSample>>,
    /// Surgeries found in the journal (not run again).
    pub resumed: usize,
    /// The profile of what this process ran.
    pub profile: Profile,
}

/// Run slice `shard` of the campaign. With `dir`, every finished surgery is appended to its
/// journal, and a journal already there of the same campaign and slice is resumed (`fresh`:
/// started afresh). `jobs` surgeries run at once (each parallel inside; 0: as many as the
/// pool has threads); the records do not depend on it. `progress(done, total)` after each surgery.
pub fn run_slice(config: &Config, opts: &ValidateOptions, shard: Shard, dir: Option<&Path>, fresh: bool, jobs: usize, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<SliceRun> {
    let (start, cpu0) = (Instant::now(), process_cpu_s());
    let c = campaign(config, opts)?;
    let (journal, previous) = match dir {
        Some(d) => {
            let (j, p) = journal::Journal::open(d, &c, shard, fresh)?;
            (Some(j), p)
        }
        None => (None, None),
    };
    let (mut records, mut oos) = previous.map_or((Vec::new(), None), |p| (p.surgeries, p.out_of_sample));
    let resumed = records.len();
    let todo: Vec<usize> = (0..opts.surgeries).filter(|&s| shard.contains(s) && !records.iter().any(|r| r.surgery == s)).collect();
    let total = todo.len() + resumed;
    let (t, cpu) = (Instant::now(), process_cpu_s());
    let worlds = if todo.is_empty() { Vec::new() } else { build_worlds(&c)? };
    let world = Phase { name: "cases (kidney, surfaces, target)".into(), wall_s: t.elapsed().as_secs_f64(), cpu_s: process_cpu_s() - cpu };
    if let Some(j) = &journal {
        j.append(&journal::Line::Started { world: world.clone(), threads: rayon::current_num_threads() })?;
    }
    let done = AtomicUsize::new(resumed);
    let oos_time = std::sync::Mutex::new(Phase { name: "out of sample (surgery 0)".into(), ..Default::default() });
    let one = |s: usize| -> Result<(SurgeryRecord, Option<Vec<OutOfSample>>)> {
        let keep = s == 0 && opts.out_of_sample > 0;
        let (rec, kept) = surgery::run_surgery(&c.scenario, &worlds, &c.config, opts, s, keep)?;
        let o = match kept {
            Some(k) => {
                let (t, cpu) = (Instant::now(), process_cpu_s());
                let o = surgery::out_of_sample(&worlds, &c.config, k, opts.out_of_sample)?;
                let mut p = oos_time.lock().unwrap_or_else(|p| p.into_inner());
                p.wall_s += t.elapsed().as_secs_f64();
                p.cpu_s += process_cpu_s() - cpu;
                if let Some(j) = &journal {
                    j.append(&journal::Line::OutOfSample(o.clone()))?;
                }
                Some(o)
            }
            None => None,
        };
        if let Some(j) = &journal {
            j.append(&journal::Line::Surgery(Box::new(rec.clone())))?;
        }
        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
        Ok((rec, o))
    };
    let jobs = if jobs == 0 { rayon::current_num_threads() } else { jobs };
    let new: Vec<Result<(SurgeryRecord, Option<Vec<OutOfSample>>)>> = if jobs >= rayon::current_num_threads() && jobs >= 2 {
        todo.par_iter().with_max_len(1).map(|&s| one(s)).collect()
    } else if jobs >= 2 {
        // `jobs` surgeries in flight: the slice in rounds of `jobs`, each round in parallel.
        todo.chunks(jobs).flat_map(|round| round.par_iter().with_max_len(1).map(|&s| one(s)).collect::<Vec<_>>()).collect()
    } else {
        todo.iter().map(|&s| one(s)).collect()
    };
    let mut ran = Vec::new();
    for r in new {
        let (rec, o) = r?;
        if o.is_some() {
            oos = o;
        }
        ran.push(rec);
    }
    let setup = vec![world, oos_time.into_inner().unwrap_or_else(|p| p.into_inner())];
    let profile = Profile::of(&ran, setup, jobs, rayon::current_num_threads(), Some(start.elapsed().as_secs_f64()), Some(process_cpu_s() - cpu0));
    records.extend(ran);
    records.sort_by_key(|r| r.surgery);
    Ok(SliceRun { campaign: c, shard, records, out_of_sample: oos, resumed, profile })
}

/// Run scenario `opts.scenario` whole, in memory. `progress(done, total)` after each surgery.
pub fn run(config: &Config, opts: &ValidateOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<(ValidateReport, Profile)> {
    let s = run_slice(config, opts, Shard::WHOLE, None, false, 1, progress)?;
    let report = aggregate(&s.campaign, &s.records, s.out_of_sample.clone().unwrap_or_default())?;
    Ok((report, s.profile))
}

/// Merge the slices in `dirs` (their journals): the report of the whole campaign, and the
/// profile of its surgeries (their summed times; the set-up of every process that ran).
pub fn merge_dirs(dirs: &[PathBuf]) -> Result<(ValidateReport, Profile)> {
    let c = journal::merge(dirs)?;
    let mut world = Phase { name: "cases (kidney, surfaces, target)".into(), ..Default::default() };
    for (p, _) in &c.starts {
        world.wall_s += p.wall_s;
        world.cpu_s += p.cpu_s;
    }
    let threads = c.starts.iter().map(|s| s.1).max().unwrap_or(1);
    let profile = Profile::of(&c.surgeries, vec![world], 1, threads, None, None);
    let report = aggregate(&c.campaign, &c.surgeries, c.out_of_sample.unwrap_or_default())?;
    Ok((report, profile))
}

/// What to do with a run directory that already holds something.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DirPolicy {
    /// Resume a journal of the same campaign and slice; anything else there is an error.
    Resume,
    /// Start afresh (the journal and the outputs there are replaced).
    Replace,
    /// Resume a journal of the same campaign and slice, start afresh otherwise.
    ResumeOrReplace,
}

/// The files a run directory may hold that a fresh start replaces.
fn ours(name: &str) -> bool {
    OUTPUTS.contains(&name) || name == "profile.json" || name == journal::JOURNAL || name.ends_with(".partial")
}

/// Run slice `shard` into `dir` (its journal; resumed or replaced by `policy`). The whole
/// campaign (shard 1/1) also writes its outputs there ([`write`]) and returns its report.
pub fn run_in_dir(config: &Config, opts: &ValidateOptions, shard: Shard, dir: &Path, policy: DirPolicy, jobs: usize, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<(SliceRun, Option<ValidateReport>)> {
    let c = campaign(config, opts)?;
    let same = || journal::read(dir).is_ok_and(|(j, _)| j.campaign == c && j.shard == shard);
    let fresh = match policy {
        DirPolicy::Replace => true,
        DirPolicy::ResumeOrReplace => !same(),
        DirPolicy::Resume => {
            let foreign = std::fs::read_dir(dir).map(|d| d.flatten().any(|e| !ours(&e.file_name().to_string_lossy()))).unwrap_or(false);
            let has_journal = dir.join(journal::JOURNAL).exists();
            if foreign || (!has_journal && std::fs::read_dir(dir).is_ok_and(|mut d| d.next().is_some())) {
                return Err(OutputError::Other { path: dir.to_path_buf(), msg: "output directory already exists and holds no journal of this campaign (choose another --out or pass --overwrite)".into() }.into());
            }
            false
        }
    };
    if fresh && dir.exists() {
        if let Ok(d) = std::fs::read_dir(dir) {
            for e in d.flatten() {
                if ours(&e.file_name().to_string_lossy()) {
                    std::fs::remove_file(e.path()).map_err(|err| OutputError::io(e.path(), err))?;
                }
            }
        }
    }
    let s = run_slice(config, opts, shard, Some(dir), fresh, jobs, progress)?;
    let report = if shard == Shard::WHOLE {
        let r = aggregate(&s.campaign, &s.records, s.out_of_sample.clone().unwrap_or_default())?;
        write(dir, &r, &s.profile)?;
        Some(r)
    } else {
        None
    };
    Ok((s, report))
}

/// Merge the slices in `dirs` and write the outputs into `out` (which must not hold anything
/// but our files unless `overwrite`).
pub fn merge_into(dirs: &[PathBuf], out: &Path, overwrite: bool) -> Result<(ValidateReport, Profile)> {
    if !overwrite && std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some()) {
        return Err(OutputError::Other { path: out.to_path_buf(), msg: "output directory already exists (choose another --out or pass --overwrite)".into() }.into());
    }
    let (r, p) = merge_dirs(dirs)?;
    write(out, &r, &p)?;
    Ok((r, p))
}

/// The text summary of a report (what `safemargin validate` prints).
pub fn summary(r: &ValidateReport) -> Vec<String> {
    let sc = &r.scenario;
    let o = &r.options;
    let nr = if o.nr_per_alpha { "Nr ⌈20/α⌉ per α".to_string() } else { format!("Nr {} per surgery", o.n_registrations) };
    let mut out = vec![
        format!("scenario {}: {} ({})", sc.name, sc.description, if sc.expect_kept { "expected to keep the promise" } else { "expected to break it" }),
        format!("{} simulated surgeries ({} refused), {nr}, {} ICP, swab noise σ used {:.2} mm on average (estimated {:.2} mm)", o.surgeries, r.refused, r.metric, r.mean_sigma_used_mm, r.mean_sigma_estimated_mm),
    ];
    for (at, e) in [("centre", r.error_ratio_centre), ("boundary", r.error_ratio_boundary)] {
        out.push(format!("true error vs the ensemble at the tumor {at}: {:.3} mm RMS vs {:.3} mm RMS → {:.2}× what the ensemble states", e.true_rms_mm, e.ensemble_rms_mm, e.ratio));
    }
    out.push(format!("verdict: kept when the 95 % interval's upper end < {}·α, refuted when its lower end > α, inconclusive otherwise", r.kept_factor));
    out.push(format!("{:9} {:>7} {:>6} {:>10} {:>8} {:>17} {:>9}  verdict", "method", "α", "Nr", "positives", "rate", "95 % CI", "cm³"));
    for c in &r.calibration {
        out.push(format!(
            "{:9} {:>7} {:>6} {:>4} / {:<4} {:>8.4} [{:.4}, {:.4}] {:>9.2}  {}",
            c.method.to_string(),
            c.alpha,
            c.n_registrations,
            c.positives,
            c.surgeries,
            c.rate,
            c.ci_low,
            c.ci_high,
            c.mean_volume_cm3,
            if c.verdict == Verdict::Refuted { "REFUTED".to_string() } else { c.verdict.to_string() }
        ));
    }
    if let Some(f) = &r.model_check {
        out.push(format!(
            "model check: {} of {} planned surgeries flagged as not explained by the error model (rate {:.3}, 95 % CI [{:.3}, {:.3}], level {})",
            f.flagged, f.checked, f.rate, f.ci_low, f.ci_high, f.level
        ));
        let unflagged: Vec<String> = r.calibration.iter().zip(&f.unflagged_positives).map(|(c, (k, n))| format!("{} α {} {k}/{n}", c.method, c.alpha)).collect();
        out.push(format!("positives among the unflagged: {}", unflagged.join(", ")));
    }
    for x in &r.out_of_sample {
        out.push(format!("out of sample ({} fresh ensembles): {} α {} → mean risk {:.4}, max {:.4}, {} exceed α", x.ensembles, x.method, x.alpha, x.mean_risk, x.max_risk, x.exceeding));
    }
    out
}

/// The report of a whole campaign from every surgery's record (in surgery order).
pub fn aggregate(c: &Campaign, records: &[SurgeryRecord], out_of_sample: Vec<OutOfSample>) -> Result<ValidateReport> {
    let opts = &c.options;
    if records.len() != opts.surgeries || records.iter().enumerate().any(|(i, r)| r.surgery != i) {
        return Err(MarginError::Invalid(format!("a report needs every surgery 0..{} once, in order ({} records)", opts.surgeries, records.len())).into());
    }
    let registrations: Vec<SurgeryRegistration> = records.iter().filter_map(|r| r.registration.clone()).collect();
    let outcomes: Vec<SurgeryOutcome> = records.iter().flat_map(|r| r.outcomes.iter().cloned()).collect();
    let refused = records.iter().filter(|r| matches!(r.status, SurgeryStatus::Refused { .. })).count();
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
                n_registrations: surgery::members_for(opts, alpha),
                surgeries: n,
                refused,
                positives: k,
                rate: k as f64 / n.max(1) as f64,
                ci_low: lo,
                ci_high: hi,
                mean_volume_cm3: rows.iter().map(|o| o.volume_cm3).sum::<f64>() / n.max(1) as f64,
                verdict: Verdict::of(lo, hi, alpha),
            });
        }
    }
    let model_check = (c.config.registration.model_check.enabled && !registrations.is_empty()).then(|| {
        let checked = registrations.len();
        let flagged_set: std::collections::BTreeSet<usize> = registrations.iter().filter(|r| r.flagged).map(|r| r.surgery).collect();
        let flagged = flagged_set.len();
        let (lo, hi) = clopper_pearson(flagged, checked);
        let unflagged_positives = calibration
            .iter()
            .map(|row| {
                let rows = outcomes.iter().filter(|o| o.method == row.method && o.alpha == row.alpha && !flagged_set.contains(&o.surgery));
                rows.fold((0, 0), |(k, n), o| (k + o.positive as usize, n + 1))
            })
            .collect();
        FlagRate { level: c.config.registration.model_check.level, checked, flagged, rate: flagged as f64 / checked as f64, ci_low: lo, ci_high: hi, unflagged_positives }
    });
    let kept = calibration.iter().all(|c| c.verdict == Verdict::Kept);
    let refuted = calibration.iter().any(|c| c.verdict == Verdict::Refuted);
    let m = registrations.len().max(1) as f64;
    let rms = |f: &dyn Fn(&SurgeryRegistration) -> f64| (registrations.iter().map(|r| f(r).powi(2)).sum::<f64>() / m).sqrt();
    let ratio = |t: f64, e: f64| ErrorRatio { true_rms_mm: t, ensemble_rms_mm: e, ratio: t / e };
    Ok(ValidateReport {
        options: opts.clone(),
        failed: c.scenario.expect_kept && refuted,
        scenario: c.scenario.clone(),
        metric: c.config.registration.icp.metric.to_string(),
        kept_factor: KEPT_FACTOR,
        calibration,
        kept,
        refuted,
        refused,
        error_ratio_centre: ratio(rms(&|r| r.true_error_centre_mm), rms(&|r| r.ensemble_rms_centre_mm)),
        error_ratio_boundary: ratio(rms(&|r| r.true_error_boundary_mm), rms(&|r| r.ensemble_rms_boundary_mm)),
        mean_truth_d2_centre: registrations.iter().map(|r| r.truth_d2_centre).sum::<f64>() / m,
        mean_sigma_used_mm: registrations.iter().map(|r| r.sigma_used_mm).sum::<f64>() / m,
        mean_sigma_estimated_mm: registrations.iter().map(|r| r.sigma_estimated_mm).sum::<f64>() / m,
        out_of_sample,
        model_check,
        registrations,
        outcomes,
    })
}

/// The files [`write`] makes (a merge makes the same ones, byte for byte).
pub const OUTPUTS: [&str; 5] = ["calibration.csv", "surgeries.csv", "registrations.csv", "validate.json", "calibration.png"];

/// Write `dir`/`name` atomically (a temporary file renamed into place).
fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> std::result::Result<(), OutputError> {
    let path = dir.join(name);
    let tmp = dir.join(format!(".{name}.partial"));
    std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, &path)).map_err(|e| OutputError::io(&path, e))
}

/// Write calibration.csv, surgeries.csv, registrations.csv, validate.json and
/// calibration.png into `dir` (each replaced atomically), and profile.json (the timings, which
/// differ between runs).
pub fn write(dir: &Path, r: &ValidateReport, profile: &Profile) -> std::result::Result<(), OutputError> {
    std::fs::create_dir_all(dir).map_err(|e| OutputError::io(dir, e))?;
    let mut cal = String::from("scenario,method,alpha,n_registrations,surgeries,refused,positives,rate,ci_low,ci_high,mean_volume_cm3,verdict\n");
    for c in &r.calibration {
        cal += &format!(
            "{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{:.4},{}\n",
            r.scenario.name, c.method, c.alpha, c.n_registrations, c.surgeries, c.refused, c.positives, c.rate, c.ci_low, c.ci_high, c.mean_volume_cm3, c.verdict
        );
    }
    write_file(dir, "calibration.csv", cal.as_bytes())?;
    let mut s = String::from("surgery,method,alpha,n_registrations,positive,risk,volume_cm3\n");
    for o in &r.outcomes {
        s += &format!("{},{},{},{},{},{:.6},{:.4}\n", o.surgery, o.method, o.alpha, o.n_registrations, o.positive as u8, o.risk, o.volume_cm3);
    }
    write_file(dir, "surgeries.csv", s.as_bytes())?;
    let mut g = String::from("surgery,case,nominal_rmse_mm,sigma_used_mm,sigma_estimated_mm,true_error_centre_mm,true_error_boundary_mm,ensemble_rms_centre_mm,ensemble_rms_boundary_mm,truth_d2_centre,model_check_p,flagged\n");
    for x in &r.registrations {
        g += &format!(
            "{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{}\n",
            x.surgery,
            x.case,
            x.nominal_rmse_mm,
            x.sigma_used_mm,
            x.sigma_estimated_mm,
            x.true_error_centre_mm,
            x.true_error_boundary_mm,
            x.ensemble_rms_centre_mm,
            x.ensemble_rms_boundary_mm,
            x.truth_d2_centre,
            x.model_check_p.map_or(String::new(), |p| format!("{p:.4}")),
            x.flagged as u8
        );
    }
    write_file(dir, "registrations.csv", g.as_bytes())?;
    let json = serde_json::to_string_pretty(r).map_err(|e| OutputError::io(dir.join("validate.json"), std::io::Error::other(e)))?;
    write_file(dir, "validate.json", json.as_bytes())?;
    let prof = serde_json::to_string_pretty(profile).map_err(|e| OutputError::io(dir.join("profile.json"), std::io::Error::other(e)))?;
    write_file(dir, "profile.json", prof.as_bytes())?;
    let tmp = dir.join(".calibration.png.partial");
    figure::calibration_png(&tmp, &r.calibration)?;
    std::fs::rename(&tmp, dir.join("calibration.png")).map_err(|e| OutputError::io(dir.join("calibration.png"), e))
}

#[cfg(test)]
mod tests;
