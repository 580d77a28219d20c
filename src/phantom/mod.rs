//! Phantoms (the paper used a simulated tumor in a real kidney CT): a procedural
//! kidney-shaped phantom with a tumor (the built-in default case, made by our code, needing
//! no data), tumor implantation into a given kidney segmentation, and swab simulation with a
//! known ground-truth robot ↔ image transform.

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::VolumeError;
use crate::math::{rigid_about, Iso3, Matrix3, Point3, UnitQuat, Vector3};
use crate::mesh::TriMesh;
use crate::volume::{Geometry, Mask};

/// Default exposed direction (LPS): anterior (−y) and lateral for a right kidney (−x).
pub const DEFAULT_EXPOSED_DIRECTION: [f64; 3] = [-0.6, -0.8, 0.0];

/// Tumor shape to implant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum TumorShape {
    /// An ellipsoid with these diameters (mm) along its own axes.
    Ellipsoid { diameters_mm: [f64; 3] },
    /// A lobulated tumor: a sphere of `diameter_mm` whose radius varies by up to
    /// ±`roughness` (fraction) with low-frequency lobes.
    Irregular { diameter_mm: f64, roughness: f64 },
}

impl TumorShape {
    pub fn sphere(diameter_mm: f64) -> Self {
        TumorShape::Ellipsoid { diameters_mm: [diameter_mm; 3] }
    }
    pub fn max_radius(&self) -> f64 {
        match *self {
            TumorShape::Ellipsoid { diameters_mm } => diameters_mm.iter().copied().fold(0.0, f64::max) / 2.0,
            TumorShape::Irregular { diameter_mm, roughness } => diameter_mm / 2.0 * (1.0 + roughness.abs()),
        }
    }
}

/// Where and how to implant a tumor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TumorPlacement {
    pub shape: TumorShape,
    /// Depth of the tumor centre below the kidney surface (mm); 0 = half exophytic,
    /// negative = mostly outside.
    pub depth_mm: f64,
    /// The tumor sits at the kidney surface point farthest along this direction (LPS).
    pub site_direction: [f64; 3],
}

impl Default for TumorPlacement {
    fn default() -> Self {
        Self { shape: TumorShape::sphere(25.0), depth_mm: 5.0, site_direction: DEFAULT_EXPOSED_DIRECTION }
    }
}

/// Kidney and tumor masks on one grid, and the continuous shapes they were voxelised from.
#[derive(Debug, Clone)]
pub struct PhantomCase {
    /// Kidney tissue (tumor voxels excluded).
    pub kidney: Mask,
    pub tumor: Mask,
    pub tumor_centre: Point3,
    /// The collecting system (renal pelvis, infundibula, calyces) voxelised from
    /// [`ProceduralKidney::in_collecting_system`]: a structure at risk for the demo.
    pub collecting_system: Mask,
    pub kidney_shape: ProceduralKidney,
    pub tumor_shape: AnalyticTumor,
}

fn smooth_lobes(dir: &Vector3, lobes: &[(Vector3, f64)]) -> f64 {
    lobes.iter().map(|(d, a)| a * (3.0 * dir.dot(d)).cos()).sum()
}

/// The procedural kidney as a continuous shape: a bean (an ellipsoid bent along its long
/// axis, with low-frequency lobes) with a hilum notch, in LPS mm.
#[derive(Debug, Clone)]
pub struct ProceduralKidney {
    centre: Point3,
    /// Image → kidney frame (u long axis, v medio-lateral, w antero-posterior).
    inv: Matrix3,
    semi_axes: [f64; 3],
    lobes: Vec<(Vector3, f64)>,
}

