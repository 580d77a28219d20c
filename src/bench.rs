//! `safemargin bench`: the pipeline on a built-in or real case with wall time per phase,
//! registrations per second, growth iterations, peak memory, threads and the machine.

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use crate::config::Config;
use crate::error::Result;
use crate::phantom::{implant_tumor, simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::{Case, CaseSource, Plan};
use crate::volume::seg::{SegmentSelector, Segmentation};

#[derive(Debug, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub logical_cpus: usize,
    pub threads: usize,
    pub memory_gib: f64,
}

pub fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown".into());
    let memory_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("MemTotal")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()))
        .map_or(0.0, |kb| kb / 1024.0 / 1024.0);
    Machine { cpu, logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()), threads: rayon::current_num_threads(), memory_gib }
}

/// Peak resident memory of this process (MiB), from /proc/self/status VmHWM.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()))
        .map_or(0.0, |kb| kb / 1024.0)
}

#[derive(Debug, Serialize)]
pub struct BenchMargin {
    pub method: String,
    pub seconds: f64,
    pub iterations: usize,
    pub risk: f64,
    /// The displayed margin (grown voxels and the partial-volume band).
    pub margin_volume_cm3: f64,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub case: String,
    pub n_registrations: usize,
    pub swab_points: usize,
    pub target_points: usize,
    pub metric: String,
    pub ensemble_grid_mm: Option<f64>,
    /// Exact registrations calibrating the grid ensemble (included in `ensemble_s`).
    pub grid_calibration_members: Option<usize>,
    pub spacing_mm: f64,
    pub load_and_surface_s: f64,
    /// Target, global search and multi-start ICP.
    pub nominal_registration_s: f64,
    /// Of which the global pose search (`registration.global_search`).
    #[serde(default)]
    pub global_search_s: f64,
    /// The model check (`registration.model_check`: its white-noise simulations).
    #[serde(default)]
    pub model_check_s: f64,
    pub ensemble_s: f64,
    pub registrations_per_s: f64,
    pub mean_icp_iterations: f64,
    pub distance_fields_s: f64,
    pub margins: Vec<BenchMargin>,
    /// The structures at risk under every margin (the phantom's collecting system), and how
    /// many structure × margin scores that was.
    #[serde(default)]
    pub structures_s: f64,
    #[serde(default)]
    pub structure_scores: usize,
    /// The swab guidance map (`registration::guidance`) over every vertex of the kidney
    /// surface, and how many vertices.
    #[serde(default)]
    pub guidance_s: f64,
    #[serde(default)]
    pub guidance_vertices: usize,
    /// The node's live preview ([`crate::preview`]) of the same swab at Nr
    /// [`PREVIEW_BENCH_NR`], α [`PREVIEW_BENCH_ALPHA`], after the run: its whole time (plan and
    /// displayed surface) and its phases.
    #[serde(default)]
    pub preview: Option<BenchPreview>,
    pub outputs_s: f64,
    pub end_to_end_s: f64,
    pub peak_rss_mib: f64,
    /// The node's live clearance (`~/tool_clearance`): mean time of one tool-tip query
    /// (signed distance to the first margin's cut surface and to the tumor), measured after
    /// the run over `tool_clearance_samples` tips within 5 mm of the tumor surface.
    pub tool_clearance_us_per_sample: f64,
    pub tool_clearance_samples: usize,
    pub machine: Machine,
}

/// The live preview's settings in the benchmark (the issue's: Nr 2000, α 0.05).
pub const PREVIEW_BENCH_NR: usize = 2000;
pub const PREVIEW_BENCH_ALPHA: f64 = 0.05;

#[derive(Debug, Serialize)]
pub struct BenchPreview {
    pub n_registrations: usize,
    pub alpha: f64,
    /// A preview once the node's earlier previews made what they share
    /// ([`crate::preview::PreviewCache`]: target, working grid, distance grid, tumor surface).
    pub total_s: f64,
    /// The node's first preview (nothing shared yet).
    pub first_s: f64,
    pub nominal_registration_s: f64,
    pub ensemble_s: f64,
    pub distance_fields_s: f64,
    pub growth_s: f64,
    pub guidance_s: f64,
    pub surface_s: f64,
    pub mesh_triangles: usize,
}

