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
use crate::ros::watch::{FrameWatch, Watched};
use crate::swab::{SwabRecorder, Verdict};
use crate::volume::seg::SegmentSelector;

/// The plan the node computes against: case, initial guess and engine configuration, and
/// the surfaces of the case's structures at risk (image mm; the overlay shows them).
pub struct PlanBase {
    pub case: Case,
    pub guess: Iso3,
    pub config: Config,
    pub structure_meshes: Vec<crate::mesh::TriMesh>,
    /// The kidney surface simplified for `~/swab_guidance`, with each of its vertices' index in
    /// the case's surface (whose vertices the guidance map is over).
    pub guidance_mesh: (crate::mesh::TriMesh, Vec<u32>),
    /// What the live previews of this plan share.
    pub preview_cache: crate::preview::PreviewCache,
}

impl PlanBase {
    fn new(mut case: Case, guess: Iso3, config: Config, specs: &[crate::config::StructureSpec], segmentation: Option<&Path>) -> crate::Result<Self> {
        case.set_structures(specs, segmentation)?;
        // Shown, not scored (the risk is the voxels'): simplified to within
        // STRUCTURE_DISPLAY_ERROR_MM, so the overlay stays light on the wire.
        let structure_meshes = case.structures.iter().map(|s| crate::mesh::decimate(&crate::mesh::extract_surface(&s.mask, config.surface.smoothing_iterations), STRUCTURE_DISPLAY_ERROR_MM).0).collect();
        let guidance_mesh = crate::mesh::decimate(&case.surface, GUIDANCE_DISPLAY_ERROR_MM);
        Ok(PlanBase { case, guess, config, structure_meshes, guidance_mesh, preview_cache: Default::default() })
    }
}

/// How far (mm) a structure's overlay mesh may depart from its voxels' smoothed surface.
pub const STRUCTURE_DISPLAY_ERROR_MM: f64 = 0.25;

/// How far (mm) the kidney surface of `~/swab_guidance` may depart from the registration's:
/// a colour map over the organ, light on the wire (the phantom's 73 524 triangles become
/// about 3 700, 3.5 mm edges).
pub const GUIDANCE_DISPLAY_ERROR_MM: f64 = 0.1;

/// The structures a node scores: the engine config's, then `plan.structures`
/// (`SEGMENT[:TOLERANCE]`, from `plan.structures_file` when set).
fn structure_specs(p: &NodeParams, config: &Config, base_dir: Option<&Path>) -> crate::Result<Vec<crate::config::StructureSpec>> {
    let file = (!p.plan.structures_file.is_empty()).then(|| p.resolve(&p.plan.structures_file, base_dir));
    let mut specs = config.structures.clone();
    for (i, s) in p.plan.structures.iter().enumerate() {
        let spec = crate::config::StructureSpec::parse(s).map_err(|e| crate::error::ConfigError::field(&format!("plan.structures[{i}]"), s, e))?;
        specs.push(crate::config::StructureSpec { file: file.clone(), ..spec });
    }
    Ok(specs)
}

/// Load the plan named by the parameters (`base_dir` resolves relative paths).
pub fn load_plan(p: &NodeParams, base_dir: Option<&Path>) -> crate::Result<PlanBase> {
    let config = load_config(Preset::Default, (!p.engine_config.is_empty()).then(|| p.resolve(&p.engine_config, base_dir)).as_deref())?;
    let smoothing = config.surface.smoothing_iterations;
    let pp = &p.plan;
    let specs = structure_specs(p, &config, base_dir)?;
    if pp.segmentation.is_empty() {
        let case = Case::phantom(&TumorPlacement::default(), pp.phantom_seed, smoothing)?;
        let guess = if pp.initial_guess.is_empty() {
            simulate_swab(&case.surface, &SwabOptions::default(), pp.phantom_seed)?.initial_guess
        } else {
            crate::registration::io::read_transform(&p.resolve(&pp.initial_guess, base_dir))?
        };
        return PlanBase::new(case, guess, config, &specs, None);
    }
    if pp.initial_guess.is_empty() {
        return Err(crate::error::ConfigError::field("plan.initial_guess", "\"\"", "required with a segmentation file").into());
    }
    let seg = p.resolve(&pp.segmentation, base_dir);
    let tumor_file = (!pp.tumor_file.is_empty()).then(|| p.resolve(&pp.tumor_file, base_dir));
    let surface = (!pp.surface.is_empty()).then(|| p.resolve(&pp.surface, base_dir));
    let case = Case::from_files(&seg, &SegmentSelector::parse(&pp.kidney_segment), tumor_file.as_deref(), &SegmentSelector::parse(&pp.tumor_segment), surface.as_deref(), smoothing)?;
    let guess = crate::registration::io::read_transform(&p.resolve(&pp.initial_guess, base_dir))?;
    PlanBase::new(case, guess, config, &specs, Some(&seg))
}

/// Everything one computation publishes.
pub struct ComputeOutputs {
    pub response: ComputeMarginResponse,
    pub margin_mesh: Marker,
    pub tumor_mesh: Marker,
    pub overlay: MarkerArray,
    /// Where to swab next: the kidney surface (simplified), each vertex coloured by the gain
    /// of one more swab point there ([`crate::pipeline::Guidance`]).
    pub swab_guidance: Marker,
    pub risks: Vec<MarginRisk>,
    pub registration: TransformStamped,
    /// The published margin's cut surface and the tumor (full resolution, image frame) with
    /// the registration: the tool tip's live clearance.
    pub clearance: Arc<crate::mesh::clearance::Clearance>,
    /// The error model's check of this case (is the case inside the model?), as
    /// `(DiagnosticStatus level, message)`: `None` until the library reports one; then
    /// `/diagnostics` shows "not available".
    pub model_check: Option<(u8, String)>,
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
    /// A preview gives up at this time (cancels itself): see [`PREVIEW_TIME_LIMIT_S`].
    deadline: Option<Instant>,
}

/// A preview that has not finished after this long (s) gives up: the next one, on more
/// points, starts instead (the preview's gate on the error at the tumor keeps most previews
/// near a second).
pub const PREVIEW_TIME_LIMIT_S: f64 = 10.0;

impl JobProgress {
    /// The progress of a preview, which cancels itself after `limit_s`.
    pub fn with_deadline(alpha: f64, methods: Methods, limit_s: f64) -> Self {
        JobProgress { deadline: Some(Instant::now() + std::time::Duration::from_secs_f64(limit_s)), ..Self::new(alpha, methods) }
    }

    /// The deadline passed.
    pub fn timed_out(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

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
            deadline: None,
        }
    }

    /// Ask the computation to stop: it does within a fraction of a second (at its next
    /// ensemble batch, growth iteration or stage) and ends as cancelled.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::SeqCst);
    }

    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::SeqCst) || self.timed_out()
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
    /// The tool axis at each point (robot frame), or empty when some sample had no orientation.
    pub swab_axes: Vec<crate::math::Vector3>,
    pub alpha: f64,
    pub nr: usize,
    pub methods: Methods,
    pub seed: u64,
    pub frame: String,
    pub image_frame: String,
    pub stamp_ns: i64,
    /// Notes of the node's own for the reply (a swab split at a frame motion).
    pub notes: Vec<String>,
    /// The console meshes' simplification bound (mm).
    pub console_error_mm: f64,
}