impl ProceduralKidney {
    /// The kidney of `seed` (the same draws as always: the built-in case is unchanged).
    pub fn new(seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6b69_646e_6579);
        // Kidney frame: u = long axis, v = medio-lateral (medial = +v), w = antero-posterior.
        let centre = Point3::new(-70.0, 20.0, -150.0);
        let tilt = UnitQuat::from_scaled_axis(Vector3::new(0.0, 0.25, 0.0)) * UnitQuat::from_scaled_axis(Vector3::new(0.2, 0.0, 0.0));
        let axes = tilt.to_rotation_matrix().into_inner();
        // columns: u -> mostly z (S-I), v -> mostly x (medial for a right kidney is +x), w -> y
        let frame = axes * Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0);
        let lobes: Vec<(Vector3, f64)> = (0..4)
            .map(|_| {
                let d = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
                (d, 0.03 * (rng.random::<f64>() - 0.5))
            })
            .collect();
        Self { centre, inv: frame.transpose(), semi_axes: [55.0, 29.0, 22.0], lobes }
    }

    pub fn centre(&self) -> Point3 {
        self.centre
    }

    /// Is the image point `p` (LPS mm) inside the kidney?
    pub fn inside(&self, p: &Point3) -> bool {
        let [a, b, c] = self.semi_axes;
        let l = self.inv * (p - self.centre);
        let (u, mut v, w) = (l.x, l.y, l.z);
        // Bean: bend the medio-lateral coordinate with the long axis.
        v += 0.006 * u * u - 6.0;
        let r = ((u / a).powi(2) + (v / b).powi(2) + (w / c).powi(2)).sqrt();
        let dir = Vector3::new(u / a, v / b, w / c).normalize();
        if r > 1.0 + smooth_lobes(&dir, &self.lobes) {
            return false;
        }
        // Hilum: a notch on the medial side.
        let hilum = Vector3::new(u, v - (b - 2.0), w * 1.3);
        hilum.norm() > 15.0
    }

    /// The kidney frame's bent coordinates of `p`: (long axis, medio-lateral after the bean's
    /// bend, antero-posterior), in which the kidney is about the ellipsoid of `semi_axes`.
    fn bent(&self, p: &Point3) -> Vector3 {
        let l = self.inv * (p - self.centre);
        Vector3::new(l.x, l.y + 0.006 * l.x * l.x - 6.0, l.z)
    }

    /// Is `p` inside the collecting system: a renal pelvis at the hilum (it leaves the
    /// kidney through it) and six infundibula 2.5 mm in radius, to the poles and into the
    /// anterior, posterior and lateral parenchyma, each ending in a calyx 4 mm in radius.
    /// Made by our code (no data); the same for every seed.
    pub fn in_collecting_system(&self, p: &Point3) -> bool {
        let q = self.bent(p);
        let pelvis = Vector3::new(0.0, 10.0, 0.0);
        let d = q - pelvis;
        if (d.x / 11.0).powi(2) + (d.y / 5.0).powi(2) + (d.z / 6.0).powi(2) <= 1.0 {
            return true;
        }
        COLLECTING_SYSTEM_CALYCES.iter().any(|c| {
            let c = Vector3::from(*c);
            // The infundibulum: the segment pelvis → calyx, and the calyx's cup.
            let e = c - pelvis;
            let t = ((q - pelvis).dot(&e) / e.norm_squared()).clamp(0.0, 1.0);
            (q - (pelvis + e * t)).norm() <= 2.5 || (q - c).norm() <= 4.0
        })
    }
}

/// The calyces' centres in the kidney's bent frame (long axis, medio-lateral, antero-posterior).
/// The default tumor (25 mm, 5 mm deep, anterolateral) sits about (0, −16, −12.5) in this
/// frame: its nearest calyx is 3–4.5 mm from it over case seeds 1–5, as a calyx near a tumor
/// this deep would be.
const COLLECTING_SYSTEM_CALYCES: [[f64; 3]; 6] = [[38.0, 0.0, 0.0], [-38.0, 0.0, 0.0], [10.0, -8.0, 10.0], [20.0, -6.0, -9.0], [-20.0, -6.0, -9.0], [0.0, -2.0, 2.0]];

