//! The model check: is the swab explained by the error model (a rigid registration plus white,
//! isotropic tool noise)?
//!
//! The nominal registration's signed residuals (distance to the surface, positive outside)
//! are tested for what white noise does not produce:
//!
//! - `mean`: a signed mean, |r̄| / (s / √n): a constant offset of the surface along its normals
//!   (the segmentation too large or too small, the tool indenting the tissue), or a tool-tip
//!   offset along a tool axis that stays near the normal;
//! - `spatial`: the correlation of each residual with its k nearest neighbours' (Moran's I on
//!   the swab's k-nearest-neighbour graph): any structure on the scale of a few point spacings
//!   (a deformation, a local segmentation error);
//! - `trend`: the fraction of the residuals' variance that a quadratic in position explains
//!   (R²): structure on the scale of the patch;
//! - `serial`: the lag-1 correlation along the swab's order (a swab is a time-ordered path: a
//!   drift of the tool or the organ during the swab).
//!
//! The fit itself shapes the residuals (it removes what a rigid motion can explain), so their
//! null distributions are not the textbook ones. They are **calibrated by simulation** for
//! this case: `simulations` white-noise swabs of σ̂ at the registered swab's closest surface
//! points, each registered the same way, give each statistic's null distribution. The four
//! are combined as the largest of their standardised values, whose null distribution comes
//! from the same draws: one Monte Carlo test for the four together, exact at its level up to
//! the simulations' resolution. (A min-p combination of the four rank p-values is not: with
//! ties at the smallest rank it cannot go below ≈ 4 / (simulations + 1).)
//!
//! What it cannot see: anything a rigid motion explains (a tool offset along a fixed axis is a
//! translation of the whole swab; an organ that moved rigidly) leaves white residuals. Those
//! are stated as the model's conditions, and priors on them are `ensemble.error_sources`.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;
use crate::math::{Iso3, Point3, Vector3};
use crate::mesh::TriMesh;
use crate::registration::ensemble::mix_seed;
use crate::registration::icp::{icp_batch_with, IcpOptions, ToolAxes};
use crate::registration::target::Target;

/// What to do with a swab the model does not explain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnInconsistent {
    /// Plan, and say plainly that the risk is not a guarantee (terminal, report, node).
    Warn,
    /// Refuse to plan.
    Refuse,
}

/// The model check's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckOptions {
    pub enabled: bool,
    /// White-noise swabs simulated to calibrate the statistics (the p-value's resolution is
    /// 1 / (simulations + 1): with 99 and level 0.01 a swab is flagged when it is further
    /// from white noise than every simulation, which white noise itself is 1 % of the time).
    pub simulations: usize,
    /// The swab is flagged when the combined p-value is at most this.
    pub level: f64,
    /// Neighbours per point in the spatial statistic.
    pub neighbours: usize,
    pub on_inconsistent: OnInconsistent,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self { enabled: true, simulations: 99, level: 0.01, neighbours: 8, on_inconsistent: OnInconsistent::Warn }
    }
}

impl CheckOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.enabled && !(19..=100_000).contains(&self.simulations) {
            return Err(format!("simulations {} must be in 19..=100000", self.simulations));
        }
        if !(self.level > 0.0 && self.level < 1.0) {
            return Err(format!("level {} must be in (0, 1)", self.level));
        }
        if self.enabled && self.level < 1.0 / (self.simulations as f64 + 1.0) {
            return Err(format!("level {} is below the resolution 1/(simulations + 1) of {} simulations", self.level, self.simulations));
        }
        if !(1..=64).contains(&self.neighbours) {
            return Err(format!("neighbours {} must be in 1..=64", self.neighbours));
        }
        Ok(())
    }
}

/// The statistics, in the order of [`ModelCheck::statistics`].
pub const STATISTICS: [&str; 4] = ["mean", "spatial", "trend", "serial"];

