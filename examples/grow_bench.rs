//! Times the margin growth alone, repeatedly, on the built-in phantom (case seed 1) with a
//! saved ensemble: `cargo run --release --example grow_bench -- ENSEMBLE.csv [REPEATS]`.
//! Prints the fastest of the repeats per method (the growth is deterministic: every repeat
//! grows the same margin). `GROW_BENCH_DEFORMATION=SD,LENGTH` (mm) adds a deformation field
//! per member (`ensemble.error_sources.deformation_sd_mm`, `deformation_length_mm`).

use safemargin::config::Config;
use safemargin::margin::grow::{grow, Method};
use safemargin::margin::Roi;
use safemargin::phantom::TumorPlacement;
use safemargin::pipeline::{risk_model, Case};
use safemargin::registration::Ensemble;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let csv = args.get(1).ok_or_else(|| anyhow::anyhow!("usage: grow_bench ENSEMBLE.csv [REPEATS]"))?;
    let repeats: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let config = Config::default();
    let case = Case::phantom(&TumorPlacement::default(), 1, config.surface.smoothing_iterations)?;
    let roi = Roi::new(&case.tumor, Some(&case.kidney), config.grid.spacing_mm, config.grid.roi_padding_mm)?;
    let ens = Ensemble::read_csv(std::path::Path::new(csv))?;
    let mut model = risk_model(&ens, false, config.grid.spacing_mm, config.margin.quantisation_variance);
    if let Ok(spec) = std::env::var("GROW_BENCH_DEFORMATION") {
        let v: Vec<f64> = spec.split(',').map(|s| s.trim().parse()).collect::<Result<_, _>>()?;
        let [sd_mm, length_mm] = v[..] else { anyhow::bail!("GROW_BENCH_DEFORMATION=SD,LENGTH") };
        model = model.with_deformation(&safemargin::margin::deform::Deformation { sd_mm, length_mm }, config.seed);
    }
    let opts = config.margin.grow_options();
    for method in [Method::Variable, Method::Uniform] {
        let mut best = f64::INFINITY;
        let mut last = None;
        for _ in 0..repeats {
            let t = std::time::Instant::now();
            let r = grow(&roi, &model, method, &opts, None)?;
            best = best.min(t.elapsed().as_secs_f64());
            last = Some(r);
        }
        let r = last.expect("at least one repeat");
        let vol = r.margin.iter().filter(|&&m| m != 0).count() as f64 * roi.voxel_volume_mm3() / 1000.0;
        println!("{method}: best of {repeats} {best:.3} s, {} iterations, risk {:.4}, {vol:.3} cm³", r.log.len() - 1, r.risk);
    }
    Ok(())
}