/// Procedurally generated right kidney (≈ 110 × 60 × 45 mm bean with a hilum) on a
/// CT-like anisotropic grid (0.7 × 0.7 × 1.0 mm, LPS), with a tumor implanted at the
/// exposed anterolateral surface. The masks are voxelised (a voxel is in when its centre is)
/// from the continuous shapes, which the case keeps.
pub fn procedural_kidney(placement: &TumorPlacement, seed: u64) -> Result<PhantomCase, VolumeError> {
    let shape = ProceduralKidney::new(seed);
    let centre = shape.centre();
    let spacing = [0.7, 0.7, 1.0];
    let half = [48.0 + 25.0, 48.0 + 25.0, 60.0 + 25.0];
    let dims = [(2.0 * half[0] / spacing[0]) as usize, (2.0 * half[1] / spacing[1]) as usize, (2.0 * half[2] / spacing[2]) as usize];
    let origin = Point3::new(centre.x - half[0], centre.y - half[1], centre.z - half[2]);
    let g = Geometry::new(dims, origin, Matrix3::from_diagonal(&Vector3::new(spacing[0], spacing[1], spacing[2])))?;
    let mut kidney = Mask::empty(g.clone());
    kidney.data.par_iter_mut().enumerate().for_each(|(idx, v)| *v = shape.inside(&g.world_of(idx)) as u8);
    let (mut tumor_mask, tumor) = implant_tumor(&kidney, placement, seed)?;
    for (k, t) in kidney.data.iter_mut().zip(&tumor_mask.data) {
        if *t != 0 {
            *k = 0;
        }
    }
    let mut collecting_system = Mask::empty(g.clone());
    collecting_system.data.par_iter_mut().enumerate().for_each(|(idx, v)| *v = shape.in_collecting_system(&g.world_of(idx)) as u8);
    tumor_mask.geometry = g;
    Ok(PhantomCase { kidney, tumor: tumor_mask, tumor_centre: tumor.centre, collecting_system, kidney_shape: shape, tumor_shape: tumor })
}

/// An implanted tumor as a continuous, star-shaped solid (an ellipsoid or a lobulated
/// sphere) about its centre, in LPS mm.
#[derive(Debug, Clone)]
pub struct AnalyticTumor {
    pub centre: Point3,
    orient: UnitQuat,
    shape: TumorShape,
    lobes: Vec<(Vector3, f64)>,
    lobe_norm: f64,
}

impl AnalyticTumor {
    /// Radius of the tumor along the unit direction `u` of its own frame.
    fn radius_along(&self, u: &Vector3) -> f64 {
        match self.shape {
            TumorShape::Ellipsoid { diameters_mm: d } => 1.0 / ((2.0 * u.x / d[0]).powi(2) + (2.0 * u.y / d[1]).powi(2) + (2.0 * u.z / d[2]).powi(2)).sqrt(),
            TumorShape::Irregular { diameter_mm, roughness } => {
                let bump: f64 = self.lobes.iter().map(|(d, a)| a * (2.0 * u.dot(d)).cos()).sum::<f64>() / self.lobe_norm;
                diameter_mm / 2.0 * (1.0 + roughness * bump)
            }
        }
    }

    /// Is the image point `p` inside the tumor?
    pub fn inside(&self, p: &Point3) -> bool {
        let l = self.orient.inverse() * (p - self.centre);
        let r = l.norm();
        if r == 0.0 {
            return true;
        }
        match self.shape {
            TumorShape::Ellipsoid { diameters_mm: d } => (2.0 * l.x / d[0]).powi(2) + (2.0 * l.y / d[1]).powi(2) + (2.0 * l.z / d[2]).powi(2) <= 1.0,
            TumorShape::Irregular { .. } => r <= self.radius_along(&(l / r)),
        }
    }

    pub fn max_radius(&self) -> f64 {
        self.shape.max_radius()
    }

    /// `n` points on the tumor's surface, one per direction of a Fibonacci sphere (about
    /// √(4π/n) rad apart: 0.14 mm at a 15 mm radius for n = 150 000).
    pub fn surface_points(&self, n: usize) -> Vec<Point3> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .into_par_iter()
            .map(|k| {
                let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = golden * k as f64;
                let u = Vector3::new(r * phi.cos(), r * phi.sin(), z);
                self.centre + self.orient * (u * self.radius_along(&u))
            })
            .collect()
    }
}

