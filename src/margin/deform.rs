//! Deformation as an error source: a smooth random displacement per ensemble member.
//!
//! Under member i the tissue displayed at x truly lies at A_i x + u_i(x), where A_i is the
//! member's registration error (a 3×4 affine, [`crate::margin::risk::RiskModel`]) and u_i a
//! random field drawn for that member alone. The field is a sum of [`FEATURES`] random Fourier
//! features of a Gaussian-kernel Gaussian process (Rahimi & Recht 2007):
//!
//! u(x) = c Σ_j a_j cos(ω_j·x + b_j), c = σ √(2/F), a_j ~ N(0, I₃), ω_j ~ N(0, I/ℓ²), b_j ~ U[0, 2π),
//!
//! so that every component of u has variance σ² at every point and the correlation
//! exp(−|x − y|²/(2ℓ²)) between points (the squared-exponential kernel of length ℓ). With few
//! features the field is a Gaussian scale mixture rather than Gaussian: its tails are heavier,
//! which errs towards a thicker margin.
//!
//! The field is independent of the registration: it stands for what a rigid registration
//! cannot follow (the tissue between the swabbed patch and the tumor moving between CT and
//! surgery). What the deformation does to the swab's residuals is the model check's business.
//!
//! **Exact for the risk criterion.** A member is no longer affine, so the moved voxel cube is
//! not a parallelepiped. At a voxel centre x the member's map is A x + u(x) with Jacobian
//! M = L + ∇u(x), and for a point x' of the voxel cube (|x' − x| ≤ ρ, the half diagonal)
//! the Taylor remainder |u(x') − u(x) − ∇u(x)(x' − x)| is at most ½ K ρ², K = c Σ_j |a_j| |ω_j|²
//! a bound on the field's second derivative everywhere. The moved cube therefore lies in the
//! parallelepiped of M around the moved centre, dilated by δ = ½ K ρ². The separating-axis
//! test of that dilated parallelepiped against a tumor voxel (every radius grown by δ) can
//! only report a contact that the true image of the cube might make, never miss one: the
//! criterion stays never optimistic, and at 0.4 mm voxels δ is a few hundredths of a
//! millimetre. The search's brick bounds grow the same way (see
//! [`crate::margin::bricks::HitTest`]).

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::math::{Matrix3, Point3, Vector3};

/// Random Fourier features per member's field.
pub const FEATURES: usize = 6;

/// The deformation prior: per-axis standard deviation of the displacement and its correlation
/// length (squared-exponential kernel).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Deformation {
    pub sd_mm: f64,
    pub length_mm: f64,
}

/// One member's displacement field, with bounds that hold everywhere.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    /// c·a_j (mm), ω_j (1/mm), b_j.
    amp: [[f64; 3]; FEATURES],
    omega: [[f64; 3]; FEATURES],
    phase: [f64; FEATURES],
    /// sup |u| ≤ Σ |c a_j|.
    pub sup_mm: f64,
    /// sup ‖∇u‖₂ ≤ Σ |c a_j| |ω_j|.
    pub gradient_bound: f64,
    /// sup ‖∇²u‖ ≤ Σ |c a_j| |ω_j|² (1/mm).
    pub curvature_bound: f64,
}

