//! Iterative closest point: point-to-point (Besl & McKay; closed-form Kabsch/Umeyama step) and
//! point-to-plane (Chen & Medioni; linearised 6×6 normal equations), returning the result as
//! data (transform, RMSE, iterations, converged, inliers).

use serde::{Deserialize, Serialize};

use crate::error::RegistrationError;
use crate::math::{Iso3, Matrix3, Point3, UnitQuat, Vector3};
use crate::registration::target::{Target, NO_HINT};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IcpMetric {
    /// The paper's: closest target vertex, closed-form rigid step.
    PointToPoint,
    /// Closest point on the triangle mesh, residual along the face normal.
    PointToPlane,
}

impl std::fmt::Display for IcpMetric {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            IcpMetric::PointToPoint => "point_to_point",
            IcpMetric::PointToPlane => "point_to_plane",
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IcpOptions {
    pub metric: IcpMetric,
    pub max_iterations: usize,
    /// Converged when an update rotates less than this (rad) ...
    pub tol_rotation_rad: f64,
    /// ... and translates less than this (mm).
    pub tol_translation_mm: f64,
    /// ... or when the RMSE changes by less than this fraction between iterations
    /// (point-to-plane slides tangentially in steps of ~0.01 mm that never vanish). `None`:
    /// the metric's default, [`IcpOptions::rmse_tolerance`].
    pub tol_rmse_relative: Option<f64>,
    /// Correspondences farther than this are ignored (`None`: keep all).
    pub max_correspondence_mm: Option<f64>,
    /// Point-to-plane only: estimate, jointly with the pose, a constant offset d of the swabbed
    /// surface along its outward normals (the segmentation too large or too small, the tool
    /// indenting the tissue), under a N(0, τ²) prior of this τ (mm): where the swab cannot
    /// tell d from a translation the prior holds it. `None`: no offset (d = 0).
    pub surface_offset_prior_mm: Option<f64>,
    /// Point-to-plane only, and only for a swab with tool orientations ([`ToolAxes`]):
    /// estimate, jointly with the pose, a constant tool-tip offset ℓ along the tool axis (the
    /// tip reported ℓ deeper than it touched: a tool-tip calibration error), under a N(0, τ²)
    /// prior of this τ (mm). A tool axis that hardly turns during the swab moves every point
    /// alike, and the prior holds ℓ. `None`: no tool offset (ℓ = 0).
    #[serde(default)]
    pub tool_offset_prior_mm: Option<f64>,
}

impl Default for IcpOptions {
    fn default() -> Self {
        Self {
            metric: IcpMetric::PointToPlane,
            max_iterations: 60,
            tol_rotation_rad: 1e-4,
            tol_translation_mm: 1e-3,
            tol_rmse_relative: None,
            max_correspondence_mm: None,
            surface_offset_prior_mm: None,
            tool_offset_prior_mm: None,
        }
    }
}

impl IcpOptions {
    /// The relative RMSE change that stops ICP: as set, or 1e-4 for point-to-plane (it
    /// converges in a few Gauss–Newton steps; 1e-5 only adds iterations: 5.4 instead of 4.6,
    /// the same spread to 0.2 %, members 0.02 mm apart, see README; with face normals
    /// instead of the distance gradient it slid on, 1.8 % of members to the iteration cap)
    /// and 1e-5 for point-to-point (it crawls: at 1e-4 it stops early, 5 % wider).
    pub fn rmse_tolerance(&self) -> f64 {
        self.tol_rmse_relative.unwrap_or(match self.metric {
            IcpMetric::PointToPlane => 1e-4,
            IcpMetric::PointToPoint => 1e-5,
        })
    }
}

/// Result of one registration: `target_from_source` and its quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    pub transform: Iso3,
    /// RMS distance from the transformed source points to their closest target points (mm).
    pub rmse_mm: f64,
    pub iterations: usize,
    pub converged: bool,
    pub inliers: usize,
    /// The estimated surface offset d (mm, positive: the swab lies outside the surface; 0
    /// when not estimated) and its posterior standard deviation (NaN when not estimated).
    pub surface_offset_mm: f64,
    pub surface_offset_sd_mm: f64,
    /// The estimated tool-tip offset ℓ along the tool axis (mm, positive: the tip reported
    /// deeper than it touched; 0 when not estimated) and its posterior standard deviation
    /// (NaN when not estimated).
    pub tool_offset_mm: f64,
    pub tool_offset_sd_mm: f64,
}

