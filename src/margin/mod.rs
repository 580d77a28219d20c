//! The margin (paper II-C … II-E): the region-of-interest grid, distance fields, risk and
//! the growth loop.

pub mod bricks;
pub mod deform;
pub mod edt;
pub mod grow;
pub mod risk;
pub mod structure;

#[cfg(test)]
mod physical_tests;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::error::{MarginError, VolumeError};
use crate::math::{Matrix3, Point3, Vector3};
use crate::volume::resample::{grid_covering, resample_covering, resample_nearest, world_bbox};
use crate::volume::{Geometry, Mask};
pub use grow::{grow, GrowOptions, GrowResult, IterationLog, Method};
pub use risk::{Criterion, NearestRule, RiskModel};

/// The 26-neighbourhood offsets.
pub fn neighbours26() -> [[i64; 3]; 26] {
    let mut out = [[0i64; 3]; 26];
    let mut n = 0;
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                if dx != 0 || dy != 0 || dz != 0 {
                    out[n] = [dx, dy, dz];
                    n += 1;
                }
            }
        }
    }
    out
}

/// The isotropic, LPS-aligned working grid around the tumor with everything the growth
/// needs precomputed: tumor and kidney masks, distance to the tumor and the nearest tumor
/// voxel of every voxel, and the tumor boundary in a k-d tree and in cubes.
#[derive(Clone)]
pub struct Roi {
    pub geometry: Geometry,
    pub spacing_mm: f64,
    /// Where the tumor can be: what the risk and the growth treat as tumor. The segmented
    /// tumor's covering, grown by its partial-volume extent when asked ([`Roi::covering`]).
    pub tumor: Vec<u8>,
    /// The segmented tumor's covering without that extent (what is displayed as the tumor);
    /// `tumor` minus this is the partial-volume band, which the displayed margin includes.
    pub segmented_tumor: Vec<u8>,
    /// Kidney tissue (tumor excluded).
    pub kidney: Vec<u8>,
    /// Euclidean distance (mm) from each voxel centre to the nearest tumor voxel centre.
    pub dist_mm: Vec<f64>,
    /// Linear index of that nearest tumor voxel.
    pub nearest_tumor: Vec<u32>,
    /// Tumor voxels with a 6-neighbour outside the tumor.
    pub boundary_points: Vec<Point3>,
    boundary_tree: ImmutableKdTree<f64, 3>,
    /// The boundary points in cubes of [`BOUNDARY_BIN_MM`]: the Mahalanobis-nearest search
    /// bounds a whole cube before its points.
    boundary_bins: BoundaryBins,
    pub padding_mm: f64,
}

/// Edge of the cubes the tumor boundary points are binned in (mm).
const BOUNDARY_BIN_MM: f64 = 2.0;

/// The tumor boundary points grouped by cube: each cube's centre, and its points as a range
/// of `order` (indices into the boundary points).
#[derive(Clone, Default)]
struct BoundaryBins {
    centres: Vec<Point3>,
    ranges: Vec<(u32, u32)>,
    order: Vec<u32>,
    /// The cube centres, for the cubes in Euclidean reach.
    tree: Option<ImmutableKdTree<f64, 3>>,
}

impl BoundaryBins {
    fn new(points: &[Point3], origin: &Point3) -> Self {
        let cube = |p: &Point3| {
            let f = (p - origin) / BOUNDARY_BIN_MM;
            [f.z.floor() as i64, f.y.floor() as i64, f.x.floor() as i64]
        };
        let mut keyed: Vec<([i64; 3], u32)> = points.iter().enumerate().map(|(i, p)| (cube(p), i as u32)).collect();
        keyed.sort_unstable();
        let mut bins = Self { order: keyed.iter().map(|&(_, i)| i).collect(), ..Default::default() };
        let mut start = 0u32;
        for run in keyed.chunk_by(|a, b| a.0 == b.0) {
            let [k, j, i] = run[0].0.map(|a| (a as f64 + 0.5) * BOUNDARY_BIN_MM);
            bins.centres.push(origin + Vector3::new(i, j, k));
            bins.ranges.push((start, start + run.len() as u32));
            start += run.len() as u32;
        }
        let arr: Vec<[f64; 3]> = bins.centres.iter().map(|c| [c.x, c.y, c.z]).collect();
        bins.tree = (!arr.is_empty()).then(|| ImmutableKdTree::new_from_slice(&arr));
        bins
    }
}

