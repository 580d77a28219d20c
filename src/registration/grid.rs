//! O(1) closest-point lookup for the ensemble's point-to-plane ICP: a signed distance field
//! with normals on a regular grid over the region the (perturbed, re-noised) swab can occupy.
//! A query is a trilinear interpolation (8 nodes): surface point p − d·n, normal n. Built by
//! finding each node's nearest triangle (exact for the nodes within 1.5 cells of a triangle,
//! then two raster sweeps offering every node its 13 visited neighbours' triangles), then the
//! exact closest point on it. Points outside the grid fall back to the exact BVH query. The
//! difference to the exact search is measured in the tests.

use rayon::prelude::*;
use wide::f32x4;

use crate::error::RegistrationError;
use crate::math::{Point3, Vector3};
use crate::mesh::TriMesh;
use crate::registration::target::Target;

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

/// World position of grid node (i, j, k) for origin `lo` and cell `h_mm`.
#[inline]
fn node_centre(lo: &Point3, h_mm: f64, i: usize, j: usize, k: usize) -> Point3 {
    Point3::new(lo.x + i as f64 * h_mm, lo.y + j as f64 * h_mm, lo.z + k as f64 * h_mm)
}

/// The 13 neighbours visited before a node in raster order (x fastest), as (di, dj, dk).
fn half_neighbourhood() -> Vec<(i64, i64, i64)> {
    let mut half = Vec::new();
    for dk in -1i64..=1 {
        for dj in -1i64..=1 {
            for di in -1i64..=1 {
                if (dk, dj, di) < (0, 0, 0) {
                    half.push((di, dj, dk));
                }
            }
        }
    }
    half
}

/// Each node's nearest triangle (index, or NONE): exact for the nodes within 1.5 cells of a
/// triangle, then two raster sweeps offering every node the triangles of its 13 visited
/// neighbours. The seeding runs in parallel over z-slabs (each slab sees the triangles in
/// index order, as the serial loop did); a sweep skips a triangle it has already tried for
/// the node (it would lose again, or tie with itself). Bit for bit the serial
/// [`tests::nearest_triangles_reference`], which a test checks.
fn nearest_triangles(tris: &[[Point3; 3]], lo: Point3, h_mm: f64, dims: [usize; 3]) -> Vec<u32> {
    let n = dims[0] * dims[1] * dims[2];
    let slice = dims[0] * dims[1];
    let centre = |i: usize, j: usize, k: usize| node_centre(&lo, h_mm, i, j, k);
    // Each triangle's node box (grown by 1.5 cells, clamped to the grid), if it meets the grid.
    let boxes: Vec<Option<([usize; 3], [usize; 3])>> = tris
        .par_iter()
        .map(|[a, b, c]| {
            let mut clo = [0usize; 3];
            let mut chi = [0usize; 3];
            for ax in 0..3 {
                let mn = a[ax].min(b[ax]).min(c[ax]) - 1.5 * h_mm;
                let mx = a[ax].max(b[ax]).max(c[ax]) + 1.5 * h_mm;
                let l = ((mn - lo[ax]) / h_mm).ceil();
                let u = ((mx - lo[ax]) / h_mm).floor();
                if u < 0.0 || l > (dims[ax] - 1) as f64 || l > u {
                    return None;
                }
                clo[ax] = l.max(0.0) as usize;
                chi[ax] = (u.min((dims[ax] - 1) as f64)) as usize;
            }
            Some((clo, chi))
        })
        .collect();
    let mut best = vec![f64::INFINITY; n];
    let mut cell_tri = vec![NONE; n];
    let slab = dims[2].div_ceil(64).max(1);
    best.par_chunks_mut(slab * slice).zip(cell_tri.par_chunks_mut(slab * slice)).enumerate().for_each(|(c, (best, cell_tri))| {
        let (k0, k1) = (c * slab, ((c + 1) * slab).min(dims[2]));
        for (t, bx) in boxes.iter().enumerate() {
            let Some((clo, chi)) = bx else { continue };
            if chi[2] < k0 || clo[2] >= k1 {
                continue;
            }
            let [a, b, cc] = &tris[t];
            for k in clo[2].max(k0)..=chi[2].min(k1 - 1) {
                for j in clo[1]..=chi[1] {
                    for i in clo[0]..=chi[0] {
                        let p = centre(i, j, k);
                        let d = (closest_on_triangle(&p, a, b, cc) - p).norm_squared();
                        let idx = i + dims[0] * (j + dims[1] * (k - k0));
                        if d < best[idx] {
                            best[idx] = d;
                            cell_tri[idx] = t as u32;
                        }
                    }
                }
            }
        }
    });
    sweep(tris, &centre, dims, best, cell_tri)
}