/// What one registration's source brings for the tool-tip offset: the tool axis at each point
/// (unit, in the source's frame, pointing from the tool into the tissue) and the centres of
/// the offsets' priors (0 for a nominal fit; drawn from the prior for an ensemble member, so
/// that its estimates are draws from the posterior: randomise-then-optimise).
#[derive(Debug, Clone, Copy, Default)]
pub struct ToolAxes<'a> {
    pub axes: &'a [Vector3],
    pub surface_prior_mean_mm: f64,
    pub tool_prior_mean_mm: f64,
}

/// Closed-form least-squares rigid transform mapping `src[i]` onto `dst[i]` (Kabsch).
pub fn kabsch(src: &[Point3], dst: &[Point3]) -> Option<Iso3> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let cs = src.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
    let cd = dst.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s.coords - cs) * (d.coords - cd).transpose();
    }
    rotation_from_cross_covariance(&h).map(|r| {
        let t = cd - r * cs;
        Iso3::from_parts(t.into(), r)
    })
}

fn rotation_from_cross_covariance(h: &Matrix3) -> Option<UnitQuat> {
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let dm = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = v * dm * u.transpose();
    Some(UnitQuat::from_matrix(&r))
}

/// One registration between correspondence passes: what [`icp`] keeps from one iteration to
/// the next. [`icp`] drives one; [`icp_batch`] drives several in lockstep, point by point.
struct Run {
    t: Iso3,
    moved: Vec<Point3>,
    matched: Vec<Point3>,
    normals: Vec<Vector3>,
    hints: Vec<u32>,
    rmse: f64,
    sse: f64,
    inliers: usize,
    rm: Matrix3,
    tv: Vector3,
    /// The surface offset estimate and its posterior standard deviation.
    offset: f64,
    offset_sd: f64,
    /// The tool-tip offset estimate, its posterior sd, and the rotated tool axes of the inliers.
    tool: f64,
    tool_sd: f64,
    axes: Vec<Vector3>,
}

impl Run {
    fn new(n: usize, init: &Iso3) -> Self {
        Self {
            t: *init,
            moved: vec![Point3::origin(); n],
            matched: vec![Point3::origin(); n],
            normals: vec![Vector3::zeros(); n],
            hints: vec![NO_HINT; n],
            rmse: f64::INFINITY,
            sse: 0.0,
            inliers: 0,
            rm: Matrix3::identity(),
            tv: Vector3::zeros(),
            offset: 0.0,
            offset_sd: f64::NAN,
            tool: 0.0,
            tool_sd: f64::NAN,
            axes: Vec::new(),
        }
    }

    fn result(&self, it: usize, converged: bool) -> IcpResult {
        IcpResult {
            transform: self.t,
            rmse_mm: self.rmse,
            iterations: it,
            converged,
            inliers: self.inliers,
            surface_offset_mm: self.offset,
            surface_offset_sd_mm: self.offset_sd,
            tool_offset_mm: self.tool,
            tool_offset_sd_mm: self.tool_sd,
        }
    }

    /// Start a correspondence pass. The rotation as a matrix once per iteration: 9
    /// multiply-adds per point, not a quaternion rotation.
    #[inline]
    fn begin(&mut self) {
        self.sse = 0.0;
        self.inliers = 0;
        (self.rm, self.tv) = (self.t.rotation.to_rotation_matrix().into_inner(), self.t.translation.vector);
    }

    /// Source point `j` (the dominant cost: the closest-point query).
    #[inline]
    fn correspond<T: Target + ?Sized>(&mut self, j: usize, p: &Point3, target: &T, max_d2: f64, offset: bool, axis: Option<&Vector3>) {
        // The tip where it touched: ℓ back along the tool axis.
        let (p, ra) = match axis {
            Some(a) => (p - a * self.tool, self.rm * a),
            None => (*p, Vector3::zeros()),
        };
        let x = Point3::from(self.rm * p.coords + self.tv);
        let (q, n) = if offset { target.closest_outward(&x, &mut self.hints[j]) } else { target.closest_hinted(&x, &mut self.hints[j]) };
        let d2 = (x - q).norm_squared();
        // With an offset the residual is the signed distance less the offset (the normal is
        // outward, so (x − q)·n is the signed distance).
        self.sse += if offset { ((x - q).dot(&n) - self.offset).powi(2) } else { d2 };
        if d2 <= max_d2 {
            self.moved[self.inliers] = x;
            self.matched[self.inliers] = q;
            self.normals[self.inliers] = n;
            if axis.is_some() {
                self.axes[self.inliers] = ra;
            }
            self.inliers += 1;
        }
    }