impl Roi {
    /// Resample `tumor` (covering: every working voxel its voxels overlap) and `kidney`
    /// (nearest neighbour) onto an isotropic grid of `spacing_mm` covering the tumor plus
    /// `padding_mm` on every side.
    pub fn new(tumor: &Mask, kidney: Option<&Mask>, spacing_mm: f64, padding_mm: f64) -> Result<Self, VolumeError> {
        Self::covering(tumor, kidney, spacing_mm, padding_mm, 0.0)
    }

    /// [`Roi::new`] with the tumor's partial-volume extent: every segmented voxel's cube grown
    /// by `grow_voxels` of its own size on each side along each of its axes (0.5: out to the
    /// neighbouring voxel centres, where a boundary segmented by the voxel-centre rule can truly
    /// lie; [`crate::volume::resample::resample_covering_grown`]). That region is the tumor for
    /// the risk and the growth; the segmented tumor is kept for display.
    pub fn covering(tumor: &Mask, kidney: Option<&Mask>, spacing_mm: f64, padding_mm: f64, grow_voxels: f64) -> Result<Self, VolumeError> {
        let (lo, hi) = world_bbox(tumor).ok_or_else(|| VolumeError::Geometry("tumor mask is empty".into()))?;
        let sp = tumor.geometry.spacing_mm();
        let pad = Vector3::repeat(padding_mm + grow_voxels.max(0.0) * sp.iter().copied().fold(0.0, f64::max));
        let g = grid_covering(lo - pad, hi + pad, spacing_mm)?;
        // The tumor whole: every working voxel its segmented cubes overlap (nearest-neighbour
        // resampling would move its boundary by up to half a voxel, inward too).
        let segmented = resample_covering(tumor, &g);
        if segmented.count() == 0 {
            return Err(VolumeError::Geometry(format!("tumor vanished when resampled to {spacing_mm} mm")));
        }
        let t = if grow_voxels > 0.0 { crate::volume::resample::resample_covering_grown(tumor, &g, grow_voxels) } else { segmented.clone() };
        let k = match kidney {
            Some(k) => {
                // Kidney tissue outside the segmented tumor (the partial-volume band is tissue
                // the margin removes).
                let mut r = resample_nearest(k, &g);
                for (v, &tv) in r.data.iter_mut().zip(&segmented.data) {
                    if tv != 0 {
                        *v = 0;
                    }
                }
                r.data
            }
            None => vec![0; g.len()],
        };
        let mut roi = Self::from_grid(g, t.data, k, padding_mm);
        roi.segmented_tumor = segmented.data;
        Ok(roi)
    }

