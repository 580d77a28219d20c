//! Outputs of a run: metrics (the paper's Table II and more), the run directory (written
//! atomically), `report.json`, CSVs, labelmaps, meshes and figures.

pub mod figures;
pub mod html;
pub mod outdir;

use std::path::Path;

use serde::Serialize;

use crate::config::Config;
use crate::displayed::{self, MarginSurface, Surfaces};
use crate::error::{OutputError, Result};
use crate::margin::grow::{GrowResult, Method};
use crate::margin::Roi;
use crate::math::Point3;
use crate::mesh::{io as mesh_io, TriMesh};
use crate::pipeline::{Case, CaseSource, PlanResult, RegistrationSummary, Timings};
use crate::registration::target::Target;
use crate::volume::resample::{grid_covering, resample_nearest, world_bbox};
use crate::volume::seg::{write_seg_nrrd, SegmentOut};
use crate::volume::{nifti_io, Geometry};
pub use outdir::OutputDir;

/// Metrics of one margin. Definitions are in the README ("Metrics").
#[derive(Debug, Clone, Serialize)]
pub struct MarginMetrics {
    pub method: Method,
    pub margin_voxels: usize,
    pub margin_volume_cm3: f64,
    pub kidney_in_margin_cm3: f64,
    pub risk: f64,
    pub risk_upper_95: f64,
    pub hits: usize,
    pub members: usize,
    pub shell_mahalanobis_mean: f64,
    pub shell_mahalanobis_std: f64,
    pub thickness_min_mm: f64,
    pub thickness_mean_mm: f64,
    pub thickness_max_mm: f64,
    pub iterations: usize,
    pub growth_seconds: f64,
}

/// A structure's risk under one margin, as reported (`report.json`, the terminal).
#[derive(Debug, Clone, Serialize)]
pub struct StructureMetrics {
    pub name: String,
    pub method: Method,
    /// The accepted probability of entering it.
    pub tolerance: f64,
    /// Members under which the removed tissue meets it, of `members`.
    pub hits: usize,
    pub members: usize,
    pub risk: f64,
    pub risk_upper_95: f64,
    /// The upper bound exceeds the tolerance: the margin that keeps the tumor's α enters the
    /// structure more often than tolerated.
    pub conflict: bool,
    /// Smallest displayed distance (mm) between the tumor ∪ margin and the structure
    /// (voxel centres; `null`: the structure is not on the working grid).
    pub clearance_mm: Option<f64>,
    /// Voxels of the displayed tumor ∪ margin that are the structure's.
    pub displayed_overlap_voxels: usize,
    /// Members counted as entering because they could carry the cut off the working grid.
    pub beyond_grid: usize,
    /// With a conflict, where: margin voxels (and tumor voxels) that meet the structure under
    /// one of `located_members` members that enter it.
    pub conflict_margin_voxels: usize,
    pub conflict_margin_cm3: f64,
    pub conflict_tumor_voxels: usize,
    pub located_members: usize,
}

/// The reported form of every structure result.
pub fn structure_metrics(roi: &Roi, results: &[crate::pipeline::StructureResult]) -> Vec<StructureMetrics> {
    results
        .iter()
        .map(|r| {
            let h = &r.hits;
            let in_tumor = h.voxel_hits.iter().filter(|(v, _)| roi.tumor[*v as usize] != 0).count();
            let in_margin = h.voxel_hits.len() - in_tumor;
            StructureMetrics {
                name: r.name.clone(),
                method: r.method,
                tolerance: r.tolerance,
                hits: h.hits,
                members: h.members,
                risk: h.risk(),
                risk_upper_95: h.upper_95(),
                conflict: r.conflict(),
                clearance_mm: h.clearance_mm.is_finite().then_some(h.clearance_mm),
                displayed_overlap_voxels: h.displayed_overlap,
                beyond_grid: h.beyond_grid,
                conflict_margin_voxels: in_margin,
                conflict_margin_cm3: in_margin as f64 * roi.voxel_volume_mm3() / 1000.0,
                conflict_tumor_voxels: in_tumor,
                located_members: h.located,
            }
        })
        .collect()
}

/// The name of a structure's conflict segment in `margin.seg.nrrd`.
pub fn conflict_segment_name(structure: &str, method: Method) -> String {
    format!("{structure} conflict ({})", margin_segment_name(method))
}

/// What a reader must know about the structures: every conflict, and where.
pub fn structure_notes(ms: &[StructureMetrics], alpha: f64) -> Vec<String> {
    let mut n = Vec::new();
    for m in ms {
        if m.displayed_overlap_voxels > 0 {
            n.push(format!(
                "the displayed {} already contains {} voxels of the {}: the cut as shown enters it",
                margin_segment_name(m.method),
                m.displayed_overlap_voxels,
                m.name
            ));
        }
        if m.conflict && m.hits == 0 {
            // ln(0.05) / ln(1 − tol): the members an ensemble needs for 0 hits to show the tolerance.
            let need = ((0.05f64).ln() / (1.0 - m.tolerance).ln()).ceil();
            n.push(format!(
                "the {}'s tolerance {} cannot be shown with {} members: none enters it, but the 95 % upper bound of that is {:.5}; an ensemble of at least {need} members could show it",
                m.name, m.tolerance, m.members, m.risk_upper_95
            ));
        } else if m.conflict {
            n.push(format!(
                "CONFLICT: the {} keeps the tumor's α = {alpha} but enters the {} with probability {:.4} (95 % upper bound {:.4}) against its tolerance {}; {} margin voxels ({:.3} cm³) and {} tumor voxels meet it under {} of the {} members that enter it (segment '{}' in margin.seg.nrrd). Thinning the margin there would trade tumor left behind for the structure: a surgical decision, not made here.",
                margin_segment_name(m.method),
                m.name,
                m.risk,
                m.risk_upper_95,
                m.tolerance,
                m.conflict_margin_voxels,
                m.conflict_margin_cm3,
                m.conflict_tumor_voxels,
                m.located_members,
                m.hits,
                conflict_segment_name(&m.name, m.method)
            ));
        }
        if m.beyond_grid > 0 {
            n.push(format!(
                "{} of {} members could move the {} off the working grid, where the {} is not known: counted as entering it (raise grid.roi_padding_mm to score them)",
                m.beyond_grid,
                m.members,
                margin_segment_name(m.method),
                m.name
            ));
        }
    }
    n
}

