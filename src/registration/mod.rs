//! Registration of the swab to the kidney surface (paper II-A) and the registration
//! ensemble (II-B).

pub mod ensemble;
pub mod check;
pub mod global;
pub mod grid;
pub mod guidance;
pub mod icp;
pub mod io;
pub mod target;

use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;
use crate::math::{rigid_about, Iso3, Point3, Vector3};
pub use ensemble::{Ensemble, EnsembleOptions, Member};
pub use icp::{icp, IcpMetric, IcpOptions, IcpResult};
pub use target::{MeshTarget, PointTarget, Target};

/// Multi-start options for the nominal registration, and what it refuses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NominalOptions {
    /// Rotation offsets (deg) tried about each axis around the guess, in both directions.
    pub start_rotations_deg: [f64; 2],
    /// Registration fails when the best RMSE exceeds this (mm).
    pub max_fit_rmse_mm: f64,
    /// Fewest swab points accepted.
    pub min_points: usize,
    /// What the tool's noise can be (σ, mm): a fit whose σ̂ lies above the range (one-sided
    /// χ² test at 0.999) is refused: its residuals are not the tool's noise (a wrong basin, a
    /// moved or deformed organ, a swab of another surface).
    pub noise_prior_mm: [f64; 2],
    /// Two minima farther apart than this at the tumor (mm) are rivals; nearer ones are one
    /// basin's spread, which the ensemble measures.
    pub rival_distance_mm: f64,
    /// A rival whose worse fit noise alone explains with at least this probability
    /// (Φ(−√ΔSSE / 2σ̂)) means the swab does not determine the pose: refused.
    pub rival_probability: f64,
}

impl Default for NominalOptions {
    fn default() -> Self {
        Self { start_rotations_deg: [10.0, 20.0], max_fit_rmse_mm: 3.0, min_points: 20, noise_prior_mm: [0.0, 2.5], rival_distance_mm: 3.0, rival_probability: 1e-3 }
    }
}

impl NominalOptions {
    pub fn validate(&self) -> Result<(), String> {
        let [lo, hi] = self.noise_prior_mm;
        if !(lo >= 0.0 && lo < hi && hi.is_finite()) {
            return Err(format!("noise_prior_mm [{lo}, {hi}] must be a range 0 ≤ low < high"));
        }
        if !(self.rival_distance_mm > 0.0 && self.rival_distance_mm.is_finite()) {
            return Err("rival_distance_mm must be positive".into());
        }
        if !(self.rival_probability > 0.0 && self.rival_probability < 1.0) {
            return Err("rival_probability must be in (0, 1)".into());
        }
        Ok(())
    }
}

/// Two registrations are the same minimum when they place every probe point within this
/// distance of each other (mm): ICP reaches one minimum from two starts within hundredths.
pub const SAME_MINIMUM_MM: f64 = 1.0;

/// A distinct minimum the multi-start found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Minimum {
    #[serde(skip)]
    pub image_from_robot: Iso3,
    pub rmse_mm: f64,
    /// Index of the start that reached it first.
    pub start: usize,
    /// Its largest displacement from the best minimum over the probe points (mm).
    pub distance_mm: f64,
    /// Φ(−√ΔSSE / 2σ̂): how likely measurement noise alone made this minimum fit worse than
    /// the best although it is the truth (1 for the best).
    pub flip_probability: f64,
    /// The ridge between this minimum and the best, when it was measured (a far minimum that
    /// noise could explain): the largest SSE along the straight path between the two poses
    /// above the worse end, in units of σ̂². Above [`BARRIER_SIGMA2`] a ridge separates two
    /// basins; below, the two lie along one valley of nearly equal fits. Said in the refusal.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub barrier_sigma2: Option<f64>,
}

/// A ridge separates two basins when it rises above the worse of them by more than the
/// 0.999 quantile of χ² with 6 degrees of freedom (in σ̂²): poses that much worse than a
/// minimum are outside its 99.9 % confidence region, so noise cannot carry a registration
/// over it.
pub const BARRIER_SIGMA2: f64 = 22.458;

/// The nominal registration: `image_from_robot`, its fit and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct Nominal {
    pub image_from_robot: Iso3,
    pub fit: IcpResult,
    pub starts_tried: usize,
    /// Index of the winning start (0 = the guess itself).
    pub best_start: usize,
    /// The distinct minima, best first (the first is the nominal registration).
    pub minima: Vec<Minimum>,
}

impl Nominal {
    /// The other minima the ensemble should also start from: distinct, and plausible
    /// (flip probability ≥ 10⁻⁹), as transforms S = T_rival · T_nominal⁻¹ of the
    /// nominally registered swab.
    pub fn rival_starts(&self) -> Vec<Iso3> {
        self.minima.iter().skip(1).filter(|m| m.flip_probability >= 1e-9).map(|m| m.image_from_robot * self.image_from_robot.inverse()).collect()
    }
}

pub fn centroid(points: &[Point3]) -> Point3 {
    Point3::from(points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len().max(1) as f64)
}

/// Φ(−z) for z ≥ 0: the standard normal's upper tail.
fn upper_tail(z: f64) -> f64 {
    0.5 * statrs::function::erf::erfc(z / std::f64::consts::SQRT_2)
}