/// Time one live preview of `plan`'s swab.
fn time_preview(plan: &Plan) -> Result<BenchPreview> {
    let config = crate::preview::preview_config(&plan.config, PREVIEW_BENCH_ALPHA, PREVIEW_BENCH_NR, plan.config.seed)?;
    // The node's second preview onward: the case's tumor surface made already.
    let cache = crate::preview::PreviewCache::default();
    let swab = || crate::preview::SwabSoFar { points: &plan.swab_robot, axes: &plan.swab_axes };
    let first = crate::preview::run(&plan.case, swab(), plan.guess, &config, &cache, &())?.total_s;
    let p = crate::preview::run(&plan.case, swab(), plan.guess, &config, &cache, &())?;
    let crate::preview::PreviewOf::Margin { result, surface, .. } = &p.of else {
        return Err(crate::error::MarginError::Invalid("the benchmark's swab is too short for a preview margin".into()).into());
    };
    let t = &result.timings;
    Ok(BenchPreview {
        n_registrations: PREVIEW_BENCH_NR,
        alpha: PREVIEW_BENCH_ALPHA,
        total_s: p.total_s,
        first_s: first,
        nominal_registration_s: p.register_s,
        ensemble_s: t.ensemble_s,
        distance_fields_s: t.distance_fields_s,
        growth_s: t.growth_s.iter().map(|(_, s)| s).sum(),
        guidance_s: t.guidance_s,
        surface_s: p.surface_s,
        mesh_triangles: surface.mesh.triangles.len(),
    })
}

/// The benchmark case: the phantom (or a real kidney with an implanted 25 mm tumor) and a
/// simulated 553-point swab, seed 1.
fn bench_plan(config: Config, real_kidney: Option<(&Path, &str)>) -> Result<(Plan, String)> {
    let smoothing = config.surface.smoothing_iterations;
    let placement = TumorPlacement::default();
    let (case, name) = match real_kidney {
        None => (Case::phantom(&placement, 1, smoothing)?, "built-in phantom".to_string()),
        Some((path, seg)) => {
            let s = Segmentation::load(path)?;
            let kidney = s.mask(&SegmentSelector::parse(seg))?;
            let (tumor, _) = implant_tumor(&kidney, &placement, 1)?;
            let kidney_only = crate::volume::Mask { geometry: kidney.geometry.clone(), data: kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| k & (t ^ 1)).collect() };
            let src = CaseSource::Phantom { seed: 1, placement };
            (Case::from_masks(src, kidney_only, tumor, smoothing)?, format!("{} + 25 mm tumor", path.display()))
        }
    };
    let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1)?;
    Ok((Plan { case, swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config, truth: Some(swab.robot_from_image.inverse()) }, name))
}

/// What [`export_peers`] wrote, and our own rates on exactly those members.
#[derive(Debug, Serialize)]
pub struct PeerExport {
    pub case: String,
    pub members: usize,
    pub swab_points: usize,
    pub target_points: usize,
    pub tumor_centre: [f64; 3],
    pub icp: crate::registration::icp::IcpOptions,
    pub ours_exact_registrations_per_s: f64,
    pub ours_exact_mean_iterations: f64,
    pub ours_grid_registrations_per_s: f64,
    pub ours_grid_mean_iterations: f64,
    pub ours_grid_mm: f64,
    pub threads: usize,
    /// Files (little-endian f64, row-major) and their shapes.
    pub files: Vec<(String, Vec<usize>)>,
}

fn write_f64(dir: &Path, name: &str, values: &[f64]) -> Result<()> {
    let mut bytes = Vec::with_capacity(values.len() * 8);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let path = dir.join(name);
    std::fs::write(&path, bytes).map_err(|e| crate::error::OutputError::io(path, e))?;
    Ok(())
}

/// The 4×4 matrix of a transform, row-major.
fn iso16(t: &crate::math::Iso3) -> [f64; 16] {
    let mut out = [0.0; 16];
    out.copy_from_slice(t.to_homogeneous().transpose().as_slice());
    out
}