    /// End iteration `it` over `n` source points: the result when ICP stops here. `extra`:
    /// the tool axes are in use; `means`: the priors' centres (surface, tool).
    fn finish(&mut self, it: usize, n: usize, opts: &IcpOptions, tol_rmse: f64, tool: bool, means: (f64, f64)) -> Option<Result<IcpResult, RegistrationError>> {
        let prev_rmse = self.rmse;
        self.rmse = (self.sse / n as f64).sqrt();
        let (rmse, inliers) = (self.rmse, self.inliers);
        if (prev_rmse - rmse).abs() <= tol_rmse * rmse {
            return Some(Ok(self.result(it, true)));
        }
        if inliers < 6 {
            return Some(Ok(self.result(it, false)));
        }
        let (mut d_offset, mut d_tool) = (0.0, 0.0);
        let surface = opts.surface_offset_prior_mm;
        let tool_tau = opts.tool_offset_prior_mm.filter(|_| tool);
        let delta = match (opts.metric, surface, tool_tau) {
            (IcpMetric::PointToPoint, _, _) => kabsch(&self.moved[..inliers], &self.matched[..inliers]),
            (IcpMetric::PointToPlane, None, None) => point_to_plane_step(&self.moved[..inliers], &self.matched[..inliers], &self.normals[..inliers]),
            (IcpMetric::PointToPlane, _, _) => {
                // The priors' weight in the normal equations is σ²/τ², σ² the current mean
                // squared residual (floored at (0.05 mm)²).
                let sigma2 = (self.sse / n as f64).max(0.0025);
                let axes = if tool_tau.is_some() { Some(&self.axes[..inliers]) } else { None };
                let priors = Priors { surface: surface.map(|t| (t, means.0)), tool: tool_tau.map(|t| (t, means.1)) };
                point_to_plane_offsets_step(&self.moved[..inliers], &self.matched[..inliers], &self.normals[..inliers], axes, (self.offset, self.tool), sigma2, &priors).map(|s| {
                    (d_offset, d_tool) = (s.d_surface, s.d_tool);
                    if surface.is_some() {
                        self.offset_sd = s.surface_sd;
                    }
                    if tool_tau.is_some() {
                        self.tool_sd = s.tool_sd;
                    }
                    s.pose
                })
            }
        };
        let Some(delta) = delta else { return Some(Err(RegistrationError::Diverged)) };
        self.offset += d_offset;
        self.tool += d_tool;
        self.t = delta * self.t;
        if !self.t.translation.vector.iter().all(|v| v.is_finite()) || !self.tool.is_finite() || !self.offset.is_finite() {
            return Some(Err(RegistrationError::Diverged));
        }
        let (ang, tr) = (delta.rotation.angle(), delta.translation.vector.norm());
        if ang < opts.tol_rotation_rad && tr < opts.tol_translation_mm && d_offset.abs() < opts.tol_translation_mm && d_tool.abs() < opts.tol_translation_mm {
            return Some(Ok(self.result(it, true)));
        }
        None
    }

    /// The result after the last allowed iteration.
    fn capped(&self, opts: &IcpOptions) -> IcpResult {
        self.result(opts.max_iterations, false)
    }
}

/// Run ICP from `init` (`target_from_source`). Generic over the target so that a concrete
/// target (the ensemble's grid) is called without dynamic dispatch; `dyn Target` works too.
pub fn icp<T: Target + ?Sized>(source: &[Point3], target: &T, init: &Iso3, opts: &IcpOptions) -> Result<IcpResult, RegistrationError> {
    icp_batch(std::slice::from_ref(&source), target, init, opts).pop().unwrap_or(Err(RegistrationError::Diverged))
}