/// Implant a tumor into a kidney mask: at the kidney surface point farthest along
/// `site_direction`, the tumor centre `depth_mm` below the surface along the inward normal.
/// Returns the tumor mask (same grid; a voxel is in when its centre is) and the continuous
/// tumor.
pub fn implant_tumor(kidney: &Mask, placement: &TumorPlacement, seed: u64) -> Result<(Mask, AnalyticTumor), VolumeError> {
    let dir = Vector3::from(placement.site_direction);
    if !(dir.norm() > 0.0 && dir.iter().all(|v| v.is_finite())) {
        return Err(VolumeError::Geometry("tumor site direction must be a non-zero vector".into()));
    }
    let dir = dir.normalize();
    let g = &kidney.geometry;
    let centroid = kidney.centroid().ok_or_else(|| VolumeError::Geometry("kidney mask is empty".into()))?;
    // Surface point: the kidney voxel farthest along `dir` among those near the ray from the centroid.
    let mut best: Option<(f64, Point3)> = None;
    for (idx, &k) in kidney.data.iter().enumerate() {
        if k == 0 {
            continue;
        }
        let p = g.world_of(idx);
        let rel = p - centroid;
        let along = rel.dot(&dir);
        let off = (rel - dir * along).norm();
        if off < 4.0 && best.is_none_or(|(b, _)| along > b) {
            best = Some((along, p));
        }
    }
    let (_, surface) = best.ok_or_else(|| VolumeError::Geometry("no kidney surface along the tumor site direction".into()))?;
    let centre = surface - dir * placement.depth_mm;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x74_756d_6f72);
    let orient = UnitQuat::from_scaled_axis(Vector3::new(rng.random::<f64>(), rng.random::<f64>(), rng.random::<f64>()) * 0.8);
    let lobes: Vec<(Vector3, f64)> = (0..5)
        .map(|_| (Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize(), rng.random::<f64>() * 2.0 - 1.0))
        .collect();
    let lobe_norm: f64 = lobes.iter().map(|l| l.1.abs()).sum::<f64>().max(1e-9);
    let analytic = AnalyticTumor { centre, orient, shape: placement.shape, lobes, lobe_norm };
    let rmax = placement.shape.max_radius();
    if !(rmax > 0.0 && rmax.is_finite()) {
        return Err(VolumeError::Geometry(format!("tumor size {rmax} mm must be positive")));
    }
    let mut tumor = Mask::empty(g.clone());
    // Only visit the tumor's bounding box in index space.
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for dx in [-rmax, rmax] {
        for dy in [-rmax, rmax] {
            for dz in [-rmax, rmax] {
                let c = g.index_of(&(centre + Vector3::new(dx, dy, dz)));
                for a in 0..3 {
                    let f = c[a].floor().max(0.0) as usize;
                    let cc = (c[a].ceil().max(0.0) as usize + 1).min(g.dims[a]);
                    lo[a] = lo[a].min(f.min(g.dims[a]));
                    hi[a] = hi[a].max(cc);
                }
            }
        }
    }
    for k in lo[2]..hi[2] {
        for j in lo[1]..hi[1] {
            for i in lo[0]..hi[0] {
                if analytic.inside(&g.world([i as f64, j as f64, k as f64])) {
                    let idx = g.linear(i, j, k);
                    tumor.data[idx] = 1;
                }
            }
        }
    }
    if tumor.count() == 0 {
        return Err(VolumeError::Geometry("implanted tumor is empty (smaller than a voxel?)".into()));
    }
    Ok((tumor, analytic))
}

/// Swab simulation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SwabOptions {
    pub n_points: usize,
    /// Tool-tip measurement noise σ (mm, isotropic).
    pub noise_sd_mm: f64,
    /// Fraction of the exposed surface area the swab patch covers.
    pub coverage: f64,
    /// Direction the surgeon sees the kidney from (LPS); surface facing it is exposed.
    pub exposed_direction: [f64; 3],
    /// Error of the initial registration guess: rotation (deg) and translation (mm).
    pub guess_error_deg: f64,
    pub guess_error_mm: f64,
    /// The tool passes through a port (the robot's remote centre of motion) this far from the
    /// patch's centre along `exposed_direction`, so its axis at each swab point points from
    /// the port to the point and turns as the swab moves (150 mm: the kidney seen from a
    /// laparoscopic port, the axis turning by about ±12° over half the exposed surface).
    /// `None`: the tool axis stays along −`exposed_direction`.
    pub port_distance_mm: Option<f64>,
    /// The tool's wrist turns its tip's axis away from the shaft's (the port's) by up to this
    /// angle (deg), drawn per point (uniform over the cone's solid angle): a surgeon who
    /// articulates the wrist while swabbing. 0: the tip's axis is the shaft's.
    #[serde(default)]
    pub wrist_tilt_deg: f64,
}

