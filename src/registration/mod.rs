//! Registration of the swab to the kidney surface (paper II-A) and the registration
//! ensemble (II-B).

pub mod ensemble;
pub mod grid;
pub mod icp;
pub mod io;
pub mod target;

use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;
use crate::math::{rigid_about, Iso3, Point3, Vector3};
pub use ensemble::{Ensemble, EnsembleOptions, Member};
pub use icp::{icp, IcpMetric, IcpOptions, IcpResult};
pub use target::{MeshTarget, PointTarget, Target};

/// Multi-start options for the nominal registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NominalOptions {
    /// Rotation offsets (deg) tried about each axis around the guess, in both directions.
    pub start_rotations_deg: [f64; 2],
    /// Registration fails when the best RMSE exceeds this (mm).
    pub max_fit_rmse_mm: f64,
    /// Fewest swab points accepted.
    pub min_points: usize,
}

impl Default for NominalOptions {
    fn default() -> Self {
        Self { start_rotations_deg: [10.0, 20.0], max_fit_rmse_mm: 3.0, min_points: 20 }
    }
}

/// The nominal registration: `image_from_robot`, its fit and how it was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nominal {
    pub image_from_robot: Iso3,
    pub fit: IcpResult,
    pub starts_tried: usize,
    /// Index of the winning start (0 = the guess itself).
    pub best_start: usize,
}

pub fn centroid(points: &[Point3]) -> Point3 {
    Point3::from(points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len().max(1) as f64)
}

/// Register the swab (robot frame) to the target surface (image frame), multi-start ICP
/// around `guess` (`image_from_robot`). The start with the lowest RMSE wins.
pub fn register_nominal(
    swab_robot: &[Point3],
    target: &dyn Target,
    guess: &Iso3,
    icp_opts: &IcpOptions,
    opts: &NominalOptions,
) -> Result<Nominal, RegistrationError> {
    if swab_robot.len() < opts.min_points {
        return Err(RegistrationError::TooFewPoints { got: swab_robot.len(), need: opts.min_points });
    }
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
    let mut best: Option<(usize, IcpResult)> = None;
    for (i, s) in starts.iter().enumerate() {
        let r = match icp(swab_robot, target, s, icp_opts) {
            Ok(r) => r,
            Err(RegistrationError::Diverged) => continue,
            Err(e) => return Err(e),
        };
        if best.as_ref().is_none_or(|(_, b)| r.rmse_mm < b.rmse_mm) {
            best = Some((i, r));
        }
    }
    let Some((best_start, fit)) = best else {
        return Err(RegistrationError::NoFit { rmse_mm: f64::INFINITY, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    };
    if !(fit.rmse_mm <= opts.max_fit_rmse_mm) {
        return Err(RegistrationError::NoFit { rmse_mm: fit.rmse_mm, limit_mm: opts.max_fit_rmse_mm, starts: starts.len() });
    }
    Ok(Nominal { image_from_robot: fit.transform, fit, starts_tried: starts.len(), best_start })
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
            let r = register_nominal(&swab.points_robot, tgt, &swab.initial_guess, &opts, &NominalOptions::default()).unwrap();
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
        let e = register_nominal(&pts, &target, &Iso3::identity(), &IcpOptions::default(), &NominalOptions::default()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, RegistrationError::NoFit { .. }) && msg.contains("RMSE"), "{msg}");
        let e = register_nominal(&pts[..5], &target, &Iso3::identity(), &IcpOptions::default(), &NominalOptions::default()).unwrap_err();
        assert!(matches!(e, RegistrationError::TooFewPoints { got: 5, .. }), "{e}");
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