/// The structures' rows of the terminal summary, in the comparison table's columns (one per
/// margin).
pub fn structure_table(ms: &[StructureMetrics]) -> String {
    let mut s = String::new();
    let mut names: Vec<&str> = Vec::new();
    for m in ms {
        if !names.contains(&m.name.as_str()) {
            names.push(&m.name);
        }
    }
    for name in names {
        let rows: Vec<&StructureMetrics> = ms.iter().filter(|m| m.name == name).collect();
        let line = |s: &mut String, label: String, f: &dyn Fn(&StructureMetrics) -> String| {
            s.push_str(&format!("{label:<44}"));
            for m in &rows {
                s.push_str(&format!("{:>14}", f(m)));
            }
            s.push('\n');
        };
        line(&mut s, format!("{name} (tolerance {}): risk", rows[0].tolerance), &|m| format!("{:.4}", m.risk));
        line(&mut s, "  one-sided 95 % upper bound".into(), &|m| format!("{:.4}{}", m.risk_upper_95, if m.conflict { "!" } else { "" }));
        line(&mut s, "  displayed clearance (mm)".into(), &|m| m.clearance_mm.map_or("–".to_string(), |c| format!("{c:.1}")));
    }
    s
}

/// A margin's thickness by direction from the tumor centre, on cells of `CELL_DEG` × `CELL_DEG`
/// degrees of longitude (atan2(y, x), LPS) and latitude (towards +z, superior): row-major from
/// (−180°, −90°), `NaN` where the ray misses the surface.
pub struct ThicknessMap {
    pub nx: usize,
    pub ny: usize,
    pub cell_deg: f64,
    pub thickness_mm: Vec<f64>,
}

impl ThicknessMap {
    pub const CELL_DEG: f64 = 2.0;