impl Default for SwabOptions {
    fn default() -> Self {
        Self { n_points: 553, noise_sd_mm: 1.0, coverage: 0.5, exposed_direction: DEFAULT_EXPOSED_DIRECTION, guess_error_deg: 5.0, guess_error_mm: 5.0, port_distance_mm: Some(DEFAULT_PORT_DISTANCE_MM), wrist_tilt_deg: 0.0 }
    }
}

/// [`SwabOptions::port_distance_mm`]'s default (mm).
pub const DEFAULT_PORT_DISTANCE_MM: f64 = 150.0;

/// A simulated swab: points in the robot frame plus the truth.
#[derive(Debug, Clone)]
pub struct SimulatedSwab {
    pub points_robot: Vec<Point3>,
    /// The tool axis at each point (robot frame, unit, from the tool into the tissue).
    pub tool_axes_robot: Vec<Vector3>,
    /// Ground truth: maps image mm to robot mm.
    pub robot_from_image: Iso3,
    /// A perturbed guess of `image_from_robot` for the registration to start from.
    pub initial_guess: Iso3,
    /// Triangles of the organ surface in the patch.
    pub patch_triangles: usize,
    pub patch_area_mm2: f64,
    pub exposed_area_mm2: f64,
}

/// A fixed, arbitrary robot base pose relative to the CT (seeded).
pub fn ground_truth_robot_from_image(seed: u64) -> Iso3 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x72_6f62_6f74);
    let axis = Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
    let angle = 0.4 + rng.random::<f64>();
    let t = Vector3::new(120.0, -40.0, 310.0) + Vector3::new(rng.random::<f64>(), rng.random::<f64>(), rng.random::<f64>()) * 20.0;
    Iso3::from_parts(t.into(), UnitQuat::from_scaled_axis(axis * angle))
}

/// Simulate a swab over a patch of about `coverage` of the exposed surface of `organ`
/// (kidney ∪ tumor surface, image frame): points sampled on the mesh, isotropic noise.
pub fn simulate_swab(organ: &TriMesh, opts: &SwabOptions, seed: u64) -> Result<SimulatedSwab, VolumeError> {
    simulate_swab_with(organ, opts, seed, None)
}

/// A smooth non-rigid deformation between CT and surgery: tissue at y (image mm) is at
/// y + peak · sin(2π k·(y − origin)/λ + φ) · d during surgery (a plane wave: `peak_mm` at its
/// crests, wavelength λ, unit direction d of the displacement, unit wave direction k).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Deformation {
    pub peak_mm: f64,
    pub wavelength_mm: f64,
    pub direction: [f64; 3],
    pub wave: [f64; 3],
    pub origin: [f64; 3],
    pub phase: f64,
}

impl Deformation {
    /// A seeded deformation of `peak_mm` and `wavelength_mm` with its phase set so that the
    /// crest lies at `at` (the displacement is largest there).
    pub fn seeded(peak_mm: f64, wavelength_mm: f64, at: Point3, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6465_666f);
        let dir = |rng: &mut rand_chacha::ChaCha8Rng| Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
        let d = dir(&mut rng);
        let k = dir(&mut rng);
        Self { peak_mm, wavelength_mm, direction: d.into(), wave: k.into(), origin: at.coords.into(), phase: std::f64::consts::FRAC_PI_2 }
    }

    /// Where tissue at CT position `y` is during surgery.
    pub fn apply(&self, y: &Point3) -> Point3 {
        let arg = 2.0 * std::f64::consts::PI * Vector3::from(self.wave).dot(&(y - Point3::from(self.origin))) / self.wavelength_mm + self.phase;
        y + Vector3::from(self.direction) * (self.peak_mm * arg.sin())
    }
}

