//! O(1) closest-point lookup for the ensemble's point-to-plane ICP: a signed distance field
//! with normals on a regular grid over the region the (perturbed, re-noised) swab can occupy.
//! A query is a trilinear interpolation (8 nodes): surface point p − d·n, normal n. Built by
//! finding each node's nearest triangle (exact for the nodes within 1.5 cells of a triangle,
//! then two raster sweeps offering every node its 13 visited neighbours' triangles), then the
//! exact closest point on it. Points outside the grid fall back to the exact BVH query. The
//! difference to the exact search is measured in the tests.

use crate::error::RegistrationError;
use crate::math::{Point3, Vector3};
use crate::mesh::TriMesh;
use crate::registration::target::{MeshTarget, Target};

const NONE: u32 = u32::MAX;

/// Closest point on triangle (a, b, c) to p (Ericson, Real-Time Collision Detection 5.1.5).
#[inline]
pub fn closest_on_triangle(p: &Point3, a: &Point3, b: &Point3, c: &Point3) -> Point3 {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    a + ab * v + ac * w
}

pub struct GridTarget {
    origin: Point3,
    h: f64,
    inv_h: f64,
    dims: [usize; 3],
    /// Per node: signed distance to the surface (mm, positive outside) and the outward
    /// unit normal of the distance field, as [d, nx, ny, nz].
    field: Vec<[f32; 4]>,
    fallback: MeshTarget,
    n_vertices: usize,
}