/// One statistic of the observed residuals against its simulated null distribution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckStatistic {
    pub name: &'static str,
    /// The statistic (larger is less like white noise).
    pub value: f64,
    /// Its median over the white-noise simulations.
    pub null_median: f64,
    /// The fraction of simulations (counting the observation) at least as large.
    pub p_value: f64,
}

/// The model check's verdict.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelCheck {
    /// The combined p-value is above the level.
    pub consistent: bool,
    /// The combined test's p-value over the four statistics, calibrated by the simulations.
    pub p_value: f64,
    pub level: f64,
    pub simulations: usize,
    /// The noise σ̂ the simulations used (mm; along the surface normal on average).
    pub sigma_mm: f64,
    /// With the tool's orientations: the noise's σ across and along the tool axis (mm) that
    /// the residuals imply, the shape the simulations drew (`None`: isotropic σ̂).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_shape_mm: Option<[f64; 2]>,
    /// The signed mean residual (mm; positive: the swab lies outside the surface).
    pub mean_residual_mm: f64,
    /// RMS of the residuals' quadratic trend in position (mm).
    pub trend_rms_mm: f64,
    pub statistics: Vec<CheckStatistic>,
}

/// Said wherever the verdict is shown when the swab is not explained.
pub const NOT_A_GUARANTEE: &str = "this swab is not explained by the error model; the risk below is not a guarantee";

impl ModelCheck {
    /// The statistic that decided (the smallest p-value).
    pub fn strongest(&self) -> Option<&CheckStatistic> {
        self.statistics.iter().min_by(|a, b| a.p_value.total_cmp(&b.p_value))
    }

    /// One line for a terminal, a status topic or a log.
    pub fn summary(&self) -> String {
        let s = self.strongest();
        let what = s.map_or(String::new(), |s| format!("; strongest: {} {:.3} (null median {:.3}, p {:.3})", s.name, s.value, s.null_median, s.p_value));
        if self.consistent {
            format!("model check: consistent with rigid registration + white noise (p = {:.3} > {}, {} simulations){what}", self.p_value, self.level, self.simulations)
        } else {
            format!(
                "model check: INCONSISTENT (p = {:.3} ≤ {}, {} simulations; mean residual {:+.2} mm, trend {:.2} mm RMS){what}: {NOT_A_GUARANTEE}",
                self.p_value, self.level, self.simulations, self.mean_residual_mm, self.trend_rms_mm
            )
        }
    }
}

/// The fixed design of one swab: what the statistics need besides the residuals.
struct Design {
    /// k nearest neighbours of each point (indices).
    neighbours: Vec<Vec<u32>>,
    /// Quadratic basis at each point (centred, scaled), 10 columns with the constant.
    basis: nalgebra::DMatrix<f64>,
    /// Pseudo-inverse of `basis` (10 × n).
    pinv: nalgebra::DMatrix<f64>,
}

impl Design {
    fn new(points: &[Point3], k: usize) -> Result<Self, RegistrationError> {
        let n = points.len();
        let arr: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree: kiddo::ImmutableKdTree<f64, 3> = kiddo::ImmutableKdTree::new_from_slice(&arr);
        let k = k.min(n.saturating_sub(1)).max(1);
        let neighbours = arr
            .iter()
            .enumerate()
            .map(|(i, a)| {
                tree.nearest_n::<kiddo::SquaredEuclidean>(a, std::num::NonZero::new(k + 1).unwrap_or(std::num::NonZero::<usize>::MIN))
                    .into_iter()
                    .map(|nn| nn.item as u32)
                    .filter(|&j| j as usize != i)
                    .take(k)
                    .collect()
            })
            .collect();
        let c = crate::registration::centroid(points);
        let scale = points.iter().map(|p| (p - c).norm()).fold(0.0, f64::max).max(1e-9);
        let basis = nalgebra::DMatrix::from_fn(n, 10, |i, j| {
            let v = (points[i] - c) / scale;
            match j {
                0 => 1.0,
                1 => v.x,
                2 => v.y,
                3 => v.z,
                4 => v.x * v.x,
                5 => v.y * v.y,
                6 => v.z * v.z,
                7 => v.x * v.y,
                8 => v.x * v.z,
                _ => v.y * v.z,
            }
        });
        let pinv = basis.clone().pseudo_inverse(1e-9).map_err(|e| RegistrationError::Invalid(format!("model check: {e}")))?;
        Ok(Self { neighbours, basis, pinv })
    }