/// How a simulated swab departs from the model the ensemble assumes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SwabReality {
    /// σ along the tool axis, as a multiple of `SwabOptions::noise_sd_mm` (1: isotropic).
    pub axial_noise_factor: f64,
    /// A constant error of the tool-tip calibration along the tool axis (mm; positive:
    /// reported deeper than the true contact).
    pub tool_offset_mm: f64,
    /// Tissue deformation between CT and surgery (the swab touches the deformed surface).
    pub deformation: Option<Deformation>,
}

impl Default for SwabReality {
    fn default() -> Self {
        Self { axial_noise_factor: 1.0, tool_offset_mm: 0.0, deformation: None }
    }
}

/// Where a simulated swab comes from when it must not share the model's discretisation:
/// the organ's true surface (the boundary of `inside`, kidney ∪ tumor), onto which each point
/// sampled on the mesh is moved along the mesh normal, and how the measurement departs from
/// the model.
pub struct TrueSurface<'a> {
    pub inside: &'a (dyn Fn(&Point3) -> bool + Sync),
    pub reality: SwabReality,
}

/// The point where the segment p + t·n, |t| ≤ `reach`, crosses the boundary of `inside`
/// (bisection to 10⁻⁶ mm), if its ends lie on opposite sides.
pub fn project_to_boundary(inside: &(dyn Fn(&Point3) -> bool + Sync), p: &Point3, n: &Vector3, reach: f64) -> Option<Point3> {
    let (mut a, mut b) = (-reach, reach);
    let ia = inside(&(p + n * a));
    if ia == inside(&(p + n * b)) {
        return None;
    }
    while b - a > 1e-6 {
        let m = 0.5 * (a + b);
        if inside(&(p + n * m)) == ia {
            a = m;
        } else {
            b = m;
        }
    }
    Some(p + n * (0.5 * (a + b)))
}