impl GridTarget {
    /// Grid of cell size `h_mm` over `[lo, hi]` (image mm).
    pub fn new(mesh: &TriMesh, lo: Point3, hi: Point3, h_mm: f64) -> Result<Self, RegistrationError> {
        let fallback = MeshTarget::new(mesh)?;
        let tris: Vec<[Point3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.triangle(t)).collect();
        let normals: Vec<Vector3> = (0..mesh.triangles.len())
            .map(|t| {
                let n = mesh.face_normal(t);
                let l = n.norm();
                if l > 0.0 { n / l } else { Vector3::z() }
            })
            .collect();
        let mut dims = [0usize; 3];
        for a in 0..3 {
            dims[a] = (((hi[a] - lo[a]) / h_mm).ceil().max(1.0) as usize + 1).min(2048);
        }
        let n = dims[0] * dims[1] * dims[2];
        if n > 64_000_000 {
            return Err(RegistrationError::EmptyTarget);
        }
        let lin = |i: usize, j: usize, k: usize| i + dims[0] * (j + dims[1] * k);
        let centre = |i: usize, j: usize, k: usize| Point3::new(lo.x + i as f64 * h_mm, lo.y + j as f64 * h_mm, lo.z + k as f64 * h_mm);
        let mut best = vec![f64::INFINITY; n];
        let mut cell_tri = vec![NONE; n];
        // Seed: cells within 1.5 cells of each triangle get exact distances.
        for (t, [a, b, c]) in tris.iter().enumerate() {
            let mut clo = [0usize; 3];
            let mut chi = [0usize; 3];
            let mut outside = false;
            for ax in 0..3 {
                let mn = a[ax].min(b[ax]).min(c[ax]) - 1.5 * h_mm;
                let mx = a[ax].max(b[ax]).max(c[ax]) + 1.5 * h_mm;
                let l = ((mn - lo[ax]) / h_mm).ceil();
                let u = ((mx - lo[ax]) / h_mm).floor();
                if u < 0.0 || l > (dims[ax] - 1) as f64 {
                    outside = true;
                    break;
                }
                clo[ax] = l.max(0.0) as usize;
                chi[ax] = (u.min((dims[ax] - 1) as f64)) as usize;
            }
            if outside {
                continue;
            }
            for k in clo[2]..=chi[2] {
                for j in clo[1]..=chi[1] {
                    for i in clo[0]..=chi[0] {
                        let p = centre(i, j, k);
                        let d = (closest_on_triangle(&p, a, b, c) - p).norm_squared();
                        let idx = lin(i, j, k);
                        if d < best[idx] {
                            best[idx] = d;
                            cell_tri[idx] = t as u32;
                        }
                    }
                }
            }
        }
        // Two raster sweeps: offer each cell the triangles of its 13 already-visited
        // neighbours (the half of the 26-neighbourhood before it in raster order).
        let mut half: Vec<(i64, i64, i64)> = Vec::new();
        for dk in -1i64..=1 {
            for dj in -1i64..=1 {
                for di in -1i64..=1 {
                    if (dk, dj, di) < (0, 0, 0) {
                        half.push((di, dj, dk));
                    }
                }
            }
        }
        for pass in 0..2 {
            let order: Box<dyn Iterator<Item = usize>> = if pass == 0 { Box::new(0..n) } else { Box::new((0..n).rev()) };
            let s: i64 = if pass == 0 { 1 } else { -1 };
            for idx in order {
                let i = idx % dims[0];
                let j = (idx / dims[0]) % dims[1];
                let k = idx / (dims[0] * dims[1]);
                let p = centre(i, j, k);
                for &(di, dj, dk) in &half {
                    let (di, dj, dk) = (di * s, dj * s, dk * s);
                    let (ni, nj, nk) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                    if ni < 0 || nj < 0 || nk < 0 || ni as usize >= dims[0] || nj as usize >= dims[1] || nk as usize >= dims[2] {
                        continue;
                    }
                    let t = cell_tri[lin(ni as usize, nj as usize, nk as usize)];
                    if t == NONE || t == cell_tri[idx] {
                        continue;
                    }
                    let [a, b, c] = &tris[t as usize];
                    let d = (closest_on_triangle(&p, a, b, c) - p).norm_squared();
                    if d < best[idx] {
                        best[idx] = d;
                        cell_tri[idx] = t;
                    }
                }
            }
        }
        // Signed distance and normal at every node from its nearest triangle.
        let field: Vec<[f32; 4]> = (0..n)
            .map(|idx| {
                let t = cell_tri[idx];
                if t == NONE {
                    return [f32::NAN; 4];
                }
                let i = idx % dims[0];
                let j = (idx / dims[0]) % dims[1];
                let k = idx / (dims[0] * dims[1]);
                let p = centre(i, j, k);
                let [a, b, c] = &tris[t as usize];
                let q = closest_on_triangle(&p, a, b, c);
                let v = p - q;
                let d = v.norm();
                let nt = normals[t as usize];
                let sign = if v.dot(&nt) >= 0.0 { 1.0 } else { -1.0 };
                let n = if d > 1e-3 * h_mm { v / d * sign } else { nt };
                [(sign * d) as f32, n.x as f32, n.y as f32, n.z as f32]
            })
            .collect();
        Ok(Self { origin: lo, h: h_mm, inv_h: 1.0 / h_mm, dims, field, fallback, n_vertices: mesh.vertices.len() })
    }

    /// Grid covering the swab (image frame) grown by `reach_mm` on every side.
    pub fn around(mesh: &TriMesh, points: &[Point3], reach_mm: f64, h_mm: f64) -> Result<Self, RegistrationError> {
        let mut lo = Point3::new(f64::MAX, f64::MAX, f64::MAX);
        let mut hi = Point3::new(f64::MIN, f64::MIN, f64::MIN);
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] - reach_mm);
                hi[a] = hi[a].max(p[a] + reach_mm);
            }
        }
        if points.is_empty() {
            return Err(RegistrationError::TooFewPoints { got: 0, need: 1 });
        }
        Self::new(mesh, lo, hi, h_mm)
    }

    pub fn cells(&self) -> usize {
        self.field.len()
    }

    pub fn cell_mm(&self) -> f64 {
        self.h
    }
}