/// The two raster sweeps of [`nearest_triangles`], as a wavefront over z-slices: slice k's row
/// j reads only slice k∓1's rows j−1..j+1 and its own earlier rows, so once those rows are
/// done it sees exactly what the serial sweep would. Slices go round-robin to the threads
/// (rayon's count); a thread waits for the rows it needs (atomic row counters, no unsafe).
fn sweep(tris: &[[Point3; 3]], centre: &(dyn Fn(usize, usize, usize) -> Point3 + Sync), dims: [usize; 3], best: Vec<f64>, cell_tri: Vec<u32>) -> Vec<u32> {
    use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering::{Acquire, Relaxed, Release}};
    let half = half_neighbourhood();
    let (nx, ny, nz) = (dims[0] as i64, dims[1] as i64, dims[2] as i64);
    let best: Vec<AtomicU64> = best.into_iter().map(|d| AtomicU64::new(d.to_bits())).collect();
    let cell_tri: Vec<AtomicU32> = cell_tri.into_iter().map(AtomicU32::new).collect();
    // Each triangle's bounding sphere: |p − c| − r bounds its distance from below, so a
    // triangle whose bound is not below the best squared distance cannot win (nor would the
    // exact test, which needs d < best): skipped, same result.
    let spheres: Vec<(Point3, f64)> = tris
        .par_iter()
        .map(|[a, b, c]| {
            let m = Point3::from((a.coords + b.coords + c.coords) / 3.0);
            (m, (a - m).norm().max((b - m).norm()).max((c - m).norm()) * (1.0 + 1e-12))
        })
        .collect();
    let visit = |i: usize, j: usize, k: usize, s: i64| {
        let idx = i + dims[0] * (j + dims[1] * k);
        let p = centre(i, j, k);
        let mut tried = [NONE; 13];
        let mut n_tried = 0;
        let mut own = cell_tri[idx].load(Relaxed);
        let mut own_d = f64::from_bits(best[idx].load(Relaxed));
        for &(di, dj, dk) in &half {
            let (ni, nj, nk) = (i as i64 + di * s, j as i64 + dj * s, k as i64 + dk * s);
            if ni < 0 || nj < 0 || nk < 0 || ni >= nx || nj >= ny || nk >= nz {
                continue;
            }
            let t = cell_tri[(ni + nx * (nj + ny * nk)) as usize].load(Relaxed);
            if t == NONE || t == own || tried[..n_tried].contains(&t) {
                continue;
            }
            tried[n_tried] = t;
            n_tried += 1;
            let (m, r) = &spheres[t as usize];
            let lb = (p - m).norm() - r;
            if lb > 0.0 && lb * lb >= own_d {
                continue;
            }
            let [a, b, c] = &tris[t as usize];
            let d = (closest_on_triangle(&p, a, b, c) - p).norm_squared();
            if d < own_d {
                own_d = d;
                own = t;
            }
        }
        best[idx].store(own_d.to_bits(), Relaxed);
        cell_tri[idx].store(own, Relaxed);
    };
    let threads = rayon::current_num_threads().clamp(1, dims[2]);
    for forward in [true, false] {
        // rows[k]: rows of slice k finished in this pass.
        let rows: Vec<AtomicUsize> = (0..dims[2]).map(|_| AtomicUsize::new(0)).collect();
        let run = |first: usize| {
            let ks: Vec<usize> = if forward { (first..dims[2]).step_by(threads).collect() } else { (0..dims[2]).rev().skip(first).step_by(threads).collect() };
            for k in ks {
                let prev = if forward { k.checked_sub(1) } else { (k + 1 < dims[2]).then_some(k + 1) };
                for r in 0..dims[1] {
                    if let Some(pk) = prev {
                        // Rows j−1..j+1 of the previous slice (in this pass's order: r + 2 rows).
                        let need = (r + 2).min(dims[1]);
                        let mut spins = 0u32;
                        while rows[pk].load(Acquire) < need {
                            spins += 1;
                            if spins < 64 { std::hint::spin_loop() } else { std::thread::yield_now() }
                        }
                    }
                    let j = if forward { r } else { dims[1] - 1 - r };
                    if forward {
                        for i in 0..dims[0] {
                            visit(i, j, k, 1);
                        }
                    } else {
                        for i in (0..dims[0]).rev() {
                            visit(i, j, k, -1);
                        }
                    }
                    rows[k].store(r + 1, Release);
                }
            }
        };
        std::thread::scope(|sc| {
            for first in 1..threads {
                let run = &run;
                sc.spawn(move || run(first));
            }
            run(0);
        });
    }
    cell_tri.into_iter().map(AtomicU32::into_inner).collect()
}

