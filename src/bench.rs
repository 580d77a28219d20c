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
    pub spacing_mm: f64,
    pub load_and_surface_s: f64,
    pub nominal_registration_s: f64,
    pub ensemble_s: f64,
    pub registrations_per_s: f64,
    pub mean_icp_iterations: f64,
    pub distance_fields_s: f64,
    pub margins: Vec<BenchMargin>,
    pub outputs_s: f64,
    pub end_to_end_s: f64,
    pub peak_rss_mib: f64,
    pub machine: Machine,
}

/// Run the benchmark. `real_kidney`: implant a 25 mm tumor into that segmentation's
/// segment `kidney_segment`; otherwise the procedural phantom.
pub fn run(config: Config, real_kidney: Option<(&Path, &str)>, write_outputs: bool) -> Result<BenchReport> {
    config.validate()?;
    let t0 = Instant::now();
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
    let load_s = t0.elapsed().as_secs_f64();
    let plan = Plan { case, swab_robot: swab.points_robot, guess: swab.initial_guess, config: config.clone(), truth: Some(swab.robot_from_image.inverse()) };
    let result = plan.run(&())?;
    let t_out = Instant::now();
    if write_outputs {
        let dir = tempfile::tempdir().map_err(|e| crate::error::OutputError::io(std::env::temp_dir(), e))?;
        let out = crate::report::OutputDir::create(&dir.path().join("run"), false)?;
        crate::report::write_run(&out, &plan.case, &result, &plan.config, "bench")?;
        out.commit()?;
    }
    let outputs_s = t_out.elapsed().as_secs_f64();
    let t = &result.timings;
    let n = result.ensemble.len();
    Ok(BenchReport {
        case: name,
        n_registrations: n,
        swab_points: plan.swab_robot.len(),
        target_points: result.registration.target_points,
        metric: config.registration.icp.metric.to_string(),
        ensemble_grid_mm: config.registration.ensemble_grid_mm,
        spacing_mm: config.grid.spacing_mm,
        load_and_surface_s: load_s,
        nominal_registration_s: t.nominal_registration_s + t.target_s,
        ensemble_s: t.ensemble_s,
        registrations_per_s: n as f64 / t.ensemble_s.max(1e-9),
        mean_icp_iterations: result.ensemble.members.iter().map(|m| m.iterations).sum::<usize>() as f64 / n.max(1) as f64,
        distance_fields_s: t.distance_fields_s,
        margins: result
            .margins
            .iter()
            .zip(&t.growth_s)
            .map(|(m, (_, s))| BenchMargin { method: m.method.to_string(), seconds: *s, iterations: m.log.len().saturating_sub(1), risk: m.risk, margin_volume_cm3: m.margin.iter().filter(|&&v| v != 0).count() as f64 * result.roi.voxel_volume_mm3() / 1000.0 })
            .collect(),
        outputs_s,
        end_to_end_s: t0.elapsed().as_secs_f64(),
        peak_rss_mib: peak_rss_mib(),
        machine: machine(),
    })
}
