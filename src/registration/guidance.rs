//! Where to swab next: for every candidate surface point, how much one more swab point there
//! would reduce the registration error at the tumor.
//!
//! Point-to-plane linearisation about the registered pose: a small rigid motion δ = (ω, t)
//! (rotation vector, translation; about the swab centroid o) moves a point p by ω × (p − o) + t,
//! and changes its residual along the surface normal n by j·δ with j = [(p − o) × n; n]. Under
//! white noise of σ the pose's information is H = P + Σ_i j_i j_iᵀ / σ², with a weak prior P
//! ([`PRIOR_ROTATION_RAD`], [`PRIOR_TRANSLATION_MM`]) that keeps a patch which leaves a direction
//! free finite instead of singular. The error at the target c is B δ with B = [−[c − o]×, I],
//! of covariance B H⁻¹ Bᵀ. One more point q with normal m adds a rank-one term, and by
//! Sherman–Morrison the expected squared error at c falls by
//!
//! gain(q) = ‖B H⁻¹ j_q‖² / (σ² + j_qᵀ H⁻¹ j_q)  (mm²),
//!
//! for every candidate at the cost of one 6-vector product: the whole kidney surface in
//! milliseconds.

use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

use crate::error::RegistrationError;
use crate::math::{Point3, Vector3};
use crate::mesh::TriMesh;
use crate::registration::target::Target;

type M6 = SMatrix<f64, 6, 6>;
type V6 = SVector<f64, 6>;

/// The prior's standard deviation of the rotation (rad per axis): far wider than any swab leaves
/// it, so that it only matters where the swab says nothing.
pub const PRIOR_ROTATION_RAD: f64 = 0.5;
/// The prior's standard deviation of the translation (mm per axis).
pub const PRIOR_TRANSLATION_MM: f64 = 50.0;

/// The current swab's information about the pose, and what one more point would add.
pub struct SwabInformation {
    origin: Point3,
    /// H⁻¹ (rad, mm), and B H⁻¹ for the target.
    cov: M6,
    b: SMatrix<f64, 3, 6>,
    bh: SMatrix<f64, 3, 6>,
    sigma_mm: f64,
}

fn jacobian(o: &Point3, p: &Point3, n: &Vector3) -> V6 {
    let r = (p - o).cross(n);
    V6::new(r.x, r.y, r.z, n.x, n.y, n.z)
}

impl SwabInformation {
    /// The information of the swab points `points` with the surface normals `normals` at their
    /// closest points (registered, image frame), for the error at `target` under noise `sigma_mm`.
    pub fn new(points: &[Point3], normals: &[Vector3], target: &Point3, sigma_mm: f64) -> Result<Self, RegistrationError> {
        if points.len() != normals.len() || points.is_empty() {
            return Err(RegistrationError::TooFewPoints { got: points.len().min(normals.len()), need: 1 });
        }
        if !(sigma_mm > 0.0 && sigma_mm.is_finite()) || points.iter().any(|p| !p.coords.iter().all(|v| v.is_finite())) || normals.iter().any(|n| !n.iter().all(|v| v.is_finite())) {
            return Err(RegistrationError::Diverged);
        }
        let origin = crate::registration::centroid(points);
        let mut h = M6::zeros();
        for a in 0..3 {
            h[(a, a)] = 1.0 / PRIOR_ROTATION_RAD.powi(2);
            h[(a + 3, a + 3)] = 1.0 / PRIOR_TRANSLATION_MM.powi(2);
        }
        let w = 1.0 / (sigma_mm * sigma_mm);
        for (p, n) in points.iter().zip(normals) {
            let j = jacobian(&origin, p, n);
            h.ger(w, &j, &j, 1.0);
        }
        let cov = h.try_inverse().ok_or(RegistrationError::Diverged)?;
        let c = target - origin;
        #[rustfmt::skip]
        let b = SMatrix::<f64, 3, 6>::new(
            0.0, c.z, -c.y, 1.0, 0.0, 0.0,
            -c.z, 0.0, c.x, 0.0, 1.0, 0.0,
            c.y, -c.x, 0.0, 0.0, 0.0, 1.0,
        );
        Ok(Self { origin, bh: b * cov, b, cov, sigma_mm })
    }