impl Target for GridTarget {
    /// Trilinear interpolation of the signed distance d and normal n at p: the surface point
    /// is p − d·n (exact for a plane; curvature error ~ h²/(8R), microns at 1 mm cells).
    #[inline]
    fn closest(&self, p: &Point3) -> (Point3, Vector3) {
        let fx = (p.x - self.origin.x) * self.inv_h;
        let fy = (p.y - self.origin.y) * self.inv_h;
        let fz = (p.z - self.origin.z) * self.inv_h;
        if fx >= 0.0 && fy >= 0.0 && fz >= 0.0 {
            let (i, j, k) = (fx as usize, fy as usize, fz as usize);
            if i + 1 < self.dims[0] && j + 1 < self.dims[1] && k + 1 < self.dims[2] {
                let (u, v, w) = (fx - i as f64, fy - j as f64, fz - k as f64);
                let nx = self.dims[0];
                let nxy = nx * self.dims[1];
                let base = i + nx * j + nxy * k;
                let mut acc = [0.0f64; 4];
                let mut ok = true;
                for (off, wt) in [
                    (0, (1.0 - u) * (1.0 - v) * (1.0 - w)),
                    (1, u * (1.0 - v) * (1.0 - w)),
                    (nx, (1.0 - u) * v * (1.0 - w)),
                    (nx + 1, u * v * (1.0 - w)),
                    (nxy, (1.0 - u) * (1.0 - v) * w),
                    (nxy + 1, u * (1.0 - v) * w),
                    (nxy + nx, (1.0 - u) * v * w),
                    (nxy + nx + 1, u * v * w),
                ] {
                    let f = &self.field[base + off];
                    if f[0].is_nan() {
                        ok = false;
                        break;
                    }
                    for c in 0..4 {
                        acc[c] += wt * f[c] as f64;
                    }
                }
                if ok {
                    let n = Vector3::new(acc[1], acc[2], acc[3]);
                    let l = n.norm();
                    if l > 1e-9 {
                        let n = n / l;
                        return (p - n * acc[0], n);
                    }
                }
            }
        }
        self.fallback.closest(p)
    }
    fn size(&self) -> usize {
        self.n_vertices
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn closest_on_triangle_matches_parry() {
        use parry3d_f64::query::PointQuery;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut r = || Point3::new(rng.random::<f64>() * 10.0 - 5.0, rng.random::<f64>() * 10.0 - 5.0, rng.random::<f64>() * 10.0 - 5.0);
        for _ in 0..2000 {
            let (a, b, c, p) = (r(), r(), r(), r());
            let ours = closest_on_triangle(&p, &a, &b, &c);
            let tri = parry3d_f64::shape::Triangle::new(a, b, c);
            let theirs = tri.project_local_point(&p, false).point;
            assert!((ours - theirs).norm() < 1e-9, "{ours:?} vs {theirs:?}");
        }
    }

    #[test]
    fn grid_lookup_is_within_microns_of_the_exact_closest_point_near_the_surface() {
        let c = crate::phantom::procedural_kidney(&crate::phantom::TumorPlacement::default(), 1).unwrap();
        let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
        let mesh = crate::mesh::extract_surface(&organ, 10);
        let exact = MeshTarget::new(&mesh).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let sample = mesh.sample_surface(3000, |_| true, &mut rng);
        let grid = GridTarget::around(&mesh, &sample, 20.0, 1.0).unwrap();
        let mut near = Vec::new();
        let mut far = Vec::new();
        for s in &sample {
            // Points up to 17 mm off the surface, as perturbed ICP starts see them.
            let dir = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5);
            let p = s + dir * 20.0 * rng.random::<f64>();
            let de = (exact.closest(&p).0 - p).norm();
            let dg = (grid.closest(&p).0 - p).norm();
            if de < 3.0 { near.push((dg - de).abs()) } else { far.push((dg - de).abs() / de) }
        }
        let q = |v: &mut Vec<f64>, f: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() as f64 * f) as usize).min(v.len() - 1)]
        };
        let (n50, n99, f99) = (q(&mut near, 0.5), q(&mut near, 0.99), q(&mut far, 0.99));
        eprintln!("grid vs exact closest distance: within 3 mm median {n50:.2e} mm, p99 {n99:.2e} mm; beyond 3 mm p99 relative {f99:.2e}");
        assert!(n50 < 0.01 && n99 < 0.1, "near the surface: median {n50}, p99 {n99}");
        assert!(f99 < 0.03, "far from the surface: p99 relative {f99}");
    }
}