    /// The partial-volume band: voxels the risk treats as tumor that were not segmented as
    /// tumor (empty without the correction).
    pub fn partial_volume_band(&self) -> impl Iterator<Item = bool> + '_ {
        self.tumor.iter().zip(&self.segmented_tumor).map(|(&t, &s)| t != 0 && s == 0)
    }

    /// Build from masks already on an isotropic axis-aligned grid.
    pub fn from_grid(geometry: Geometry, tumor: Vec<u8>, kidney: Vec<u8>, padding_mm: f64) -> Self {
        let spacing_mm = geometry.spacing_mm()[0];
        let (d2, nearest_tumor) = edt::edt_with_features(&tumor, geometry.dims, geometry.spacing_mm());
        let dist_mm = d2.iter().map(|d| d.sqrt()).collect();
        let dims = geometry.dims;
        let mut boundary_points = Vec::new();
        for (idx, &t) in tumor.iter().enumerate() {
            if t == 0 {
                continue;
            }
            let [i, j, k] = geometry.unlinear(idx);
            let mut edge = false;
            for (a, c) in [i, j, k].iter().enumerate() {
                if *c == 0 || *c + 1 == dims[a] {
                    edge = true;
                }
            }
            let outside = edge
                || [[1i64, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]].iter().any(|o| {
                    let n = geometry.linear((i as i64 + o[0]) as usize, (j as i64 + o[1]) as usize, (k as i64 + o[2]) as usize);
                    tumor[n] == 0
                });
            if outside {
                boundary_points.push(geometry.world_of(idx));
            }
        }
        let arr: Vec<[f64; 3]> = boundary_points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let boundary_tree = ImmutableKdTree::new_from_slice(&arr);
        let segmented_tumor = tumor.clone();
        let boundary_bins = BoundaryBins::new(&boundary_points, &geometry.origin());
        Self { geometry, spacing_mm, tumor, segmented_tumor, kidney, dist_mm, nearest_tumor, boundary_points, boundary_tree, boundary_bins, padding_mm }
    }

    pub fn voxel_volume_mm3(&self) -> f64 {
        self.spacing_mm.powi(3)
    }

    pub fn tumor_lookup(&self) -> risk::TumorLookup<'_> {
        risk::TumorLookup { origin: self.geometry.origin(), spacing_mm: self.spacing_mm, dims: self.geometry.dims, tumor: &self.tumor }
    }

    /// Centre and radius of a ball containing the whole grid.
    pub fn bounding_ball(&self) -> (Point3, f64) {
        let c = self.geometry.corner_points();
        let centre = Point3::from((c[0].coords + c[7].coords) / 2.0);
        (centre, (c[7] - c[0]).norm() / 2.0 + self.spacing_mm)
    }

    /// Is a voxel on the outer layer of the grid?
    pub fn on_border(&self, idx: usize) -> bool {
        let c = self.geometry.unlinear(idx);
        (0..3).any(|a| c[a] == 0 || c[a] + 1 == self.geometry.dims[a])
    }

    /// Squared Mahalanobis distance of voxel `idx`'s mean true position to the tumor, grown
    /// by `grow_mm` ([`Roi::footprint_growth`]).
    pub fn mahalanobis_d2(&self, model: &RiskModel, idx: usize, rule: NearestRule, grow_mm: f64) -> f64 {
        let x = self.geometry.world_of(idx);
        let nearest = self.geometry.world_of(self.nearest_tumor[idx] as usize);
        self.mahalanobis_d2_at(model, &x, &nearest, rule, grow_mm)
    }

    /// Squared Mahalanobis distance of an arbitrary displayed point to the tumor's voxel
    /// cubes (the tumor grown by h/2 from its voxel centres).
    pub fn mahalanobis_d2_point(&self, model: &RiskModel, x: &Point3, rule: NearestRule) -> f64 {
        let nn = self.boundary_tree.nearest_one::<SquaredEuclidean>(&[x.x, x.y, x.z]);
        let nearest = self.boundary_points[nn.item as usize];
        self.mahalanobis_d2_at(model, x, &nearest, rule, self.spacing_mm / 2.0)
    }

    /// How far (L∞, mm) the tumor's voxel centres grow into the region where a shell voxel's
    /// centre must truly land for the voxel to leave tumor behind: a voxel's cube meets a
    /// tumor voxel's cube when their centres are within h per axis (surface criterion); the
    /// centre criterion asks for the centre itself inside a tumor voxel, ranked (as before) by
    /// the distance to tumor voxel centres.
    pub fn footprint_growth(&self, criterion: Criterion) -> f64 {
        match criterion {
            Criterion::Surface => self.spacing_mm,
            Criterion::Centre => 0.0,
        }
    }

    fn mahalanobis_d2_at(&self, model: &RiskModel, x: &Point3, euclidean_nearest: &Point3, rule: NearestRule, grow_mm: f64) -> f64 {
        let (mu, _, inv) = model.precision_at(x);
        let d2_to = |t: &Point3| box_mahalanobis_d2(&mu, &inv, t, grow_mm);
        match rule {
            NearestRule::Euclidean => d2_to(euclidean_nearest),
            NearestRule::Mahalanobis => {
                let q = [mu.x, mu.y, mu.z];
                let nn = self.boundary_tree.nearest_one::<SquaredEuclidean>(&q);
                let mut best = d2_to(&self.boundary_points[nn.item as usize]);
                // The cubes whose lower bound ([`BoxBound`], the cube's half edge added to the
                // footprint) could beat the best, lowest bound first; in each, the points whose
                // own bound could. Once a bound is above the best, nothing after it wins (nor
                // ties): the minimum over every boundary point, bit for bit.
                let cut = |b: f64| b * (1.0 + 1e-6) + 1e-12;
                let bound = BoxBound::new(&inv);
                let (g, g_cube) = (grow_mm.max(0.0), grow_mm.max(0.0) + BOUNDARY_BIN_MM / 2.0);
                let bins = &self.boundary_bins;
                let Some(tree) = &bins.tree else { return best };
                // d² ≥ dist(mu, box)² / λmax(Σ) ≥ (|mu − t| − g√3)² / λmax: only points within
                // √(best·λmax) + g√3 of mu can beat `best`, in cubes whose centre is within
                // that and half a cube diagonal (λmax of the precision used).
                let r = (best * bound.largest_variance()).sqrt() * (1.0 + 1e-9) + g_cube * 3f64.sqrt() + 1e-12;
                let mut order: Vec<(f64, usize)> = tree
                    .within_unsorted::<SquaredEuclidean>(&q, r * r)
                    .into_iter()
                    .filter_map(|n| {
                        let b = n.item as usize;
                        let lb = bound.below(&mu, &bins.centres[b], g_cube);
                        (lb <= cut(best)).then_some((lb, b))
                    })
                    .collect();
                order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                for (lb, b) in order {
                    if lb > cut(best) {
                        break;
                    }
                    let (start, end) = bins.ranges[b];
                    for &i in &bins.order[start as usize..end as usize] {
                        let t = &self.boundary_points[i as usize];
                        if bound.below(&mu, t, g) <= cut(best) {
                            best = best.min(d2_to(t));
                        }
                    }
                }
                best
            }
        }
    }

    /// Distance (mm) from a world point to the nearest tumor boundary voxel centre.
    pub fn distance_to_tumor(&self, p: &Point3) -> f64 {
        self.boundary_tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]).distance.sqrt()
    }
}

