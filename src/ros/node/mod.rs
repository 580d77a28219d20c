//! The safemargin ROS 2 node: a message adapter over the library. `NodeCore` holds the
//! state (swab recorder, journal, plan, compute job) and is free of DDS; `run` wires it to
//! ros2-client topics and services. Bag replay feeds the same handlers as the live
//! subscriptions.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crate::app::load_config;
use crate::config::{Config, Methods, Preset};
use crate::math::{Iso3, Point3};
use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::{Case, Plan, Progress};
use crate::ros::convert;
use crate::ros::journal::SwabJournal;
use crate::ros::msgs::*;
use crate::ros::params::NodeParams;
use crate::swab::{SwabRecorder, Verdict};
use crate::volume::seg::SegmentSelector;

/// The plan the node computes against: case, initial guess and engine configuration.
pub struct PlanBase {
    pub case: Case,
    pub guess: Iso3,
    pub config: Config,
}

/// Load the plan named by the parameters (`base_dir` resolves relative paths).
pub fn load_plan(p: &NodeParams, base_dir: Option<&Path>) -> crate::Result<PlanBase> {
    let config = load_config(Preset::Default, (!p.engine_config.is_empty()).then(|| p.resolve(&p.engine_config, base_dir)).as_deref())?;
    let smoothing = config.surface.smoothing_iterations;
    let pp = &p.plan;
    if pp.segmentation.is_empty() {
        let case = Case::phantom(&TumorPlacement::default(), pp.phantom_seed, smoothing)?;
        let guess = if pp.initial_guess.is_empty() {
            simulate_swab(&case.surface, &SwabOptions::default(), pp.phantom_seed)?.initial_guess
        } else {
            crate::registration::io::read_transform(&p.resolve(&pp.initial_guess, base_dir))?
        };
        return Ok(PlanBase { case, guess, config });
    }
    if pp.initial_guess.is_empty() {
        return Err(crate::error::ConfigError::field("plan.initial_guess", "\"\"", "required with a segmentation file").into());
    }
    let seg = p.resolve(&pp.segmentation, base_dir);
    let tumor_file = (!pp.tumor_file.is_empty()).then(|| p.resolve(&pp.tumor_file, base_dir));
    let surface = (!pp.surface.is_empty()).then(|| p.resolve(&pp.surface, base_dir));
    let case = Case::from_files(&seg, &SegmentSelector::parse(&pp.kidney_segment), tumor_file.as_deref(), &SegmentSelector::parse(&pp.tumor_segment), surface.as_deref(), smoothing)?;
    let guess = crate::registration::io::read_transform(&p.resolve(&pp.initial_guess, base_dir))?;
    Ok(PlanBase { case, guess, config })
}

/// Everything one computation publishes.
pub struct ComputeOutputs {
    pub response: ComputeMarginResponse,
    pub margin_mesh: Marker,
    pub tumor_mesh: Marker,
    pub overlay: MarkerArray,
    pub risks: Vec<MarginRisk>,
    pub registration: TransformStamped,
    /// The published margin's cut surface and the tumor (full resolution, image frame) with
    /// the registration: the tool tip's live clearance.
    pub clearance: Arc<crate::mesh::clearance::Clearance>,
}

/// A compute request with the node defaults filled in, or the reason it is refused.
pub fn checked_request(req: &ComputeMarginRequest, p: &NodeParams) -> Result<(f64, usize, Methods, u64), String> {
    let alpha = if req.risk_tolerance == 0.0 { p.risk_tolerance } else { req.risk_tolerance };
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(format!("risk_tolerance {} must be in (0, 1)", req.risk_tolerance));
    }
    let nr = if req.n_registrations == 0 { p.n_registrations } else { req.n_registrations } as usize;
    if nr > 1_000_000 {
        return Err(format!("n_registrations {nr} exceeds 1000000"));
    }
    crate::config::check_members_for_alpha(alpha, nr).map_err(|e| e.to_string())?;
    let method = if req.method.is_empty() { p.method.as_str() } else { req.method.as_str() };
    let methods = match method {
        "variable" => Methods::Variable,
        "uniform" => Methods::Uniform,
        "both" => Methods::Both,
        m => return Err(format!("method '{}' must be variable, uniform or both", m.chars().take(40).collect::<String>())),
    };
    let seed = if req.seed == 0 { p.seed } else { req.seed };
    Ok((alpha, nr, methods, seed))
}

