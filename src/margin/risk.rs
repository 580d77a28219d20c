//! Risk under the ensemble.
//!
//! * **Overall positive-margin risk (II-C)**: the fraction of members under which any voxel
//!   of the analysed shell truly lies inside the tumor.
//! * **Point risk (II-D)**: the covariance Σ(p) of a voxel's true positions over the ensemble,
//!   in closed form from the ensemble's first and second moments, and the Mahalanobis distance
//!   from its mean position to the tumor; point risk = 1 − F_χ²₃(d²).

use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, ContinuousCDF};

use crate::math::{Matrix3, Point3, Vector3};

type M12 = nalgebra::SMatrix<f64, 12, 12>;
type V12 = nalgebra::SVector<f64, 12>;

/// Which tumor point a voxel's Mahalanobis distance is measured to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NearestRule {
    /// The Euclidean-nearest tumor voxel (the paper's rule).
    Euclidean,
    /// The tumor boundary voxel with the smallest Mahalanobis distance.
    Mahalanobis,
}

/// The ensemble as 3×4 affines A_i = E_i⁻¹ (true position of a displayed point), with the
/// moments that make per-voxel statistics O(1).
pub struct RiskModel {
    pub affines: Vec<[f64; 12]>,
    mean: V12,
    /// Sample covariance (1/(N−1)) of the 12 affine entries.
    cov: M12,
    /// Variance added to every axis (voxel quantisation, h²/12), mm².
    pub regularisation_mm2: f64,
    /// Each member's deformation field ([`crate::margin::deform`]), or none (rigid members).
    pub fields: Vec<crate::margin::deform::Field>,
    /// The fields' variance per axis (σ², mm²), added to Σ(p) for the point risk.
    pub field_var_mm2: f64,
}

#[inline]
pub fn apply(a: &[f64; 12], p: &Point3) -> Point3 {
    Point3::new(
        a[0] * p.x + a[1] * p.y + a[2] * p.z + a[3],
        a[4] * p.x + a[5] * p.y + a[6] * p.z + a[7],
        a[8] * p.x + a[9] * p.y + a[10] * p.z + a[11],
    )
}

impl RiskModel {
    pub fn new(affines: Vec<[f64; 12]>, regularisation_mm2: f64) -> Self {
        let n = affines.len().max(1) as f64;
        let mut mean = V12::zeros();
        for a in &affines {
            mean += V12::from_row_slice(a);
        }
        mean /= n;
        // Two-pass (centred) second moments: numerically stable.
        let mut cov = M12::zeros();
        for a in &affines {
            let d = V12::from_row_slice(a) - mean;
            cov.ger(1.0, &d, &d, 1.0);
        }
        cov /= (affines.len().max(2) - 1) as f64;
        Self { affines, mean, cov, regularisation_mm2, fields: Vec::new(), field_var_mm2: 0.0 }
    }

    /// The same members, each with its own deformation field drawn from `prior` (member i's
    /// field is a function of the seed and i alone).
    pub fn with_deformation(mut self, prior: &crate::margin::deform::Deformation, seed: u64) -> Self {
        self.fields = crate::margin::deform::fields(prior, seed, self.affines.len());
        self.field_var_mm2 = prior.sd_mm * prior.sd_mm;
        self
    }

    /// Member i's true position of the displayed point `p` (its affine, and its field).
    pub fn true_position(&self, i: usize, p: &Point3) -> Point3 {
        let y = apply(&self.affines[i], p);
        match self.fields.get(i) {
            Some(f) => y + f.at(p),
            None => y,
        }
    }

    pub fn len(&self) -> usize {
        self.affines.len()
    }

    pub fn is_empty(&self) -> bool {
        self.affines.is_empty()
    }