/// Export the ensemble problem of the benchmark for other ICP libraries (bench/peers/): the
/// target surface vertices with normals, and for each of the first `members` members its
/// starting swab (noise and perturbation applied, in the image frame) and P_i, plus our error
/// transforms E_i from the exact point-to-plane search and from the `grid_mm` grid, timed
/// on exactly these members.
pub fn export_peers(config: Config, real_kidney: Option<(&Path, &str)>, dir: &Path, members: usize, grid_mm: f64) -> Result<PeerExport> {
    use crate::registration::{ensemble, grid::GridTarget, target::MeshTarget};
    config.validate()?;
    let (plan, name) = bench_plan(config, real_kidney)?;
    std::fs::create_dir_all(dir).map_err(|e| crate::error::OutputError::io(dir.to_path_buf(), e))?;
    let (target, _) = plan.target()?;
    let nominal = plan.register(target.as_ref())?;
    let swab_image: Vec<crate::math::Point3> = plan.swab_robot.iter().map(|p| nominal.image_from_robot * p).collect();
    let centre = crate::registration::centroid(&swab_image);
    let (mut eopts, noise) = plan.ensemble_options(&nominal, &swab_image);
    eopts.n_registrations = members;
    let seed = plan.config.seed;
    let mut sources = Vec::with_capacity(members * swab_image.len() * 3);
    let mut perturb = Vec::with_capacity(members * 16);
    for i in 0..members {
        let (pts, p, _) = ensemble::member_start(i, &swab_image, &centre, &eopts, seed)?;
        sources.extend(pts.iter().flat_map(|q| [q.x, q.y, q.z]));
        perturb.extend(iso16(&p));
    }
    let surface = &plan.case.surface;
    let normals = surface.vertex_normals();
    let target_xyzn: Vec<f64> = surface.vertices.iter().zip(&normals).flat_map(|(p, n)| [p.x, p.y, p.z, n.x, n.y, n.z]).collect();
    let mut icp_p2plane = plan.config.registration.icp;
    icp_p2plane.metric = crate::registration::icp::IcpMetric::PointToPlane;
    // The peers get the tolerance as a number.
    icp_p2plane.tol_rmse_relative = Some(icp_p2plane.rmse_tolerance());
    let mesh = MeshTarget::new(surface)?;
    let time = |t: &dyn crate::registration::target::Target| -> Result<(f64, f64, Vec<f64>)> {
        let t0 = Instant::now();
        let e = ensemble::run(&swab_image, t, &eopts, &icp_p2plane, nominal.fit.rmse_mm, seed, true, None)?;
        let rate = members as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        let iters = e.members.iter().map(|m| m.iterations).sum::<usize>() as f64 / members.max(1) as f64;
        Ok((rate, iters, e.members.iter().flat_map(|m| iso16(&m.error)).collect()))
    };
    let (exact_rate, exact_it, exact_e) = time(&mesh)?;
    let grid = GridTarget::around(surface, &swab_image, plan.ensemble_reach_mm(&swab_image, noise.used_mm), grid_mm, &mesh)?;
    let (grid_rate, grid_it, grid_e) = time(&grid)?;
    let s = swab_image.len();
    let files = vec![
        ("target_xyz_normal.f64".to_string(), vec![surface.vertices.len(), 6]),
        ("sources.f64".to_string(), vec![members, s, 3]),
        ("perturbation.f64".to_string(), vec![members, 4, 4]),
        ("ours_exact_error.f64".to_string(), vec![members, 4, 4]),
        ("ours_grid_error.f64".to_string(), vec![members, 4, 4]),
    ];
    write_f64(dir, &files[0].0, &target_xyzn)?;
    write_f64(dir, &files[1].0, &sources)?;
    write_f64(dir, &files[2].0, &perturb)?;
    write_f64(dir, &files[3].0, &exact_e)?;
    write_f64(dir, &files[4].0, &grid_e)?;
    let tc = plan.case.tumor_centre();
    let export = PeerExport {
        case: name,
        members,
        swab_points: s,
        target_points: surface.vertices.len(),
        tumor_centre: [tc.x, tc.y, tc.z],
        icp: icp_p2plane,
        ours_exact_registrations_per_s: exact_rate,
        ours_exact_mean_iterations: exact_it,
        ours_grid_registrations_per_s: grid_rate,
        ours_grid_mean_iterations: grid_it,
        ours_grid_mm: grid_mm,
        threads: rayon::current_num_threads(),
        files,
    };
    let path = dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&export).map_err(|e| crate::error::OutputError::io(path.clone(), std::io::Error::other(e)))?).map_err(|e| crate::error::OutputError::io(path, e))?;
    Ok(export)
}