/// What a running computation has done, shared with the node's loop (the action's feedback,
/// `~/status`), and the loop's way to stop it ([`JobProgress::cancel`]).
pub struct JobProgress {
    stage: std::sync::Mutex<&'static str>,
    members_done: AtomicU64,
    members_total: AtomicU64,
    /// Margins the request grows (1 or 2), and how many have started.
    methods: u64,
    methods_started: AtomicU64,
    iterations: AtomicU64,
    /// f64 bits: the overall risk after the first and the latest growth iteration.
    first_risk: AtomicU64,
    risk: AtomicU64,
    alpha: f64,
    cancel: AtomicBool,
}

impl JobProgress {
    pub fn new(alpha: f64, methods: Methods) -> Self {
        let nan = f64::NAN.to_bits();
        JobProgress {
            stage: std::sync::Mutex::new("registration"),
            members_done: AtomicU64::new(0),
            members_total: AtomicU64::new(0),
            methods: if methods == Methods::Both { 2 } else { 1 },
            methods_started: AtomicU64::new(0),
            iterations: AtomicU64::new(0),
            first_risk: AtomicU64::new(nan),
            risk: AtomicU64::new(nan),
            alpha,
            cancel: AtomicBool::new(false),
        }
    }

    /// Ask the computation to stop: it does within a fraction of a second (at its next
    /// ensemble batch, growth iteration or stage) and ends as cancelled.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::SeqCst);
    }

    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::SeqCst)
    }

    fn set_stage(&self, stage: &'static str) {
        if let Ok(mut s) = self.stage.lock() {
            *s = stage;
        }
    }

    fn stage(&self) -> &'static str {
        self.stage.lock().map(|s| *s).unwrap_or("")
    }

    /// A rough fraction of the whole computation: registration up to 5 %, the ensemble to
    /// 80 % (by members), each margin an equal share to 95 % (by the logarithm of its risk
    /// from the first iteration's down to α), the surfaces the rest. No allocation: the node
    /// asks for it on every pass of its loop (`~/status`).
    pub fn fraction(&self) -> f32 {
        let (done, total) = (self.members_done.load(Ordering::Relaxed), self.members_total.load(Ordering::Relaxed));
        let (r0, r) = (f64::from_bits(self.first_risk.load(Ordering::Relaxed)), f64::from_bits(self.risk.load(Ordering::Relaxed)));
        let started = self.methods_started.load(Ordering::Relaxed);
        let f = match self.stage() {
            "registration" => 0.0,
            "ensemble" => 0.05 + 0.75 * done as f64 / total.max(1) as f64,
            "surfaces" => 0.95,
            _ => {
                let g = if r.is_nan() || r0.is_nan() { 0.0 } else if r0 <= self.alpha || r <= self.alpha { 1.0 } else { ((r0 / r).ln() / (r0 / self.alpha).ln()).clamp(0.0, 1.0) };
                0.8 + 0.15 * ((started.saturating_sub(1)) as f64 + g) / self.methods as f64
            }
        };
        f as f32
    }

    /// The action's feedback ([`JobProgress::fraction`] as its `progress`).
    pub fn feedback(&self) -> ComputeMarginFeedback {
        let clamp = |x: u64| x.min(u32::MAX as u64) as u32;
        ComputeMarginFeedback {
            stage: self.stage().to_string(),
            progress: self.fraction(),
            members_done: clamp(self.members_done.load(Ordering::Relaxed)),
            members_total: clamp(self.members_total.load(Ordering::Relaxed)),
            iterations: clamp(self.iterations.load(Ordering::Relaxed)),
            current_risk: f64::from_bits(self.risk.load(Ordering::Relaxed)),
        }
    }
}

