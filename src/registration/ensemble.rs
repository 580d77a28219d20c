//! The registration ensemble (paper II-B): Nr registrations of the nominally registered swab
//! with fresh measurement noise, optional bootstrap resampling, and a random rigid
//! perturbation P_i of the start. Member i's **error transform** is E_i = G_i · P_i, where G_i
//! is the ICP result; a perfect registration gives E_i = I. A voxel displayed at x truly lies
//! at E_i⁻¹ x.
//!
//! Members run in parallel (rayon) with a serial twin; each has its own seed derived from the
//! master seed, so results do not depend on the thread count.

use std::io::Write;
use std::path::Path;
use std::ops::ControlFlow;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{InputError, OutputError, RegistrationError};
use crate::math::{iso_from_matrix, rigid_about, Iso3, Matrix4, Point3, Vector3};
use crate::registration::icp::{icp_batch_with, IcpOptions, ToolAxes};
use crate::registration::target::Target;

/// What the ensemble draws for each member, resolved for one swab (the configuration is
/// [`crate::config::EnsembleConfig`]; σ is the value the pipeline settled on).
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleOptions {
    /// Nr, the number of registrations.
    pub n_registrations: usize,
    /// σ of the fresh isotropic measurement noise added to every swab point (mm).
    pub noise_sd_mm: f64,
    /// Resample the swab points with replacement for each member.
    pub bootstrap: bool,
    /// Perturbation half-ranges: rotation vector components (deg) about the swab centroid.
    pub perturb_rotation_deg: [f64; 3],
    /// Perturbation half-ranges: translation (mm).
    pub perturb_translation_mm: [f64; 3],
    /// A member is a wrong fit when its RMSE exceeds this factor times the expected RMSE
    /// √(nominal² + σ²).
    pub wrong_fit_factor: f64,
    /// σ (mm, per axis) of a constant tool-tip offset drawn for each member and added to all
    /// its points (a tool-tip calibration error the swab cannot show).
    pub tool_offset_sd_mm: f64,
    /// σ (mm) of a segmentation boundary offset drawn for each member: all its points move by
    /// it along the surface normals (the surface segmented too large or too small).
    pub segmentation_offset_sd_mm: f64,
    /// Unit surface normals at the swab points (needed when `segmentation_offset_sd_mm` > 0).
    pub surface_normals: Vec<Vector3>,
    /// The tool axis at each swab point (unit, image frame: the robot-frame axes turned by the
    /// nominal registration), for the tool-tip offset each member re-estimates
    /// ([`IcpOptions::tool_offset_prior_mm`]); empty: no orientations.
    pub tool_axes: Vec<Vector3>,
    /// Other minima of the nominal registration ([`crate::registration::Nominal::rival_starts`]):
    /// every member is also registered from each (its re-noised swab moved by S, no
    /// perturbation) and keeps the fit with the lowest RMSE, so the ensemble sees a rival
    /// basin as often as the noise makes it win. Empty: no extra registrations.
    pub rival_starts: Vec<Iso3>,
}

impl Default for EnsembleOptions {
    fn default() -> Self {
        Self {
            n_registrations: 25_000,
            noise_sd_mm: 1.0,
            bootstrap: false,
            perturb_rotation_deg: [5.0; 3],
            perturb_translation_mm: [5.0; 3],
            wrong_fit_factor: 1.5,
            tool_offset_sd_mm: 0.0,
            segmentation_offset_sd_mm: 0.0,
            surface_normals: Vec::new(),
            tool_axes: Vec::new(),
            rival_starts: Vec::new(),
        }
    }
}

/// One ensemble member.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Member {
    /// E_i = G_i · P_i.
    pub error: Iso3,
    /// Perturbation parameters (rotation vector deg, translation mm).
    pub perturbation: [f64; 6],
    pub rmse_mm: f64,
    pub iterations: usize,
    pub converged: bool,
    pub wrong_fit: bool,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Ensemble {
    pub members: Vec<Member>,
}