    /// One ray per cell, through the cell's central direction, from outside the surface
    /// inwards: the thickness where it first meets the surface (its outermost crossing),
    /// measured as the vertices' thickness is, the distance to the tumor surface. Every cell
    /// gets a value whatever its solid angle; binning the surface's vertices by direction
    /// instead left the cells near the poles (a 2° cell there spans a fraction of a voxel)
    /// and scattered others empty.
    pub fn new(surface: &TriMesh, tumor: &dyn Target, centre: &Point3) -> Self {
        use parry3d_f64::query::{Ray, RayCast};
        let cell_deg = Self::CELL_DEG;
        let (nx, ny) = ((360.0 / cell_deg) as usize, (180.0 / cell_deg) as usize);
        let reach = surface.vertices.iter().map(|v| (v - centre).norm()).fold(0.0, f64::max) + 1.0;
        let mesh = if surface.is_empty() { None } else { parry3d_f64::shape::TriMesh::new(surface.vertices.clone(), surface.triangles.clone()).ok() };
        // In parallel over cells (an indexed collect: the same map whatever the threads).
        use rayon::prelude::*;
        let thickness_mm = (0..nx * ny)
            .into_par_iter()
            .map(|c| {
                let Some(mesh) = &mesh else { return f64::NAN };
                let lon = ((c % nx) as f64 + 0.5) * cell_deg - 180.0;
                let lat = ((c / nx) as f64 + 0.5) * cell_deg - 90.0;
                let (lon, lat) = (lon.to_radians(), lat.to_radians());
                let dir = crate::math::Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
                let ray = Ray::new(centre + dir * reach, -dir);
                match mesh.cast_local_ray(&ray, reach, false) {
                    Some(toi) => {
                        let hit = ray.point_at(toi);
                        (tumor.closest(&hit).0 - hit).norm()
                    }
                    None => f64::NAN,
                }
            })
            .collect();
        Self { nx, ny, cell_deg, thickness_mm }
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

pub fn metrics(roi: &Roi, r: &GrowResult, surface: &MarginSurface) -> MarginMetrics {
    let vox = roi.voxel_volume_mm3();
    // The displayed margin: the grown voxels and the partial-volume band.
    let shown = displayed::margin_voxels(roi, &r.margin);
    let margin_voxels = shown.iter().filter(|&&m| m != 0).count();
    let kidney_voxels = shown.iter().zip(&roi.kidney).filter(|(&m, &k)| m != 0 && k != 0).count();
    let (mm, ms) = mean_std(&r.shell_mahalanobis);
    let t = &surface.thickness_mm;
    MarginMetrics {
        method: r.method,
        margin_voxels,
        margin_volume_cm3: margin_voxels as f64 * vox / 1000.0,
        kidney_in_margin_cm3: kidney_voxels as f64 * vox / 1000.0,
        risk: r.risk,
        risk_upper_95: r.risk_upper,
        hits: r.hits,
        members: r.n_members,
        shell_mahalanobis_mean: mm,
        shell_mahalanobis_std: ms,
        thickness_min_mm: t.iter().copied().fold(f64::INFINITY, f64::min),
        thickness_mean_mm: mean_std(t).0,
        thickness_max_mm: t.iter().copied().fold(0.0, f64::max),
        iterations: r.log.len().saturating_sub(1),
        growth_seconds: r.seconds,
    }
}

/// When both margins were grown and the variable one takes more tissue than the uniform one,
/// both keeping the same risk bound. The variable margin ranks shell voxels by the point
/// risk, a Gaussian model of the error (its Mahalanobis distance); where the members that
/// leave tumor behind are not where that model expects them, it grows where the error is
/// spread instead (the paper's settings on both Table II cases; a sparse, noisy swab with
/// many unconverged members). Volumes as displayed (the partial-volume band in both).
pub fn comparison_note(roi: &Roi, margins: &[GrowResult]) -> Option<String> {
    let of = |m: Method| margins.iter().find(|r| r.method == m);
    let (v, u) = (of(Method::Variable)?, of(Method::Uniform)?);
    let cm3 = |r: &GrowResult| displayed::margin_voxels(roi, &r.margin).iter().filter(|&&x| x != 0).count() as f64 * roi.voxel_volume_mm3() / 1000.0;
    let (cv, cu) = (cm3(v), cm3(u));
    (cv > cu).then(|| {
        format!(
            "the variable margin takes {cv:.2} cm³ against the uniform one's {cu:.2} cm³ ({:.1}×) at the same risk bound: it ranks shell voxels by a Gaussian model of the error (the point risk), and the members that leave tumor behind are not where that model expects them. Both keep the bound; the uniform margin removes less tissue.",
            cv / cu
        )
    })
}

/// What the tumor segmentation's resolution adds to every margin, when it is in the model.
pub fn partial_volume_note(case: &Case, plan: &PlanResult) -> Option<String> {
    let band = plan.roi.partial_volume_band().filter(|&b| b).count() as f64 * plan.roi.voxel_volume_mm3() / 1000.0;
    (band > 0.0).then(|| {
        let [x, y, z] = case.tumor_source.geometry.spacing_mm();
        format!(
            "The tumor segmentation's voxels are {x:.2} × {y:.2} × {z:.2} mm: its true boundary may lie anywhere within its boundary voxels, so the risk treats every segmented voxel grown by half its spacing as tumor (grid.tumor_partial_volume). That band, {band:.2} cm³, is part of every margin shown."
        )
    })
}

/// `report.json`.
#[derive(Debug, Serialize)]
pub struct Report<'a> {
    pub tool: &'static str,
    pub version: &'static str,
    pub command: String,
    pub seed: u64,
    pub config: &'a Config,
    pub case: &'a CaseSource,
    pub grid: GridInfo,
    pub registration: &'a RegistrationSummary,
    pub timings: &'a Timings,
    pub margins: &'a [MarginMetrics],
    /// Every structure at risk under every margin.
    pub structures: &'a [StructureMetrics],
    pub notes: Vec<String>,
    pub files: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct GridInfo {
    pub spacing_mm: f64,
    pub dims: [usize; 3],
    pub origin_lps_mm: [f64; 3],
    pub tumor_volume_cm3: f64,
    /// The partial-volume band (the segmented tumor's voxels grown by half their spacing,
    /// minus the tumor), part of every displayed margin; 0 without the correction.
    pub partial_volume_band_cm3: f64,
    pub output_dims: [usize; 3],
}

/// The share of the exact ensemble's variance over the tumor that the grid calibration may
/// miss before the report warns ([`crate::registration::ensemble::GridCalibration`]; six
/// cases at 250 calibration members: −3.0 % to +0.6 %, negative: the calibrated ensemble
/// wider).
pub const MAX_VARIANCE_MISSED: f64 = 0.05;

/// Notes a reader of the report must see.
pub fn notes(reg: &RegistrationSummary, config: &Config) -> Vec<String> {
    let mut n = Vec::new();
    let noise = &reg.noise;
    if let (true, Some(c)) = (noise.disagrees(), noise.configured_mm) {
        n.push(format!(
            "the configured swab noise σ = {c} mm and the σ estimated from the nominal registration's residuals, {:.2} mm, differ by {:.0} % (more than {:.0} %): the ensemble used {:.2} mm{}.",
            noise.estimated_mm,
            100.0 * (noise.estimated_mm - c).abs() / c,
            100.0 * crate::config::NOISE_DISAGREEMENT,
            noise.used_mm,
            if noise.from_residuals { " (the estimate; the configured value is a floor)" } else if noise.estimated_mm > c { ": the residuals show more error than the model was told; the risk is then understated unless the rest is an error source the ensemble models" } else { "" }
        ));
    }
    if reg.r2_error_on_perturbation > 0.5 {
        n.push(format!(
            "R² of the registration error on the starting perturbation is {:.2}: the ensemble spread mostly reflects where ICP stopped from each start (non-convergence), not registration uncertainty; tighten ICP convergence or reduce the perturbation.",
            reg.r2_error_on_perturbation
        ));
    }
    if reg.wrong_fits > 0 {
        n.push(format!(
            "{} of {} members are wrong fits (RMSE > {}× the expected √(nominal² + σ²)); they are {} the risk.",
            reg.wrong_fits,
            reg.members,
            config.ensemble.wrong_fit_factor,
            if reg.wrong_fits_excluded { "EXCLUDED from" } else { "kept in (conservative)" }
        ));
    }
    let h = config.registration.ensemble_grid_mm.unwrap_or(f64::NAN);
    match reg.grid_calibration {
        None => {}
        Some(c) if c.members == 0 => n.push(format!(
            "the ensemble used the raw {h} mm distance grid (registration.ensemble_grid_mm with ensemble_grid_calibration: 0), which under-reports the positive-margin risk: on the built-in phantom a margin grown on it for α = 0.01 has a 1.2 % risk under the exact ensemble. Calibrate it (ensemble_grid_calibration: 250) or rerun without it (ensemble_grid_mm: null) for the margin you cut by."
        )),
        Some(c) if c.members >= reg.members => {}
        Some(c) => {
            n.push(format!(
                "the ensemble used the {h} mm distance grid, calibrated by {} exact registrations (exact minus grid at the tumor: {:.3} mm RMS; spread {:.3} mm exact vs {:.3} mm raw grid): its risk estimates the exact ensemble's within Monte-Carlo error but is not the same draw; for the exact ensemble bit for bit, set ensemble_grid_mm: null.",
                c.members, c.rms_difference_mm, c.exact_spread_mm, c.grid_spread_mm
            ));
            // NaN (no spread to compare) warns too.
            #[allow(clippy::neg_cmp_op_on_partial_ord)]
            if !(c.variance_missed_fraction <= MAX_VARIANCE_MISSED) {
                n.push(format!(
                    "the grid calibration misses {:.0} % of the exact ensemble's variance over the tumor (the grid's error depends on the member): the risk may be under-reported; rerun without the grid (ensemble_grid_mm: null), with a finer one, or with more calibration members.",
                    100.0 * c.variance_missed_fraction
                ));
            }
        }
    }
    if let Some(s) = reg.tool_axis_spread_deg {
        n.push(if s < crate::pipeline::TOOL_AXIS_SPREAD_DEG {
            format!("the tool axis stayed within {s:.1}° during the swab: a tool-tip offset along it moves every point alike and cannot be told from a translation; only a prior covers it (ensemble.error_sources.tool_offset_sd_mm, {} mm here)", config.ensemble.error_sources.tool_offset_sd_mm)
        } else {
            format!("the tool axis turned through {s:.1}° during the swab")
        });
    }
    // The estimated offsets, always (what the margin rests on), first the tool's.
    if let Some(o) = &reg.tool_offset {
        n.push(o.summary());
    }
    if let Some(o) = &reg.surface_offset {
        n.push(o.summary());
    }
    if let Some(d) = config.ensemble.error_sources.deformation() {
        n.push(format!(
            "every member carries its own smooth random tissue displacement around the tumor (ensemble.error_sources: σ {} mm per axis, correlation length {} mm), independent of its registration: the risk covers a deformation of that size that the swab does not show; a swab that does show one is still flagged by the model check.",
            d.sd_mm, d.length_mm
        ));
    }
    if let Some(c) = reg.model_check.as_ref().filter(|c| !c.consistent) {
        n.insert(0, format!("{}. {}", crate::registration::check::NOT_A_GUARANTEE, c.summary()));
    }
    if reg.members_converged < reg.members {
        n.push(format!("{} of {} members did not converge within {} ICP iterations.", reg.members - reg.members_converged, reg.members, config.registration.icp.max_iterations));
    }
    n
}

/// Table II-style comparison for the terminal.
pub fn comparison_table(ms: &[MarginMetrics], alpha: f64) -> String {
    let mut s = String::new();
    s.push_str(&format!("{:<44}", "metric"));
    for m in ms {
        s.push_str(&format!("{:>14}", m.method.to_string()));
    }
    s.push('\n');
    let row = |s: &mut String, name: &str, f: &dyn Fn(&MarginMetrics) -> String| {
        s.push_str(&format!("{name:<44}"));
        for m in ms {
            s.push_str(&format!("{:>14}", f(m)));
        }
        s.push('\n');
    };
    row(&mut s, "margin volume (cm³)", &|m| format!("{:.2}", m.margin_volume_cm3));
    row(&mut s, "kidney tissue in margin (cm³)", &|m| format!("{:.2}", m.kidney_in_margin_cm3));
    row(&mut s, &format!("positive-margin risk (α = {alpha})"), &|m| format!("{:.4}", m.risk));
    row(&mut s, "  one-sided 95 % upper bound", &|m| format!("{:.4}", m.risk_upper_95));
    row(&mut s, "final-shell Mahalanobis distance, mean", &|m| format!("{:.2}", m.shell_mahalanobis_mean));
    row(&mut s, "final-shell Mahalanobis distance, std", &|m| format!("{:.2}", m.shell_mahalanobis_std));
    row(&mut s, "thickness min / mean / max (mm)", &|m| format!("{:.1}/{:.1}/{:.1}", m.thickness_min_mm, m.thickness_mean_mm, m.thickness_max_mm));
    row(&mut s, "growth iterations", &|m| m.iterations.to_string());
    row(&mut s, "growth time (s)", &|m| format!("{:.2}", m.growth_seconds));
    s
}

/// The output grid: the working grid's lattice extended to cover the kidney (when that stays
/// below 40 M voxels), so Slicer shows the margin with its kidney.
pub fn output_grid(case: &Case, roi: &Roi) -> Geometry {
    let h = roi.spacing_mm;
    let o = roi.geometry.origin();
    let Some((klo, khi)) = world_bbox(&case.kidney) else { return roi.geometry.clone() };
    let rc = roi.geometry.corner_points();
    let (rlo, rhi) = (rc[0], rc[7]);
    let mut lo = [0.0; 3];
    let mut hi = [0.0; 3];
    for a in 0..3 {
        // Snap to the working lattice.
        let l = klo[a].min(rlo[a]);
        let u = khi[a].max(rhi[a]);
        lo[a] = o[a] - ((o[a] - l) / h).ceil() * h;
        hi[a] = u;
    }
    match grid_covering(Point3::from(lo), Point3::from(hi), h) {
        Ok(g) if g.len() <= 40_000_000 => g,
        _ => roi.geometry.clone(),
    }
}

/// Paste a mask from the working grid into the (lattice-aligned) output grid.
fn paste(roi: &Roi, data: &[u8], out: &Geometry) -> Vec<u8> {
    let mut v = vec![0u8; out.len()];
    let off = out.index_of(&roi.geometry.origin());
    let off = [off[0].round() as i64, off[1].round() as i64, off[2].round() as i64];
    let d = roi.geometry.dims;
    for k in 0..d[2] {
        for j in 0..d[1] {
            for i in 0..d[0] {
                let val = data[roi.geometry.linear(i, j, k)];
                if val == 0 {
                    continue;
                }
                let (a, b, c) = (i as i64 + off[0], j as i64 + off[1], k as i64 + off[2]);
                if a >= 0 && b >= 0 && c >= 0 && (a as usize) < out.dims[0] && (b as usize) < out.dims[1] && (c as usize) < out.dims[2] {
                    v[out.linear(a as usize, b as usize, c as usize)] = val;
                }
            }
        }
    }
    v
}

/// Volumes on the output grid: kidney, tumor, and each margin.
pub struct OutputVolumes {
    pub geometry: Geometry,
    pub kidney: Vec<u8>,
    pub tumor: Vec<u8>,
    /// The partial-volume band (all zero without the correction): part of every displayed
    /// margin, and tumor for the risk.
    pub band: Vec<u8>,
    pub margins: Vec<(Method, Vec<u8>)>,
    /// The structures at risk as scored (every output voxel their voxels overlap), by name.
    pub structures: Vec<(String, Vec<u8>)>,
    /// Where a margin that exceeds a structure's tolerance meets it, by segment name.
    pub conflicts: Vec<(String, Vec<u8>)>,
}

/// The segment of `margin.seg.nrrd` that holds the partial-volume band, when there is one: the
/// voxels the risk treats as possibly tumor (the segmented tumor grown by half its own voxel),
/// part of every margin shown. `check` scores a margin with it as tumor, as the plan did.
pub const BAND_SEGMENT: &str = "partial-volume band";

pub fn output_volumes(case: &Case, plan: &PlanResult) -> OutputVolumes {
    let g = output_grid(case, &plan.roi);
    let kidney = resample_nearest(&case.kidney, &g).data;
    let tumor = paste(&plan.roi, &plan.roi.segmented_tumor, &g);
    let kidney = kidney.iter().zip(&tumor).map(|(&k, &t)| k & (t ^ 1)).collect();
    let band: Vec<u8> = plan.roi.partial_volume_band().map(u8::from).collect();
    let band = paste(&plan.roi, &band, &g);
    let margins = plan.margins.iter().map(|m| (m.method, paste(&plan.roi, &displayed::margin_voxels(&plan.roi, &m.margin), &g))).collect();
    let structures = case.structures.iter().map(|st| (st.name.clone(), crate::volume::resample::resample_covering(&st.mask, &g).data)).collect();
    let conflicts = plan
        .structures
        .iter()
        .filter(|r| r.conflict() && !r.hits.voxel_hits.is_empty())
        .map(|r| {
            let mut on_roi = vec![0u8; plan.roi.geometry.len()];
            for &(v, _) in &r.hits.voxel_hits {
                on_roi[v as usize] = 1;
            }
            (conflict_segment_name(&r.name, r.method), paste(&plan.roi, &on_roi, &g))
        })
        .collect();
    OutputVolumes { geometry: g, kidney, tumor, band, margins, structures, conflicts }
}

pub fn write_iterations_csv(path: &Path, margins: &[GrowResult]) -> std::result::Result<(), OutputError> {
    let mut s = String::from("method,iteration,shell_voxels,margin_voxels,moved,risk,risk_upper\n");
    for m in margins {
        for l in &m.log {
            s.push_str(&format!("{},{},{},{},{},{},{}\n", m.method, l.iteration, l.shell_voxels, l.margin_voxels, l.moved, l.risk, l.risk_upper));
        }
    }
    std::fs::write(path, s).map_err(|e| OutputError::io(path, e))
}

fn margin_segment_name(m: Method) -> &'static str {
    match m {
        Method::Variable => "margin",
        Method::Uniform => "uniform margin",
    }
}

/// Write every output of a planning run into `dir` (a temporary directory that the caller
/// commits). Returns the metrics and the file names written.
pub fn write_run(dir: &OutputDir, case: &Case, plan: &PlanResult, config: &Config, command: &str) -> Result<RunOutputs> {
    let mut files = Vec::new();
    let vols = output_volumes(case, plan);
    // Segmentation for Slicer.
    let colours = [[0.85, 0.55, 0.45], [0.9, 0.15, 0.15], [0.2, 0.8, 0.3], [0.25, 0.45, 0.95]];
    let mut segs = vec![SegmentOut { name: "tumor", color: colours[1], mask: &vols.tumor }];
    for (m, data) in &vols.margins {
        segs.push(SegmentOut { name: margin_segment_name(*m), color: if *m == Method::Variable { colours[2] } else { colours[3] }, mask: data });
    }
    segs.push(SegmentOut { name: "kidney", color: colours[0], mask: &vols.kidney });
    if vols.band.iter().any(|&b| b != 0) {
        segs.push(SegmentOut { name: BAND_SEGMENT, color: [0.95, 0.6, 0.1], mask: &vols.band });
    }
    // The structures as scored, and where a margin that exceeds a structure's tolerance
    // meets it.
    for (name, mask) in &vols.structures {
        segs.push(SegmentOut { name, color: [0.95, 0.85, 0.25], mask });
    }
    for (name, mask) in &vols.conflicts {
        segs.push(SegmentOut { name, color: [0.75, 0.1, 0.85], mask });
    }
    write_seg_nrrd(&dir.path("margin.seg.nrrd"), &vols.geometry, &segs)?;
    files.push("margin.seg.nrrd".into());
    // Labelmap: 1 kidney, 2 tumor, 3 margin (the first method grown).
    let mut labels: Vec<u8> = vols.kidney.clone();
    if let Some((_, m)) = vols.margins.first() {
        for (l, &v) in labels.iter_mut().zip(m) {
            if v != 0 {
                *l = 3;
            }
        }
    }
    for (l, &t) in labels.iter_mut().zip(&vols.tumor) {
        if t != 0 {
            *l = 2;
        }
    }
    nifti_io::write_labelmap(&dir.path("margin.nii.gz"), &vols.geometry, &labels)?;
    files.push("margin.nii.gz".into());
    // Meshes.
    let Surfaces { tumor: tumor_mesh, tumor_target, margins: surfaces } = displayed::surfaces(plan, config)?;
    mesh_io::write_stl(&dir.path("tumor.stl"), &tumor_mesh)?;
    files.push("tumor.stl".into());
    let mut all_metrics = Vec::new();
    let mut kept_surfaces = Vec::new();
    for (r, surf) in plan.margins.iter().zip(surfaces) {
        let m = metrics(&plan.roi, r, &surf);
        let (stl, ply) = match r.method {
            Method::Variable => ("margin.stl", "margin.ply"),
            Method::Uniform => ("margin_uniform.stl", "margin_uniform.ply"),
        };
        mesh_io::write_stl(&dir.path(stl), &surf.mesh)?;
        mesh_io::write_ply(&dir.path(ply), &surf.mesh, &[("thickness_mm", &surf.thickness_mm), ("point_risk", &surf.point_risk)])?;
        files.push(stl.into());
        files.push(ply.into());
        all_metrics.push(m);
        kept_surfaces.push((r.method, surf));
    }
    plan.ensemble.write_csv(&dir.path("ensemble.csv"))?;
    files.push("ensemble.csv".into());
    write_iterations_csv(&dir.path("iterations.csv"), &plan.margins)?;
    files.push("iterations.csv".into());
    crate::registration::io::write_transform(&dir.path("registration.json"), &plan.nominal.image_from_robot, "image_from_robot")?;
    files.push("registration.json".into());
    // Figures.
    let centre = case.tumor_centre();
    let tumor_radius = plan.roi.boundary_points.iter().map(|p| (p - centre).norm()).fold(0.0, f64::max);
    figures::slices_png(&dir.path("slices.png"), &vols, &centre, tumor_radius)?;
    files.push("slices.png".into());
    figures::risk_png(&dir.path("risk.png"), &plan.margins, config.margin.alpha)?;
    files.push("risk.png".into());
    let maps: Vec<(Method, ThicknessMap)> = kept_surfaces.iter().map(|(m, s)| (*m, ThicknessMap::new(&s.mesh, &tumor_target, &centre))).collect();
    figures::thickness_png(&dir.path("thickness.png"), &maps)?;
    files.push("thickness.png".into());
    if !plan.guidance.gain_mm2.is_empty() {
        figures::guidance_png(&dir.path("guidance.png"), &case.surface, &plan.guidance, &centre)?;
        files.push("guidance.png".into());
    }
    files.push("report.json".into());
    files.push("report.html".into());
    let structures = structure_metrics(&plan.roi, &plan.structures);
    let report = Report {
        tool: "safemargin",
        version: env!("CARGO_PKG_VERSION"),
        command: command.to_string(),
        seed: config.seed,
        config,
        case: &case.source,
        grid: GridInfo {
            spacing_mm: plan.roi.spacing_mm,
            dims: plan.roi.geometry.dims,
            origin_lps_mm: plan.roi.geometry.origin().coords.into(),
            tumor_volume_cm3: plan.roi.segmented_tumor.iter().filter(|&&t| t != 0).count() as f64 * plan.roi.voxel_volume_mm3() / 1000.0,
            partial_volume_band_cm3: plan.roi.partial_volume_band().filter(|&b| b).count() as f64 * plan.roi.voxel_volume_mm3() / 1000.0,
            output_dims: vols.geometry.dims,
        },
        registration: &plan.registration,
        timings: &plan.timings,
        margins: &all_metrics,
        structures: &structures,
        notes: {
            let mut n = notes(&plan.registration, config);
            n.extend(comparison_note(&plan.roi, &plan.margins));
            n.extend(partial_volume_note(case, plan));
            n.extend(structure_notes(&structures, config.margin.alpha));
            n
        },
        files: files.clone(),
    };
    let json = serde_json::to_string_pretty(&report).map_err(|e| OutputError::Other { path: dir.path("report.json"), msg: e.to_string() })?;
    std::fs::write(dir.path("report.json"), json).map_err(|e| OutputError::io(dir.path("report.json"), e))?;
    let (slices, risk, thickness, guidance) = (dir.path("slices.png"), dir.path("risk.png"), dir.path("thickness.png"), dir.path("guidance.png"));
    let calibration = match &config.report.calibration {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| OutputError::io(p.clone(), e))?;
            Some(serde_json::from_str::<crate::validate::ValidateReport>(&text).map_err(|e| OutputError::Other { path: p.clone(), msg: format!("not a `safemargin validate` summary (validate.json): {e}") })?)
        }
        None => None,
    };
    html::write(
        &dir.path("report.html"),
        &html::PageInputs {
            command,
            case: &case.source,
            config,
            plan,
            metrics: &all_metrics,
            structures: &structures,
            notes: &report.notes,
            tumor_volume_cm3: report.grid.tumor_volume_cm3,
            figures: vec![
                (&slices, "Axial, coronal and sagittal slices through the tumor: kidney grey, tumor red, variable margin green, uniform margin blue; structures at risk yellow, where a margin exceeding a structure's tolerance meets it magenta."),
                (&risk, "Overall positive-margin risk against the growth iteration, with the tolerance α."),
                (&thickness, "Thickness of each margin around the tumor, by direction from the tumor centre."),
            ]
            .into_iter()
            .map(|(p, c)| (p.as_path(), c))
            .chain(guidance.exists().then_some((guidance.as_path(), "Where to swab next: the kidney surface from the swabbed side and from the far side, each point coloured by how much one more swab point there would lower the registration error at the tumor (point-to-plane information of the swab; the largest gains are where the swab leaves the pose free).")))
            .collect(),
            calibration: calibration.as_ref(),
        },
    )?;
    let notes = report.notes.clone();
    drop(report);
    Ok(RunOutputs { metrics: all_metrics, structures, notes, files })
}