/// [`simulate_swab`], or with `truth` a swab of the true surface: each sample moved onto it
/// (samples whose segment along the mesh normal does not cross it, within 3 mm, are drawn
/// again), moved by the deformation, then noise (σ across the tool axis, `axial_noise_factor`·σ
/// along it) and the tool offset. The tool axis points into the organ, from the port
/// ([`SwabOptions::port_distance_mm`]) or against `exposed_direction`.
pub fn simulate_swab_with(organ: &TriMesh, opts: &SwabOptions, seed: u64, truth: Option<&TrueSurface>) -> Result<SimulatedSwab, VolumeError> {
    let view = Vector3::from(opts.exposed_direction);
    if !(view.norm() > 0.0) || !(opts.coverage > 0.0 && opts.coverage <= 1.0) || opts.n_points == 0 {
        return Err(VolumeError::Geometry("swab: exposed direction must be non-zero, coverage in (0, 1], points > 0".into()));
    }
    let view = view.normalize();
    let nt = organ.triangles.len();
    let centres: Vec<Point3> = (0..nt).map(|t| {
        let [a, b, c] = organ.triangle(t);
        Point3::from((a.coords + b.coords + c.coords) / 3.0)
    }).collect();
    let areas: Vec<f64> = (0..nt).map(|t| 0.5 * organ.face_normal(t).norm()).collect();
    let exposed: Vec<bool> = (0..nt).map(|t| {
        let n = organ.face_normal(t);
        n.norm() > 0.0 && n.normalize().dot(&view) > 0.25
    }).collect();
    let exposed_area: f64 = (0..nt).filter(|&t| exposed[t]).map(|t| areas[t]).sum();
    if exposed_area <= 0.0 {
        return Err(VolumeError::Geometry("no exposed surface faces the given direction".into()));
    }
    // Patch centre: the exposed face farthest along the view direction; patch = exposed faces
    // within radius ρ, ρ found by bisection so that the area ≈ coverage · exposed area.
    let centre = (0..nt).filter(|&t| exposed[t]).max_by(|&x, &y| centres[x].coords.dot(&view).total_cmp(&centres[y].coords.dot(&view))).map(|t| centres[t]).unwrap_or_else(Point3::origin);
    let area_within = |rho: f64| -> f64 { (0..nt).filter(|&t| exposed[t] && (centres[t] - centre).norm() <= rho).map(|t| areas[t]).sum() };
    let (mut lo, mut hi) = (0.0, 300.0);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        if area_within(mid) < opts.coverage * exposed_area {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let rho = hi;
    let in_patch = |t: usize| exposed[t] && (centres[t] - centre).norm() <= rho;
    let patch_triangles = (0..nt).filter(|&t| in_patch(t)).count();
    let patch_area = area_within(rho);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7377_6162);
    let noise = Normal::new(0.0, opts.noise_sd_mm.max(0.0)).map_err(|e| VolumeError::Geometry(e.to_string()))?;
    let truth_pose = ground_truth_robot_from_image(seed);
    let port = match opts.port_distance_mm {
        Some(d) if d.is_finite() && d > 0.0 => Some(centre + view * d),
        Some(d) => return Err(VolumeError::Geometry(format!("swab: port distance {d} mm must be positive"))),
        None => None,
    };
    if !(opts.wrist_tilt_deg >= 0.0 && opts.wrist_tilt_deg <= 80.0) {
        return Err(VolumeError::Geometry(format!("swab: wrist tilt {}° must be in [0, 80]", opts.wrist_tilt_deg)));
    }
    // The shaft's axis at a (true) contact point.
    let shaft_at = |p: &Point3| port.map_or(-view, |o| (p - o).try_normalize(1e-12).unwrap_or(-view));
    // The wrist's tilt of each point, from a stream of its own (the other draws are the same
    // with or without it): cos θ uniform in [cos tilt, 1], azimuth uniform.
    let tilts: Vec<(f64, f64)> = {
        let mut wr = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x0077_7269_7374);
        let c0 = opts.wrist_tilt_deg.to_radians().cos();
        (0..opts.n_points).map(|_| if opts.wrist_tilt_deg > 0.0 { ((1.0 - (1.0 - c0) * wr.random::<f64>()).clamp(-1.0, 1.0).acos(), 2.0 * std::f64::consts::PI * wr.random::<f64>()) } else { (0.0, 0.0) }).collect()
    };
    let axis_of = |j: usize, p: &Point3| {
        let s = shaft_at(p);
        let (theta, phi) = tilts[j];
        if theta == 0.0 {
            return s;
        }
        let u = s.cross(&Vector3::new(1.0, 0.0, 0.0)).try_normalize(1e-6).unwrap_or_else(|| s.cross(&Vector3::new(0.0, 1.0, 0.0)).normalize());
        let v = s.cross(&u);
        (s * theta.cos() + (u * phi.cos() + v * phi.sin()) * theta.sin()).normalize()
    };
    let (pts, points_robot) = match truth {
        None => {
            let pts = organ.sample_surface(opts.n_points, in_patch, &mut rng);
            let robot = pts.iter().map(|p| truth_pose * (p + Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng)))).collect::<Vec<_>>();
            (pts, robot)
        }
        Some(t) => {
            let r = &t.reality;
            if !(r.axial_noise_factor >= 0.0 && r.axial_noise_factor.is_finite() && r.tool_offset_mm.is_finite()) {
                return Err(VolumeError::Geometry("swab: axial noise factor must be ≥ 0 and the tool offset finite".into()));
            }
            let mut pts = Vec::with_capacity(opts.n_points);
            let mut tries = 0;
            while pts.len() < opts.n_points {
                tries += 1;
                if tries > 100 * opts.n_points + 1000 {
                    return Err(VolumeError::Geometry("swab: the true surface is not within 3 mm of the mesh's patch".into()));
                }
                let need = opts.n_points - pts.len();
                for (p, tri) in organ.sample_surface_with_faces(need, in_patch, &mut rng) {
                    if let Some(q) = project_to_boundary(t.inside, &p, &organ.unit_face_normal(tri), 3.0) {
                        pts.push(q);
                    }
                }
            }
            let robot = pts
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    let on = r.deformation.map_or(*p, |d| d.apply(p));
                    let axis = axis_of(j, p);
                    let e = Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng));
                    // Stretch the component along the tool axis.
                    let e = e + axis * (e.dot(&axis) * (r.axial_noise_factor - 1.0));
                    truth_pose * (on + e + axis * r.tool_offset_mm)
                })
                .collect::<Vec<_>>();
            (pts, robot)
        }
    };
    // Guess: truth perturbed by a rotation of guess_error_deg about a random axis through the
    // swab centroid and a translation of guess_error_mm in a random direction.
    let rand_dir = |rng: &mut rand_chacha::ChaCha8Rng| Vector3::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
    let c = crate::registration::centroid(&pts);
    let err = rigid_about(&c, &(rand_dir(&mut rng) * opts.guess_error_deg.to_radians()), &(rand_dir(&mut rng) * opts.guess_error_mm));
    let initial_guess = err * truth_pose.inverse();
    let tool_axes_robot = pts.iter().enumerate().map(|(j, p)| truth_pose.rotation * axis_of(j, p)).collect();
    Ok(SimulatedSwab { points_robot, tool_axes_robot, robot_from_image: truth_pose, initial_guess, patch_triangles, patch_area_mm2: patch_area, exposed_area_mm2: exposed_area })
}