/// [`icp`] for several sources at once, in lockstep: each iteration queries source point j
/// of every registration still running before point j + 1, so consecutive queries land near
/// each other on the surface (the ensemble's members are the same swab, moved and
/// re-noised) and the search's nodes stay in cache. Each registration does the same
/// arithmetic in the same order as it would alone: the same results bit for bit (a test
/// compares them).
pub fn icp_batch<S: AsRef<[Point3]>, T: Target + ?Sized>(sources: &[S], target: &T, init: &Iso3, opts: &IcpOptions) -> Vec<Result<IcpResult, RegistrationError>> {
    icp_batch_with(sources, &[], target, init, opts)
}

/// [`icp_batch`] with the tool axes of each source (`tools[k]` for source k; empty, or axes
/// of another length than the source: no tool offset for that source).
pub fn icp_batch_with<S: AsRef<[Point3]>, T: Target + ?Sized>(sources: &[S], tools: &[ToolAxes], target: &T, init: &Iso3, opts: &IcpOptions) -> Vec<Result<IcpResult, RegistrationError>> {
    let max_d2 = opts.max_correspondence_mm.map_or(f64::INFINITY, |d| d * d);
    let tol_rmse = opts.rmse_tolerance();
    let offset = opts.metric == IcpMetric::PointToPlane && opts.surface_offset_prior_mm.is_some();
    let longest = sources.iter().map(|s| s.as_ref().len()).max().unwrap_or(0);
    let none = ToolAxes::default();
    let tool_of = |k: usize| tools.get(k).unwrap_or(&none);
    let uses_tool: Vec<bool> = (0..sources.len()).map(|k| opts.metric == IcpMetric::PointToPlane && opts.tool_offset_prior_mm.is_some() && !sources[k].as_ref().is_empty() && tool_of(k).axes.len() == sources[k].as_ref().len()).collect();
    let mut runs: Vec<Run> = sources.iter().map(|s| Run::new(s.as_ref().len(), init)).collect();
    for (k, r) in runs.iter_mut().enumerate() {
        if uses_tool[k] {
            r.axes = vec![Vector3::zeros(); sources[k].as_ref().len()];
        }
    }
    let mut results: Vec<Option<Result<IcpResult, RegistrationError>>> = sources.iter().map(|_| None).collect();
    let mut active: Vec<usize> = (0..sources.len()).collect();
    for it in 1..=opts.max_iterations {
        if active.is_empty() {
            break;
        }
        for &k in &active {
            runs[k].begin();
        }
        for j in 0..longest {
            for &k in &active {
                if let Some(p) = sources[k].as_ref().get(j) {
                    let axis = if uses_tool[k] { tool_of(k).axes.get(j) } else { None };
                    runs[k].correspond(j, p, target, max_d2, offset, axis);
                }
            }
        }
        for &k in &active {
            let t = tool_of(k);
            results[k] = runs[k].finish(it, sources[k].as_ref().len(), opts, tol_rmse, uses_tool[k], (t.surface_prior_mean_mm, t.tool_prior_mean_mm));
        }
        active.retain(|&k| results[k].is_none());
    }
    results.into_iter().zip(&runs).map(|(r, run)| r.unwrap_or_else(|| Ok(run.capped(opts)))).collect()
}

/// The priors of the offsets a step estimates: (τ, centre) each, `None` when not estimated.
struct Priors {
    surface: Option<(f64, f64)>,
    tool: Option<(f64, f64)>,
}

/// One step's updates: the pose, the offsets' updates and their posterior sds.
struct OffsetsStep {
    pose: Iso3,
    d_surface: f64,
    d_tool: f64,
    surface_sd: f64,
    tool_sd: f64,
}