/// The grid's data, shared (cheaply cloned) between targets with different fallbacks: the
/// node's live previews reuse one while their swabs stay inside it.
#[derive(Clone)]
pub struct GridField {
    origin: Point3,
    h: f64,
    inv_h: f64,
    dims: [usize; 3],
    /// Per node: signed distance to the surface (mm, positive outside) and the outward
    /// unit normal of the distance field, as [d, nx, ny, nz].
    field: std::sync::Arc<Vec<[f32; 4]>>,
    n_vertices: usize,
}

impl GridField {
    pub fn cells(&self) -> usize {
        self.field.len()
    }

    /// The node spacing (mm).
    pub fn cell_mm(&self) -> f64 {
        self.h
    }

    /// The grid spans the box `[lo, hi]`.
    pub fn covers(&self, lo: &Point3, hi: &Point3) -> bool {
        (0..3).all(|a| lo[a] >= self.origin[a] && hi[a] <= self.origin[a] + self.h * (self.dims[a] - 1) as f64)
    }
}

pub struct GridTarget<'a> {
    g: GridField,
    /// The exact search, for points outside the grid.
    fallback: &'a dyn Target,
}

/// The box around `points` grown by `reach_mm` on every side.
pub fn reach_box(points: &[Point3], reach_mm: f64) -> (Point3, Point3) {
    let mut lo = Point3::new(f64::MAX, f64::MAX, f64::MAX);
    let mut hi = Point3::new(f64::MIN, f64::MIN, f64::MIN);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a] - reach_mm);
            hi[a] = hi[a].max(p[a] + reach_mm);
        }
    }
    (lo, hi)
}

impl<'a> GridTarget<'a> {
    /// Grid of cell size `h_mm` over `[lo, hi]` (image mm); `fallback` (the mesh's exact
    /// search) answers outside it.
    pub fn new(mesh: &TriMesh, lo: Point3, hi: Point3, h_mm: f64, fallback: &'a dyn Target) -> Result<Self, RegistrationError> {
        if mesh.is_empty() {
            return Err(RegistrationError::EmptyTarget);
        }
        let tris: Vec<[Point3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.triangle(t)).collect();
        let normals: Vec<Vector3> = (0..mesh.triangles.len()).map(|t| mesh.unit_face_normal(t)).collect();
        let mut dims = [0usize; 3];
        for a in 0..3 {
            dims[a] = (((hi[a] - lo[a]) / h_mm).ceil().max(1.0) as usize + 1).min(2048);
        }
        let n = dims[0] * dims[1] * dims[2];
        if n > 64_000_000 {
            return Err(RegistrationError::EmptyTarget);
        }
        let cell_tri = nearest_triangles(&tris, lo, h_mm, dims);
        let centre = |i: usize, j: usize, k: usize| node_centre(&lo, h_mm, i, j, k);
        // Signed distance and normal at every node from its nearest triangle.
        let field: Vec<[f32; 4]> = (0..n)
            .into_par_iter()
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
        Ok(Self { g: GridField { origin: lo, h: h_mm, inv_h: 1.0 / h_mm, dims, field: std::sync::Arc::new(field), n_vertices: mesh.vertices.len() }, fallback })
    }

    /// Grid covering the swab (image frame) grown by `reach_mm` on every side.
    pub fn around(mesh: &TriMesh, points: &[Point3], reach_mm: f64, h_mm: f64, exact: &'a dyn Target) -> Result<Self, RegistrationError> {
        if points.is_empty() {
            return Err(RegistrationError::TooFewPoints { got: 0, need: 1 });
        }
        let (lo, hi) = reach_box(points, reach_mm);
        Self::new(mesh, lo, hi, h_mm, exact)
    }

    /// A grid made already, with `fallback` answering outside it.
    pub fn from_field(g: GridField, fallback: &'a dyn Target) -> Self {
        Self { g, fallback }
    }

    /// The grid's data (shared, not copied).
    pub fn field(&self) -> GridField {
        self.g.clone()
    }

    pub fn cells(&self) -> usize {
        self.g.field.len()
    }

    pub fn cell_mm(&self) -> f64 {
        self.g.h
    }
}