/// The χ² quantile of `dof` degrees of freedom at 0.999 (Wilson–Hilferty; within 0.1 % for
/// dof ≥ 20).
fn chi2_999(dof: f64) -> f64 {
    let z = 3.090_232_306;
    let a = 2.0 / (9.0 * dof);
    dof * (1.0 - a + z * a.sqrt()).powi(3)
}

/// Register the swab (robot frame) to the target surface (image frame), multi-start ICP
/// around `guess` (`image_from_robot`) plus `extra_starts` (the global search's). The start
/// with the lowest RMSE wins (ties to the lower index). `probes` (image frame, e.g. the
/// tumor) are where two minima are compared; the swab's centroid is always one.
///
/// Refused: no fit within `max_fit_rmse_mm`; σ̂ above the noise prior; a rival minimum
/// farther than `rival_distance_mm` that noise explains with probability ≥
/// `rival_probability`. Each error says what to do.
pub fn register_nominal(
    swab_robot: &[Point3],
    target: &dyn Target,
    guess: &Iso3,
    extra_starts: &[Iso3],
    probes: &[Point3],
    icp_opts: &IcpOptions,
    opts: &NominalOptions,
) -> Result<Nominal, RegistrationError> {
    register_nominal_with(swab_robot, &[], target, guess, extra_starts, probes, icp_opts, opts)
}