/// What [`write_run`] reports back: the margins' and the structures' metrics, the notes, the
/// files written.
pub struct RunOutputs {
    pub metrics: Vec<MarginMetrics>,
    pub structures: Vec<StructureMetrics>,
    pub notes: Vec<String>,
    pub files: Vec<String>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::ensemble::GridCalibration;

    /// The comparison note: only with both margins, only when the variable one takes more
    /// tissue, with both volumes as displayed.
    #[test]
    fn the_comparison_note_says_when_the_variable_margin_takes_more_tissue() {
        let g = crate::volume::Geometry::axis_aligned([10, 10, 10], Point3::origin(), 0.5).unwrap();
        let roi = Roi::from_grid(g.clone(), (0..g.len()).map(|i| (i == 555) as u8).collect(), vec![1; g.len()], 2.0);
        let grown = |method, voxels: usize| GrowResult {
            method,
            margin: (0..g.len()).map(|i| (i < voxels) as u8).collect(),
            shell: Vec::new(),
            log: Vec::new(),
            hits: 0,
            n_members: 2000,
            risk: 0.0,
            risk_upper: 0.0015,
            shell_mahalanobis: Vec::new(),
            seconds: 0.0,
        };
        let (v, u) = (grown(Method::Variable, 400), grown(Method::Uniform, 100));
        let n = comparison_note(&roi, &[v, u]).expect("variable 4x the uniform margin: a note");
        assert!(n.contains("0.05 cm³ against the uniform one's 0.01 cm³ (4.0×)"), "{n}");
        assert_eq!(comparison_note(&roi, &[grown(Method::Variable, 100), grown(Method::Uniform, 400)]), None);
        assert_eq!(comparison_note(&roi, &[grown(Method::Variable, 100), grown(Method::Uniform, 100)]), None);
        assert_eq!(comparison_note(&roi, &[grown(Method::Variable, 400)]), None, "one margin: nothing to compare");
    }