impl Progress for JobProgress {
    fn phase(&self, name: &str, total: u64) {
        if name == "ensemble" {
            self.members_total.store(total, Ordering::Relaxed);
            self.set_stage("ensemble");
        } else if name.ends_with("margin") {
            self.methods_started.fetch_add(1, Ordering::Relaxed);
            self.iterations.store(0, Ordering::Relaxed);
            self.first_risk.store(f64::NAN.to_bits(), Ordering::Relaxed);
            self.risk.store(f64::NAN.to_bits(), Ordering::Relaxed);
            self.set_stage(if name.starts_with("uniform") { "uniform margin" } else { "variable margin" });
        }
    }
    fn tick(&self) {
        self.members_done.fetch_add(1, Ordering::Relaxed);
    }
    fn growth(&self, _method: crate::margin::grow::Method, risk: f64) {
        if self.iterations.fetch_add(1, Ordering::Relaxed) == 0 {
            self.first_risk.store(risk.to_bits(), Ordering::Relaxed);
        }
        self.risk.store(risk.to_bits(), Ordering::Relaxed);
    }
    fn cancelled(&self) -> bool {
        self.is_cancelled()
    }
}

/// How a computation ended.
pub enum JobEnd {
    Done(Box<ComputeOutputs>),
    Failed(String),
    /// Stopped on request ([`JobProgress::cancel`]).
    Cancelled,
}

/// The service's success message: the summary, then every note the planning report would
/// carry (how the ensemble was computed, wrong fits, non-convergence), so the console sees
/// them too.
fn response_message(summary: &str, notes: &[String]) -> String {
    let mut m = summary.to_string();
    for n in notes {
        m.push_str("; note: ");
        m.push_str(n);
    }
    m
}

/// What one computation is asked: the swab (robot frame), the request's checked values, and
/// the frames and stamp of what it publishes.
pub struct Job {
    pub swab_robot: Vec<Point3>,
    pub alpha: f64,
    pub nr: usize,
    pub methods: Methods,
    pub seed: u64,
    pub frame: String,
    pub image_frame: String,
    pub stamp_ns: i64,
}