/// min over y with |y − t|∞ ≤ g of (μ − y)ᵀ P (μ − y): the squared Mahalanobis distance from μ
/// to the box of half-size g around t (P positive definite). Cyclic coordinate descent from
/// the Euclidean clamp (each step minimises exactly along one axis within the box; the
/// problem is strictly convex, so it descends to the minimum; at most 8 sweeps, fewer once a
/// sweep moves no coordinate by 10⁻⁹ mm).
pub fn box_mahalanobis_d2(mu: &Point3, p: &Matrix3, t: &Point3, g: f64) -> f64 {
    let quad = |y: &Point3| {
        let d = mu - y;
        (d.transpose() * p * d)[(0, 0)]
    };
    if g <= 0.0 {
        return quad(t);
    }
    let (lo, hi) = (t.coords.add_scalar(-g), t.coords.add_scalar(g));
    let mut y = mu.coords.sup(&lo).inf(&hi);
    if y == mu.coords {
        return 0.0;
    }
    for _ in 0..8 {
        let mut change = 0.0f64;
        for k in 0..3 {
            if !(p[(k, k)] > 0.0) {
                continue;
            }
            let off: f64 = (0..3).filter(|&j| j != k).map(|j| p[(k, j)] * (y[j] - mu[j])).sum();
            let new = (mu[k] - off / p[(k, k)]).clamp(lo[k], hi[k]);
            change = change.max((new - y[k]).abs());
            y[k] = new;
        }
        if change < 1e-9 {
            break;
        }
    }
    quad(&Point3::from(y))
}

/// A lower bound of [`box_mahalanobis_d2`] that costs three dot products: with P = Σ_k w_k u_k u_kᵀ
/// (eigen-decomposed once per voxel), (μ − y)ᵀ P (μ − y) = Σ_k w_k (u_k·(μ − y))², and over the
/// box |y − t|∞ ≤ g each term is at least w_k (|u_k·(μ − t)| − g‖u_k‖₁)₊² (the sum of the
/// terms' minima is at most the minimum of the sum). Exact for g = 0 up to rounding, and far
/// tighter than the Euclidean bound (distance² / λmax) when the error is anisotropic. The
/// rounding of the eigen-decomposition is covered by the 10⁻⁶ relative cut its users apply.
struct BoxBound {
    /// u_k scaled by √w_k, and ‖u_k‖₁√w_k.
    rows: [Vector3; 3],
    l1: [f64; 3],
    /// The smallest w_k: 1 / λmax of the covariance P⁻¹.
    w_min: f64,
}

impl BoxBound {
    fn new(p: &Matrix3) -> Self {
        let e = p.symmetric_eigen();
        let mut rows = [Vector3::zeros(); 3];
        let mut l1 = [0.0; 3];
        for k in 0..3 {
            let u = e.eigenvectors.column(k).into_owned();
            let sw = e.eigenvalues[k].max(0.0).sqrt();
            rows[k] = u * sw;
            l1[k] = (u.x.abs() + u.y.abs() + u.z.abs()) * sw;
        }
        Self { rows, l1, w_min: e.eigenvalues.min() }
    }

    /// λmax of the covariance P⁻¹ (infinite when P is singular: everything is in reach).
    fn largest_variance(&self) -> f64 {
        if self.w_min > 0.0 { 1.0 / self.w_min } else { f64::INFINITY }
    }

    /// The bound for the box of half edge `g` around `t`.
    #[inline]
    fn below(&self, mu: &Point3, t: &Point3, g: f64) -> f64 {
        let d = mu - t;
        (0..3).map(|k| (self.rows[k].dot(&d).abs() - g * self.l1[k]).max(0.0).powi(2)).sum()
    }
}

/// Check inputs common to growth.
pub fn validate_alpha(alpha: f64) -> Result<(), MarginError> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(MarginError::Invalid(format!("risk tolerance alpha = {alpha} must be in (0, 1)")));
    }
    Ok(())
}