    /// The four statistics of residuals `r` (in [`STATISTICS`] order) and the trend's RMS.
    fn statistics(&self, r: &[f64]) -> ([f64; 4], f64) {
        let n = r.len() as f64;
        let mean = r.iter().sum::<f64>() / n;
        let d: Vec<f64> = r.iter().map(|x| x - mean).collect();
        let ss = d.iter().map(|x| x * x).sum::<f64>().max(1e-300);
        let sd = (ss / (n - 1.0).max(1.0)).sqrt();
        let mean_z = mean.abs() / (sd / n.sqrt()).max(1e-300);
        let mut cross = 0.0;
        let mut pairs = 0usize;
        for (i, nb) in self.neighbours.iter().enumerate() {
            for &j in nb {
                cross += d[i] * d[j as usize];
                pairs += 1;
            }
        }
        let moran = n * cross / (pairs.max(1) as f64 * ss);
        let serial = d.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / ss;
        let rv = nalgebra::DVector::from_column_slice(r);
        let coef = &self.pinv * &rv;
        let fitted = &self.basis * coef;
        // The trend beyond the mean (the constant column carries the mean).
        let trend_ss = fitted.iter().map(|f| (f - mean).powi(2)).sum::<f64>();
        let r2 = trend_ss / ss;
        ([mean_z, moran, r2, serial], (trend_ss / n).sqrt())
    }
}

/// The noise's σ across and along the tool axis that the residuals `r` at surface points `q`
/// imply: the least-squares line of r² against (a·n)² (intercept σ_c², slope σ_a² − σ_c²),
/// both variances floored at (σ̂/10)² and scaled so that their mean normal variance is σ̂².
/// `None` when (a·n)² hardly varies (the axis keeps one angle to the surface: the shape
/// cannot be told, isotropic stands).
fn noise_shape(r: &[f64], q: &[Point3], axes: &[Vector3], normal_at: &dyn Fn(&Point3) -> Vector3, sigma: f64) -> Option<(f64, f64)> {
    let x: Vec<f64> = q.iter().zip(axes).map(|(p, a)| a.dot(&normal_at(p)).powi(2)).collect();
    let n = x.len() as f64;
    let mx = x.iter().sum::<f64>() / n;
    let my = r.iter().map(|v| v * v).sum::<f64>() / n;
    let sxx = x.iter().map(|v| (v - mx).powi(2)).sum::<f64>();
    if !(sxx / n > 1e-3) {
        return None;
    }
    let sxy = x.iter().zip(r).map(|(v, e)| (v - mx) * (e * e - my)).sum::<f64>();
    let b = sxy / sxx;
    let floor = (0.1 * sigma).powi(2);
    let vc = (my - b * mx).max(floor);
    let va = (vc + b).max(floor);
    let scale = sigma * sigma / x.iter().map(|v| vc + (va - vc) * v).sum::<f64>().max(1e-300) * n;
    Some(((vc * scale).sqrt(), (va * scale).sqrt()))
}

/// The signed residual of a registered point: its distance to the surface, positive when it
/// lies outside (on the side of the nearest surface vertex's outward normal).
fn signed_residuals(points: &[Point3], target: &dyn Target, normal_at: &dyn Fn(&Point3) -> Vector3) -> (Vec<f64>, Vec<Point3>) {
    points
        .iter()
        .map(|x| {
            let (q, _) = target.closest(x);
            let v = x - q;
            let s = if v.dot(&normal_at(&q)) < 0.0 { -1.0 } else { 1.0 };
            (s * v.norm(), q)
        })
        .unzip()
}