/// Run one computation (on a worker thread). A cancel through `progress` ends it with
/// `Err("cancelled")`.
pub fn compute(base: &PlanBase, job: Job, progress: &JobProgress) -> Result<ComputeOutputs, String> {
    let Job { swab_robot, alpha, nr, methods, seed, frame, image_frame, stamp_ns } = job;
    let (frame, image_frame) = (frame.as_str(), image_frame.as_str());
    let start = Instant::now();
    let mut config = base.config.clone();
    config.margin.alpha = alpha;
    config.ensemble.n_registrations = nr;
    config.margin.methods = methods;
    config.seed = seed;
    config.validate().map_err(|e| e.to_string())?;
    let swab_copy = swab_robot.clone();
    let plan = Plan { case: base.case.clone(), swab_robot, guess: base.guess, config: config.clone(), truth: None };
    let result = plan.run(progress).map_err(|e| e.to_string())?;
    let cancelled = || if progress.is_cancelled() { Err("cancelled".to_string()) } else { Ok(()) };
    cancelled()?;
    progress.set_stage("surfaces");
    // The console is shown the first margin: its full surface (for the metrics) and the
    // lighter console meshes (what goes over the network).
    let t = Instant::now();
    let full = crate::report::surfaces_of(&result, &config, 1).map_err(|e| e.to_string())?;
    let surfaces_s = t.elapsed().as_secs_f64();
    cancelled()?;
    let t = Instant::now();
    let console = crate::report::console_meshes(&result, &full, &config).ok_or("no margin computed")?;
    let console_s = t.elapsed().as_secs_f64();
    cancelled()?;
    let robot_from_image = result.nominal.image_from_robot.inverse();
    let t = Instant::now();
    let clearance = Arc::new(crate::mesh::clearance::Clearance::new(&full.margins.first().ok_or("no margin computed")?.0.mesh, &full.tumor, result.nominal.image_from_robot)?);
    tracing::info!("surfaces {surfaces_s:.2} s, console meshes {console_s:.2} s, clearance {:.2} s", t.elapsed().as_secs_f64());
    let elapsed = start.elapsed().as_secs_f64();
    let (_, first_metrics) = full.margins.first().ok_or("no margin computed")?;
    let first_surface = &console.margin;
    tracing::info!(
        "console meshes: margin {} → {} triangles, tumor {} → {} triangles, largest deviation from the full surfaces {:.3} mm",
        full.margins[0].0.mesh.triangles.len(),
        console.margin.mesh.triangles.len(),
        full.tumor.triangles.len(),
        console.tumor.triangles.len(),
        console.deviation_mm
    );
    let colours: Vec<ColorRGBA> = first_surface.thickness_mm.iter().map(|&t| convert::thickness_colour(t, 3.0)).collect();
    let white = ColorRGBA { r: 1.0, g: 1.0, b: 1.0, a: 1.0 };
    let margin_mesh = convert::triangle_marker(&first_surface.mesh, &robot_from_image, frame, stamp_ns, "margin", 0, white, Some(&colours));
    let tumor_mesh = convert::triangle_marker(&console.tumor, &robot_from_image, frame, stamp_ns, "tumor", 1, ColorRGBA { r: 0.9, g: 0.15, b: 0.15, a: 1.0 }, None);
    let mut clear = Marker { header: convert::header(frame, stamp_ns), action: Marker::DELETEALL, ..Default::default() };
    clear.pose.orientation.w = 1.0;
    let overlay = MarkerArray { markers: vec![clear, tumor_mesh.clone(), margin_mesh.clone(), convert::points_marker(&swab_copy, frame, stamp_ns)] };
    let risks = std::iter::once((first_surface, first_metrics))
        .map(|(s, m)| MarginRisk {
            header: convert::header(frame, stamp_ns),
            tolerance: alpha,
            overall_risk: m.risk,
            overall_risk_upper: m.risk_upper_95,
            n_registrations: m.members as u32,
            method: m.method.to_string(),
            margin_volume_cm3: m.margin_volume_cm3,
            kidney_in_margin_cm3: m.kidney_in_margin_cm3,
            mahalanobis_mean: m.shell_mahalanobis_mean,
            mahalanobis_std: m.shell_mahalanobis_std,
            registration_rmse_mm: result.registration.nominal_rmse_mm,
            compute_time_s: elapsed,
            vertex_thickness_mm: convert::per_marker_point(&s.mesh, &s.thickness_mm),
            vertex_point_risk: convert::per_marker_point(&s.mesh, &s.point_risk),
        })
        .collect();
    Ok(ComputeOutputs {
        response: ComputeMarginResponse {
            success: true,
            message: response_message(
                &format!(
                    "{} margin: risk {:.4} (alpha {alpha}) from {} swab points, Nr {nr}, swab noise sigma {:.2} mm ({})",
                    first_metrics.method,
                    first_metrics.risk,
                    swab_copy.len(),
                    result.registration.noise.used_mm,
                    if result.registration.noise.from_residuals { "estimated from the residuals" } else { "configured" }
                ),
                &crate::report::notes(&result.registration, &config),
            ),
            overall_risk: first_metrics.risk,
            overall_risk_upper: first_metrics.risk_upper_95,
            margin_volume_cm3: first_metrics.margin_volume_cm3,
            registration_rmse_mm: result.registration.nominal_rmse_mm,
            elapsed_s: elapsed,
        },
        margin_mesh,
        tumor_mesh,
        overlay,
        risks,
        registration: convert::registration_transform(&result.nominal.image_from_robot, frame, image_frame, stamp_ns),
        clearance,
    })
}

/// Node state, independent of DDS.
pub struct NodeCore {
    pub params: NodeParams,
    pub recorder: SwabRecorder,
    pub journal: Option<SwabJournal>,
    pub plan: Result<Arc<PlanBase>, String>,
    pub state: &'static str,
    pub message: String,
    pub malformed: u64,
    /// Kinematics samples received (valid, rejected or malformed) since start.
    pub received: u64,
    /// The running (or last) computation's progress and cancel flag.
    pub progress: Arc<JobProgress>,
    pub job: Option<JoinHandle<Result<ComputeOutputs, String>>>,
    pub last_frame: String,
}