    fn summary(grid_calibration: Option<GridCalibration>) -> RegistrationSummary {
        RegistrationSummary {
            metric: crate::registration::IcpMetric::PointToPlane,
            target_points: 1000,
            swab_points: 553,
            nominal_rmse_mm: 1.0,
            nominal_iterations: 5,
            nominal_converged: true,
            starts_tried: 13,
            best_start: 0,
            minima: Vec::new(),
            members: 2000,
            members_converged: 2000,
            wrong_fits: 0,
            wrong_fits_excluded: false,
            member_rmse_median_mm: 1.4,
            r2_error_on_perturbation: 0.0,
            error_rms_at_tumor_mm: 0.3,
            true_error_at_tumor_mm: None,
            grid_calibration,
            noise: Config::default().ensemble.noise(1.0, 553),
            model_check: None,
            surface_offset: None,
            tool_offset: None,
            tool_axis_spread_deg: None,
        }
    }

    #[test]
    fn a_configured_sigma_far_from_the_estimate_is_reported() {
        let mut c = Config::default();
        let mut reg = summary(None);
        // σ from the residuals, nothing configured: no note.
        assert!(!notes(&reg, &c).iter().any(|n| n.contains("swab noise")));
        // Configured 0.5 mm, the residuals say 1.005 mm: the estimate is used, and said so.
        c.ensemble.noise_sd_mm = crate::config::NoiseSd::Mm(0.5);
        reg.noise = c.ensemble.noise(1.0, 553);
        let n = notes(&reg, &c).join("\n");
        assert!(n.contains("σ = 0.5 mm") && n.contains("1.01 mm") && n.contains("101 %") && n.contains("the estimate"), "{n}");
        // Used as given: the note says the risk is understated.
        c.ensemble.noise_sd_from_residuals = false;
        reg.noise = c.ensemble.noise(1.0, 553);
        assert_eq!(reg.noise.used_mm, 0.5);
        assert!(notes(&reg, &c).join("\n").contains("understated"));
        // Within 25 %: no note.
        c.ensemble.noise_sd_mm = crate::config::NoiseSd::Mm(0.9);
        reg.noise = c.ensemble.noise(1.0, 553);
        assert!(!notes(&reg, &c).iter().any(|n| n.contains("swab noise")));
    }