/// Run one computation (on a worker thread). A cancel through `progress` ends it with
/// `Err("cancelled")`.
pub fn compute(base: &PlanBase, job: Job, progress: &JobProgress) -> Result<ComputeOutputs, String> {
    let Job { swab_robot, swab_axes, alpha, nr, methods, seed, frame, image_frame, stamp_ns, notes: node_notes, console_error_mm } = job;
    let (frame, image_frame) = (frame.as_str(), image_frame.as_str());
    let start = Instant::now();
    let mut config = base.config.clone();
    config.margin.alpha = alpha;
    config.ensemble.n_registrations = nr;
    config.margin.methods = methods;
    config.seed = seed;
    config.validate().map_err(|e| e.to_string())?;
    let swab_copy = swab_robot.clone();
    let plan = Plan { case: base.case.clone(), swab_robot, swab_axes, guess: base.guess, config: config.clone(), truth: None };
    let result = plan.run(progress).map_err(|e| e.to_string())?;
    let cancelled = || if progress.is_cancelled() { Err("cancelled".to_string()) } else { Ok(()) };
    cancelled()?;
    progress.set_stage("surfaces");
    // The console is shown the first margin: its full surface (for the metrics) and the
    // lighter console meshes (what goes over the network).
    let t = Instant::now();
    let full = crate::displayed::surfaces_of(&result, &config, 1).map_err(|e| e.to_string())?;
    let first_metrics = &crate::report::metrics(&result.roi, result.margins.first().ok_or("no margin computed")?, full.margins.first().ok_or("no margin computed")?);
    let surfaces_s = t.elapsed().as_secs_f64();
    cancelled()?;
    let t = Instant::now();
    let console = crate::displayed::console_meshes_within(&result, &full, &config, console_error_mm).ok_or("no margin computed")?;
    let console_s = t.elapsed().as_secs_f64();
    cancelled()?;
    let robot_from_image = result.nominal.image_from_robot.inverse();
    let t = Instant::now();
    let clearance = Arc::new(crate::mesh::clearance::Clearance::new(&full.margins.first().ok_or("no margin computed")?.mesh, &full.tumor, result.nominal.image_from_robot)?);
    tracing::info!("surfaces {surfaces_s:.2} s, console meshes {console_s:.2} s, clearance {:.2} s", t.elapsed().as_secs_f64());
    let elapsed = start.elapsed().as_secs_f64();
    let first_surface = &console.margin;
    tracing::info!(
        "console meshes: margin {} → {} triangles, tumor {} → {} triangles, largest deviation from the full surfaces {:.3} mm",
        full.margins[0].mesh.triangles.len(),
        console.margin.mesh.triangles.len(),
        full.tumor.triangles.len(),
        console.tumor.triangles.len(),
        console.deviation_mm
    );
    let colours: Vec<ColorRGBA> = first_surface.thickness_mm.iter().map(|&t| convert::thickness_colour(t, 3.0)).collect();
    let white = ColorRGBA { r: 1.0, g: 1.0, b: 1.0, a: 1.0 };
    // Markers survive tf: stamp zero (RViz and Foxglove then transform with the newest tf,
    // not at a stamp that leaves the tf buffer after its 10 s) and frame_locked (RViz keeps
    // them attached to their frame as the camera moves). A late console receives a latched
    // mesh long after it was computed.
    let marker = |m: Marker| Marker { frame_locked: true, ..m };
    let margin_mesh = marker(convert::triangle_marker(&first_surface.mesh, &robot_from_image, frame, 0, "margin", 0, white, Some(&colours)));
    let tumor_mesh = marker(convert::triangle_marker(&console.tumor, &robot_from_image, frame, 0, "tumor", 1, ColorRGBA { r: 0.9, g: 0.15, b: 0.15, a: 1.0 }, None));
    let mut clear = Marker { header: convert::header(frame, 0), action: Marker::DELETEALL, ..Default::default() };
    clear.pose.orientation.w = 1.0;
    // The structures at risk, each coloured by its risk under the first margin: green when
    // none of the ensemble enters it, through yellow to red at its tolerance.
    let first_method = first_metrics.method;
    let structures: Vec<&crate::pipeline::StructureResult> = result.structures.iter().filter(|r| r.method == first_method).collect();
    let mut markers = vec![clear, tumor_mesh.clone(), margin_mesh.clone(), marker(convert::points_marker(&swab_copy, frame, 0))];
    for (i, (r, mesh)) in structures.iter().zip(&base.structure_meshes).enumerate() {
        let mut c = convert::thickness_colour(r.tolerance - r.hits.upper_95().min(r.tolerance), r.tolerance);
        c.a = 0.6;
        markers.push(marker(convert::triangle_marker(mesh, &robot_from_image, frame, 0, &format!("structure: {}", r.name), 10 + i as i32, c, None)));
    }
    let overlay = MarkerArray { markers };
    let swab_guidance = marker(guidance_marker(base, &result.guidance, &robot_from_image, frame));
    let check = result.registration.model_check.as_ref();
    let risks = vec![margin_risk(frame, stamp_ns, alpha, first_surface, first_metrics, &result, &structures, elapsed, swab_copy.len())];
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
                &crate::report::notes(&result.registration, &config)
                    .into_iter()
                    .chain(crate::report::comparison_note(&result.roi, &result.margins))
                    .chain(crate::report::structure_notes(&crate::report::structure_metrics(&result.roi, &result.structures), alpha))
                    .chain(node_notes)
                    .collect::<Vec<_>>(),
            ),
            overall_risk: first_metrics.risk,
            overall_risk_upper: first_metrics.risk_upper_95,
            margin_volume_cm3: first_metrics.margin_volume_cm3,
            registration_rmse_mm: result.registration.nominal_rmse_mm,
            elapsed_s: elapsed,
            model_consistent: check.is_none_or(|c| c.consistent),
            model_check_p: check.map_or(f64::NAN, |c| c.p_value),
        },
        margin_mesh,
        tumor_mesh,
        overlay,
        swab_guidance,
        risks,
        registration: convert::registration_transform(&result.nominal.image_from_robot, frame, image_frame, stamp_ns),
        clearance,
        model_check: check.map(|c| (if c.consistent { DiagnosticStatus::OK } else { DiagnosticStatus::ERROR }, c.summary())),
    })
}