    /// Expected squared registration error at the target (mm², the trace of its covariance).
    pub fn error_ms_mm2(&self) -> f64 {
        (0..3).map(|r| self.bh.row(r).dot(&self.b.row(r))).sum()
    }

    /// Take a swab point at `q` (normal `m`) into the information (Sherman–Morrison): the
    /// gains then say where the point after it helps most.
    pub fn add_point(&mut self, q: &Point3, m: &Vector3) {
        let j = jacobian(&self.origin, q, m);
        let hj = self.cov * j;
        let denom = self.sigma_mm * self.sigma_mm + j.dot(&hj);
        self.cov -= hj * hj.transpose() / denom;
        self.bh = self.b * self.cov;
    }

    /// How much one more swab point at `q`, where the surface normal is `m`, would lower the
    /// expected squared error at the target (mm²).
    pub fn gain_mm2(&self, q: &Point3, m: &Vector3) -> f64 {
        let j = jacobian(&self.origin, q, m);
        let hj = self.cov * j;
        let bhj = self.bh * j;
        bhj.norm_squared() / (self.sigma_mm * self.sigma_mm + j.dot(&hj))
    }
}

/// The swab's information from a registered swab: its points in the image frame, the surface
/// normal at each one's closest point on `target` (the sign does not matter: the information
/// has j jᵀ), for the error at `at` under noise `sigma_mm`.
pub fn of_registered_swab(swab_image: &[Point3], target: &dyn Target, at: &Point3, sigma_mm: f64) -> Result<SwabInformation, RegistrationError> {
    let normals: Vec<Vector3> = swab_image.iter().map(|p| target.closest(p).1).collect();
    SwabInformation::new(swab_image, &normals, at, sigma_mm)
}