impl NodeCore {
    /// Open the journal (recovering an interrupted swab) and load the plan; a plan that
    /// cannot be loaded is reported and refused at compute time, the node keeps serving.
    pub fn new(params: NodeParams, base_dir: Option<&Path>) -> Self {
        let mut recorder = SwabRecorder::new(params.swab.clone());
        let journal = match SwabJournal::open(&params.resolve(&params.journal_dir, None)) {
            Ok((j, rec)) => {
                if !rec.points.is_empty() {
                    tracing::info!("resumed {} swab points from {}", rec.points.len(), rec.from.as_ref().map(|p| p.display().to_string()).unwrap_or_default());
                }
                recorder.restore(rec.frame, rec.points);
                Some(j)
            }
            Err(e) => {
                tracing::error!("swab journal unavailable ({e}); points will not survive a restart");
                None
            }
        };
        let plan = load_plan(&params, base_dir).map(Arc::new).map_err(|e| e.to_string());
        let (state, message) = match &plan {
            Ok(_) => ("idle", String::new()),
            Err(e) => {
                tracing::error!("plan not loaded: {e}");
                ("error", format!("plan not loaded: {e}"))
            }
        };
        let last_frame = recorder.frame().unwrap_or("").to_string();
        let progress = Arc::new(JobProgress::new(params.risk_tolerance, Methods::Variable));
        Self { params, recorder, journal, plan, state, message, malformed: 0, received: 0, progress, job: None, last_frame }
    }

    pub fn on_pose(&mut self, msg: &PoseStamped) -> Verdict {
        let s = convert::tool_sample(msg);
        let v = self.recorder.offer(&s);
        if v == Verdict::Accepted {
            self.last_frame = s.frame_id.clone();
            if let Some(j) = self.journal.as_mut() {
                if let Err(e) = j.append(s.stamp_ns, &s.frame_id, &s.position_mm) {
                    tracing::error!("journal write failed: {e}");
                }
            }
        }
        v
    }

    pub fn on_gate(&mut self, joy: &Joy) {
        match joy.buttons.get(self.params.gate_button as usize) {
            Some(1) => self.start_swab(),
            Some(0) => self.stop_swab(),
            _ => TriggerResponse::default(),
        };
    }

    pub fn start_swab(&mut self) -> TriggerResponse {
        self.recorder.set_recording(true);
        if self.job.is_none() {
            self.state = "recording";
        }
        TriggerResponse { success: true, message: format!("recording ({} points so far)", self.recorder.points().len()) }
    }

    pub fn stop_swab(&mut self) -> TriggerResponse {
        self.recorder.set_recording(false);
        if self.job.is_none() && self.state == "recording" {
            self.state = "idle";
        }
        TriggerResponse { success: true, message: format!("stopped with {} points", self.recorder.points().len()) }
    }

    pub fn clear_swab(&mut self) -> TriggerResponse {
        self.recorder.clear();
        if let Some(j) = self.journal.take() {
            match j.rotate() {
                Ok(j) => self.journal = Some(j),
                Err(e) => tracing::error!("could not start a new journal: {e}"),
            }
        }
        TriggerResponse { success: true, message: "swab cleared (previous journal kept)".into() }
    }