#[cfg(test)]
mod ensemble_tests {
    use super::*;
    use crate::registration::{ensemble, EnsembleOptions, IcpOptions};

    #[test]
    fn ensemble_with_the_grid_agrees_with_the_exact_search() {
        let c = crate::phantom::procedural_kidney(&crate::phantom::TumorPlacement::default(), 1).unwrap();
        let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
        let mesh = crate::mesh::extract_surface(&organ, 10);
        let swab = crate::phantom::simulate_swab(&mesh, &crate::phantom::SwabOptions::default(), 1).unwrap();
        let img: Vec<Point3> = swab.points_robot.iter().map(|p| swab.robot_from_image.inverse() * p).collect();
        let exact = MeshTarget::new(&mesh).unwrap();
        let grid = GridTarget::around(&mesh, &img, 25.0, 1.0).unwrap();
        let nm: usize = 64;
        let opts = EnsembleOptions { n_registrations: nm, ..Default::default() };
        let icp = IcpOptions::default();
        let t0 = std::time::Instant::now();
        let a = ensemble::run(&img, &exact, &opts, &icp, 1.0, 7, true, None).unwrap();
        let te = t0.elapsed();
        let t0 = std::time::Instant::now();
        let b = ensemble::run(&img, &grid, &opts, &icp, 1.0, 7, true, None).unwrap();
        let tg = t0.elapsed();
        let at = c.tumor_centre;
        let rms = |f: &dyn Fn(usize) -> f64| (f64::from((0..nm).map(|i| f(i).powi(2)).sum::<f64>() as f32) / nm as f64).sqrt();
        let diff = rms(&|i| (a.members[i].error * at - b.members[i].error * at).norm());
        let spread = rms(&|i| (a.members[i].error * at - at).norm());
        // ICP's own stopping noise: the exact search with a 100× tighter RMSE tolerance.
        let tight = IcpOptions { tol_rmse_relative: icp.tol_rmse_relative / 100.0, max_iterations: 200, ..icp };
        let a2 = ensemble::run(&img, &exact, &opts, &tight, 1.0, 7, true, None).unwrap();
        let b2 = ensemble::run(&img, &grid, &opts, &tight, 1.0, 7, true, None).unwrap();
        let stop_noise = rms(&|i| (a.members[i].error * at - a2.members[i].error * at).norm());
        let tight_diff = rms(&|i| (a2.members[i].error * at - b2.members[i].error * at).norm());
        let spread_grid = rms(&|i| (b.members[i].error * at - at).norm());
        eprintln!("stopping noise of the exact search {stop_noise:.4} mm; grid vs exact at the tight tolerance {tight_diff:.4} mm; spread exact {spread:.4} grid {spread_grid:.4}");
        let it = |e: &crate::registration::Ensemble| e.members.iter().map(|m| m.iterations).sum::<usize>() as f64 / nm as f64;
        eprintln!("grid vs exact ensemble at the tumor centre: RMS difference {diff:.4} mm, ensemble spread {spread:.3} mm; exact {te:?} ({:.1} it), grid {tg:?} ({:.1} it)", it(&a), it(&b));
        // Measured: 0.07 mm RMS per member (0.024 mm is ICP's own stopping noise), spread about
        // 1 % smaller than the exact search's. Hence opt-in, not the default.
        assert!(diff < 0.3 * spread, "difference {diff} vs spread {spread}");
        assert!((spread_grid / spread - 1.0).abs() < 0.05, "spread {spread_grid} vs {spread}");
    }
}