/// The guidance map: for every vertex of `surface` (with its vertex normal), the gain (mm²) of
/// one more swab point there ([`SwabInformation::gain_mm2`]).
pub fn surface_gains(info: &SwabInformation, surface: &TriMesh) -> Vec<f64> {
    let normals = surface.vertex_normals();
    surface.vertices.par_iter().zip(&normals).map(|(q, m)| info.gain_mm2(q, m)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// Points on an ellipsoid of semi-axes `ax` (kidney-sized: no rotation leaves it unchanged)
    /// whose direction from the centre is within `max_deg` of +z, with their outward normals.
    fn cap(n: usize, ax: [f64; 3], max_deg: f64, rng: &mut impl Rng) -> Vec<(Point3, Vector3)> {
        let cmin = max_deg.to_radians().cos();
        (0..n)
            .map(|_| {
                let z: f64 = cmin + (1.0 - cmin) * rng.random::<f64>();
                let phi = std::f64::consts::TAU * rng.random::<f64>();
                let s = (1.0 - z * z).sqrt();
                let u = Vector3::new(s * phi.cos(), s * phi.sin(), z);
                let p = Point3::new(ax[0] * u.x, ax[1] * u.y, ax[2] * u.z);
                (p, Vector3::new(u.x / ax[0], u.y / ax[1], u.z / ax[2]).normalize())
            })
            .collect()
    }

    /// The linearised point-to-plane least squares of noisy points, solved afresh per draw:
    /// the RMS error at `c` over `trials` (the reference the closed form is not).
    fn simulated_rms(pts: &[(Point3, Vector3)], c: &Point3, sigma: f64, trials: usize, seed: u64) -> f64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let nrm = Normal::new(0.0, sigma).unwrap();
        let o = crate::registration::centroid(&pts.iter().map(|p| p.0).collect::<Vec<_>>());
        let prior = |a: usize| if a < 3 { PRIOR_ROTATION_RAD } else { PRIOR_TRANSLATION_MM };
        let std = Normal::new(0.0, 1.0).unwrap();
        let mut sum = 0.0;
        for _ in 0..trials {
            // The truth drawn from the prior, as the posterior H⁻¹ assumes.
            let truth = V6::from_fn(|a, _| prior(a) * std.sample(&mut rng));
            let mut h = M6::zeros();
            let mut g = V6::zeros();
            for a in 0..3 {
                h[(a, a)] = 1.0 / PRIOR_ROTATION_RAD.powi(2);
                h[(a + 3, a + 3)] = 1.0 / PRIOR_TRANSLATION_MM.powi(2);
            }
            for (p, n) in pts {
                let j = jacobian(&o, p, n);
                let e: f64 = j.dot(&truth) + nrm.sample(&mut rng);
                h.ger(1.0 / (sigma * sigma), &j, &j, 1.0);
                g += j * (e / (sigma * sigma));
            }
            let d = h.lu().solve(&g).unwrap() - truth;
            let w = Vector3::new(d[0], d[1], d[2]);
            let t = Vector3::new(d[3], d[4], d[5]);
            sum += (w.cross(&(c - o)) + t).norm_squared();
        }
        (sum / trials as f64).sqrt()
    }

    /// On a swab confined to one patch (a 30° cap on a kidney-sized ellipsoid) with the tumor
    /// off to the side, the most useful points lie off the patch, where it leaves the pose free; adding
    /// them shrinks the error at the tumor more than adding as many points at random, in a
    /// seeded simulation of the least squares with fresh noise.
    #[test]
    fn guidance_points_where_the_patch_leaves_the_pose_free() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (ax, sigma) = ([55.0, 30.0, 25.0], 1.0);
        let swab = cap(200, ax, 30.0, &mut rng);
        let target = Point3::new(40.0, 0.0, -8.0);
        let (p, n): (Vec<Point3>, Vec<Vector3>) = swab.iter().copied().unzip();
        let info = SwabInformation::new(&p, &n, &target, sigma).unwrap();
        let candidates = cap(3000, ax, 180.0, &mut rng);
        let mut gains: Vec<(f64, usize)> = candidates.iter().enumerate().map(|(i, (q, m))| (info.gain_mm2(q, m), i)).collect();
        gains.sort_by(|a, b| b.0.total_cmp(&a.0));
        // The best 50 lie well off the patch (more than 45° from its pole).
        for &(_, i) in &gains[..50] {
            let u = Vector3::new(candidates[i].0.x / ax[0], candidates[i].0.y / ax[1], candidates[i].0.z / ax[2]);
            assert!(u.z < 45f64.to_radians().cos(), "a top candidate on the patch: {:?}", candidates[i].0);
        }
        // The closed form agrees with the simulation before any point is added.
        let sim0 = simulated_rms(&swab, &target, sigma, 400, 11);
        assert!((info.error_ms_mm2().sqrt() / sim0 - 1.0).abs() < 0.1, "closed form {} vs simulated {sim0}", info.error_ms_mm2().sqrt());
        let add = 20;
        // Swab where the map says, one point at a time (each taken into the information).
        let mut greedy = SwabInformation::new(&p, &n, &target, sigma).unwrap();
        let mut picked = Vec::new();
        for _ in 0..add {
            let best = (0..candidates.len()).max_by(|&a, &b| greedy.gain_mm2(&candidates[a].0, &candidates[a].1).total_cmp(&greedy.gain_mm2(&candidates[b].0, &candidates[b].1))).unwrap();
            greedy.add_point(&candidates[best].0, &candidates[best].1);
            picked.push(candidates[best]);
        }
        let guided: Vec<(Point3, Vector3)> = swab.iter().copied().chain(picked).collect();
        let predicted = greedy.error_ms_mm2().sqrt();
        let random: Vec<(Point3, Vector3)> = swab.iter().copied().chain((0..add).map(|_| candidates[rng.random_range(0..candidates.len())])).collect();
        let (g, rnd) = (simulated_rms(&guided, &target, sigma, 400, 12), simulated_rms(&random, &target, sigma, 400, 12));
        eprintln!("error at the tumor: {sim0:.3} mm, +{add} guided {g:.3} mm (predicted {predicted:.3}), +{add} random {rnd:.3} mm");
        assert!(g < 0.8 * rnd && g < sim0, "guided {g} random {rnd} before {sim0}");
        assert!((predicted / g - 1.0).abs() < 0.1, "the updated information predicts {predicted}, the simulation gives {g}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let p = [Point3::origin()];
        let n = [Vector3::z()];
        assert!(SwabInformation::new(&p, &[], &Point3::origin(), 1.0).is_err());
        assert!(SwabInformation::new(&p, &n, &Point3::origin(), 0.0).is_err());
        assert!(SwabInformation::new(&[Point3::new(f64::NAN, 0.0, 0.0)], &n, &Point3::origin(), 1.0).is_err());
    }
}