/// sin θ and cos θ without libm (the growth evaluates the fields tens of millions of times):
/// θ reduced by the nearest multiple of π/2 in two parts (Cody–Waite; exact to ~1e-16
/// relative for |θ| ≤ 1e5), then the Taylor series through r¹⁵ / r¹⁴ on |r| ≤ π/4, whose
/// truncation is below 1e-14. Agreement with libm to 1e-12 for |θ| ≤ 1e4 is a test (the
/// error grows with |θ|, as the ulp of θ does); every bound that uses
/// the field is rounded up by far more ([`FIELD_ROUNDING_MM`]).
#[inline]
pub fn sin_cos(theta: f64) -> (f64, f64) {
    const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
    const PIO2_HI: f64 = std::f64::consts::FRAC_PI_2;
    // π/2 − PIO2_HI.
    const PIO2_LO: f64 = 6.123_233_995_736_766e-17;
    // Round to nearest without libm: adding 1.5·2⁵² leaves the integer part in the mantissa
    // (|θ·2/π| < 2⁵¹; larger θ, which no field reaches, would lose accuracy, not safety:
    // the bounds hold for any value of cos and sin in [−1, 1] … and |r| stays ≤ π/4 + ulp).
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let kf = (theta * TWO_OVER_PI + ROUND) - ROUND;
    let r = (theta - kf * PIO2_HI) - kf * PIO2_LO;
    let r2 = r * r;
    let s = r * (1.0 + r2 * (-1.0 / 6.0 + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0 + r2 * (-1.0 / 39_916_800.0 + r2 * (1.0 / 6_227_020_800.0 + r2 * (-1.0 / 1_307_674_368_000.0))))))));
    let c = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40_320.0 + r2 * (-1.0 / 3_628_800.0 + r2 * (1.0 / 479_001_600.0 + r2 * (-1.0 / 87_178_291_200.0)))))));
    match (kf as i64).rem_euclid(4) {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

/// How far (mm) the fields' arithmetic may stray from the exact field: added to every
/// bound derived from them (the series' error is ~1e-14 per unit amplitude).
pub const FIELD_ROUNDING_MM: f64 = 1e-9;

#[inline]
fn dot(a: &[f64; 3], x: &Point3) -> f64 {
    a[0] * x.x + a[1] * x.y + a[2] * x.z
}

impl Field {
    /// The displacement at `x` (mm).
    #[inline]
    pub fn at(&self, x: &Point3) -> Vector3 {
        let mut u = Vector3::zeros();
        for j in 0..FEATURES {
            let (_, c) = sin_cos(dot(&self.omega[j], x) + self.phase[j]);
            u += Vector3::from(self.amp[j]) * c;
        }
        u
    }

    /// The displacement at `x` and its Jacobian ∂u/∂x.
    #[inline]
    pub fn with_jacobian(&self, x: &Point3) -> (Vector3, Matrix3) {
        let mut u = Vector3::zeros();
        let mut jac = Matrix3::zeros();
        for j in 0..FEATURES {
            let (s, c) = sin_cos(dot(&self.omega[j], x) + self.phase[j]);
            let a = Vector3::from(self.amp[j]);
            u += a * c;
            jac -= a * (Vector3::from(self.omega[j]) * s).transpose();
        }
        (u, jac)
    }
}

/// Member i's field under `prior`, from `seed`: a pure function of (prior, seed, i), so that
/// the first n members' fields are the same whatever the ensemble's size.
pub fn member_field(prior: &Deformation, seed: u64, i: usize) -> Field {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6465_666f_726d);
    rng.set_stream(i as u64);
    let c = prior.sd_mm * (2.0 / FEATURES as f64).sqrt();
    let mut f = Field { amp: [[0.0; 3]; FEATURES], omega: [[0.0; 3]; FEATURES], phase: [0.0; FEATURES], sup_mm: 0.0, gradient_bound: 0.0, curvature_bound: 0.0 };
    for j in 0..FEATURES {
        for k in 0..3 {
            let g: f64 = StandardNormal.sample(&mut rng);
            f.amp[j][k] = c * g;
        }
        for k in 0..3 {
            let g: f64 = StandardNormal.sample(&mut rng);
            f.omega[j][k] = g / prior.length_mm;
        }
        f.phase[j] = std::f64::consts::TAU * rng.random::<f64>();
        let (a, w) = (Vector3::from(f.amp[j]).norm(), Vector3::from(f.omega[j]).norm());
        f.sup_mm += a;
        f.gradient_bound += a * w;
        f.curvature_bound += a * w * w;
    }
    // Round the bounds up past the arithmetic's error.
    f.sup_mm = f.sup_mm * (1.0 + 1e-9) + FIELD_ROUNDING_MM;
    for b in [&mut f.gradient_bound, &mut f.curvature_bound] {
        *b = *b * (1.0 + 1e-9) + 1e-12;
    }
    f
}

/// The first `n` members' fields.
pub fn fields(prior: &Deformation, seed: u64, n: usize) -> Vec<Field> {
    use rayon::prelude::*;
    (0..n).into_par_iter().map(|i| member_field(prior, seed, i)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The field has the prior's variance per axis and its kernel's correlation, and its
    /// Jacobian is the derivative of its values.
    #[test]
    fn sin_cos_agrees_with_libm() {
        let mut worst = 0.0f64;
        for k in -200_000..200_000 {
            let t = k as f64 * 1.234_567e-3 + (k as f64 * 0.37).sin() * 1e-3;
            let (s, c) = sin_cos(t);
            worst = worst.max((s - t.sin()).abs()).max((c - t.cos()).abs());
        }
        for t in [0.0, std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_2, std::f64::consts::PI, -3.0 * std::f64::consts::FRAC_PI_2, 1e4 + 0.1] {
            let (s, c) = sin_cos(t);
            worst = worst.max((s - t.sin()).abs()).max((c - t.cos()).abs());
        }
        assert!(worst < 1e-12, "worst {worst:e}");
    }

    #[test]
    fn fields_have_the_priors_variance_correlation_and_derivative() {
        let prior = Deformation { sd_mm: 1.5, length_mm: 10.0 };
        let n = 6000;
        let fs = fields(&prior, 7, n);
        let (x, y) = (Point3::new(3.0, -2.0, 40.0), Point3::new(3.0 + 10.0, -2.0, 40.0));
        let (mut v, mut cxy) = (0.0, 0.0);
        for f in &fs {
            let (ux, uy) = (f.at(&x), f.at(&y));
            v += ux.norm_squared() / 3.0;
            cxy += ux.dot(&uy) / 3.0;
        }
        v /= n as f64;
        cxy /= n as f64;
        assert!((v.sqrt() - 1.5).abs() < 0.05, "sd {}", v.sqrt());
        // Correlation at one length: exp(−½) = 0.607.
        assert!((cxy / v - (-0.5f64).exp()).abs() < 0.04, "correlation {}", cxy / v);
        let f = &fs[3];
        let (_, jac) = f.with_jacobian(&x);
        let h = 1e-5;
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = h;
            let num = (f.at(&(x + e)) - f.at(&(x - e))) / (2.0 * h);
            assert!((num - jac.column(k)).norm() < 1e-6, "column {k}");
        }
        // The bounds hold at sampled points.
        for f in fs.iter().take(200) {
            for t in 0..20 {
                let p = Point3::new(t as f64 * 3.7, -(t as f64) * 1.3, 11.0 * (t as f64).sin());
                let (u, j) = f.with_jacobian(&p);
                assert!(u.norm() <= f.sup_mm && j.norm() <= f.gradient_bound * 3f64.sqrt());
            }
        }
        // Prefix-stable: member i does not depend on the ensemble's size.
        assert_eq!(fields(&prior, 7, 10)[9], fs[9]);
    }
}