/// SplitMix64 finaliser: decorrelates member seeds derived from one master seed.
pub fn mix_seed(master: u64, index: u64) -> u64 {
    let mut z = master ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Member i's starting swab: the swab with fresh noise (and bootstrap resampling), moved by
/// its perturbation P_i about `center`. Returns the points, P_i and P_i's parameters.
pub fn member_start(i: usize, swab_image: &[Point3], center: &Point3, opts: &EnsembleOptions, seed: u64) -> Result<(Vec<Point3>, Iso3, [f64; 6]), RegistrationError> {
    member_draw(i, swab_image, center, opts, seed).map(|(pts, p, params, _)| (pts, p, params))
}

/// A member's start: its points, P_i, P_i's parameters, and the swab point each was drawn from.
type MemberDraw = (Vec<Point3>, Iso3, [f64; 6], Vec<usize>);

/// [`member_start`] and the swab point each of its points was drawn from.
fn member_draw(i: usize, swab_image: &[Point3], center: &Point3, opts: &EnsembleOptions, seed: u64) -> Result<MemberDraw, RegistrationError> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix_seed(seed, i as u64));
    let noise = Normal::new(0.0, opts.noise_sd_mm.max(0.0)).map_err(|_| RegistrationError::Diverged)?;
    let n = swab_image.len();
    let mut pts = Vec::with_capacity(n);
    let mut sources = Vec::with_capacity(n);
    for j in 0..n {
        let k = if opts.bootstrap { rng.random_range(0..n) } else { j };
        let e = Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng));
        pts.push(swab_image[k] + e);
        sources.push(k);
    }
    let mut params = [0.0; 6];
    for a in 0..3 {
        params[a] = opts.perturb_rotation_deg[a] * (2.0 * rng.random::<f64>() - 1.0);
        params[a + 3] = opts.perturb_translation_mm[a] * (2.0 * rng.random::<f64>() - 1.0);
    }
    // Error sources beyond the noise, drawn after everything else (a member without them is
    // the same draw as before they existed).
    if opts.tool_offset_sd_mm > 0.0 {
        let d = Normal::new(0.0, opts.tool_offset_sd_mm).map_err(|_| RegistrationError::Diverged)?;
        let o = Vector3::new(d.sample(&mut rng), d.sample(&mut rng), d.sample(&mut rng));
        pts.iter_mut().for_each(|q| *q += o);
    }
    if opts.segmentation_offset_sd_mm > 0.0 {
        if opts.surface_normals.len() != n {
            return Err(RegistrationError::Invalid(format!("{} surface normals for {n} swab points", opts.surface_normals.len())));
        }
        let delta = Normal::new(0.0, opts.segmentation_offset_sd_mm).map_err(|_| RegistrationError::Diverged)?.sample(&mut rng);
        // Bootstrap draws a point's source from the swab; its normal follows it.
        for (q, nrm) in pts.iter_mut().zip(sources.iter().map(|&j| opts.surface_normals[j])) {
            *q += nrm * delta;
        }
    }
    let rv = Vector3::new(params[0], params[1], params[2]).map(f64::to_radians);
    let p = rigid_about(center, &rv, &Vector3::new(params[3], params[4], params[5]));
    let perturbed: Vec<Point3> = pts.iter().map(|q| p * q).collect();
    Ok((perturbed, p, params, sources))
}

/// Member i's tool axes (its points' axes turned by its perturbation) and the centres of its
/// offsets' priors, each drawn from its prior N(0, τ²) (randomise-then-optimise: with the
/// fresh noise, the member's offsets are then draws from their posterior, not the posterior
/// mean again), from a stream of its own so that the rest of the member is the same draw with
/// the estimation on or off.
fn member_offsets(i: usize, sources: &[usize], p: &Iso3, opts: &EnsembleOptions, icp_opts: &IcpOptions, seed: u64) -> (Vec<Vector3>, f64, f64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix_seed(seed ^ 0x6f66_6673_6574, i as u64));
    let mut draw = |tau: Option<f64>| tau.and_then(|t| Normal::new(0.0, t).ok()).map_or(0.0, |d| d.sample(&mut rng));
    let surface = draw(icp_opts.surface_offset_prior_mm);
    let with_axes = icp_opts.tool_offset_prior_mm.is_some() && !opts.tool_axes.is_empty() && sources.iter().all(|&k| k < opts.tool_axes.len());
    if !with_axes {
        return (Vec::new(), surface, 0.0);
    }
    let tool = draw(icp_opts.tool_offset_prior_mm);
    (sources.iter().map(|&k| p.rotation * opts.tool_axes[k]).collect(), surface, tool)
}