/// Order points into a path (greedy nearest neighbour from the first point): the indices.
/// The default simulated swab (seed `seed`) as a surgeon traces it: the points in the order
/// of a path over the tissue (ordered by the noise-free twin, so the noise does not chain
/// alike points), as the shipped bags replay it.
pub fn traced_swab(organ: &TriMesh, seed: u64) -> Result<SimulatedSwab, VolumeError> {
    let mut swab = simulate_swab(organ, &SwabOptions::default(), seed)?;
    let clean = simulate_swab(organ, &SwabOptions { noise_sd_mm: 0.0, ..SwabOptions::default() }, seed)?;
    let order = path_order(&clean.points_robot);
    swab.points_robot = order.iter().map(|&k| swab.points_robot[k]).collect();
    swab.tool_axes_robot = order.iter().map(|&k| swab.tool_axes_robot[k]).collect();
    Ok(swab)
}

pub fn path_order(points: &[Point3]) -> Vec<usize> {
    let mut left: Vec<usize> = (0..points.len()).collect();
    let mut out = Vec::with_capacity(points.len());
    if left.is_empty() {
        return out;
    }
    let mut cur = left.swap_remove(0);
    out.push(cur);
    while !left.is_empty() {
        let (i, _) = left.iter().enumerate().map(|(i, &k)| (i, (points[k] - points[cur]).norm_squared())).fold((0, f64::MAX), |a, b| if b.1 < a.1 { b } else { a });
        cur = left.swap_remove(i);
        out.push(cur);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_phantom_is_kidney_sized_with_a_25mm_tumor_at_the_surface() {
        let case = procedural_kidney(&TumorPlacement::default(), 1).unwrap();
        let kv = case.kidney.volume_mm3() / 1000.0;
        assert!((80.0..250.0).contains(&kv), "kidney volume {kv} cm3");
        let tv = case.tumor.volume_mm3();
        let expect = 4.0 / 3.0 * std::f64::consts::PI * 12.5f64.powi(3);
        assert!((tv / expect - 1.0).abs() < 0.05, "tumor volume {tv} vs {expect}");
        // Tumor is partly inside the kidney region: kidney voxels surround part of it.
        let (lo, hi) = case.tumor.bbox().unwrap();
        for a in 0..3 {
            assert!(lo[a] > 0 && hi[a] < case.tumor.geometry.dims[a], "tumor touches the image edge");
        }
        // Deterministic.
        let again = procedural_kidney(&TumorPlacement::default(), 1).unwrap();
        assert_eq!(again.tumor.data, case.tumor.data);
        assert_eq!(again.kidney.data, case.kidney.data);
    }

    #[test]
    fn irregular_tumor_has_about_the_requested_size() {
        let placement = TumorPlacement { shape: TumorShape::Irregular { diameter_mm: 20.0, roughness: 0.2 }, ..Default::default() };
        let case = procedural_kidney(&placement, 4).unwrap();
        let eq_d = (6.0 * case.tumor.volume_mm3() / std::f64::consts::PI).cbrt();
        assert!((eq_d - 20.0).abs() < 3.0, "equivalent diameter {eq_d}");
    }
}