    /// The tool's orientations: a swab whose tool axis hardly turned says that a tool-tip
    /// offset cannot be told from a translation, naming the prior; one that turned does not;
    /// a flagged model check comes first, with its words.
    #[test]
    fn notes_say_when_the_tool_axis_cannot_show_an_offset_and_lead_with_an_inconsistent_swab() {
        let config = Config::default();
        let mut reg = summary(None);
        reg.tool_axis_spread_deg = Some(4.0);
        let n = notes(&reg, &config).join("\n");
        assert!(n.contains("within 4.0°") && n.contains("cannot be told from a translation") && n.contains("tool_offset_sd_mm"), "{n}");
        reg.tool_axis_spread_deg = Some(25.0);
        let n = notes(&reg, &config).join("\n");
        assert!(n.contains("turned through 25.0°") && !n.contains("cannot be told"), "{n}");
        // The tool-tip offset: estimated, not constrained, or without orientations, each said.
        for (o, says) in [
            (crate::pipeline::ToolOffset { estimate_mm: 0.93, sd_mm: 0.21, prior_sd_mm: 1.0, constrained: true, orientations: true }, "+0.93 ± 0.21 mm"),
            (crate::pipeline::ToolOffset { estimate_mm: 0.1, sd_mm: 0.8, prior_sd_mm: 1.0, constrained: false, orientations: true }, "the prior stands"),
            (crate::pipeline::ToolOffset { estimate_mm: 0.0, sd_mm: 1.0, prior_sd_mm: 1.0, constrained: false, orientations: false }, "no tool orientations"),
        ] {
            reg.tool_offset = Some(o);
            let n = notes(&reg, &config).join("\n");
            assert!(n.contains(says), "{says}: {n}");
        }
        reg.tool_offset = None;
        reg.model_check = Some(crate::registration::check::ModelCheck {
            consistent: false,
            p_value: 0.01,
            level: 0.01,
            simulations: 99,
            noise_shape_mm: None,
            sigma_mm: 1.0,
            mean_residual_mm: 0.2,
            trend_rms_mm: 0.3,
            statistics: vec![crate::registration::check::CheckStatistic { name: "trend", value: 0.4, null_median: 0.02, p_value: 0.01 }],
        });
        let n = notes(&reg, &config);
        assert!(n[0].starts_with(crate::registration::check::NOT_A_GUARANTEE) && n[0].contains("trend"), "{n:?}");
    }