/// Members registered together in lockstep ([`icp_batch`]): consecutive closest-point
/// queries then land near each other on the surface: the exact ensemble 8 % faster (Nr 5000:
/// 11.9–12.5 s against 12.9–13.8 s one member at a time); 16 and 64 no better than 32.
const LOCKSTEP: usize = 32;

/// Members `indices`, registered in lockstep.
#[allow(clippy::too_many_arguments)]
fn run_members<T: Target + ?Sized>(
    indices: &[usize],
    swab_image: &[Point3],
    center: &Point3,
    target: &T,
    opts: &EnsembleOptions,
    icp_opts: &IcpOptions,
    seed: u64,
    expected_rmse: f64,
) -> Vec<Result<Member, RegistrationError>> {
    let starts: Result<Vec<_>, _> = indices.iter().map(|&i| member_draw(i, swab_image, center, opts, seed)).collect();
    let starts = match starts {
        Ok(s) => s,
        Err(e) => return vec![Err(e)],
    };
    let estimates = icp_opts.surface_offset_prior_mm.is_some() || (icp_opts.tool_offset_prior_mm.is_some() && !opts.tool_axes.is_empty());
    let offsets: Vec<(Vec<Vector3>, f64, f64)> = if estimates { indices.iter().zip(&starts).map(|(&i, (_, p, _, src))| member_offsets(i, src, p, opts, icp_opts, seed)).collect() } else { Vec::new() };
    let (mut sources, moves): (Vec<_>, Vec<_>) = starts.into_iter().map(|(pts, p, params, _)| (pts, (p, params))).unzip();
    // The rival starts: each member's swab without its perturbation (P⁻¹ undoes it), moved by S.
    let n = sources.len();
    for s in &opts.rival_starts {
        for k in 0..n {
            let back = *s * moves[k].0.inverse();
            let moved: Vec<Point3> = sources[k].iter().map(|q| back * q).collect();
            sources.push(moved);
        }
    }
    // A rival start's copy keeps its member's axes turned back by P⁻¹ and on by S.
    let mut axes_of: Vec<Vec<Vector3>> = offsets.iter().map(|o| o.0.clone()).collect();
    for s in &opts.rival_starts {
        for k in 0..offsets.len() {
            let back = (*s * moves[k].0.inverse()).rotation;
            axes_of.push(offsets[k].0.iter().map(|a| back * a).collect());
        }
    }
    let tools: Vec<ToolAxes> = axes_of.iter().enumerate().map(|(k, a)| {
        let o = &offsets[k % n.max(1)];
        ToolAxes { axes: a, surface_prior_mean_mm: o.1, tool_prior_mean_mm: o.2 }
    }).collect();
    let mut fits = icp_batch_with(&sources, &tools, target, &Iso3::identity(), icp_opts);
    let rivals = fits.split_off(n);
    moves
        .iter()
        .zip(fits)
        .enumerate()
        .map(|(k, ((p, params), g))| {
            let mut g = g?;
            let mut start = *p;
            for (r, s) in opts.rival_starts.iter().enumerate() {
                if let Ok(h) = &rivals[r * n + k] {
                    if h.rmse_mm < g.rmse_mm {
                        (g, start) = (*h, *s);
                    }
                }
            }
            let p = &start;
            Ok(Member {
                error: g.transform * p,
                perturbation: *params,
                rmse_mm: g.rmse_mm,
                iterations: g.iterations,
                converged: g.converged,
                wrong_fit: g.rmse_mm > opts.wrong_fit_factor * expected_rmse,
            })
        })
        .collect()
}