    /// Mean true position and its covariance (without regularisation) of the displayed
    /// point `p`, in closed form: μ = Ā q, Σ_ab = Σ_kl q_k q_l Cov(A_ak, A_bl), q = [p; 1].
    #[allow(clippy::needless_range_loop)] // the indices are the matrices' own
    pub fn position_stats(&self, p: &Point3) -> (Point3, Matrix3) {
        let q = [p.x, p.y, p.z, 1.0];
        let mut mu = [0.0; 3];
        for a in 0..3 {
            for k in 0..4 {
                mu[a] += self.mean[a * 4 + k] * q[k];
            }
        }
        let mut s = Matrix3::zeros();
        for a in 0..3 {
            for b in a..3 {
                let mut acc = 0.0;
                for k in 0..4 {
                    let mut inner = 0.0;
                    for l in 0..4 {
                        inner += self.cov[(a * 4 + k, b * 4 + l)] * q[l];
                    }
                    acc += q[k] * inner;
                }
                s[(a, b)] = acc;
                s[(b, a)] = acc;
            }
        }
        (Point3::new(mu[0], mu[1], mu[2]), s)
    }

    /// Reference: the same statistics by looping over every member (O(Nr)).
    pub fn position_stats_brute_force(&self, p: &Point3) -> (Point3, Matrix3) {
        let n = self.affines.len() as f64;
        let pts: Vec<Point3> = self.affines.iter().map(|a| apply(a, p)).collect();
        let mean = pts.iter().fold(Vector3::zeros(), |acc, x| acc + x.coords) / n;
        let mut s = Matrix3::zeros();
        for x in &pts {
            let d = x.coords - mean;
            s += d * d.transpose();
        }
        (Point3::from(mean), s / (n - 1.0))
    }

    /// Regularised covariance and its inverse.
    pub fn precision_at(&self, p: &Point3) -> (Point3, Matrix3, Matrix3) {
        let (mu, mut s) = self.position_stats(p);
        for a in 0..3 {
            s[(a, a)] += self.regularisation_mm2 + self.field_var_mm2;
        }
        let inv = s.try_inverse().unwrap_or_else(|| Matrix3::identity() / self.regularisation_mm2.max(1e-12));
        (mu, s, inv)
    }
}

/// 1 − F_χ²₃(d²): the point risk for a squared Mahalanobis distance.
///
/// ```
/// use safemargin::margin::risk::point_risk;
/// // d² = 11.34 is the 99 % quantile of χ²₃.
/// assert!((point_risk(11.344_866_730) - 0.01).abs() < 1e-8);
/// // Rank by d² itself: far away the risk underflows to 0 and would tie.
/// assert_eq!(point_risk(2000.0), 0.0);
/// ```
pub fn point_risk(d2: f64) -> f64 {
    match ChiSquared::new(3.0) {
        Ok(c) => c.sf(d2.max(0.0)),
        Err(_) => f64::NAN,
    }
}

/// Tumor membership on an axis-aligned isotropic grid (nearest-voxel test).
pub struct TumorLookup<'a> {
    pub origin: Point3,
    pub spacing_mm: f64,
    pub dims: [usize; 3],
    pub tumor: &'a [u8],
}

impl TumorLookup<'_> {
    /// Linear index of the grid voxel nearest to `y`, if `y` is on the grid.
    #[inline]
    pub fn index_of(&self, y: &Point3) -> Option<usize> {
        // Nearest voxel: floor(f + ½). `f64::round` is a libm call on baseline x86-64 and
        // dominated the overall-risk search; for f ≥ −½ this is the same voxel except at an
        // exact half-way point, which this rounds up.
        let inv = 1.0 / self.spacing_mm;
        let fi = (y.x - self.origin.x) * inv + 0.5;
        let fj = (y.y - self.origin.y) * inv + 0.5;
        let fk = (y.z - self.origin.z) * inv + 0.5;
        if !(fi >= 0.0 && fj >= 0.0 && fk >= 0.0) {
            return None;
        }
        let (i, j, k) = (fi as usize, fj as usize, fk as usize);
        if i >= self.dims[0] || j >= self.dims[1] || k >= self.dims[2] {
            return None;
        }
        Some(i + self.dims[0] * (j + self.dims[1] * k))
    }

    #[inline]
    pub fn contains(&self, y: &Point3) -> bool {
        self.index_of(y).is_some_and(|v| self.tumor[v] != 0)
    }
}