/// One tool-tip clearance query, timed one at a time as the node makes them (one per
/// kinematics sample): tips at the tumor surface's vertices moved by up to ±5 mm along each
/// axis (deterministic), in the robot frame. Returns (µs per query, queries).
fn time_clearance(result: &crate::pipeline::PlanResult, config: &Config) -> Result<(f64, usize)> {
    let surfaces = crate::displayed::surfaces_of(result, config, 1)?;
    let Some(margin) = surfaces.margins.first() else { return Ok((f64::NAN, 0)) };
    let clearance = crate::mesh::clearance::Clearance::new(&margin.mesh, &surfaces.tumor, result.nominal.image_from_robot).map_err(|msg| crate::error::OutputError::Other { path: "tool clearance".into(), msg })?;
    let robot_from_image = result.nominal.image_from_robot.inverse();
    let v = &surfaces.tumor.vertices;
    let n = 20_000.min(v.len() * 10).max(1);
    let mut state = 0x5AFEu64;
    let mut unit = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let tips: Vec<crate::math::Point3> = (0..n).map(|i| robot_from_image * (v[i % v.len().max(1)] + crate::math::Vector3::new(unit(), unit(), unit()) * 5.0)).collect();
    let t = Instant::now();
    let mut sink = 0.0;
    for p in &tips {
        let c = clearance.at_robot(p);
        sink += c.to_cut_surface_mm + c.to_tumor_mm;
    }
    let us = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    std::hint::black_box(sink);
    Ok((us, n))
}

impl BenchReport {
    /// The text `safemargin bench` prints: the case and machine, then the time of each phase
    /// (`outputs`: writing them too).
    pub fn text(&self, outputs: bool) -> String {
        use std::fmt::Write;
        let r = self;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "case: {} | Nr {} | {} swab points | {} to {} target points | grid {} mm | {} threads on {} ({} logical CPUs, {:.0} GiB)",
            r.case, r.n_registrations, r.swab_points, r.metric, r.target_points, r.spacing_mm, r.machine.threads, r.machine.cpu, r.machine.logical_cpus, r.machine.memory_gib
        );
        let _ = writeln!(s, "  load + surface        {:8.2} s", r.load_and_surface_s);
        let _ = writeln!(s, "  nominal registration  {:8.2} s", r.nominal_registration_s);
        let _ = writeln!(s, "  model check           {:8.2} s", r.model_check_s);
        let _ = writeln!(
            s,
            "  ensemble              {:8.2} s  ({:.0} registrations/s, {:.1} ICP iterations each{})",
            r.ensemble_s,
            r.registrations_per_s,
            r.mean_icp_iterations,
            r.ensemble_grid_mm
                .map(|h| match r.grid_calibration_members {
                    Some(m) => format!(", {h} mm distance grid calibrated by {m} exact"),
                    None => format!(", raw {h} mm distance grid"),
                })
                .unwrap_or_default()
        );
        let _ = writeln!(s, "  distance fields       {:8.2} s", r.distance_fields_s);
        for m in &r.margins {
            let _ = writeln!(s, "  growth ({:<8})      {:8.2} s  ({} iterations, risk {:.4}, {:.2} cm³)", m.method, m.seconds, m.iterations, m.risk, m.margin_volume_cm3);
        }
        let _ = writeln!(s, "  swab guidance         {:8.3} s  ({} surface vertices)", r.guidance_s, r.guidance_vertices);
        if r.structure_scores > 0 {
            let _ = writeln!(s, "  structures at risk    {:8.2} s  ({} structure × margin scores)", r.structures_s, r.structure_scores);
        }
        if let Some(p) = &r.preview {
            let _ = writeln!(
                s,
                "  live preview          {:8.2} s  (Nr {}, α {}: registration {:.2}, ensemble {:.2}, distance fields {:.2}, growth {:.2}, guidance {:.3}, surface {:.2} s; {} triangles; the first {:.2} s)",
                p.total_s, p.n_registrations, p.alpha, p.nominal_registration_s, p.ensemble_s, p.distance_fields_s, p.growth_s, p.guidance_s, p.surface_s, p.mesh_triangles, p.first_s
            );
        }
        if outputs {
            let _ = writeln!(s, "  outputs               {:8.2} s", r.outputs_s);
        }
        let _ = writeln!(s, "  end to end            {:8.2} s, peak memory {:.0} MiB", r.end_to_end_s, r.peak_rss_mib);
        let _ = writeln!(
            s,
            "  tool-tip clearance    {:8.2} µs per sample (after the run: {} tips within 5 mm of the tumor, signed distance to the cut surface and the tumor)",
            r.tool_clearance_us_per_sample, r.tool_clearance_samples
        );
        s
    }
}