/// Run the ensemble on the swab already mapped into the image frame by the nominal
/// registration. `nominal_rmse_mm` sets the wrong-fit threshold. `progress` is called once
/// per finished member. `parallel = false` runs the serial twin.
#[allow(clippy::too_many_arguments)]
pub fn run<T: Target + ?Sized>(
    swab_image: &[Point3],
    target: &T,
    opts: &EnsembleOptions,
    icp_opts: &IcpOptions,
    nominal_rmse_mm: f64,
    seed: u64,
    parallel: bool,
    progress: Option<&(dyn Fn() -> ControlFlow<()> + Sync)>,
) -> Result<Ensemble, RegistrationError> {
    let center = super::centroid(swab_image);
    let expected = (nominal_rmse_mm.powi(2) + opts.noise_sd_mm.powi(2)).sqrt();
    // `progress` is called once per finished member; a `Break` stops the ensemble before
    // its next batch of LOCKSTEP members (a fraction of a millisecond each).
    let stop = std::sync::atomic::AtomicBool::new(false);
    let batch = |indices: &[usize]| {
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            return vec![Err(RegistrationError::Cancelled)];
        }
        let r = run_members(indices, swab_image, &center, target, opts, icp_opts, seed, expected);
        if let Some(p) = progress {
            if indices.iter().fold(false, |b, _| p().is_break() || b) {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        }
        r
    };
    let indices: Vec<usize> = (0..opts.n_registrations).collect();
    let members: Result<Vec<Member>, _> = if parallel {
        indices.par_chunks(LOCKSTEP).flat_map_iter(batch).collect()
    } else {
        indices.chunks(LOCKSTEP).flat_map(batch).collect()
    };
    if stop.into_inner() {
        return Err(RegistrationError::Cancelled);
    }
    Ok(Ensemble { members: members? })
}

/// How a grid ensemble was calibrated against the exact search ([`calibrate`]), measured on
/// the calibration members with u = E·c − c at the first probe point c (the tumor centre);
/// the variance not carried over is the largest over every probe point (the centre and the
/// tumor's extremes, where the rotation part of the error shows).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GridCalibration {
    /// Members registered both ways; their exact results are kept as members.
    pub members: usize,
    /// RMS of the exact-minus-grid displacement |u_exact − u_grid| (mm).
    pub rms_difference_mm: f64,
    /// |mean of u_exact − u_grid|: the grid's bias (mm).
    pub mean_difference_mm: f64,
    /// RMS spread of u_exact about its mean (mm).
    pub exact_spread_mm: f64,
    /// RMS spread of u_grid about its mean (mm): the raw grid's, narrower.
    pub grid_spread_mm: f64,
    /// The part of the exact variance the calibration cannot carry over, 2 tr cov(u_grid,
    /// u_exact − u_grid) / tr cov(u_exact), the largest over the probe points: zero when the
    /// grid's error is independent of the member, negative when the calibrated ensemble is
    /// wider than the exact one.
    pub variance_missed_fraction: f64,
}