/// How the overall risk (II-C) decides that a member leaves tumor behind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// The physical criterion (default): tumor tissue is left behind when some point of the
    /// true tumor lies outside the interior of the resected region (tumor ∪ margin, the voxel
    /// cubes as displayed), i.e. when the closed cube of some analysed-shell voxel, moved by
    /// the member, meets the closed cube of a tumor voxel. Touching counts: the cut surface
    /// must not reach the tumor. Decided exactly for any affine member (a separating-axis
    /// test of the moved cube, a parallelepiped, against each candidate tumor voxel).
    #[default]
    Surface,
    /// The voxel centre lands in a tumor voxel (the discretisation most implementations use).
    /// Half a voxel optimistic: a shell voxel that shares a face, an edge or a corner with the
    /// tumor is "safe" at the identity. Kept only for comparison.
    Centre,
}

impl std::fmt::Display for Criterion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Criterion::Surface => "surface",
            Criterion::Centre => "centre",
        })
    }
}

/// One-sided 95 % Clopper–Pearson upper bound of a binomial proportion, `k` of `n`: the
/// largest p under which seeing at most `k` has probability ≥ 5 %, the 0.95 quantile of
/// Beta(k + 1, n − k). Exact (never below the nominal coverage), unlike the Wilson bound.
///
/// ```
/// use safemargin::margin::risk::upper_bound_95;
/// // 0 of n: 1 − 0.05^(1/n).
/// assert!((upper_bound_95(0, 1000) - (1.0 - 0.05f64.powf(1.0 / 1000.0))).abs() < 1e-12);
/// // 200 of 25 000 (0.8 %): the bound is 0.899 % (the exact binomial tail, by bisection:
/// // 0.00899049190).
/// let u = upper_bound_95(200, 25_000);
/// assert!((u - 0.008_990_49).abs() < 1e-7, "{u}");
/// ```
pub fn upper_bound_95(k: usize, n: usize) -> f64 {
    if n == 0 || k >= n {
        return 1.0;
    }
    if k == 0 {
        return 1.0 - 0.05f64.powf(1.0 / n as f64);
    }
    match statrs::distribution::Beta::new(k as f64 + 1.0, (n - k) as f64) {
        Ok(b) => b.inverse_cdf(0.95),
        Err(_) => 1.0,
    }
}

/// Does the closed unit cube centred at `d` (index units), moved by the linear map `l`
/// (its edges are the columns of `l`), meet the closed unit cube centred at the origin?
/// The plain separating-axis theorem over all 15 axes (3 world axes, 3 face normals of the
/// parallelepiped, 9 edge cross products), touching counted as meeting. This is the
/// reference for the engine's precomputed form ([`crate::margin::bricks`]).
pub fn moved_cube_meets_cube(l: &Matrix3, d: &Vector3) -> bool {
    let cols = [l.column(0).into_owned(), l.column(1).into_owned(), l.column(2).into_owned()];
    let world = [Vector3::x(), Vector3::y(), Vector3::z()];
    let mut axes: Vec<Vector3> = world.to_vec();
    axes.push(cols[1].cross(&cols[2]));
    axes.push(cols[2].cross(&cols[0]));
    axes.push(cols[0].cross(&cols[1]));
    for e in &world {
        for c in &cols {
            axes.push(e.cross(c));
        }
    }
    axes.iter().all(|n| {
        let len = n.norm();
        if len < 1e-12 {
            return true;
        }
        let n = n / len;
        let r_moved = 0.5 * cols.iter().map(|c| n.dot(c).abs()).sum::<f64>();
        let r_fixed = 0.5 * (n.x.abs() + n.y.abs() + n.z.abs());
        n.dot(d).abs() <= r_moved + r_fixed + 1e-9
    })
}

/// The linear part of member `a` (3×4 row-major affine).
pub fn linear_part(a: &[f64; 12]) -> Matrix3 {
    Matrix3::new(a[0], a[1], a[2], a[4], a[5], a[6], a[8], a[9], a[10])
}