/// `~/margin_risk` (and `~/preview/margin_risk`) of the first margin of `result`: its per-vertex
/// arrays align with the points of the margin's TRIANGLE_LIST marker.
#[allow(clippy::too_many_arguments)]
fn margin_risk(frame: &str, stamp_ns: i64, alpha: f64, s: &crate::displayed::MarginSurface, m: &crate::report::MarginMetrics, result: &crate::pipeline::PlanResult, structures: &[&crate::pipeline::StructureResult], elapsed: f64, swab_points: usize) -> MarginRisk {
    let check = result.registration.model_check.as_ref();
    MarginRisk {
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
        model_consistent: check.is_none_or(|c| c.consistent),
        model_check_p: check.map_or(f64::NAN, |c| c.p_value),
        model_check: check.map_or_else(|| "model check: off".to_string(), |c| c.summary()),
        structure_names: structures.iter().map(|r| r.name.clone()).collect(),
        structure_tolerances: structures.iter().map(|r| r.tolerance).collect(),
        structure_risks: structures.iter().map(|r| r.hits.risk()).collect(),
        structure_risk_uppers: structures.iter().map(|r| r.hits.upper_95()).collect(),
        structure_conflicts: structures.iter().map(|r| r.conflict()).collect(),
        swab_points: swab_points.min(u32::MAX as usize) as u32,
        error_rms_at_tumor_mm: result.registration.error_rms_at_tumor_mm,
    }
}

/// What one preview publishes.
pub struct PreviewOutputs {
    /// `~/preview/margin_mesh` (the preview's variable margin, coloured by thickness) and
    /// `~/preview/margin_risk` (model check off, no structures: the final computation's);
    /// none while the swab is too short for a margin ([`crate::preview::PreviewOf::SwabMore`]).
    pub margin: Option<(Marker, MarginRisk)>,
    /// `~/swab_guidance` from the swab so far (none when its registration was refused).
    pub swab_guidance: Option<Marker>,
    /// This preview's entry of `~/preview/convergence`: swab points, ensemble error RMS at the
    /// tumor (NaN without a margin), its linearised prediction, risk bound, volume, time.
    pub entry: (u32, f64, f64, f64, f64, f64),
    /// Why there is no margin yet, in words.
    pub note: Option<String>,
}

/// One live preview ([`crate::ros::params::PreviewParams`], [`crate::preview`]): the variable
/// margin at the preview's α and Nr on the swab so far, its mesh and risk for `~/preview/…`,
/// and the guidance map of that swab. A cancel through `progress` ends it with an error.
pub fn compute_preview(base: &PlanBase, job: Job, progress: &JobProgress) -> Result<PreviewOutputs, String> {
    let Job { swab_robot, swab_axes, alpha, nr, seed, frame, stamp_ns, .. } = job;
    let config = crate::preview::preview_config(&base.config, alpha, nr, seed).map_err(|e| e.to_string())?;
    let p = crate::preview::run(&base.case, crate::preview::SwabSoFar { points: &swab_robot, axes: &swab_axes }, base.guess, &config, &base.preview_cache, progress).map_err(|e| e.to_string())?;
    if progress.is_cancelled() {
        return Err("cancelled".into());
    }
    let n = swab_robot.len();
    let n32 = n.min(u32::MAX as usize) as u32;
    let marked = |m: Marker| Marker { frame_locked: true, ..m };
    match &p.of {
        crate::preview::PreviewOf::Refused { reason } => Ok(PreviewOutputs { margin: None, swab_guidance: None, entry: (n32, f64::NAN, f64::NAN, f64::NAN, f64::NAN, p.total_s), note: Some(format!("no preview margin yet: {reason}")) }),
        crate::preview::PreviewOf::SwabMore { nominal, guidance, error_rms_mm, limit_mm } => {
            let robot_from_image = nominal.image_from_robot.inverse();
            Ok(PreviewOutputs {
                margin: None,
                swab_guidance: Some(marked(guidance_marker(base, guidance, &robot_from_image, &frame))),
                entry: (n32, f64::NAN, guidance.error_rms_mm, f64::NAN, f64::NAN, p.total_s),
                note: Some(format!("no preview margin yet: the swab's {n} points leave {error_rms_mm:.1} mm RMS of registration error at the tumor (a margin needs at most {limit_mm:.1} mm); swab where ~/swab_guidance is bright")),
            })
        }
        crate::preview::PreviewOf::Margin { result, surface, metrics } => {
            let robot_from_image = result.nominal.image_from_robot.inverse();
            let colours: Vec<ColorRGBA> = surface.thickness_mm.iter().map(|&t| convert::thickness_colour(t, 3.0)).collect();
            let white = ColorRGBA { r: 1.0, g: 1.0, b: 1.0, a: 0.8 };
            let margin_mesh = marked(convert::triangle_marker(&surface.mesh, &robot_from_image, &frame, 0, "preview margin", 0, white, Some(&colours)));
            let risk = margin_risk(&frame, stamp_ns, alpha, surface, metrics, result, &[], p.total_s, n);
            tracing::debug!("preview: plan {:.2} s, surface {:.2} s", p.plan_s, p.surface_s);
            Ok(PreviewOutputs {
                margin: Some((margin_mesh, risk)),
                swab_guidance: Some(marked(guidance_marker(base, &result.guidance, &robot_from_image, &frame))),
                entry: (n32, result.registration.error_rms_at_tumor_mm, result.guidance.error_rms_mm, metrics.risk_upper_95, metrics.margin_volume_cm3, p.total_s),
                note: None,
            })
        }
    }
}

/// The threads previews run on: as many as the machine has, at a lower priority (nice 10)
/// than the node's loop, so that a preview never holds up the kinematics it is computed from.
fn preview_pool() -> Option<Arc<rayon::ThreadPool>> {
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("preview-{i}"))
        .start_handler(|_| lower_priority())
        .build()
        .map_err(|e| tracing::warn!("no preview thread pool ({e}); previews are off"))
        .ok()
        .map(Arc::new)
}

/// Lower the calling thread's priority (Linux: a thread's nice value is its own).
fn lower_priority() {
    #[cfg(target_os = "linux")]
    if let Err(e) = rustix::process::setpriority_process(None, 10) {
        tracing::debug!("could not lower a preview thread's priority: {e}");
    }
}

/// `~/swab_guidance`: the kidney surface, simplified as the structures are, each vertex
/// coloured by its gain (viridis-like ramp from dark blue, none, to yellow, the largest).
fn guidance_marker(base: &PlanBase, g: &crate::pipeline::Guidance, robot_from_image: &Iso3, frame: &str) -> Marker {
    let (mesh, from) = &base.guidance_mesh;
    let gmax = g.gain_mm2.iter().copied().filter(|x| x.is_finite()).fold(0.0, f64::max).max(1e-12);
    let colours: Vec<ColorRGBA> = from
        .iter()
        .map(|&i| {
            let u = (g.gain_mm2.get(i as usize).copied().unwrap_or(0.0) / gmax).clamp(0.0, 1.0) as f32;
            ColorRGBA { r: 0.27 + 0.7 * u * u, g: 0.05 + 0.85 * u, b: 0.33 + 0.4 * u - 0.6 * u * u, a: 1.0 }
        })
        .collect();
    convert::triangle_marker(mesh, robot_from_image, frame, 0, "swab guidance", 2, ColorRGBA { r: 1.0, g: 1.0, b: 1.0, a: 1.0 }, (!mesh.is_empty()).then_some(colours.as_slice()))
}