    /// Start a computation, or refuse with a response saying why.
    pub fn start_compute(&mut self, req: &ComputeMarginRequest, stamp_ns: i64) -> Result<(), ComputeMarginResponse> {
        let refuse = |m: String| ComputeMarginResponse { success: false, message: m, ..Default::default() };
        if self.job.is_some() {
            return Err(refuse("a computation is already running; wait for its result".into()));
        }
        let base = self.plan.clone().map_err(|e| refuse(format!("cannot compute: {e}")))?;
        let (alpha, nr, methods, seed) = checked_request(req, &self.params).map_err(refuse)?;
        let n = self.recorder.points().len();
        if n < self.params.min_points {
            return Err(refuse(format!("too few swab points: {n} (need at least {})", self.params.min_points)));
        }
        let swab_robot = self.recorder.points().to_vec();
        let frame = if self.params.frame_id.is_empty() { self.recorder.frame().unwrap_or(&self.last_frame).to_string() } else { self.params.frame_id.clone() };
        let image_frame = self.params.image_frame.clone();
        let progress = Arc::new(JobProgress::new(alpha, methods));
        self.progress = progress.clone();
        self.state = "computing";
        tracing::info!("computing ({methods:?}) from {n} swab points, Nr {nr}, alpha {alpha}");
        self.job = Some(std::thread::spawn(move || {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| compute(&base, Job { swab_robot, alpha, nr, methods, seed, frame, image_frame, stamp_ns }, &progress)))
                .unwrap_or_else(|_| Err("internal error during the computation".into()))
        }));
        Ok(())
    }

    /// Ask the running computation, if any, to stop; it ends as [`JobEnd::Cancelled`].
    pub fn cancel_compute(&self) -> bool {
        if self.job.is_some() {
            self.progress.cancel();
            tracing::info!("cancelling the computation");
        }
        self.job.is_some()
    }

    /// The finished computation, if any.
    pub fn poll_compute(&mut self) -> Option<JobEnd> {
        if self.job.as_ref().is_some_and(|j| j.is_finished()) {
            let j = self.job.take()?;
            let r = j.join().unwrap_or_else(|_| Err("computation thread failed".into()));
            let end = match r {
                Ok(out) => {
                    self.state = "done";
                    self.message.clear();
                    JobEnd::Done(Box::new(out))
                }
                // A computation that stopped after a cancel was asked is cancelled, whatever
                // stage it stopped in; one that finished all the same is done.
                Err(_) if self.progress.is_cancelled() => {
                    self.state = "idle";
                    self.message = "computation cancelled".into();
                    tracing::info!("computation cancelled");
                    JobEnd::Cancelled
                }
                Err(e) => {
                    self.state = "error";
                    self.message = e.clone();
                    JobEnd::Failed(e)
                }
            };
            if self.recorder.is_recording() {
                self.state = "recording";
            }
            return Some(end);
        }
        None
    }

    pub fn status(&self, stamp_ns: i64) -> Status {
        let progress = if self.job.is_some() { self.progress.fraction() } else { 0.0 };
        Status {
            header: convert::header(&self.last_frame, stamp_ns),
            state: self.state.to_string(),
            points: self.recorder.points().len() as u32,
            dropped: (self.recorder.dropped.rejected() + self.malformed) as u32,
            received: self.received.min(u32::MAX as u64) as u32,
            progress,
            message: self.message.clone(),
        }
    }
}

pub fn now_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

/// Options of the DDS node.
pub struct RunOptions {
    pub namespace: String,
    pub node_name: String,
    pub remaps: std::collections::BTreeMap<String, String>,
    pub replay: Option<PathBuf>,
    pub replay_rate: f64,
    pub base_dir: Option<PathBuf>,
}

#[cfg(feature = "dds")]
pub mod action;
#[cfg(feature = "dds")]
pub mod dds;
#[cfg(feature = "dds")]
pub mod tools;

#[cfg(test)]
mod tests {
    use super::*;

    /// The service answer carries the planning report's notes: the exact ensemble's none,
    /// the raw grid's caveat, the calibrated grid's calibration.
    #[test]
    fn the_service_message_carries_the_report_notes() {
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let (raw, calibrated) = ("under-reports the positive-margin risk", "calibrated by 50 exact registrations");
        for (grid, calibration) in [(None, 250), (Some(1.0), 0), (Some(1.0), 50)] {
            let mut config = Config::default();
            config.registration.ensemble_grid_mm = grid;
            config.registration.ensemble_grid_calibration = calibration;
            let base = PlanBase { case: case.clone(), guess: swab.initial_guess, config };
            let job = Job { swab_robot: swab.points_robot.clone(), alpha: 0.1, nr: 200, methods: Methods::Variable, seed: 3, frame: "psm1".into(), image_frame: "image".into(), stamp_ns: 1 };
            let out = compute(&base, job, &JobProgress::new(0.1, Methods::Variable)).unwrap();
            let m = &out.response.message;
            assert!(out.response.success && m.starts_with("variable margin: risk"), "{m}");
            assert_eq!(m.contains(raw), grid.is_some() && calibration == 0, "{m}");
            assert_eq!(m.contains(calibrated), grid.is_some() && calibration == 50, "{m}");
        }
    }
}