    /// The notes tell the exact ensemble, the raw grid, the calibrated grid (and warn when
    /// its calibration misses more than MAX_VARIANCE_MISSED of the exact variance, or cannot
    /// tell), and a calibration that covered every member apart.
    #[test]
    fn notes_tell_raw_from_calibrated_grid_and_warn_on_a_dependent_grid_error() {
        let mut config = Config::default();
        assert!(notes(&summary(None), &config).is_empty());
        config.registration.ensemble_grid_mm = Some(1.0);
        let cal = |members: usize, missed: f64| GridCalibration { members, rms_difference_mm: 0.07, mean_difference_mm: 0.02, exact_spread_mm: 0.29, grid_spread_mm: 0.285, variance_missed_fraction: missed };
        let raw = notes(&summary(Some(cal(0, f64::NAN))), &config).join("\n");
        assert!(raw.contains("raw 1 mm distance grid") && raw.contains("under-reports"), "{raw}");
        for (missed, warns) in [(-0.02, false), (0.049, false), (0.051, true), (f64::NAN, true)] {
            let n = notes(&summary(Some(cal(250, missed))), &config);
            assert!(n[0].contains("calibrated by 250 exact registrations") && !n[0].contains("under-reports"), "{n:?}");
            assert_eq!(n.iter().any(|x| x.contains("misses")), warns, "missed {missed}: {n:?}");
        }
        assert!(notes(&summary(Some(cal(2000, -0.01))), &config).is_empty(), "every member exact: nothing to note");
    }