/// Calibrate a grid ensemble with the exact search (multi-fidelity Monte Carlo). `exact`
/// holds the exact twins of the first members of `grid` (the same seeds: member k started
/// from the same perturbation and noise, registered with the exact search), D_k =
/// E_k^exact · (E_k^grid)⁻¹ their differences. The calibrated ensemble keeps the exact
/// members, and gives every later grid member i one of those differences, D_k(i) · E_i^grid,
/// k(i) drawn uniformly and reproducibly from `seed`. When the grid's error does not depend
/// on the member (measured: [`GridCalibration::variance_missed_fraction`]), member i is then
/// distributed exactly as an exact member: the grid's bias and its missing spread (the
/// mesh's facets, which the trilinear field smooths) come back, and the risk it reports
/// agrees with the exact ensemble's within Monte-Carlo error instead of 6–31 % below it
/// (README, Targets).
/// `at`: the probe points of the diagnostics (the first one for the spreads).
pub fn calibrate(grid: &Ensemble, exact: &Ensemble, seed: u64, at: &[Point3]) -> (Ensemble, GridCalibration) {
    let m = exact.len().min(grid.len());
    let nan = f64::NAN;
    let unmeasured = |members| GridCalibration { members, rms_difference_mm: nan, mean_difference_mm: nan, exact_spread_mm: nan, grid_spread_mm: nan, variance_missed_fraction: nan };
    if m == 0 {
        return (grid.clone(), unmeasured(0));
    }
    let diffs: Vec<Iso3> = (0..m).map(|k| exact.members[k].error * grid.members[k].error.inverse()).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix_seed(seed, u64::MAX - 1));
    let members = grid
        .members
        .iter()
        .enumerate()
        .map(|(i, g)| {
            if i < m {
                exact.members[i]
            } else {
                let k = rng.random_range(0..m);
                Member { error: diffs[k] * g.error, ..*g }
            }
        })
        .collect();
    let mean = |v: &[Vector3]| v.iter().fold(Vector3::zeros(), |a, x| a + x) / m as f64;
    let spread = |v: &[Vector3], c: &Vector3| (v.iter().map(|x| (x - c).norm_squared()).sum::<f64>() / m as f64).sqrt();
    // Displacements at p: exact, grid; their means; the exact variance not carried over.
    let at_point = |p: &Point3| {
        let ue: Vec<Vector3> = exact.members[..m].iter().map(|x| x.error * p - p).collect();
        let ug: Vec<Vector3> = grid.members[..m].iter().map(|x| x.error * p - p).collect();
        let (me, mg) = (mean(&ue), mean(&ug));
        let cross = ue.iter().zip(&ug).map(|(e, g)| (g - mg).dot(&((e - me) - (g - mg)))).sum::<f64>() / m as f64;
        let missed = 2.0 * cross / spread(&ue, &me).powi(2);
        (ue, ug, me, mg, missed)
    };
    let Some(first) = at.first() else { return (Ensemble { members }, unmeasured(m)) };
    let (ue, ug, me, mg, missed_centre) = at_point(first);
    let calibration = GridCalibration {
        members: m,
        rms_difference_mm: (ue.iter().zip(&ug).map(|(e, g)| (e - g).norm_squared()).sum::<f64>() / m as f64).sqrt(),
        mean_difference_mm: (me - mg).norm(),
        exact_spread_mm: spread(&ue, &me),
        grid_spread_mm: spread(&ug, &mg),
        // NaN anywhere stays NaN (and warns).
        variance_missed_fraction: at[1..].iter().map(|p| at_point(p).4).fold(missed_centre, |a, b| if a.is_nan() || b.is_nan() { f64::NAN } else { a.max(b) }),
    };
    (Ensemble { members }, calibration)
}

/// 3×4 affine `[R | t]` of a transform, row-major.
pub fn affine12(t: &Iso3) -> [f64; 12] {
    let m = t.to_homogeneous();
    [m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(0, 3)], m[(1, 0)], m[(1, 1)], m[(1, 2)], m[(1, 3)], m[(2, 0)], m[(2, 1)], m[(2, 2)], m[(2, 3)]]
}

pub const CSV_HEADER: &str = "r00,r01,r02,r10,r11,r12,r20,r21,r22,t0,t1,t2,rmse_mm,iterations,converged";

impl Ensemble {
    pub fn len(&self) -> usize {
        self.members.len()
    }
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// A_i = E_i⁻¹ as 3×4 affines: where a displayed point truly lies.
    pub fn true_from_displayed(&self, exclude_wrong_fits: bool) -> Vec<[f64; 12]> {
        self.members
            .iter()
            .filter(|m| !(exclude_wrong_fits && m.wrong_fit))
            .map(|m| affine12(&m.error.inverse()))
            .collect()
    }

    pub fn wrong_fits(&self) -> usize {
        self.members.iter().filter(|m| m.wrong_fit).count()
    }