/// Does the shell voxel displayed at `x` leave tumor behind under member `a`, by `criterion`?
/// Reference path: every tumor voxel within reach tested one by one.
pub fn voxel_hits_brute_force(a: &[f64; 12], x: &Point3, criterion: Criterion, tumor: &TumorLookup) -> bool {
    match criterion {
        Criterion::Centre => tumor.contains(&apply(a, x)),
        Criterion::Surface => {
            let h = tumor.spacing_mm;
            let y = apply(a, x);
            let f = (y - tumor.origin) / h;
            let l = linear_part(a);
            // Every tumor voxel whose cube can meet the moved cube's bounding box (and one more).
            let r = |row: usize| 0.5 * (l[(row, 0)].abs() + l[(row, 1)].abs() + l[(row, 2)].abs()) + 1.5;
            let span = |row: usize| (f[row] - r(row)).floor() as i64..=(f[row] + r(row)).ceil() as i64;
            for k in span(2) {
                for j in span(1) {
                    for i in span(0) {
                        if i < 0 || j < 0 || k < 0 || i as usize >= tumor.dims[0] || j as usize >= tumor.dims[1] || k as usize >= tumor.dims[2] {
                            continue;
                        }
                        let v = i as usize + tumor.dims[0] * (j as usize + tumor.dims[1] * k as usize);
                        if tumor.tumor[v] != 0 && moved_cube_meets_cube(&l, &(f - Vector3::new(i as f64, j as f64, k as f64))) {
                            return true;
                        }
                    }
                }
            }
            false
        }
    }
}

/// Reference path: every shell voxel under every member, no bounds.
pub fn count_hits_brute_force(model: &RiskModel, shell: &[Point3], criterion: Criterion, tumor: &TumorLookup) -> usize {
    model.affines.iter().filter(|a| shell.iter().any(|x| voxel_hits_brute_force(a, x, criterion, tumor))).count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{rigid_about, Iso3};
    use crate::registration::ensemble::affine12;
    use rand::{Rng, SeedableRng};

    fn random_affines(n: usize, seed: u64) -> Vec<[f64; 12]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let rv = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5) * 0.05;
                let t = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, 3.0 * (rng.random::<f64>() - 0.5));
                let iso: Iso3 = rigid_about(&Point3::new(10.0, -20.0, 30.0), &rv, &t);
                affine12(&iso)
            })
            .collect()
    }

    #[test]
    fn closed_form_covariance_equals_sample_covariance() {
        let m = RiskModel::new(random_affines(3000, 1), 0.0);
        for p in [Point3::new(0.0, 0.0, 0.0), Point3::new(40.0, -60.0, 120.0), Point3::new(-130.0, 20.0, 300.0)] {
            let (mu, s) = m.position_stats(&p);
            let (mu_b, s_b) = m.position_stats_brute_force(&p);
            assert!((mu - mu_b).norm() <= 1e-9 * mu_b.coords.norm().max(1.0));
            let rel = (s - s_b).abs().max() / s_b.abs().max();
            assert!(rel < 1e-9, "relative difference {rel}");
        }
    }

    #[test]
    fn the_upper_bound_is_where_seeing_that_few_has_five_percent_probability() {
        use statrs::distribution::{Binomial, DiscreteCDF};
        for (k, n) in [(0usize, 1000usize), (3, 500), (20, 2000), (223, 25_000), (2500, 25_000)] {
            let u = upper_bound_95(k, n);
            assert!(u > k as f64 / n as f64, "{k}/{n}: {u}");
            // P(X ≤ k | p = u) = 5 %, and above u it is less.
            let at = Binomial::new(u, n as u64).unwrap().cdf(k as u64);
            assert!((at - 0.05).abs() < 1e-6, "{k}/{n}: P(X ≤ k) = {at} at the bound {u}");
            assert!(Binomial::new(u * 1.01, n as u64).unwrap().cdf(k as u64) < 0.05);
        }
        assert_eq!(upper_bound_95(5, 5), 1.0);
        assert_eq!(upper_bound_95(0, 0), 1.0);
    }

    #[test]
    fn chi_square_point_risk() {
        // F_χ²₃(7.815) = 0.95
        assert!((point_risk(7.814_727_903) - 0.05).abs() < 1e-6);
        assert!((point_risk(0.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn displacement_bound_holds() {
        let m = RiskModel::new(random_affines(500, 2), 0.0);
        let c = Point3::new(0.0, 0.0, 0.0);
        let lin = crate::margin::bricks::linear_deviation_norms(&m.affines);
        let b = crate::margin::bricks::displacement_bounds(&m.affines, &lin, &c, 50.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for _ in 0..200 {
            let dir = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
            let x = c + dir * 50.0 * rng.random::<f64>();
            for (a, bound) in m.affines.iter().zip(&b) {
                assert!((apply(a, &x) - x).norm() <= bound + 1e-9);
            }
        }
    }
}