/// Run the benchmark. `real_kidney`: implant a 25 mm tumor into that segmentation's
/// segment `kidney_segment`; otherwise the procedural phantom.
pub fn run(config: Config, real_kidney: Option<(&Path, &str)>, write_outputs: bool) -> Result<BenchReport> {
    config.validate()?;
    let t0 = Instant::now();
    let (plan, name) = bench_plan(config.clone(), real_kidney)?;
    let load_s = t0.elapsed().as_secs_f64();
    let result = plan.run(&())?;
    let t_out = Instant::now();
    if write_outputs {
        let dir = tempfile::tempdir().map_err(|e| crate::error::OutputError::io(std::env::temp_dir(), e))?;
        let out = crate::report::OutputDir::create(&dir.path().join("run"), false)?;
        crate::report::write_run(&out, &plan.case, &result, &plan.config, "bench")?;
        out.commit()?;
    }
    let outputs_s = t_out.elapsed().as_secs_f64();
    let end_to_end_s = t0.elapsed().as_secs_f64();
    // The peak of the run itself, before the timings after it (the preview keeps its caches).
    let peak_rss = peak_rss_mib();
    let (tool_clearance_us_per_sample, tool_clearance_samples) = time_clearance(&result, &config)?;
    let preview = Some(time_preview(&plan)?);
    let t = &result.timings;
    let n = result.ensemble.len();
    Ok(BenchReport {
        case: name,
        n_registrations: n,
        swab_points: plan.swab_robot.len(),
        target_points: result.registration.target_points,
        metric: config.registration.icp.metric.to_string(),
        ensemble_grid_mm: config.registration.ensemble_grid_mm,
        grid_calibration_members: result.registration.grid_calibration.map(|c| c.members),
        spacing_mm: config.grid.spacing_mm,
        load_and_surface_s: load_s,
        nominal_registration_s: t.nominal_registration_s + t.target_s,
        global_search_s: t.global_search_s,
        model_check_s: t.model_check_s,
        ensemble_s: t.ensemble_s,
        registrations_per_s: n as f64 / t.ensemble_s.max(1e-9),
        mean_icp_iterations: result.ensemble.members.iter().map(|m| m.iterations).sum::<usize>() as f64 / n.max(1) as f64,
        distance_fields_s: t.distance_fields_s,
        margins: result
            .margins
            .iter()
            .zip(&t.growth_s)
            .map(|(m, (_, s))| BenchMargin { method: m.method.to_string(), seconds: *s, iterations: m.log.len().saturating_sub(1), risk: m.risk, margin_volume_cm3: crate::displayed::margin_voxels(&result.roi, &m.margin).iter().filter(|&&v| v != 0).count() as f64 * result.roi.voxel_volume_mm3() / 1000.0 })
            .collect(),
        structures_s: t.structures_s,
        structure_scores: result.structures.len(),
        guidance_s: t.guidance_s,
        guidance_vertices: result.guidance.gain_mm2.len(),
        preview,
        outputs_s,
        end_to_end_s,
        peak_rss_mib: peak_rss,
        tool_clearance_us_per_sample,
        tool_clearance_samples,
        machine: machine(),
    })
}
