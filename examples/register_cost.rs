//! CPU cost of the nominal registration's phases on the built-in phantom (user + system time
//! of this process from /proc, so that a loaded machine measures the work, not the wait):
//! `RAYON_NUM_THREADS=1 cargo run --release --example register_cost -- [REPEATS]`.
use safemargin::config::Config;
use safemargin::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use safemargin::pipeline::{Case, Plan};

fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = s.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

fn main() -> anyhow::Result<()> {
    let n: usize = std::env::args().nth(1).map_or(Ok(5), |v| v.parse())?;
    let config = Config::default();
    let case = Case::phantom(&TumorPlacement::default(), 1, config.surface.smoothing_iterations)?;
    let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1)?;
    let plan = Plan { case, swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config, truth: None };
    let (target, _) = plan.target()?;
    let (mut g, mut r, mut r0) = (0.0, 0.0, 0.0);
    for _ in 0..n {
        let t = cpu_s();
        let starts = plan.global_starts()?;
        let t1 = cpu_s();
        plan.register_from(target.as_ref(), &starts)?;
        let t2 = cpu_s();
        plan.register_from(target.as_ref(), &[])?;
        let t3 = cpu_s();
        (g, r, r0) = (g + t1 - t, r + t2 - t1, r0 + t3 - t2);
    }
    let k = n as f64;
    println!("CPU s per registration: global search {:.3}, multi-start with its {} starts {:.3}, multi-start about the guess alone {:.3}", g / k, plan.config.registration.global_search.candidates, r / k, r0 / k);
    Ok(())
}