/// One Gauss–Newton step of point-to-plane ICP with offsets: minimise
/// Σ ((R x + t − q)·n − d − ℓ (R a)·n)² + (σ²/τ_d²)(d − m_d)² + (σ²/τ_ℓ²)(ℓ − m_ℓ)² over the
/// pose, the surface offset d (n the outward normals) and the tool-tip offset ℓ along the
/// rotated tool axes R a, from the current offsets `(d, ℓ)` (the moved points `x` include ℓ
/// already). An offset without a prior is not estimated (its row is left out). Returns the
/// rigid update, the offsets' updates and their posterior standard deviations
/// σ·√[(AᵀA + prior)⁻¹]_kk.
fn point_to_plane_offsets_step(x: &[Point3], q: &[Point3], n: &[Vector3], axes: Option<&[Vector3]>, (d, l): (f64, f64), sigma2: f64, priors: &Priors) -> Option<OffsetsStep> {
    type M8 = nalgebra::SMatrix<f64, 8, 8>;
    type V8 = nalgebra::SVector<f64, 8>;
    let c = x.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / x.len() as f64;
    let mut ata = M8::zeros();
    let mut atb = V8::zeros();
    let (with_d, with_l) = (priors.surface.is_some(), priors.tool.is_some() && axes.is_some());
    for (i, ((xi, qi), ni)) in x.iter().zip(q).zip(n).enumerate() {
        let xc = xi.coords - c;
        let cr = xc.cross(ni);
        let ld = match axes {
            Some(a) if with_l => -a[i].dot(ni),
            _ => 0.0,
        };
        let row = V8::from_column_slice(&[cr.x, cr.y, cr.z, ni.x, ni.y, ni.z, if with_d { -1.0 } else { 0.0 }, ld]);
        let r = (qi - xi).dot(ni) + if with_d { d } else { 0.0 };
        ata += row * row.transpose();
        atb += row * r;
    }
    let tr = (0..6).map(|k| ata[(k, k)]).sum::<f64>().max(1e-12);
    for k in 0..6 {
        ata[(k, k)] += 1e-9 * tr;
    }
    for (k, prior, now) in [(6, priors.surface.filter(|_| with_d), d), (7, priors.tool.filter(|_| with_l), l)] {
        match prior {
            Some((tau, mean)) => {
                let lambda = sigma2 / (tau * tau).max(1e-12);
                ata[(k, k)] += lambda;
                atb[k] -= lambda * (now - mean);
            }
            // Not estimated: the row is zero, the unit diagonal keeps its update at zero.
            None => ata[(k, k)] = 1.0,
        }
    }
    let chol = ata.cholesky()?;
    let sol = chol.solve(&atb);
    let inv = chol.inverse();
    let sd = |k: usize| (inv[(k, k)] * sigma2).max(0.0).sqrt();
    let w = Vector3::new(sol[0], sol[1], sol[2]);
    let tv = Vector3::new(sol[3], sol[4], sol[5]);
    let r = UnitQuat::from_scaled_axis(w);
    let t = c - r * c + tv;
    Some(OffsetsStep {
        pose: Iso3::from_parts(t.into(), r),
        d_surface: if with_d { sol[6] } else { 0.0 },
        d_tool: if with_l { sol[7] } else { 0.0 },
        surface_sd: if with_d { sd(6) } else { f64::NAN },
        tool_sd: if with_l { sd(7) } else { f64::NAN },
    })
}

/// One Gauss–Newton step of point-to-plane ICP: minimise Σ ((R x + t − q)·n)² with R ≈ I + [ω]×.
/// Solved about the centroid of `x` for conditioning; returns the full rigid update.
fn point_to_plane_step(x: &[Point3], q: &[Point3], n: &[Vector3]) -> Option<Iso3> {
    let c = x.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / x.len() as f64;
    let mut ata = nalgebra::Matrix6::<f64>::zeros();
    let mut atb = nalgebra::Vector6::<f64>::zeros();
    for ((xi, qi), ni) in x.iter().zip(q).zip(n) {
        let xc = xi.coords - c;
        let cr = xc.cross(ni);
        let row = nalgebra::Vector6::new(cr.x, cr.y, cr.z, ni.x, ni.y, ni.z);
        let r = (qi - xi).dot(ni);
        ata += row * row.transpose();
        atb += row * r;
    }
    // Tiny Tikhonov term keeps flat patches (unconstrained in-plane motion) solvable.
    let tr = ata.trace().max(1e-12);
    for d in 0..6 {
        ata[(d, d)] += 1e-9 * tr;
    }
    let sol = ata.cholesky()?.solve(&atb);
    let w = Vector3::new(sol[0], sol[1], sol[2]);
    let tv = Vector3::new(sol[3], sol[4], sol[5]);
    let r = UnitQuat::from_scaled_axis(w);
    // x' = R (x - c) + c + t
    let t = c - r * c + tv;
    Some(Iso3::from_parts(t.into(), r))
}