    /// A UV sphere (`n` × `n`/2 cells) of `radius` around `c`, outward-facing.
    fn uv_sphere(c: Point3, radius: f64, n: usize) -> TriMesh {
        let m = n / 2;
        let mut vertices = vec![c + crate::math::Vector3::z() * radius, c - crate::math::Vector3::z() * radius];
        for j in 1..m {
            let lat = std::f64::consts::PI * (j as f64 / m as f64 - 0.5);
            for i in 0..n {
                let lon = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                vertices.push(c + crate::math::Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin()) * radius);
            }
        }
        let at = |j: usize, i: usize| (2 + (j - 1) * n + i % n) as u32;
        let mut triangles = Vec::new();
        for i in 0..n {
            triangles.push([1, at(1, i + 1), at(1, i)]);
            triangles.push([0, at(m - 1, i), at(m - 1, i + 1)]);
            for j in 1..m - 1 {
                triangles.push([at(j, i), at(j, i + 1), at(j + 1, i + 1)]);
                triangles.push([at(j, i), at(j + 1, i + 1), at(j + 1, i)]);
            }
        }
        TriMesh { vertices, triangles }
    }

    /// The tumor: a sphere of radius 10 mm at the origin, its closest point in closed form.
    struct Ball;
    impl Target for Ball {
        fn closest(&self, p: &Point3) -> (Point3, crate::math::Vector3) {
            let n = p.coords.normalize();
            (Point3::from(n * 10.0), n)
        }
        fn size(&self) -> usize {
            1
        }
    }

    /// Every direction gets a thickness, poles included, and the directions are the ones the
    /// axes say: a 12 mm margin sphere shifted 1 mm along +y around a 10 mm tumor is 3 mm thick
    /// at longitude +90°, 1 mm at −90° and √(12² − 1) − 10 ≈ 1.96 mm towards either pole.
    #[test]
    fn the_thickness_map_has_a_value_in_every_direction_at_the_right_place() {
        let surface = uv_sphere(Point3::new(0.0, 1.0, 0.0), 12.0, 240);
        let map = ThicknessMap::new(&surface, &Ball, &Point3::origin());
        assert_eq!((map.nx, map.ny, map.thickness_mm.len()), (180, 90, 180 * 90));
        assert!(map.thickness_mm.iter().all(|t| t.is_finite()), "a direction without a thickness");
        let at = |lon: f64, lat: f64| {
            let i = ((lon + 180.0) / map.cell_deg) as usize;
            let j = ((lat + 90.0) / map.cell_deg) as usize;
            map.thickness_mm[i.min(map.nx - 1) + map.nx * j.min(map.ny - 1)]
        };
        // The thickness along direction u of the shifted sphere: the ray's exit at distance
        // s = (u·o) + √((u·o)² − |o|² + R²) from the origin, minus the tumor radius.
        let closed_form = |lon: f64, lat: f64| {
            let (lon, lat) = ((lon + 1.0f64).to_radians(), (lat + 1.0f64).to_radians());
            let uo = lat.cos() * lon.sin();
            uo + (uo * uo - 1.0 + 144.0).sqrt() - 10.0
        };
        for (lon, lat) in [(90.0, 0.0), (-90.0, 0.0), (0.0, 0.0), (180.0, 0.0), (30.0, 88.0), (-150.0, -88.0), (60.0, 44.0)] {
            let (got, want) = (at(lon, lat), closed_form(lon.min(178.0), lat));
            assert!((got - want).abs() < 0.02, "lon {lon} lat {lat}: {got} vs {want}");
        }
        assert!(at(90.0, 0.0) > 2.9 && at(-90.0, 0.0) < 1.1);
        // No surface: no thickness, and no panic.
        let empty = ThicknessMap::new(&TriMesh::default(), &Ball, &Point3::origin());
        assert!(empty.thickness_mm.iter().all(|t| t.is_nan()));
    }
}

/// One preview of a growing swab, as `safemargin preview` reports it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PreviewStep {
    pub swab_points: usize,
    /// A margin was grown (else: the swab does not pin the pose down near the tumor yet).
    pub margin: bool,
    /// The ensemble's RMS error at the tumor centre (mm; NaN → null without a margin).
    pub error_rms_at_tumor_mm: Option<f64>,
    /// The linearised one, from the swab's information (the guidance map's; NaN → null when
    /// the registration refused the swab).
    pub predicted_error_rms_mm: f64,
    /// Without a margin: the error that stopped it (the linearised one, or the ensemble's when
    /// that passed).
    pub stopped_at_error_rms_mm: Option<f64>,
    /// Why the registration refused the swab so far, when it did.
    pub refused: Option<String>,
    pub overall_risk_upper: Option<f64>,
    pub margin_volume_cm3: Option<f64>,
    pub compute_s: f64,
}