    /// Fraction of the variance of the error displacement at `at` (E_i·at − at) explained by a
    /// linear model in the perturbation parameters (R²). Near 1: the ensemble measures where
    /// ICP stopped from each start (non-convergence), not registration uncertainty.
    pub fn r2_on_perturbation(&self, at: &Point3) -> f64 {
        let n = self.members.len();
        if n < 8 {
            return f64::NAN;
        }
        let x = nalgebra::DMatrix::from_fn(n, 7, |r, c| if c == 0 { 1.0 } else { self.members[r].perturbation[c - 1] });
        let y = nalgebra::DMatrix::from_fn(n, 3, |r, c| (self.members[r].error * at - at)[c]);
        let xtx = x.transpose() * &x;
        let Some(chol) = xtx.cholesky() else { return f64::NAN };
        let beta = chol.solve(&(x.transpose() * &y));
        let res = &y - &x * beta;
        let mean = y.row_mean();
        let mut ss_tot = 0.0;
        for r in 0..n {
            for c in 0..3 {
                ss_tot += (y[(r, c)] - mean[c]).powi(2);
            }
        }
        if ss_tot <= 0.0 {
            return 0.0;
        }
        1.0 - res.norm_squared() / ss_tot
    }

    pub fn write_csv(&self, path: &Path) -> Result<(), OutputError> {
        let f = std::fs::File::create(path).map_err(|e| OutputError::io(path, e))?;
        let mut w = std::io::BufWriter::new(f);
        let io = |e| OutputError::io(path, e);
        writeln!(w, "{CSV_HEADER}").map_err(io)?;
        for m in &self.members {
            let a = affine12(&m.error);
            writeln!(
                w,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                a[0], a[1], a[2], a[4], a[5], a[6], a[8], a[9], a[10], a[3], a[7], a[11], m.rmse_mm, m.iterations, m.converged as u8
            )
            .map_err(io)?;
        }
        w.flush().map_err(io)
    }

    pub fn read_csv(path: &Path) -> Result<Self, InputError> {
        let text = std::fs::read_to_string(path).map_err(|e| InputError::Io { path: path.to_path_buf(), source: e })?;
        Self::parse_csv(&text, path)
    }

    pub fn parse_csv(text: &str, path: &Path) -> Result<Self, InputError> {
        let perr = |line: usize, msg: String| InputError::Parse { path: path.to_path_buf(), line, msg };
        let mut lines = text.lines().enumerate();
        match lines.next() {
            Some((_, h)) if h.trim() == CSV_HEADER => {}
            Some((_, h)) => return Err(perr(1, format!("header must be '{CSV_HEADER}', got '{}'", h.chars().take(120).collect::<String>()))),
            None => return Err(perr(1, "empty file".into())),
        }
        let mut members = Vec::new();
        for (ln, line) in lines {
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 15 {
                return Err(perr(ln + 1, format!("{} fields, expected 15", f.len())));
            }
            let mut v = [0.0; 12];
            for c in 0..12 {
                v[c] = f[c].trim().parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| perr(ln + 1, format!("column {} '{}' is not a finite number", c + 1, f[c])))?;
            }
            let rmse = f[12].trim().parse::<f64>().map_err(|_| perr(ln + 1, format!("rmse_mm '{}' is not a number", f[12])))?;
            let iterations = f[13].trim().parse::<usize>().map_err(|_| perr(ln + 1, format!("iterations '{}' is not an integer", f[13])))?;
            let converged = match f[14].trim() {
                "1" | "true" => true,
                "0" | "false" => false,
                o => return Err(perr(ln + 1, format!("converged '{o}' must be 0 or 1"))),
            };
            let m = Matrix4::new(v[0], v[1], v[2], v[9], v[3], v[4], v[5], v[10], v[6], v[7], v[8], v[11], 0.0, 0.0, 0.0, 1.0);
            let error = iso_from_matrix(&m, 1e-6).ok_or_else(|| perr(ln + 1, "rotation part is not a rotation matrix".into()))?;
            members.push(Member { error, perturbation: [0.0; 6], rmse_mm: rmse, iterations, converged, wrong_fit: false });
        }
        if members.is_empty() {
            return Err(InputError::Invalid { path: path.to_path_buf(), msg: "no ensemble members".into() });
        }
        Ok(Ensemble { members })
    }
}