/// [`register_nominal`] of a swab with the tool axis at each point (robot frame, unit, into
/// the tissue; empty: no orientations), for the tool-tip offset
/// (`icp_opts.tool_offset_prior_mm`).
#[allow(clippy::too_many_arguments)]
pub fn register_nominal_with(
    swab_robot: &[Point3],
    tool_axes: &[Vector3],
    target: &dyn Target,
    guess: &Iso3,
    extra_starts: &[Iso3],
    probes: &[Point3],
    icp_opts: &IcpOptions,
    opts: &NominalOptions,
) -> Result<Nominal, RegistrationError> {
    use rayon::prelude::*;
    if !tool_axes.is_empty() && tool_axes.len() != swab_robot.len() {
        return Err(RegistrationError::Invalid(format!("{} tool axes for {} swab points", tool_axes.len(), swab_robot.len())));
    }
    let tool = icp::ToolAxes { axes: tool_axes, ..Default::default() };
    let icp = |src: &[Point3], target: &dyn Target, init: &Iso3, o: &IcpOptions| icp::icp_batch_with(&[src], &[tool], target, init, o).pop().unwrap_or(Err(RegistrationError::Diverged));
    if swab_robot.len() < opts.min_points {
        return Err(RegistrationError::TooFewPoints { got: swab_robot.len(), need: opts.min_points });
    }
    opts.validate().map_err(|e| RegistrationError::Invalid(format!("registration.nominal: {e}")))?;
    let c = guess * centroid(swab_robot);
    let mut starts = vec![*guess];
    for &deg in &opts.start_rotations_deg {
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let mut rv = Vector3::zeros();
                rv[axis] = sign * deg.to_radians();
                starts.push(rigid_about(&c, &rv, &Vector3::zeros()) * guess);
            }
        }
    }
    starts.extend_from_slice(extra_starts);
    let fits: Vec<Result<IcpResult, RegistrationError>> = starts.par_iter().map(|s| icp(swab_robot, target, s, icp_opts)).collect();
    let mut found: Vec<(usize, IcpResult)> = Vec::new();
    for (i, r) in fits.into_iter().enumerate() {
        match r {
            Ok(r) if r.rmse_mm.is_finite() => found.push((i, r)),
            Ok(_) | Err(RegistrationError::Diverged) => {}
            Err(e) => return Err(e),
        }
    }
    // Best first; ties to the lower start index.
    found.sort_by(|a, b| a.1.rmse_mm.total_cmp(&b.1.rmse_mm).then(a.0.cmp(&b.0)));
    let Some(&(best_start, fit)) = found.first() else {
        return Err(RegistrationError::NoFit { rmse_mm: f64::INFINITY, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    };
    if !(fit.rmse_mm <= opts.max_fit_rmse_mm) {
        return Err(RegistrationError::NoFit { rmse_mm: fit.rmse_mm, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    }
    let n = swab_robot.len() as f64;
    let dof = (n - 6.0).max(1.0);
    let sigma2 = fit.rmse_mm.powi(2) * n / dof;
    let sigma = sigma2.sqrt();
    let hi = opts.noise_prior_mm[1];
    if sigma2 * dof / (hi * hi) > chi2_999(dof) {
        return Err(RegistrationError::ImplausibleNoise { estimated_mm: sigma, prior_mm: opts.noise_prior_mm, points: swab_robot.len() });
    }
    // The distinct minima, compared where they matter: the probes and the swab.
    let mut points: Vec<Point3> = probes.to_vec();
    points.push(fit.transform * centroid(swab_robot));
    let distance = |a: &Iso3, b: &Iso3| {
        let d = a * b.inverse();
        points.iter().map(|p| (d * p - p).norm()).fold(0.0, f64::max)
    };
    let mut minima: Vec<Minimum> = Vec::new();
    for &(start, r) in &found {
        if r.rmse_mm > opts.max_fit_rmse_mm || minima.iter().any(|m| distance(&m.image_from_robot, &r.transform) <= SAME_MINIMUM_MM) {
            continue;
        }
        let dsse = (n * (r.rmse_mm.powi(2) - fit.rmse_mm.powi(2))).max(0.0);
        let flip_probability = if minima.is_empty() { 1.0 } else { upper_tail(dsse.sqrt() / (2.0 * sigma.max(1e-9))) };
        minima.push(Minimum { image_from_robot: r.transform, rmse_mm: r.rmse_mm, start, distance_mm: distance(&r.transform, &fit.transform), flip_probability, barrier_sigma2: None });
    }
    let suspect = |m: &Minimum| m.distance_mm > opts.rival_distance_mm && m.flip_probability >= opts.rival_probability;
    let mut fit = fit;
    if minima.iter().skip(1).any(suspect) {
        // Far minima that noise could explain. ICP stops on a relative RMSE change, which in a
        // long shallow valley leaves starts spread along its floor: polish the best and every
        // such minimum to convergence, then ask whether a ridge separates what remains.
        let tight = IcpOptions { max_iterations: 400, tol_rotation_rad: 1e-7, tol_translation_mm: 1e-6, tol_rmse_relative: Some(1e-10), ..*icp_opts };
        let mut polished: Vec<(usize, IcpResult)> = std::iter::once((best_start, fit))
            .chain(minima.iter().skip(1).filter(|m| suspect(m)).map(|m| (m.start, IcpResult { transform: m.image_from_robot, rmse_mm: m.rmse_mm, ..fit })))
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|(start, r)| {
                let q = icp(swab_robot, target, &r.transform, &tight).ok().filter(|q| q.rmse_mm.is_finite() && q.rmse_mm <= r.rmse_mm);
                (start, q.unwrap_or(r))
            })
            .collect();
        polished.sort_by(|a, b| a.1.rmse_mm.total_cmp(&b.1.rmse_mm).then(a.0.cmp(&b.0)));
        fit = polished[0].1;
        let sse = |t: &Iso3| swab_robot.iter().map(|p| {
            let q = t * p;
            (q - target.closest(&q).0).norm_squared()
        }).sum::<f64>();
        let sse_best = sse(&fit.transform);
        let c = fit.transform * centroid(swab_robot);
        let mut kept: Vec<Minimum> = vec![Minimum { image_from_robot: fit.transform, rmse_mm: fit.rmse_mm, start: polished[0].0, distance_mm: 0.0, flip_probability: 1.0, barrier_sigma2: None }];
        for &(start, r) in &polished[1..] {
            if kept.iter().any(|m| distance(&m.image_from_robot, &r.transform) <= SAME_MINIMUM_MM) {
                continue;
            }
            let dsse = (n * (r.rmse_mm.powi(2) - fit.rmse_mm.powi(2))).max(0.0);
            // The straight path from the best pose: the relative motion's rotation (about the
            // swab centroid) and translation, scaled.
            let d = r.transform * fit.transform.inverse();
            let (rv, dt) = (d.rotation.scaled_axis(), d * c - c);
            let worse = sse_best.max(sse(&r.transform));
            let ridge = (1..8).map(|k| k as f64 / 8.0).map(|t| sse(&(rigid_about(&c, &(rv * t), &(dt * t)) * fit.transform))).fold(f64::NEG_INFINITY, f64::max);
            let barrier = ((ridge - worse) / sigma2.max(1e-12)).max(0.0);
            kept.push(Minimum {
                image_from_robot: r.transform,
                rmse_mm: r.rmse_mm,
                start,
                distance_mm: distance(&r.transform, &fit.transform),
                flip_probability: upper_tail(dsse.sqrt() / (2.0 * sigma.max(1e-9))),
                barrier_sigma2: Some(barrier),
            });
        }
        // The minima that were not suspect stay as found (after the polished ones).
        for m in minima.iter().skip(1).filter(|m| !suspect(m)) {
            if !kept.iter().any(|k| distance(&k.image_from_robot, &m.image_from_robot) <= SAME_MINIMUM_MM) {
                kept.push(Minimum { distance_mm: distance(&m.image_from_robot, &fit.transform), ..*m });
            }
        }
        minima = kept;
    }
    let best_start = minima[0].start;
    // Far and explained by noise after polishing: in another basin, or along a valley so flat
    // that ICP does not converge along it (a plane, a cylinder); either way the swab does not
    // determine the pose.
    if let Some(rival) = minima.iter().skip(1).find(|m| suspect(m)) {
        let how = match rival.barrier_sigma2 {
            Some(b) if b > BARRIER_SIGMA2 => "in two basins with a ridge between them",
            _ => "along a valley of equally good fits",
        };
        return Err(RegistrationError::RivalMinima {
            distance_mm: rival.distance_mm,
            rmse_best_mm: fit.rmse_mm,
            rmse_rival_mm: rival.rmse_mm,
            probability: rival.flip_probability,
            minima: minima.len(),
            starts: starts.len(),
            how,
        });
    }
    Ok(Nominal { image_from_robot: fit.transform, fit, starts_tried: starts.len(), best_start, minima })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{procedural_kidney, simulate_swab, SwabOptions, TumorPlacement};
    use std::sync::OnceLock;

    fn surface() -> &'static crate::mesh::TriMesh {
        static S: OnceLock<crate::mesh::TriMesh> = OnceLock::new();
        S.get_or_init(|| {
            let c = procedural_kidney(&TumorPlacement::default(), 3).unwrap();
            let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
            crate::mesh::extract_surface(&organ, 10)
        })
    }

    /// The default simulated swab (seed 3), mapped into the image frame by the truth.
    fn swab_image(s: &crate::mesh::TriMesh) -> Vec<Point3> {
        let swab = simulate_swab(s, &SwabOptions::default(), 3).unwrap();
        let truth = swab.robot_from_image.inverse();
        swab.points_robot.iter().map(|p| truth * p).collect()
    }

    fn error_at(e: &Iso3, p: &Point3) -> f64 {
        (e * p - p).norm()
    }

    #[test]
    fn icp_recovers_a_known_transform_to_noise_level() {
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { noise_sd_mm: 0.5, ..Default::default() }, 3).unwrap();
        let truth = swab.robot_from_image.inverse();
        let c = centroid(&swab.points_robot.iter().map(|p| truth * p).collect::<Vec<_>>());
        let mesh_target = MeshTarget::new(s).unwrap();
        let (p, n) = target::downsample_vertices(s, None, 1);
        let point_target = PointTarget::new(p, n).unwrap();
        for (metric, tgt) in [(IcpMetric::PointToPlane, &mesh_target as &dyn Target), (IcpMetric::PointToPoint, &point_target as &dyn Target)] {
            let opts = IcpOptions { metric, max_iterations: 200, ..Default::default() };
            let r = register_nominal(&swab.points_robot, tgt, &swab.initial_guess, &[], &[], &opts, &NominalOptions::default()).unwrap();
            assert!(r.fit.converged, "{metric}");
            // Residual at the noise level (σ = 0.5 mm per axis → RMS distance to the surface ≈ 0.5 mm).
            assert!(r.fit.rmse_mm < 0.8, "{metric}: rmse {}", r.fit.rmse_mm);
            let e = r.image_from_robot * truth.inverse();
            let (deg, _) = crate::math::magnitude(&e);
            assert!(error_at(&e, &c) < 0.5, "{metric}: error at swab centroid {} mm", error_at(&e, &c));
            assert!(deg < 1.0, "{metric}: rotation error {deg} deg");
            // The guess was off by 5 deg / 5 mm: ICP improved on it by an order of magnitude.
            assert!(error_at(&(swab.initial_guess * truth.inverse()), &c) > 3.0);
        }
    }

    #[test]
    fn a_swab_that_does_not_fit_and_a_tiny_swab_are_reported() {
        let s = surface();
        let target = MeshTarget::new(s).unwrap();
        // Points on a plane far from the kidney shape.
        let pts: Vec<Point3> = (0..200).map(|i| Point3::new((i % 20) as f64 * 3.0, (i / 20) as f64 * 3.0, 40.0 + ((i * 7919) % 13) as f64 * 2.0)).collect();
        let e = register_nominal(&pts, &target, &Iso3::identity(), &[], &[], &IcpOptions::default(), &NominalOptions::default()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, RegistrationError::NoFit { .. }) && msg.contains("RMSE"), "{msg}");
        let e = register_nominal(&pts[..5], &target, &Iso3::identity(), &[], &[], &IcpOptions::default(), &NominalOptions::default()).unwrap_err();
        assert!(matches!(e, RegistrationError::TooFewPoints { got: 5, .. }), "{e}");
    }

    /// A swab of a flat patch cannot fix the pose (it slides in the plane and turns about the
    /// normal): the global search's starts reach minima millimetres apart that fit equally
    /// well, and the registration is refused, saying so and what to do. On the kidney phantom
    /// the same search finds one minimum from a guess 25 mm and 10° off.
    #[test]
    fn a_swab_whose_pose_has_rival_minima_is_refused_and_the_kidney_is_not() {
        let g = crate::volume::Geometry::axis_aligned([90, 90, 40], Point3::new(-45.0, -45.0, -20.0), 1.0).unwrap();
        let block = crate::volume::Mask { geometry: g.clone(), data: (0..g.len()).map(|i| { let p = g.world_of(i); (p.x.abs() < 38.0 && p.y.abs() < 38.0 && p.z.abs() < 12.0) as u8 }).collect() };
        let flat = crate::mesh::extract_surface(&block, 10);
        let swab = simulate_swab(&flat, &SwabOptions { coverage: 0.15, exposed_direction: [0.0, 0.0, 1.0], noise_sd_mm: 0.3, n_points: 300, ..Default::default() }, 2).unwrap();
        let target = MeshTarget::new(&flat).unwrap();
        let probes = [Point3::new(0.0, 25.0, 0.0)];
        let opts = global::GlobalSearchOptions::default();
        let extra = global::search(&flat, &swab.points_robot, &swab.initial_guess, &opts).unwrap().starts;
        let e = register_nominal(&swab.points_robot, &target, &swab.initial_guess, &extra, &probes, &IcpOptions::default(), &NominalOptions::default()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, RegistrationError::RivalMinima { distance_mm, .. } if distance_mm > 3.0), "{msg}");
        assert!(msg.contains("does not determine the pose") && msg.contains("Swab more"), "{msg}");
        // The kidney: one minimum where the truth is, no rival.
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { guess_error_mm: 25.0, guess_error_deg: 10.0, ..Default::default() }, 4).unwrap();
        let truth = swab.robot_from_image.inverse();
        let target = MeshTarget::new(s).unwrap();
        let extra = global::search(s, &swab.points_robot, &swab.initial_guess, &opts).unwrap().starts;
        let c = centroid(&swab.points_robot.iter().map(|p| truth * p).collect::<Vec<_>>());
        let r = register_nominal(&swab.points_robot, &target, &swab.initial_guess, &extra, &[c], &IcpOptions::default(), &NominalOptions::default()).unwrap();
        assert!(error_at(&(r.image_from_robot * truth.inverse()), &c) < 1.0, "{} mm from the truth", error_at(&(r.image_from_robot * truth.inverse()), &c));
        assert!(r.minima.iter().skip(1).all(|m| m.flip_probability < 1e-3 || m.distance_mm <= 3.0), "{:?}", r.minima);
    }

    /// The tool-tip offset estimated with the pose from the tool's orientations: a swab taken
    /// through a port 150 mm away (the axis turning with the point) whose tip is reported ℓ
    /// deeper than it touched gives ℓ̂ within three of its stated standard deviations, a stated
    /// deviation well below the prior's, and a pose error at the swab's centre at most half
    /// the fit's without the estimate. With the axis held fixed the same offset is a
    /// translation: the stated deviation stays near the prior's (the prior stands), never a
    /// tight value the data cannot support.
    #[test]
    fn a_known_tool_offset_is_recovered_within_its_stated_uncertainty_when_the_axis_turns() {
        let s = surface();
        let opts = SwabOptions { noise_sd_mm: 0.5, n_points: 400, ..Default::default() };
        let swab = simulate_swab(s, &opts, 21).unwrap();
        let truth = swab.robot_from_image;
        let target = MeshTarget::new(s).unwrap();
        let spread = io::axis_spread_deg(&swab.tool_axes_robot).unwrap();
        assert!(spread > 8.0, "the port's axes turn by {spread}°");
        let c = centroid(&swab.points_robot.iter().map(|p| truth.inverse() * p).collect::<Vec<_>>());
        let err = |t: &Iso3| (t * truth * c - c).norm();
        let tau = 2.0;
        for l_true in [1.5, -1.0] {
            let moved: Vec<Point3> = swab.points_robot.iter().zip(&swab.tool_axes_robot).map(|(p, a)| p + a * l_true).collect();
            let with = IcpOptions { tool_offset_prior_mm: Some(tau), ..Default::default() };
            let r = register_nominal_with(&moved, &swab.tool_axes_robot, &target, &swab.initial_guess, &[], &[], &with, &NominalOptions::default()).unwrap();
            let (l, sd) = (r.fit.tool_offset_mm, r.fit.tool_offset_sd_mm);
            assert!((l - l_true).abs() < 3.0 * sd + 0.05 && sd < 0.5 * tau, "ℓ̂ {l} ± {sd} for {l_true}");
            let without = register_nominal(&moved, &target, &swab.initial_guess, &[], &[], &IcpOptions::default(), &NominalOptions::default()).unwrap();
            assert!(err(&r.image_from_robot) < 0.5 * err(&without.image_from_robot), "{l_true}: pose error {} with the estimate, {} without", err(&r.image_from_robot), err(&without.image_from_robot));
            // The axes' count must match the points'.
            assert!(register_nominal_with(&moved, &swab.tool_axes_robot[1..], &target, &swab.initial_guess, &[], &[], &with, &NominalOptions::default()).is_err());
        }
        // A fixed axis: ℓ is a translation, the prior stands.
        let fixed = simulate_swab(s, &SwabOptions { port_distance_mm: None, ..opts }, 21).unwrap();
        let moved: Vec<Point3> = fixed.points_robot.iter().zip(&fixed.tool_axes_robot).map(|(p, a)| p + a * 1.5).collect();
        let r = register_nominal_with(&moved, &fixed.tool_axes_robot, &target, &fixed.initial_guess, &[], &[], &IcpOptions { tool_offset_prior_mm: Some(tau), ..Default::default() }, &NominalOptions::default()).unwrap();
        assert!(r.fit.tool_offset_sd_mm > 0.8 * tau, "a fixed axis gave ℓ̂ {} ± {}", r.fit.tool_offset_mm, r.fit.tool_offset_sd_mm);
    }

    /// The surface offset estimated with the pose: a swab of a surface 1 mm outside the
    /// segmented one (each point moved along the outward normal) gives d̂ within three of its
    /// stated standard deviations of 1 mm, a stated deviation well below the prior's, and a
    /// pose that the offset no longer drags; without the estimate the same swab's pose is
    /// dragged towards the offset. The sign: outside is positive.
    #[test]
    fn a_known_surface_offset_is_recovered_within_its_stated_uncertainty() {
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { noise_sd_mm: 0.5, n_points: 400, ..Default::default() }, 21).unwrap();
        let truth = swab.robot_from_image;
        let target = MeshTarget::new(s).unwrap();
        let vn = s.vertex_normals();
        let nearest = |p: &Point3| vn[s.vertices.iter().enumerate().min_by(|a, b| (a.1 - p).norm_squared().total_cmp(&(b.1 - p).norm_squared())).map_or(0, |(i, _)| i)];
        let image: Vec<Point3> = swab.points_robot.iter().map(|p| truth.inverse() * p).collect();
        let c = centroid(&image);
        for d_true in [1.0, -0.7] {
            let moved: Vec<Point3> = image.iter().map(|p| truth * (p + nearest(p) * d_true)).collect();
            let with = IcpOptions { surface_offset_prior_mm: Some(2.0), ..Default::default() };
            let r = register_nominal(&moved, &target, &swab.initial_guess, &[], &[], &with, &NominalOptions::default()).unwrap();
            let (d, sd) = (r.fit.surface_offset_mm, r.fit.surface_offset_sd_mm);
            assert!((d - d_true).abs() < 3.0 * sd + 0.05 && sd < 0.5, "d̂ {d} ± {sd} for {d_true}");
            let err = |t: &Iso3| (t * truth * c - c).norm();
            let without = register_nominal(&moved, &target, &swab.initial_guess, &[], &[], &IcpOptions::default(), &NominalOptions::default()).unwrap();
            assert!(err(&r.image_from_robot) < 0.5 * err(&without.image_from_robot), "{d_true}: pose error {} with the estimate, {} without", err(&r.image_from_robot), err(&without.image_from_robot));
        }
        // No offset: d̂ within noise of 0, and the residual check still white.
        let r = register_nominal(&swab.points_robot, &target, &swab.initial_guess, &[], &[], &IcpOptions { surface_offset_prior_mm: Some(2.0), ..Default::default() }, &NominalOptions::default()).unwrap();
        assert!(r.fit.surface_offset_mm.abs() < 3.0 * r.fit.surface_offset_sd_mm + 0.05, "{:?}", r.fit);
    }

    /// Residuals larger than the tool can make are refused, naming the prior.
    #[test]
    fn residuals_beyond_the_noise_prior_are_refused() {
        let s = surface();
        let swab = simulate_swab(s, &SwabOptions { noise_sd_mm: 2.0, ..Default::default() }, 3).unwrap();
        let target = MeshTarget::new(s).unwrap();
        let strict = NominalOptions { noise_prior_mm: [0.0, 1.2], ..Default::default() };
        let e = register_nominal(&swab.points_robot, &target, &swab.initial_guess, &[], &[], &IcpOptions::default(), &strict).unwrap_err();
        assert!(matches!(e, RegistrationError::ImplausibleNoise { estimated_mm, .. } if estimated_mm > 1.5), "{e}");
        assert!(e.to_string().contains("noise_prior_mm"), "{e}");
        // Within the default prior (2.5 mm) the same swab registers.
        assert!(register_nominal(&swab.points_robot, &target, &swab.initial_guess, &[], &[], &IcpOptions::default(), &NominalOptions::default()).is_ok());
    }

    /// The exact target without its warm start: only `closest`, so ICP's hinted calls fall
    /// back to the unbounded search.
    struct Cold<'a>(&'a MeshTarget);
    impl Target for Cold<'_> {
        fn closest(&self, p: &Point3) -> (Point3, crate::math::Vector3) {
            self.0.closest(p)
        }
        fn size(&self) -> usize {
            self.0.size()
        }
    }

    #[test]
    fn warm_started_exact_search_gives_the_cold_search_ensemble_bit_for_bit() {
        let s = surface();
        let img = swab_image(s);
        let target = MeshTarget::new(s).unwrap();
        let opts = EnsembleOptions { n_registrations: 48, ..Default::default() };
        let icp_opts = IcpOptions::default();
        let warm = ensemble::run(&img, &target, &opts, &icp_opts, 1.0, 5, true, None).unwrap();
        let cold = ensemble::run(&img, &Cold(&target), &opts, &icp_opts, 1.0, 5, true, None).unwrap();
        assert_eq!(warm, cold);
        // Single queries too, from far off the surface to on it, with a stale hint.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        use rand::{Rng, SeedableRng};
        let mut hint = target::NO_HINT;
        for p in img.iter().take(200) {
            for scale in [0.0, 0.3, 2.0, 12.0] {
                let q = p + crate::math::Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5) * scale;
                assert_eq!(target.closest_hinted(&q, &mut hint), target.closest(&q), "at {q:?}");
            }
        }
    }

    /// Brute force over every triangle, ties to the highest index (parry's BVH reports
    /// whichever tied face its traversal meets first); `face`: use that face's normal
    /// instead of the distance gradient.
    struct Brute {
        tris: Vec<[Point3; 3]>,
        normals: Vec<crate::math::Vector3>,
        face: bool,
    }
    impl Target for Brute {
        fn closest(&self, p: &Point3) -> (Point3, crate::math::Vector3) {
            let (mut bd, mut bt, mut bq) = (f64::INFINITY, 0, *p);
            for (t, [a, b, c]) in self.tris.iter().enumerate() {
                let q = grid::closest_on_triangle(p, a, b, c);
                let d = (p - q).norm_squared();
                if d <= bd {
                    (bd, bt, bq) = (d, t, q);
                }
            }
            let n = if self.face { self.normals[bt] } else { target::distance_gradient(p, &bq, &self.normals[bt]) };
            (bq, n)
        }
        fn size(&self) -> usize {
            0
        }
    }

    #[test]
    fn the_ensemble_does_not_depend_on_which_tied_face_the_search_reports() {
        let s = surface();
        let img: Vec<Point3> = swab_image(s).into_iter().step_by(4).collect();
        let tris: Vec<[Point3; 3]> = (0..s.triangles.len()).map(|t| s.triangle(t)).collect();
        let normals = (0..s.triangles.len()).map(|t| s.unit_face_normal(t)).collect();
        let mut brute = Brute { tris, normals, face: false };
        let parry = MeshTarget::new(s).unwrap();
        let opts = EnsembleOptions { n_registrations: 6, ..Default::default() };
        let icp_opts = IcpOptions::default();
        let c = centroid(&img);
        let max_gap = |a: &Ensemble, b: &Ensemble| a.members.iter().zip(&b.members).map(|(x, y)| (x.error * c - y.error * c).norm()).fold(0.0, f64::max);
        let a = ensemble::run(&img, &parry, &opts, &icp_opts, 1.0, 9, true, None).unwrap();
        let b = ensemble::run(&img, &brute, &opts, &icp_opts, 1.0, 9, true, None).unwrap();
        // Two searches, two tie rules, two closest-point formulas: the same members to rounding.
        assert!(max_gap(&a, &b) < 1e-9, "gradient normal: members {} mm apart", max_gap(&a, &b));
        for (x, y) in a.members.iter().zip(&b.members) {
            assert_eq!(x.iterations, y.iterations);
        }
        // With face normals the tie rule shows: members move apart (the test meets ties).
        struct Face<'a>(&'a MeshTarget, &'a crate::mesh::TriMesh);
        impl Target for Face<'_> {
            fn closest(&self, p: &Point3) -> (Point3, crate::math::Vector3) {
                let (q, _) = self.0.closest(p);
                // parry's face: the lowest-index triangle containing q (parry's own pick is
                // not exposed here; any fixed rule differs from the brute force's highest).
                let t = (0..self.1.triangles.len())
                    .find(|&t| {
                        let [a, b, c] = self.1.triangle(t);
                        (grid::closest_on_triangle(p, &a, &b, &c) - q).norm() < 1e-9
                    })
                    .unwrap_or(0);
                (q, self.1.unit_face_normal(t))
            }
            fn size(&self) -> usize {
                0
            }
        }
        brute.face = true;
        let a = ensemble::run(&img, &Face(&parry, s), &opts, &icp_opts, 1.0, 9, true, None).unwrap();
        let b = ensemble::run(&img, &brute, &opts, &icp_opts, 1.0, 9, true, None).unwrap();
        assert!(max_gap(&a, &b) > 1e-4, "face normals: members only {} mm apart", max_gap(&a, &b));
    }

    #[test]
    fn lockstep_ensemble_equals_one_registration_at_a_time_bit_for_bit() {
        let s = surface();
        let img = swab_image(s);
        let target = MeshTarget::new(s).unwrap();
        // 40 members: one full lockstep batch and a partial one; members stop at different
        // iterations, so the batch runs with fewer and fewer of them.
        let opts = EnsembleOptions { n_registrations: 40, ..Default::default() };
        let icp_opts = IcpOptions::default();
        let e = ensemble::run(&img, &target, &opts, &icp_opts, 1.0, 21, true, None).unwrap();
        let c = centroid(&img);
        let mut iterations = std::collections::BTreeSet::new();
        for (i, m) in e.members.iter().enumerate() {
            let (pts, p, _) = ensemble::member_start(i, &img, &c, &opts, 21).unwrap();
            let g = icp(&pts, &target, &Iso3::identity(), &icp_opts).unwrap();
            assert_eq!((m.error, m.rmse_mm, m.iterations, m.converged), (g.transform * p, g.rmse_mm, g.iterations, g.converged), "member {i}");
            iterations.insert(g.iterations);
        }
        assert!(iterations.len() > 1, "members stopped at different iterations: {iterations:?}");
    }

    /// The calibrated grid ensemble against its definition: the first m members are the
    /// exact ensemble's, bit for bit; every other is its grid twin moved by one of the m
    /// exact-minus-grid differences, drawn reproducibly and spread over the pool; the
    /// diagnostics decompose the exact variance; m = 0 is the raw grid, m ≥ Nr the exact
    /// ensemble.
    #[test]
    fn calibrated_grid_ensemble_is_the_exact_head_plus_grid_members_moved_by_exact_differences() {
        let s = surface();
        let img = swab_image(s);
        let exact_target = MeshTarget::new(s).unwrap();
        let grid_target = grid::GridTarget::around(s, &img, 25.0, 1.0, &exact_target).unwrap();
        let (n, m, seed) = (120, 40, 17);
        let opts = EnsembleOptions { n_registrations: n, ..Default::default() };
        let icp_opts = IcpOptions::default();
        let raw = ensemble::run(&img, &grid_target, &opts, &icp_opts, 1.0, seed, true, None).unwrap();
        let head = ensemble::run(&img, &exact_target, &EnsembleOptions { n_registrations: m, ..opts.clone() }, &icp_opts, 1.0, seed, true, None).unwrap();
        let c = centroid(&img);
        let probes = [c, c + crate::math::Vector3::new(15.0, 0.0, 0.0), c - crate::math::Vector3::new(0.0, 0.0, 15.0)];
        let (cal, d) = ensemble::calibrate(&raw, &head, seed, &probes[..1]);
        assert_eq!(cal.len(), n);
        assert_eq!(&cal.members[..m], &head.members[..], "the calibration members are the exact ones");
        let diffs: Vec<Iso3> = (0..m).map(|k| head.members[k].error * raw.members[k].error.inverse()).collect();
        let mut used = std::collections::BTreeSet::new();
        for i in m..n {
            let (x, g) = (&cal.members[i], &raw.members[i]);
            let k = diffs.iter().position(|dk| *dk * g.error == x.error);
            assert!(k.is_some(), "member {i} is not its grid twin moved by a calibration difference");
            used.extend(k);
            assert_eq!((x.rmse_mm, x.iterations, x.converged, x.perturbation), (g.rmse_mm, g.iterations, g.converged, g.perturbation));
        }
        assert!(used.len() >= m / 2, "80 draws from 40 differences used only {} of them", used.len());
        // The grid does differ from the exact search, and the diagnostics decompose the exact
        // variance: exact² = grid² + var(difference) + missed · exact².
        assert!(d.members == m && d.rms_difference_mm > 1e-3, "{d:?}");
        let var_d = d.rms_difference_mm.powi(2) - d.mean_difference_mm.powi(2);
        let rebuilt = d.grid_spread_mm.powi(2) + var_d + d.variance_missed_fraction * d.exact_spread_mm.powi(2);
        assert!((rebuilt - d.exact_spread_mm.powi(2)).abs() < 1e-12, "{rebuilt} vs {}", d.exact_spread_mm.powi(2));
        // Reproducible; another seed draws other differences.
        assert_eq!(ensemble::calibrate(&raw, &head, seed, &probes[..1]).0, cal);
        assert_ne!(ensemble::calibrate(&raw, &head, seed + 1, &probes[..1]).0, cal);
        // More probe points: the same members and spreads, the variance not carried over the
        // largest of each point's own.
        let (cal3, d3) = ensemble::calibrate(&raw, &head, seed, &probes);
        assert_eq!(cal3, cal);
        assert_eq!((d3.rms_difference_mm, d3.exact_spread_mm, d3.grid_spread_mm), (d.rms_difference_mm, d.exact_spread_mm, d.grid_spread_mm));
        let each: Vec<f64> = probes.iter().map(|p| ensemble::calibrate(&raw, &head, seed, std::slice::from_ref(p)).1.variance_missed_fraction).collect();
        assert_eq!(d3.variance_missed_fraction, each.iter().copied().fold(f64::MIN, f64::max), "{each:?}");
        assert!(each.windows(2).any(|w| w[0] != w[1]), "the probe points see different errors: {each:?}");
        // The two ends: no calibration members is the raw grid, all of them the exact ensemble.
        let (none, d0) = ensemble::calibrate(&raw, &Ensemble::default(), seed, &probes);
        assert!(none == raw && d0.members == 0);
        let all = ensemble::run(&img, &exact_target, &opts, &icp_opts, 1.0, seed, true, None).unwrap();
        assert_eq!(ensemble::calibrate(&raw, &all, seed, &probes).0, all);
    }

    #[test]
    fn serial_and_parallel_ensembles_agree_bit_for_bit_and_csv_round_trips() {
        let s = surface();
        let img = swab_image(s);
        let target = MeshTarget::new(s).unwrap();
        let opts = EnsembleOptions { n_registrations: 24, bootstrap: true, ..Default::default() };
        let icp_opts = IcpOptions::default();
        let a = ensemble::run(&img, &target, &opts, &icp_opts, 1.0, 42, true, None).unwrap();
        let b = ensemble::run(&img, &target, &opts, &icp_opts, 1.0, 42, false, None).unwrap();
        assert_eq!(a, b);
        let c = ensemble::run(&img, &target, &opts, &icp_opts, 1.0, 43, true, None).unwrap();
        assert_ne!(a.members[0].error, c.members[0].error, "another seed gives another ensemble");
        // Errors are small after ICP even though starts were perturbed by up to 5 deg / 5 mm.
        let cen = centroid(&img);
        let max_start = a.members.iter().map(|m| m.perturbation[3..].iter().map(|v| v * v).sum::<f64>().sqrt()).fold(0.0, f64::max);
        let max_err = a.members.iter().map(|m| error_at(&m.error, &cen)).fold(0.0, f64::max);
        assert!(max_start > 3.0 && max_err < 1.5, "start offsets up to {max_start} mm, errors up to {max_err} mm");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ensemble.csv");
        a.write_csv(&p).unwrap();
        let back = Ensemble::read_csv(&p).unwrap();
        assert_eq!(back.len(), a.len());
        for (x, y) in back.members.iter().zip(&a.members) {
            assert!((x.error.to_homogeneous() - y.error.to_homogeneous()).abs().max() < 1e-12);
            assert_eq!((x.iterations, x.converged), (y.iterations, y.converged));
        }
        let bad = "r00,r01,r02,r10,r11,r12,r20,r21,r22,t0,t1,t2,rmse_mm,iterations,converged\n2,0,0,0,1,0,0,0,1,0,0,0,1,3,1\n";
        assert!(Ensemble::parse_csv(bad, &p).unwrap_err().to_string().contains("rotation"));
    }
}