/// The last computation, for `/diagnostics`.
#[derive(Debug, Clone)]
pub struct LastCompute {
    pub stamp_ns: i64,
    pub success: bool,
    pub message: String,
    pub overall_risk: f64,
    pub overall_risk_upper: f64,
    pub elapsed_s: f64,
    pub model_check: Option<(u8, String)>,
}

/// What the DDS side knows of the graph, for `/diagnostics`.
#[derive(Debug, Clone, Default)]
pub struct DdsHealth {
    pub domain_id: u16,
    pub service_mapping: String,
    pub kinematics_topic: String,
    pub kinematics_publishers: usize,
    /// Kinematics samples per second over the last diagnostics period.
    pub kinematics_hz: f64,
    /// Seconds since the last kinematics sample, if any came.
    pub kinematics_age_s: Option<f64>,
    pub gate_topic: String,
    pub gate_publishers: usize,
    pub watch_topic: String,
    pub watch_publishers: usize,
    /// Readers matched on the latched outputs (mesh, risk, registration, …).
    pub output_readers: usize,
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
    /// What moves the swab's frame (`frame_watch.topic`), when watched.
    pub watch: Option<FrameWatch>,
    pub watch_topic: String,
    /// Swabs split at a frame motion since start.
    pub splits: u64,
    /// Points set aside by those splits (kept in their journals).
    pub split_points: u64,
    /// With `frame_watch.on_motion: refuse`: why the swab is refused (until it is cleared).
    pub motion_refusal: Option<String>,
    pub last_compute: Option<LastCompute>,
    /// When the running computation was asked for.
    compute_started_ns: i64,
    /// The running live preview, its progress (and cancel flag), and the swab points it
    /// started from.
    pub preview_job: Option<JoinHandle<Result<PreviewOutputs, String>>>,
    preview_progress: Arc<JobProgress>,
    preview_points: usize,
    /// Previews published since the swab began, and their convergence entries.
    pub previews: u32,
    pub convergence: SwabConvergence,
    /// Bumped when the swab is cleared or split: a preview of the swab before is dropped.
    swab_epoch: u64,
    preview_epoch: u64,
    preview_pool: Option<Arc<rayon::ThreadPool>>,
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
        let watch_topic = params.frame_watch_topic_resolved();
        let watch = (!watch_topic.is_empty()).then(|| FrameWatch::new(params.frame_watch.tolerance_mm, params.frame_watch.tolerance_deg));
        Self {
            params,
            recorder,
            journal,
            plan,
            state,
            message,
            malformed: 0,
            received: 0,
            progress,
            job: None,
            last_frame,
            watch,
            watch_topic,
            splits: 0,
            split_points: 0,
            motion_refusal: None,
            last_compute: None,
            compute_started_ns: 0,
            preview_job: None,
            preview_progress: Arc::new(JobProgress::new(0.05, Methods::Variable)),
            preview_points: 0,
            previews: 0,
            convergence: SwabConvergence::default(),
            swab_epoch: 0,
            preview_epoch: 0,
            preview_pool: None,
        }
    }

    /// The swab began anew (cleared, or split at a frame motion): a running preview is
    /// stopped and dropped, the convergence starts over.
    fn new_swab(&mut self) {
        self.swab_epoch += 1;
        self.preview_points = 0;
        self.previews = 0;
        self.convergence = SwabConvergence::default();
        if self.preview_job.is_some() {
            self.preview_progress.cancel();
        }
        if let Ok(base) = &self.plan {
            base.preview_cache.forget_pose();
        }
    }

    /// The frame of the published outputs: `frame_id`, else the swab's.
    fn job_frame(&self) -> String {
        if self.params.frame_id.is_empty() { self.recorder.frame().unwrap_or(&self.last_frame).to_string() } else { self.params.frame_id.clone() }
    }

    /// The computation asked of the swab as recorded: its points, tool axes and frames.
    fn job(&self, alpha: f64, nr: usize, methods: Methods, seed: u64, stamp_ns: i64, notes: Vec<String>) -> Job {
        let frame = self.job_frame();
        Job {
            swab_robot: self.recorder.points().to_vec(),
            swab_axes: self.recorder.tool_axes(),
            alpha,
            nr,
            methods,
            seed,
            frame,
            image_frame: self.params.image_frame.clone(),
            stamp_ns,
            notes,
            console_error_mm: self.params.console_mesh_error_mm,
        }
    }

    /// Start a live preview when one is due: previews on, recording, no computation or
    /// preview running, the swab not refused, at least `min_points` and `preview.every_points`
    /// points, and `every_points` new ones since the last preview started. True when started.
    pub fn maybe_start_preview(&mut self, stamp_ns: i64) -> bool {
        let pv = &self.params.preview;
        let n = self.recorder.points().len();
        if !pv.enabled || !self.recorder.is_recording() || self.job.is_some() || self.preview_job.is_some() || self.motion_refusal.is_some() {
            return false;
        }
        if n < self.params.min_points.max(pv.every_points as usize) || n < self.preview_points + pv.every_points as usize {
            return false;
        }
        let Ok(base) = self.plan.clone() else { return false };
        if self.preview_pool.is_none() {
            self.preview_pool = preview_pool();
        }
        let Some(pool) = self.preview_pool.clone() else {
            self.params.preview.enabled = false;
            return false;
        };
        let job = self.job(pv.alpha, pv.n_registrations as usize, Methods::Variable, self.params.seed, stamp_ns, Vec::new());
        let progress = Arc::new(JobProgress::with_deadline(pv.alpha, Methods::Variable, PREVIEW_TIME_LIMIT_S));
        self.preview_progress = progress.clone();
        self.preview_points = n;
        self.preview_epoch = self.swab_epoch;
        tracing::debug!("preview from {n} swab points");
        self.preview_job = Some(std::thread::spawn(move || {
            lower_priority();
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pool.install(|| compute_preview(&base, job, &progress)))).unwrap_or_else(|_| Err("internal error during the preview".into()))
        }));
        true
    }

    /// The finished preview, if any, with `~/preview/convergence` updated; a cancelled or
    /// failed one (too few points for a margin, say) is logged and dropped, as is one of a swab
    /// since cleared or split.
    pub fn poll_preview(&mut self, stamp_ns: i64) -> Option<PreviewOutputs> {
        if !self.preview_job.as_ref().is_some_and(|j| j.is_finished()) {
            return None;
        }
        let r = self.preview_job.take()?.join().unwrap_or_else(|_| Err("preview thread failed".into()));
        match r {
            Ok(out) if self.preview_epoch == self.swab_epoch && !self.preview_progress.is_cancelled() => {
                let (n, err, predicted, upper, volume, t) = out.entry;
                match &out.note {
                    None => tracing::info!("preview from {n} swab points: error at the tumor {err:.3} mm RMS, risk bound {upper:.4} (alpha {}), {volume:.2} cm³, {t:.2} s", self.params.preview.alpha),
                    Some(note) => tracing::info!("preview from {n} swab points ({t:.2} s): {note}"),
                }
                self.previews += 1;
                let frame = self.job_frame();
                let c = &mut self.convergence;
                c.header = convert::header(&frame, stamp_ns);
                c.swab_points.push(n);
                c.error_rms_at_tumor_mm.push(err);
                c.predicted_error_rms_mm.push(predicted);
                c.overall_risk_upper.push(upper);
                c.margin_volume_cm3.push(volume);
                c.compute_time_s.push(t);
                Some(out)
            }
            Ok(_) => None,
            Err(_) if self.preview_progress.timed_out() && !self.preview_progress.cancel.load(Ordering::SeqCst) => {
                tracing::info!("preview from {} swab points gave up after {PREVIEW_TIME_LIMIT_S} s; the next starts {} points on", self.preview_points, self.params.preview.every_points);
                None
            }
            Err(_) if self.preview_progress.is_cancelled() => None,
            Err(e) => {
                tracing::warn!("preview from {} swab points failed: {e}", self.preview_points);
                None
            }
        }
    }

    /// A sample of the watched topic (`frame_watch.topic`). A motion beyond the tolerance
    /// while recording, with points recorded, splits the swab (the points so far stay in
    /// their journal, recording goes on in a new one) or, with `on_motion: refuse`, makes the
    /// computation refuse the swab until it is cleared.
    pub fn on_watch(&mut self, w: Watched) {
        let recording = self.recorder.is_recording();
        let Some(motion) = self.watch.as_mut().and_then(|watch| watch.offer(w, recording)) else { return };
        let n = self.recorder.points().len();
        if n == 0 {
            return;
        }
        let what = motion.describe(&self.watch_topic);
        if self.params.frame_watch.on_motion == "refuse" {
            if self.motion_refusal.is_none() {
                let m = format!("the swab spans a frame motion ({what} after {n} points): its points are in two frames; clear the swab (~/clear_swab) and swab again");
                tracing::warn!("{m}");
                self.message = m.clone();
                self.motion_refusal = Some(m);
            }
            return;
        }
        let kept = match self.journal.take() {
            Some(j) => {
                let old = j.bag_dir().to_path_buf();
                match j.rotate() {
                    Ok(j) => self.journal = Some(j),
                    Err(e) => tracing::error!("could not start a new journal: {e}"),
                }
                format!(" kept in {}", old.display())
            }
            None => String::new(),
        };
        let dropped = self.recorder.dropped;
        self.recorder.clear();
        self.recorder.dropped = dropped;
        self.new_swab();
        self.splits += 1;
        self.split_points += n as u64;
        self.message = format!("swab split at a frame motion ({what}): the {n} points before it{kept}; recording goes on in a new swab");
        tracing::warn!("{}", self.message);
    }

    pub fn on_pose(&mut self, msg: &PoseStamped) -> Verdict {
        let s = convert::tool_sample(msg);
        let v = self.recorder.offer(&s);
        if v == Verdict::Accepted {
            self.last_frame = s.frame_id.clone();
            if let Some(j) = self.journal.as_mut() {
                if let Err(e) = j.append(s.stamp_ns, &s.frame_id, &s.position_mm, s.orientation.as_ref()) {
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
        if !self.recorder.is_recording() {
            if let Some(w) = self.watch.as_mut() {
                w.restart();
            }
        }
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
        self.new_swab();
        self.motion_refusal = None;
        if let Some(w) = self.watch.as_mut() {
            w.restart();
        }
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
        if let Some(m) = &self.motion_refusal {
            return Err(refuse(format!("refused: {m}")));
        }
        let n = self.recorder.points().len();
        if n < self.params.min_points {
            return Err(refuse(format!("too few swab points: {n} (need at least {})", self.params.min_points)));
        }
        let mut notes = if self.splits > 0 {
            vec![format!("the swab was split at a frame motion ({} time(s)); this computation uses the {n} points since the last split ({} earlier points kept in their journals)", self.splits, self.split_points)]
        } else {
            Vec::new()
        };
        // The final computation takes precedence: a running preview yields at once (it stops
        // at its next ensemble batch or growth iteration, on its own thread, and is dropped).
        if self.preview_job.is_some() && !self.preview_progress.cancel.load(Ordering::SeqCst) {
            self.preview_progress.cancel();
            let m = format!("the live preview from {} swab points yielded to this computation", self.preview_points);
            tracing::info!("{m}");
            notes.push(m);
        }
        let job = self.job(alpha, nr, methods, seed, stamp_ns, notes);
        let progress = Arc::new(JobProgress::new(alpha, methods));
        self.progress = progress.clone();
        self.state = "computing";
        self.compute_started_ns = stamp_ns;
        tracing::info!("computing ({methods:?}) from {n} swab points, Nr {nr}, alpha {alpha}");
        self.job = Some(std::thread::spawn(move || {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| compute(&base, job, &progress)))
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
            let last = |success: bool, message: &str, r: Option<&ComputeOutputs>| LastCompute {
                stamp_ns: self.compute_started_ns,
                success,
                message: message.chars().take(300).collect(),
                overall_risk: r.map_or(f64::NAN, |o| o.response.overall_risk),
                overall_risk_upper: r.map_or(f64::NAN, |o| o.response.overall_risk_upper),
                elapsed_s: r.map_or(f64::NAN, |o| o.response.elapsed_s),
                model_check: r.and_then(|o| o.model_check.clone()),
            };
            self.last_compute = Some(match &r {
                Ok(out) => last(true, &out.response.message, Some(out)),
                Err(e) => last(false, e, None),
            });
            let end = match r {
                Ok(out) => {
                    self.state = "done";
                    // An inconsistent case says so on ~/status until the next computation.
                    self.message = match &out.model_check {
                        Some((level, m)) if *level != DiagnosticStatus::OK => m.clone(),
                        _ => String::new(),
                    };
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

    /// The node's `/diagnostics` (diagnostic_msgs/DiagnosticArray): the swab, the last
    /// computation, the error model's check of the case, and the DDS side's health.
    pub fn diagnostics(&self, stamp_ns: i64, node_fqn: &str, dds: &DdsHealth) -> DiagnosticArray {
        let kv = |k: &str, v: String| KeyValue { key: k.into(), value: v };
        let status = |level: u8, what: &str, message: String, values: Vec<KeyValue>| DiagnosticStatus { level, name: format!("{}: {what}", node_fqn.trim_start_matches('/')), message, hardware_id: node_fqn.into(), values };
        let d = &self.recorder.dropped;
        let swab_level = if self.motion_refusal.is_some() || self.state == "error" { DiagnosticStatus::WARN } else { DiagnosticStatus::OK };
        let swab_message = match (&self.motion_refusal, self.state) {
            (Some(m), _) => m.clone(),
            (None, "error") => self.message.clone(),
            _ => format!("{}, {} points", self.state, self.recorder.points().len()),
        };
        let swab = status(
            swab_level,
            "swab",
            swab_message,
            vec![
                kv("state", self.state.into()),
                kv("points", self.recorder.points().len().to_string()),
                kv("frame", self.recorder.frame().unwrap_or("").into()),
                kv("received", self.received.to_string()),
                kv("dropped", (d.rejected() + self.malformed).to_string()),
                kv("dropped invalid stamp", d.invalid_stamp.to_string()),
                kv("dropped wrong frame", d.wrong_frame.to_string()),
                kv("malformed", self.malformed.to_string()),
                kv("splits at a frame motion", self.splits.to_string()),
                kv("points set aside by splits", self.split_points.to_string()),
                kv("journal", self.journal.as_ref().map(|j| j.bag_dir().display().to_string()).unwrap_or_else(|| "unavailable".into())),
            ],
        );
        let computation = match &self.last_compute {
            None => status(DiagnosticStatus::STALE, "last computation", if self.job.is_some() { "computing".into() } else { "none yet".into() }, vec![kv("running", self.job.is_some().to_string())]),
            Some(c) => status(
                if c.success { DiagnosticStatus::OK } else { DiagnosticStatus::WARN },
                "last computation",
                c.message.clone(),
                vec![
                    kv("success", c.success.to_string()),
                    kv("requested at (ns)", c.stamp_ns.to_string()),
                    kv("overall risk", format!("{:.6}", c.overall_risk)),
                    kv("overall risk upper 95%", format!("{:.6}", c.overall_risk_upper)),
                    kv("elapsed (s)", format!("{:.2}", c.elapsed_s)),
                    kv("running", self.job.is_some().to_string()),
                ],
            ),
        };
        // The error model's verdict on the case (is it inside the model?), from the last
        // computation; before one, or with the check off, the slot says so.
        let model = match self.last_compute.as_ref().and_then(|c| c.model_check.clone()) {
            Some((level, message)) => status(level, "model check", message, vec![kv("verdict", if level == DiagnosticStatus::OK { "consistent" } else { "inconsistent: the risk is not a guarantee" }.into())]),
            None => status(DiagnosticStatus::STALE, "model check", "not available".into(), vec![kv("verdict", "not available".into())]),
        };
        let recording = self.recorder.is_recording();
        let (dds_level, dds_message) = if dds.kinematics_publishers == 0 {
            (DiagnosticStatus::WARN, format!("no publisher of {}", dds.kinematics_topic))
        } else if recording && dds.kinematics_age_s.is_none_or(|a| a > 1.0) {
            (DiagnosticStatus::WARN, format!("recording, but no sample on {} for over 1 s", dds.kinematics_topic))
        } else {
            (DiagnosticStatus::OK, format!("{} at {:.0} Hz", dds.kinematics_topic, dds.kinematics_hz))
        };
        let dds_status = status(
            dds_level,
            "DDS",
            dds_message,
            vec![
                kv("domain", dds.domain_id.to_string()),
                kv("service mapping", dds.service_mapping.clone()),
                kv("kinematics topic", dds.kinematics_topic.clone()),
                kv("kinematics publishers", dds.kinematics_publishers.to_string()),
                kv("kinematics rate (Hz)", format!("{:.1}", dds.kinematics_hz)),
                kv("last kinematics sample (s ago)", dds.kinematics_age_s.map_or("never".into(), |a| format!("{a:.2}"))),
                kv("gate topic", if dds.gate_topic.is_empty() { "(services only)".into() } else { dds.gate_topic.clone() }),
                kv("gate publishers", dds.gate_publishers.to_string()),
                kv("frame watch topic", if dds.watch_topic.is_empty() { "(none)".into() } else { dds.watch_topic.clone() }),
                kv("frame watch publishers", dds.watch_publishers.to_string()),
                kv("frame watch samples", self.watch.as_ref().map_or(0, |w| w.samples).to_string()),
                kv("output readers", dds.output_readers.to_string()),
            ],
        );
        DiagnosticArray { header: convert::header("", stamp_ns), status: vec![swab, computation, model, dds_status] }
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
            preview_running: self.preview_job.is_some(),
            previews: self.previews,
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
    /// The params files' `qos_overrides`, applied to the node's topics.
    pub qos: crate::ros::params::QosOverrides,
    /// The log lines to publish on `/rosout` (`None`: `--disable-rosout-logs`).
    pub rosout: Option<crate::ros::rosout::RosoutQueue>,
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
            let base = PlanBase::new(case.clone(), swab.initial_guess, config, &[], None).unwrap();
            let job = Job { swab_robot: swab.points_robot.clone(), swab_axes: swab.tool_axes_robot.clone(), alpha: 0.1, nr: 200, methods: Methods::Variable, seed: 3, frame: "psm1".into(), image_frame: "image".into(), stamp_ns: 1, notes: vec!["from the node".into()], console_error_mm: crate::displayed::CONSOLE_SIMPLIFY_MM };
            let out = compute(&base, job, &JobProgress::new(0.1, Methods::Variable)).unwrap();
            let m = &out.response.message;
            assert!(out.response.success && m.starts_with("variable margin: risk"), "{m}");
            assert_eq!(m.contains(raw), grid.is_some() && calibration == 0, "{m}");
            assert_eq!(m.contains(calibrated), grid.is_some() && calibration == 50, "{m}");
            assert!(m.ends_with("; note: from the node"), "{m}");
            // The meshes survive tf: stamp zero, frame_locked; the registration keeps its stamp.
            for mk in [&out.margin_mesh, &out.tumor_mesh].into_iter().chain(&out.overlay.markers) {
                assert!(mk.header.stamp.is_zero() && (mk.frame_locked || mk.action == Marker::DELETEALL), "{} {}", mk.ns, mk.frame_locked);
            }
            assert_eq!(out.registration.header.stamp.to_ns(), 1);
            // The model check reaches the node: its verdict in the reply, the risk message and
            // the diagnostics slot, the same one in each.
            let (level, text) = out.model_check.clone().expect("the check is on by default");
            let consistent = level == DiagnosticStatus::OK;
            assert!(text.starts_with("model check:") && out.risks[0].model_check == text, "{text}");
            assert_eq!((out.response.model_consistent, out.risks[0].model_consistent), (consistent, consistent));
            assert!(out.response.model_check_p > 0.0 && out.response.model_check_p <= 1.0 && out.response.model_check_p == out.risks[0].model_check_p);
            // The phantom's collecting system: scored in ~/margin_risk, shown in the overlay.
            let r = &out.risks[0];
            assert_eq!(r.structure_names, ["collecting system"]);
            assert_eq!((r.structure_tolerances.len(), r.structure_risks.len(), r.structure_risk_uppers.len(), r.structure_conflicts.len()), (1, 1, 1, 1));
            assert!(r.structure_risk_uppers[0] >= r.structure_risks[0] && r.structure_conflicts[0] == (r.structure_risk_uppers[0] > r.structure_tolerances[0]));
            let shown: Vec<&Marker> = out.overlay.markers.iter().filter(|m| m.ns == "structure: collecting system").collect();
            assert_eq!(shown.len(), 1);
            assert!(shown[0].points.len() > 300 && shown[0].points.len().is_multiple_of(3));
        }
    }

    /// A shipped bag fed through the node's recorder (its default filter, the coag pedal as
    /// the gate): the points and their tool axes.
    fn recorded(bag: &str) -> SwabRecorder {
        let (_, msgs) = crate::bag::read_bag(&Path::new(env!("CARGO_MANIFEST_DIR")).join("bags").join(bag)).unwrap();
        let mut rec = SwabRecorder::new(NodeParams::default().swab);
        for m in &msgs {
            if m.topic == crate::ros::demo_bag::PEDAL_TOPIC {
                rec.set_recording(decode_cdr::<Joy>(&m.data).unwrap().buttons[0] == 1);
            } else if m.topic == crate::ros::demo_bag::POSE_TOPIC {
                rec.offer(&convert::tool_sample(&decode_cdr::<PoseStamped>(&m.data).unwrap()));
            }
        }
        rec
    }

    /// The shipped bags hold what bags/README.md says: every pose with the tool's orientation;
    /// the model's own swab is consistent; the deformed kidney's swab is flagged, in the
    /// node's reply and risk message; the swab with a 1 mm tool-tip offset and the wrist
    /// articulated gives that offset back, within its stated uncertainty, when it is
    /// estimated (`registration.icp.tool_offset_prior_mm`), through the node's recorder.
    #[test]
    fn the_shipped_bags_say_what_they_hold() {
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let guess = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap().initial_guess;
        let job = |rec: &SwabRecorder| Job { swab_robot: rec.points().to_vec(), swab_axes: rec.tool_axes(), alpha: 0.1, nr: 200, methods: Methods::Variable, seed: 3, frame: "psm1".into(), image_frame: "image".into(), stamp_ns: 1, notes: Vec::new(), console_error_mm: crate::displayed::CONSOLE_SIMPLIFY_MM };
        let base = PlanBase::new(case.clone(), guess, Config::default(), &[], None).unwrap();
        for (bag, consistent) in [("phantom_swab", true), ("phantom_swab_deformed", false)] {
            let rec = recorded(bag);
            assert!(rec.points().len() > 500 && rec.tool_axes().len() == rec.points().len(), "{bag}: {} points, {} axes", rec.points().len(), rec.tool_axes().len());
            let out = compute(&base, job(&rec), &JobProgress::new(0.1, Methods::Variable)).unwrap();
            assert_eq!((out.response.model_consistent, out.risks[0].model_consistent), (consistent, consistent), "{bag}: {}", out.response.message);
            assert_eq!(out.response.message.contains(crate::registration::check::NOT_A_GUARANTEE), !consistent, "{bag}: {}", out.response.message);
        }
        let rec = recorded("phantom_swab_tool_offset");
        let mut config = Config::default();
        config.registration.icp.tool_offset_prior_mm = Some(1.0);
        let plan = Plan { case, swab_robot: rec.points().to_vec(), swab_axes: rec.tool_axes(), guess, config, truth: None };
        let (target, _) = plan.target().unwrap();
        let fit = plan.register(target.as_ref()).unwrap().fit;
        assert!((fit.tool_offset_mm - 1.0).abs() < 3.0 * fit.tool_offset_sd_mm && fit.tool_offset_sd_mm < 0.5, "ℓ̂ {} ± {} for a 1 mm offset", fit.tool_offset_mm, fit.tool_offset_sd_mm);
    }

    fn pose(x_mm: f64, stamp_ns: i64) -> PoseStamped {
        PoseStamped { header: convert::header("ECM", stamp_ns), pose: Pose { position: Point { x: x_mm / 1000.0, y: 0.0, z: 0.0 }, orientation: Quaternion::default() } }
    }

    fn camera(x_mm: f64) -> Watched {
        Watched::Pose(Iso3::translation(x_mm, 0.0, 0.0))
    }

    /// A camera motion mid-swab on the measured_cp path (frame ECM): split — the points
    /// before it stay in their journal, the computation gets only the newer ones and says so;
    /// refuse — the computation is refused until the swab is cleared. `/diagnostics` reports
    /// the split and shows the model check as not available.
    #[test]
    fn a_swab_spanning_a_camera_motion_is_split_or_refused() {
        let d = tempfile::tempdir().unwrap();
        for on_motion in ["split", "refuse"] {
            let mut p = NodeParams { measured_cp_topic: "/PSM1/measured_cp".into(), journal_dir: d.path().join(on_motion).display().to_string(), ..Default::default() };
            p.frame_watch.on_motion = on_motion.into();
            let mut core = NodeCore::new(p, None);
            assert_eq!(core.watch_topic, "/ECM/measured_cp");
            core.on_watch(camera(0.0));
            core.start_swab();
            for i in 0..40 {
                assert_eq!(core.on_pose(&pose(i as f64, 1 + i)), Verdict::Accepted);
            }
            core.on_watch(camera(0.4));
            assert_eq!(core.recorder.points().len(), 40, "within the tolerance");
            core.on_watch(camera(25.0));
            for i in 0..25 {
                core.on_pose(&pose(100.0 + i as f64, 100 + i));
            }
            let health = DdsHealth { kinematics_topic: "/PSM1/measured_cp".into(), kinematics_publishers: 1, kinematics_age_s: Some(0.01), ..Default::default() };
            let diag = core.diagnostics(5, "/safemargin", &health);
            let value = |name: &str, key: &str| diag.status.iter().find(|s| s.name == format!("safemargin: {name}")).and_then(|s| s.values.iter().find(|v| v.key == key)).map(|v| v.value.clone()).unwrap();
            let model = diag.status.iter().find(|s| s.name == "safemargin: model check").unwrap();
            assert_eq!((model.level, model.message.as_str()), (DiagnosticStatus::STALE, "not available"));
            if on_motion == "split" {
                assert_eq!(core.recorder.points().len(), 25, "the swab restarted at the motion");
                assert!(core.message.contains("swab split at a frame motion (/ECM/measured_cp moved 25.0 mm") && core.message.contains("the 40 points before it kept in"), "{}", core.message);
                assert_eq!((value("swab", "splits at a frame motion"), value("swab", "points set aside by splits")), ("1".to_string(), "40".to_string()));
                let (_, old) = crate::bag::read_bag(&d.path().join("split/swab_000000")).unwrap();
                assert_eq!(old.len(), 40, "the part before the motion is kept");
                let (_, new) = crate::bag::read_bag(&d.path().join("split/swab_000001")).unwrap();
                assert_eq!(new.len(), 25);
                assert!(core.start_compute(&ComputeMarginRequest::default(), 1).is_ok(), "25 points are enough");
                core.cancel_compute();
                while core.poll_compute().is_none() {
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
            } else {
                assert_eq!(core.recorder.points().len(), 65);
                let e = core.start_compute(&ComputeMarginRequest::default(), 1).unwrap_err();
                assert!(!e.success && e.message.contains("spans a frame motion") && e.message.contains("~/clear_swab"), "{}", e.message);
                assert_eq!(diag.status[0].level, DiagnosticStatus::WARN);
                core.clear_swab();
                assert!(core.motion_refusal.is_none());
            }
        }
    }

    /// The live preview: due every `preview.every_points` new points while recording, one at a
    /// time; a final computation asked during one is started at once and the preview yields
    /// (dropped, said in the reply); finished previews carry their swab and the ensemble's
    /// error at the tumor, which falls as the swab grows; `~/preview/convergence` keeps one
    /// entry per preview and starts over with a cleared swab.
    #[test]
    fn previews_follow_the_swab_and_yield_to_the_final_computation() {
        let d = tempfile::tempdir().unwrap();
        let mut p = NodeParams { measured_cp_topic: "/PSM1/measured_cp".into(), journal_dir: d.path().display().to_string(), ..Default::default() };
        p.frame_watch.topic = String::new();
        p.preview.every_points = 100;
        let mut core = NodeCore::new(p, None);
        let smoothing = Config::default().surface.smoothing_iterations;
        let case = Case::phantom(&TumorPlacement::default(), 1, smoothing).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let mut fed = 0;
        let mut feed = |core: &mut NodeCore, upto: usize| {
            for (i, q) in swab.points_robot.iter().enumerate().take(upto).skip(fed) {
                let m = PoseStamped { header: convert::header("PSM1_base", 1 + i as i64), pose: Pose { position: Point { x: q.x / 1000.0, y: q.y / 1000.0, z: q.z / 1000.0 }, orientation: Quaternion::default() } };
                core.on_pose(&m);
            }
            fed = upto;
        };
        let wait_preview = |core: &mut NodeCore| loop {
            core.preview_job.as_ref()?;
            if let Some(out) = core.poll_preview(5) {
                return Some(out);
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        };
        core.start_swab();
        feed(&mut core, 99);
        assert!(!core.maybe_start_preview(1), "99 points: not due");
        feed(&mut core, 120);
        assert!(core.maybe_start_preview(1), "120 points: due");
        assert!(!core.maybe_start_preview(1), "one preview at a time");
        assert!(core.status(1).preview_running);
        // The final computation, asked while the preview runs: started at once, the preview
        // cancelled and dropped.
        core.start_compute(&ComputeMarginRequest { risk_tolerance: 0.1, n_registrations: 200, method: "variable".into(), seed: 0 }, 2).unwrap();
        assert!(core.preview_progress.is_cancelled());
        assert!(!core.maybe_start_preview(1), "no preview while the computation runs");
        let end = loop {
            if let Some(e) = core.poll_compute() {
                break e;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        };
        let JobEnd::Done(out) = end else { panic!("the computation did not finish") };
        assert!(out.response.message.contains("the live preview from 120 swab points yielded to this computation"), "{}", out.response.message);
        assert!(wait_preview(&mut core).is_none(), "the yielded preview is dropped");
        assert_eq!((core.previews, core.convergence.swab_points.len()), (0, 0));
        // The next is due 100 points after the one that yielded; previews run to their end at
        // 220, 400 and all points.
        feed(&mut core, 219);
        assert!(!core.maybe_start_preview(3), "219 points: not due");
        let mut got = Vec::new();
        for upto in [220, 400, swab.points_robot.len()] {
            feed(&mut core, upto);
            assert!(core.maybe_start_preview(3), "due at {upto}");
            got.push(wait_preview(&mut core).expect("a finished preview"));
        }
        for (out, n) in got.iter().zip([220u32, 400, swab.points_robot.len() as u32]) {
            let (mesh, r) = out.margin.as_ref().unwrap_or_else(|| panic!("{n} points: {:?}", out.note));
            assert_eq!((r.swab_points, r.n_registrations, r.tolerance, r.method.as_str()), (n, 2000, 0.05, "variable"));
            assert!(r.overall_risk_upper <= 0.05 && r.structure_names.is_empty() && r.model_check == "model check: off", "{r:?}");
            let pts = mesh.points.len();
            assert!(pts > 0 && pts.is_multiple_of(3) && mesh.colors.len() == pts && r.vertex_thickness_mm.len() == pts);
            assert!(mesh.frame_locked && mesh.ns == "preview margin" && out.swab_guidance.as_ref().is_some_and(|g| g.points.len() > 3000));
        }
        let c = &core.convergence;
        assert_eq!(c.swab_points, [220, 400, swab.points_robot.len() as u32]);
        assert_eq!((core.previews, core.status(4).previews), (3, 3));
        let e = &c.error_rms_at_tumor_mm;
        eprintln!("preview error at the tumor {e:?} mm (linearised {:?}), volume {:?} cm³, time {:?} s", c.predicted_error_rms_mm, c.margin_volume_cm3, c.compute_time_s);
        assert!(e[2] < e[0] && c.predicted_error_rms_mm[2] < c.predicted_error_rms_mm[0], "the error at the tumor falls as the swab grows: {e:?}");
        core.clear_swab();
        assert_eq!((core.previews, core.convergence.swab_points.len()), (0, 0));
    }

    /// The shipped bag's swab is a trace: its first 100 and 200 points do not pin the pose down
    /// near the tumor (their ensembles' errors there 9.9 and 3.4 mm RMS; grown, the second
    /// took 43 s), and the preview says so (the error and the guidance, no margin) at once;
    /// the whole swab gives a margin within the preview's α, its error below the limit.
    #[test]
    fn a_preview_of_a_short_stroke_shows_where_to_swab_instead_of_a_margin() {
        let rec = recorded("phantom_swab");
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let guess = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap().initial_guess;
        let base = PlanBase::new(case, guess, Config::default(), &[], None).unwrap();
        let job = |n: usize| Job { swab_robot: rec.points()[..n].to_vec(), swab_axes: rec.tool_axes()[..n].to_vec(), alpha: 0.05, nr: 2000, methods: Methods::Variable, seed: 1, frame: "PSM1_base".into(), image_frame: "ct".into(), stamp_ns: 1, notes: Vec::new(), console_error_mm: 0.05 };
        let limit = crate::preview::PREVIEW_MAX_ERROR_OF_PADDING * Config::default().grid.roi_padding_mm;
        for n in [100, 200] {
            let short = compute_preview(&base, job(n), &JobProgress::new(0.05, Methods::Variable)).unwrap();
            assert!(short.margin.is_none() && short.note.as_ref().is_some_and(|m| m.contains("no preview margin yet")), "{n}: {:?}", short.note);
            let note = short.note.clone().unwrap_or_default();
            let stopped: f64 = note.split(" points leave ").nth(1).and_then(|r| r.split(' ').next()).and_then(|x| x.parse().ok()).unwrap_or(0.0);
            assert!(stopped > limit, "{n}: {note}");
            assert!(short.entry.0 == n as u32 && short.entry.1.is_nan() && short.swab_guidance.as_ref().is_some_and(|g| g.points.len() > 3000), "{n}: {:?}", short.entry);
            assert!(short.entry.5 < PREVIEW_TIME_LIMIT_S, "{n}: {:?}", short.entry);
        }
        let all = compute_preview(&base, job(rec.points().len()), &JobProgress::new(0.05, Methods::Variable)).unwrap();
        let (_, r) = all.margin.as_ref().expect("a margin from the whole swab");
        assert!(r.overall_risk_upper <= 0.05 && all.entry.2 <= limit && all.note.is_none(), "{:?}", all.entry);
    }
}