impl Target for GridTarget<'_> {
    /// Trilinear interpolation of the signed distance d and normal n at p: the surface point
    /// is p − d·n (exact for a plane; curvature error ~ h²/(8R), microns at 1 mm cells).
    #[inline(always)]
    fn closest(&self, p: &Point3) -> (Point3, Vector3) {
        match self.interpolate(p) {
            Some(r) => r,
            None => self.fallback.closest(p),
        }
    }
    /// The grid's normal is outward already; outside the grid, the exact search's, turned.
    #[inline]
    fn closest_outward(&self, p: &Point3, _hint: &mut u32) -> (Point3, Vector3) {
        self.interpolate(p).unwrap_or_else(|| {
            let mut hint = crate::registration::target::NO_HINT;
            self.fallback.closest_outward(p, &mut hint)
        })
    }
    fn size(&self) -> usize {
        self.g.n_vertices
    }
}

impl GridTarget<'_> {
    /// The trilinear lookup of [`Target::closest`]; `None` outside the grid or where a node
    /// has no triangle (then the exact search answers). Always inlined: it is the ensemble's
    /// inner loop.
    #[inline(always)]
    fn interpolate(&self, p: &Point3) -> Option<(Point3, Vector3)> {
        let fx = (p.x - self.g.origin.x) * self.g.inv_h;
        let fy = (p.y - self.g.origin.y) * self.g.inv_h;
        let fz = (p.z - self.g.origin.z) * self.g.inv_h;
        if fx >= 0.0 && fy >= 0.0 && fz >= 0.0 {
            // (Through i32: one conversion instruction; an index that large fails the test below.)
            let (i, j, k) = (fx as i32 as usize, fy as i32 as usize, fz as i32 as usize);
            if i + 1 < self.g.dims[0] && j + 1 < self.g.dims[1] && k + 1 < self.g.dims[2] {
                let (u, v, w) = ((fx - i as f64) as f32, (fy - j as f64) as f32, (fz - k as f64) as f32);
                let nx = self.g.dims[0];
                let nxy = nx * self.g.dims[1];
                let base = i + nx * j + nxy * k;
                // f32 throughout (the field is f32; a weight error of 1e-7 is 1e-6 mm at 10 mm
                // from the surface). A node without a triangle is NaN, and NaN survives any
                // weight (0·NaN = NaN): one check after the sum.
                let (u1, v1, w1) = (1.0 - u, 1.0 - v, 1.0 - w);
                // Four lanes [d, nx, ny, nz] at once, summed corner by corner in a fixed order;
                // one bounds check for the cell's two slices.
                let (lo, hi) = self.g.field.get(base..base + nxy + nx + 2).map(|c| c.split_at(nxy))?;
                let (f, g) = (|o: usize| f32x4::from(lo[o]), |o: usize| f32x4::from(hi[o]));
                let s = f32x4::splat;
                let acc = (f(0) * s(u1 * v1 * w1)
                    + f(1) * s(u * v1 * w1)
                    + f(nx) * s(u1 * v * w1)
                    + f(nx + 1) * s(u * v * w1)
                    + g(0) * s(u1 * v1 * w)
                    + g(1) * s(u * v1 * w)
                    + g(nx) * s(u1 * v * w)
                    + g(nx + 1) * s(u * v * w))
                    .to_array();
                if !acc[0].is_nan() {
                    let n = Vector3::new(acc[1] as f64, acc[2] as f64, acc[3] as f64);
                    let l = n.norm();
                    if l > 1e-9 {
                        let n = n / l;
                        return Some((p - n * acc[0] as f64, n));
                    }
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::target::MeshTarget;
    use rand::{Rng, SeedableRng};

    /// The serial construction the fast [`nearest_triangles`] must reproduce bit for bit.
    pub(super) fn nearest_triangles_reference(tris: &[[Point3; 3]], lo: Point3, h_mm: f64, dims: [usize; 3]) -> Vec<u32> {
        let n = dims[0] * dims[1] * dims[2];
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
        cell_tri
    }

    #[test]
    fn parallel_nearest_triangles_equal_the_serial_reference() {
        let c = crate::phantom::procedural_kidney(&crate::phantom::TumorPlacement::default(), 1).unwrap();
        let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
        let mesh = crate::mesh::extract_surface(&organ, 10);
        let tris: Vec<[Point3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.triangle(t)).collect();
        // A box around part of the kidney (some triangles outside it), two cell sizes.
        let mid = Point3::from(mesh.vertices.iter().fold(Vector3::zeros(), |a, v| a + v.coords) / mesh.vertices.len() as f64);
        for h in [1.0, 2.3] {
            let dims = [31, 27, 40];
            let lo = mid - Vector3::new(10.0, 12.0, 5.0);
            let slow = nearest_triangles_reference(&tris, lo, h, dims);
            assert!(slow.iter().filter(|&&t| t != NONE).count() > 1000);
            // The wavefront on 1, 2 and 3 threads (3 > this machine's cores: threads wait).
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let fast = pool.install(|| nearest_triangles(&tris, lo, h, dims));
                assert_eq!(fast, slow, "cell {h} mm, {threads} threads");
            }
        }
    }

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
        let grid = GridTarget::around(&mesh, &sample, 20.0, 1.0, &exact).unwrap();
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
        // The four-lane lookup is bit for bit the scalar trilinear interpolation it replaced.
        let mut inside = 0;
        for s in &sample {
            let p = s + Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5) * 30.0;
            let got = grid.closest(&p);
            match scalar_lookup(&grid, &p) {
                Some(want) => {
                    inside += 1;
                    assert_eq!((got.0.coords.map(f64::to_bits), got.1.map(f64::to_bits)), (want.0.coords.map(f64::to_bits), want.1.map(f64::to_bits)), "at {p}");
                }
                None => assert_eq!(got, exact.closest(&p), "outside the grid: the exact search"),
            }
        }
        assert!(inside > 2000, "{inside} of {} points inside the grid", sample.len());
    }

    /// The lookup as first written: per-lane scalar sums, per-corner indexing.
    fn scalar_lookup(g: &GridTarget, p: &Point3) -> Option<(Point3, Vector3)> {
        let f = [(p.x - g.g.origin.x) * g.g.inv_h, (p.y - g.g.origin.y) * g.g.inv_h, (p.z - g.g.origin.z) * g.g.inv_h];
        if f.iter().any(|&x| x < 0.0) {
            return None;
        }
        let (i, j, k) = (f[0] as usize, f[1] as usize, f[2] as usize);
        if i + 1 >= g.g.dims[0] || j + 1 >= g.g.dims[1] || k + 1 >= g.g.dims[2] {
            return None;
        }
        let (u, v, w) = ((f[0] - i as f64) as f32, (f[1] - j as f64) as f32, (f[2] - k as f64) as f32);
        let (nx, nxy) = (g.g.dims[0], g.g.dims[0] * g.g.dims[1]);
        let base = i + nx * j + nxy * k;
        let (u1, v1, w1) = (1.0 - u, 1.0 - v, 1.0 - w);
        let mut acc = [0.0f32; 4];
        for (off, wt) in [(0, u1 * v1 * w1), (1, u * v1 * w1), (nx, u1 * v * w1), (nx + 1, u * v * w1), (nxy, u1 * v1 * w), (nxy + 1, u * v1 * w), (nxy + nx, u1 * v * w), (nxy + nx + 1, u * v * w)] {
            for (a, f) in acc.iter_mut().zip(g.g.field[base + off]) {
                *a += wt * f;
            }
        }
        if acc[0].is_nan() {
            return None;
        }
        let n = Vector3::new(acc[1] as f64, acc[2] as f64, acc[3] as f64);
        let l = n.norm();
        (l > 1e-9).then(|| (p - n / l * acc[0] as f64, n / l))
    }
}

#[cfg(test)]
mod ensemble_tests {
    use super::*;
    use crate::registration::target::MeshTarget;
    use crate::registration::{ensemble, EnsembleOptions, IcpOptions};

    #[test]
    fn ensemble_with_the_grid_agrees_with_the_exact_search() {
        let c = crate::phantom::procedural_kidney(&crate::phantom::TumorPlacement::default(), 1).unwrap();
        let organ = crate::volume::Mask { geometry: c.kidney.geometry.clone(), data: c.kidney.data.iter().zip(&c.tumor.data).map(|(&k, &t)| k | t).collect() };
        let mesh = crate::mesh::extract_surface(&organ, 10);
        let swab = crate::phantom::simulate_swab(&mesh, &crate::phantom::SwabOptions::default(), 1).unwrap();
        let img: Vec<Point3> = swab.points_robot.iter().map(|p| swab.robot_from_image.inverse() * p).collect();
        let exact = MeshTarget::new(&mesh).unwrap();
        let grid = GridTarget::around(&mesh, &img, 25.0, 1.0, &exact).unwrap();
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
        let tight = IcpOptions { tol_rmse_relative: Some(icp.rmse_tolerance() / 100.0), max_iterations: 200, ..icp };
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