/// Check the nominal registration `image_from_robot` of `swab_robot` against the model (see
/// the module's documentation). `surface` gives the outward normals for the residuals' sign;
/// `target` and `icp_opts` are the registration's own; `seed` makes it reproducible.
/// With a surface offset estimated (`icp_opts.surface_offset_prior_mm`), the residuals are
/// taken about it: `surface_offset_mm` the nominal fit's, each simulation's its own. With a
/// tool-tip offset estimated (`icp_opts.tool_offset_prior_mm` and `tool.0` the tool axes,
/// robot frame), the points are taken where the tip touched, `tool.1` (the fit's ℓ) back
/// along the axis, and each simulation estimates its own.
#[allow(clippy::too_many_arguments)]
pub fn check(swab_robot: &[Point3], image_from_robot: &Iso3, surface_offset_mm: f64, tool: (&[Vector3], f64), target: &dyn Target, surface: &TriMesh, icp_opts: &IcpOptions, opts: &CheckOptions, seed: u64) -> Result<ModelCheck, RegistrationError> {
    opts.validate().map_err(|e| RegistrationError::Invalid(format!("registration.model_check: {e}")))?;
    let n = swab_robot.len();
    if n < 12 {
        return Err(RegistrationError::TooFewPoints { got: n, need: 12 });
    }
    let vn = surface.nearest_vertex_normal().ok_or_else(|| RegistrationError::Invalid("model check: the surface has no vertices".into()))?;
    let normal_at = |q: &Point3| vn.at(q);
    let (axes_robot, tool_offset_mm) = tool;
    let oriented = axes_robot.len() == n;
    let with_tool = icp_opts.tool_offset_prior_mm.is_some() && oriented;
    // The tool axes in the image frame (for the noise's shape; and the tool offset's, when
    // it is estimated).
    let tool_axes: Vec<Vector3> = if oriented { axes_robot.iter().map(|a| image_from_robot.rotation * a).collect() } else { Vec::new() };
    let axes: &[Vector3] = if with_tool { &tool_axes } else { &[] };
    let registered: Vec<Point3> = swab_robot.iter().enumerate().map(|(j, p)| image_from_robot * p - axes.get(j).map_or(Vector3::zeros(), |a| a * tool_offset_mm)).collect();
    let (mut r, on_surface) = signed_residuals(&registered, target, &normal_at);
    r.iter_mut().for_each(|x| *x -= surface_offset_mm);
    let sse = r.iter().map(|x| x * x).sum::<f64>();
    let sigma = (sse / (n as f64 - 6.0).max(1.0)).sqrt().max(1e-6);
    let design = Design::new(&on_surface, opts.neighbours)?;
    let (observed, trend_rms) = design.statistics(&r);
    let noise = Normal::new(0.0, 1.0).map_err(|_| RegistrationError::Diverged)?;
    // The noise's shape: isotropic σ̂, or with the tool's orientations σ_c across and σ_a
    // along each point's axis, as the residuals imply them (a tool is noisier along its axis
    // than across it; the normal residual's variance is σ_c² + (σ_a² − σ_c²)(a·n)²).
    let shape = if oriented { noise_shape(&r, &on_surface, &tool_axes, &normal_at, sigma) } else { None };
    let (sc, sa) = shape.unwrap_or((sigma, sigma));
    let draw = |j: usize, rng: &mut rand_chacha::ChaCha8Rng| {
        let g = Vector3::new(noise.sample(rng), noise.sample(rng), noise.sample(rng));
        match tool_axes.get(j).filter(|_| shape.is_some()) {
            Some(a) => g * sc + a * (g.dot(a) * (sa - sc)),
            None => g * sigma,
        }
    };
    // The null: white noise of that shape at the same surface points, in the same order,
    // registered the same way (from the truth: the fit's basin is not in question here).
    let null: Vec<[f64; 4]> = (0..opts.simulations)
        .into_par_iter()
        .map(|b| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix_seed(seed ^ 0x0063_6865_636b, b as u64));
            let sim: Vec<Point3> = on_surface.iter().enumerate().map(|(j, q)| q + draw(j, &mut rng)).collect();
            let tools = [ToolAxes { axes, ..Default::default() }];
            let fit = icp_batch_with(&[&sim], &tools, target, &Iso3::identity(), icp_opts).pop().unwrap_or(Err(RegistrationError::Diverged))?;
            let moved: Vec<Point3> = sim.iter().enumerate().map(|(j, p)| fit.transform * (p - axes.get(j).map_or(Vector3::zeros(), |a| a * fit.tool_offset_mm))).collect();
            let (mut rs, q) = signed_residuals(&moved, target, &normal_at);
            rs.iter_mut().for_each(|x| *x -= fit.surface_offset_mm);
            // The statistics at the simulation's own closest points, as the observation's are at
            // its own: a point's closest point moves with its noise (along a tilted tool axis
            // the tangential shift goes with the normal residual), and fixed positions would
            // miss that coupling.
            Ok(Design::new(&q, opts.neighbours)?.statistics(&rs).0)
        })
        .collect::<Result<_, RegistrationError>>()?;
    let total = (opts.simulations + 1) as f64;
    // p-value of value v of statistic j among the simulations (the observation counted).
    let p_of = |j: usize, v: f64| (1 + null.iter().filter(|s| s[j] >= v).count()) as f64 / total;
    let p_obs: Vec<f64> = (0..4).map(|j| p_of(j, observed[j])).collect();
    // The four combined as their largest standardised value (each statistic centred and
    // scaled by its null distribution): continuous, so no ties, and one Monte Carlo test for
    // the four together (its null distribution is the simulations' own largest value).
    let k = null.len() as f64;
    let centre: Vec<(f64, f64)> = (0..4)
        .map(|j| {
            let m = null.iter().map(|s| s[j]).sum::<f64>() / k;
            let sd = (null.iter().map(|s| (s[j] - m).powi(2)).sum::<f64>() / (k - 1.0).max(1.0)).sqrt().max(1e-300);
            (m, sd)
        })
        .collect();
    let combined = |s: &[f64; 4]| (0..4).map(|j| (s[j] - centre[j].0) / centre[j].1).fold(f64::NEG_INFINITY, f64::max);
    let t_obs = combined(&observed);
    let p_value = (1 + null.iter().filter(|s| combined(s) >= t_obs).count()) as f64 / total;
    let statistics = (0..4)
        .map(|j| {
            let mut col: Vec<f64> = null.iter().map(|s| s[j]).collect();
            col.sort_by(f64::total_cmp);
            CheckStatistic { name: STATISTICS[j], value: observed[j], null_median: col[col.len() / 2], p_value: p_obs[j] }
        })
        .collect();
    let mean = r.iter().sum::<f64>() / n as f64;
    Ok(ModelCheck { consistent: p_value > opts.level, p_value, level: opts.level, simulations: opts.simulations, sigma_mm: sigma, noise_shape_mm: shape.map(|(c, a)| [c, a]), mean_residual_mm: mean, trend_rms_mm: trend_rms, statistics })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{procedural_kidney, simulate_swab, SwabOptions, TumorPlacement};
    use crate::registration::{register_nominal, MeshTarget, NominalOptions};

    fn surface() -> &'static TriMesh {
        static S: std::sync::OnceLock<TriMesh> = std::sync::OnceLock::new();
        S.get_or_init(|| {
            let c = procedural_kidney(&TumorPlacement::default(), 3).unwrap();
            let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
            crate::mesh::extract_surface(&organ, 10)
        })
    }

    /// Register `points_robot` and check it (fewer simulations: a test of the machinery).
    fn run(points_robot: &[Point3], guess: &Iso3, sims: usize, seed: u64) -> ModelCheck {
        let s = surface();
        let target = MeshTarget::new(s).unwrap();
        let icp_opts = IcpOptions::default();
        let nominal = register_nominal(points_robot, &target, guess, &[], &[], &icp_opts, &NominalOptions::default()).unwrap();
        check(points_robot, &nominal.image_from_robot, nominal.fit.surface_offset_mm, (&[], 0.0), &target, s, &icp_opts, &CheckOptions { simulations: sims, level: 0.05, ..Default::default() }, seed).unwrap()
    }

    /// Swabs that keep the model: the flag rate is the level. 200 white-noise swabs on the
    /// phantom (fresh points, noise and pose each), each checked against 39 simulations at
    /// level 0.05: flagged at most 10 % (the binomial's 99.9 % upper end for 200 draws at 5 %
    /// is 21/200), and not never (a test that cannot fire is not calibrated either).
    #[test]
    fn white_noise_swabs_are_flagged_at_the_nominal_rate() {
        let s = surface();
        let flagged: Vec<bool> = (0..200u64)
            .map(|k| {
                let swab = simulate_swab(s, &SwabOptions { n_points: 150, noise_sd_mm: 0.5 + (k % 3) as f64 * 0.5, ..Default::default() }, 1000 + k).unwrap();
                !run(&swab.points_robot, &swab.initial_guess, 39, k).consistent
            })
            .collect();
        let rate = flagged.iter().filter(|&&f| f).count();
        eprintln!("{rate} of 200 white-noise swabs flagged at level 0.05");
        assert!((1..=21).contains(&rate), "{rate} of 200 white-noise swabs flagged at level 0.05");
    }

    /// A tool that is 3× noisier along its axis than across it, the axis turning through the
    /// port (the model's noise, of another shape): with the orientations the simulations draw
    /// the shape the residuals imply, at their own closest points, and 60 such swabs checked
    /// at level 0.05 are flagged at most 8 times (the binomial's 99.5 % upper end at 5 %);
    /// with the shape but at fixed positions this case was flagged 35 % of the time in
    /// `validate` (14 of 40 surgeries). The estimated shape is near the truth (1 mm across, 3 mm along).
    #[test]
    fn a_tool_noisier_along_its_axis_is_not_flagged_with_its_orientations() {
        let s = surface();
        let target = MeshTarget::new(s).unwrap();
        let icp_opts = IcpOptions::default();
        let mut flagged = 0;
        let mut shapes = Vec::new();
        for k in 0..60u64 {
            let clean = simulate_swab(s, &SwabOptions { n_points: 200, noise_sd_mm: 0.0, ..Default::default() }, 2000 + k).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k);
            let g = Normal::new(0.0, 1.0).unwrap();
            let pts: Vec<Point3> = clean.points_robot.iter().zip(&clean.tool_axes_robot).map(|(p, a)| {
                let e = Vector3::new(g.sample(&mut rng), g.sample(&mut rng), g.sample(&mut rng));
                p + e + a * (e.dot(a) * 2.0)
            }).collect();
            let nominal = register_nominal(&pts, &target, &clean.initial_guess, &[], &[], &icp_opts, &NominalOptions::default()).unwrap();
            let c = check(&pts, &nominal.image_from_robot, 0.0, (&clean.tool_axes_robot, 0.0), &target, s, &icp_opts, &CheckOptions { simulations: 39, level: 0.05, ..Default::default() }, k).unwrap();
            flagged += usize::from(!c.consistent);
            shapes.push(c.noise_shape_mm.unwrap());
        }
        let mean = |i: usize| shapes.iter().map(|s| s[i]).sum::<f64>() / shapes.len() as f64;
        eprintln!("{flagged} of 60 flagged; shape {:.2} across, {:.2} along", mean(0), mean(1));
        assert!(flagged <= 8, "{flagged} of 60 axis-noise swabs flagged at level 0.05");
        assert!((mean(0) - 1.0).abs() < 0.5 && (mean(1) - 3.0).abs() < 0.6, "shape {:.2} across, {:.2} along", mean(0), mean(1));
    }

    /// What white noise does not make: the swab on a surface 1 mm outside the segmented one
    /// (dilated tissue, a tool that rests above it), and a smooth deformation. Both are seen,
    /// by the statistic meant for them.
    #[test]
    fn an_offset_surface_and_a_deformation_are_flagged() {
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { n_points: 300, noise_sd_mm: 0.5, ..Default::default() }, 7).unwrap();
        let truth = swab.robot_from_image;
        let image: Vec<Point3> = swab.points_robot.iter().map(|p| truth.inverse() * p).collect();
        // Outward by 1 mm along the surface normal (the sign of the distance gradient is
        // taken from the vertex normal as in the check).
        let vn = s.vertex_normals();
        let nearest = |p: &Point3| {
            let i = s.vertices.iter().enumerate().min_by(|a, b| (a.1 - p).norm_squared().total_cmp(&(b.1 - p).norm_squared())).map_or(0, |(i, _)| i);
            vn[i]
        };
        let offset: Vec<Point3> = image.iter().map(|p| truth * (p + nearest(p) * 1.0)).collect();
        let c = run(&offset, &swab.initial_guess, 99, 1);
        // Most of the offset is absorbed by the fit (a translation along the patch's mean
        // normal): what is left is small in millimetres but not the shape white noise has.
        assert!(!c.consistent && c.mean_residual_mm > 0.0, "{c:?}");
        assert!(c.statistics[0].p_value <= 0.02, "{c:?}");
        // A smooth bend: 2 mm along z, a wavelength of 60 mm across the patch.
        let bent: Vec<Point3> = image.iter().map(|p| truth * (p + Vector3::z() * 2.0 * (2.0 * std::f64::consts::PI * p.x / 60.0).sin())).collect();
        let c = run(&bent, &swab.initial_guess, 99, 2);
        assert!(!c.consistent && c.p_value <= 0.01, "{c:?}");
        // The same swab, unbent: consistent.
        let c = run(&swab.points_robot, &swab.initial_guess, 99, 3);
        assert!(c.consistent, "{c:?}");
    }

    /// A time-ordered drift (the organ moving 1.5 mm along its normal during the swab) is
    /// seen along the path; the same points shuffled hide it from `serial` but not from the
    /// check as a whole (the drift is also a spatial pattern only when the path is ordered
    /// in space; here it is).
    #[test]
    fn a_drift_along_the_swab_path_is_serial_structure() {
        let s = surface();
        let mut swab = simulate_swab(s, &SwabOptions { n_points: 300, noise_sd_mm: 0.4, ..Default::default() }, 11).unwrap();
        let truth = swab.robot_from_image;
        let image: Vec<Point3> = swab.points_robot.iter().map(|p| truth.inverse() * p).collect();
        // Order the path along x (a raster), then drift along the view direction in time.
        let mut order: Vec<usize> = (0..image.len()).collect();
        order.sort_by(|&a, &b| image[a].x.total_cmp(&image[b].x));
        let n = order.len() as f64;
        let view = Vector3::from(crate::phantom::DEFAULT_EXPOSED_DIRECTION).normalize();
        swab.points_robot = order.iter().enumerate().map(|(t, &i)| truth * (image[i] + view * (1.5 * ((t as f64 / n) * 6.0 * std::f64::consts::PI).sin()))).collect();
        let c = run(&swab.points_robot, &swab.initial_guess, 99, 4);
        let serial = c.statistics.iter().find(|s| s.name == "serial").unwrap();
        assert!(!c.consistent && serial.p_value <= 0.02, "{c:?}");
    }

    #[test]
    fn the_check_is_reproducible_and_refuses_bad_settings() {
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { n_points: 120, ..Default::default() }, 5).unwrap();
        let a = run(&swab.points_robot, &swab.initial_guess, 39, 9);
        let b = run(&swab.points_robot, &swab.initial_guess, 39, 9);
        assert_eq!(a, b);
        for bad in [CheckOptions { simulations: 5, ..Default::default() }, CheckOptions { level: 0.0, ..Default::default() }, CheckOptions { simulations: 19, level: 0.01, ..Default::default() }, CheckOptions { neighbours: 0, ..Default::default() }] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert!(CheckOptions::default().validate().is_ok());
    }
}
