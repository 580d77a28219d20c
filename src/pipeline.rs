//! The planning session: one entry point per stage, reading like the paper.
//!
//! ```text
//! Case (segmentation → kidney, tumor, organ surface)
//!   └─ Plan::run
//!        ├─ register        II-A  multi-start ICP of the swab around the guess
//!        ├─ ensemble        II-B  Nr perturbed, re-noised registrations → E_i
//!        ├─ roi             isotropic working grid, distance fields
//!        └─ grow (×method)  II-C overall risk, II-D point risk, II-E growth
//! ```

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::config::{Config, Methods, NoiseEstimate};
use crate::error::{MarginError, Result, VolumeError};
use crate::margin::grow::{grow_with, GrowCache, GrowResult, Method};
use crate::margin::structure::{structure_hits, StructureHits};
use crate::margin::{RiskModel, Roi};
use crate::math::{Iso3, Point3, Vector3};
use crate::mesh::{extract_surface, TriMesh};
use crate::phantom::{PhantomCase, TumorPlacement};
use crate::registration::target::{downsample_vertices, MeshTarget, PointTarget, Target};
use crate::registration::ensemble::{EnsembleOptions, GridCalibration};
use crate::registration::check::ModelCheck;
use crate::registration::{ensemble, Ensemble, IcpMetric, Nominal};
use crate::volume::seg::{SegmentSelector, Segmentation};
use crate::volume::{Geometry, Mask};

/// Progress reporting hooks (the CLI shows bars; the library default is silent), and the
/// caller's way to stop a computation: [`Plan::run`] asks [`Progress::cancelled`] after every
/// ensemble member batch, every growth iteration and between its stages (no step between two
/// questions takes more than a fraction of a second on the default case), and returns an
/// error for which [`crate::Error::is_cancelled`] holds.
pub trait Progress: Sync {
    fn phase(&self, _name: &str, _total: u64) {}
    fn tick(&self) {}
    fn growth(&self, _method: Method, _risk: f64) {}
    fn done(&self) {}
    /// Whether the caller wants the computation stopped.
    fn cancelled(&self) -> bool {
        false
    }
}

/// `Err(Cancelled)` once the caller asked to stop.
pub fn check_cancelled(progress: &dyn Progress) -> Result<()> {
    if progress.cancelled() {
        return Err(crate::Error::Cancelled);
    }
    Ok(())
}

fn go_on(progress: &dyn Progress) -> ControlFlow<()> {
    if progress.cancelled() {
        ControlFlow::Break(())
    } else {
        ControlFlow::Continue(())
    }
}

impl Progress for () {}

/// Where a case came from (recorded in the report).
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CaseSource {
    Phantom { seed: u64, placement: TumorPlacement },
    Files { segmentation: PathBuf, kidney_segment: String, tumor_file: PathBuf, tumor_segment: String, surface_stl: Option<PathBuf> },
}

/// The preoperative plan: kidney and tumor masks (cropped around the organ) and the organ
/// surface in image mm.
#[derive(Debug, Clone)]
pub struct Case {
    pub source: CaseSource,
    /// Geometry of the input segmentation (outputs are in its physical space).
    pub source_geometry: Geometry,
    pub kidney: Mask,
    pub tumor: Mask,
    /// The tumor at the resolution it was segmented at (its own file's grid, cropped to it):
    /// the working grid's tumor and its partial-volume extent come from this.
    pub tumor_source: Mask,
    /// Kidney ∪ tumor surface: what the swab touches.
    pub surface: TriMesh,
    /// The structures the cut must not enter, scored under every margin
    /// ([`crate::margin::structure`]): the built-in phantom's collecting system, or what the
    /// configuration names ([`Case::set_structures`]).
    pub structures: Vec<Structure>,
}

/// A structure at risk: its name, the accepted probability of entering it, and its mask (on
/// the grid it was segmented on).
#[derive(Debug, Clone)]
pub struct Structure {
    pub name: String,
    pub tolerance: f64,
    pub mask: Mask,
}

/// The built-in phantom's structure at risk.
pub const COLLECTING_SYSTEM: &str = "collecting system";

/// A tumor touching the image edge could need margin outside the image.
pub fn check_tumor_not_at_edge(tumor: &Mask) -> std::result::Result<(), MarginError> {
    if let Some((lo, hi)) = tumor.bbox() {
        for a in 0..3 {
            let axis = ['i', 'j', 'k'][a];
            if lo[a] == 0 {
                return Err(MarginError::TumorAtEdge { axis, index: 0 });
            }
            if hi[a] == tumor.geometry.dims[a] {
                return Err(MarginError::TumorAtEdge { axis, index: hi[a] - 1 });
            }
        }
    }
    Ok(())
}

/// A mask cropped to its set voxels plus one voxel on every side (where the grid allows).
fn crop_to_set(mask: &Mask) -> std::result::Result<Mask, VolumeError> {
    let (lo, hi) = mask.bbox().ok_or_else(|| VolumeError::Geometry("tumor is empty".into()))?;
    let lo = lo.map(|v| v.saturating_sub(1));
    let hi = [0, 1, 2].map(|a| (hi[a] + 1).min(mask.geometry.dims[a]));
    mask.crop(lo, hi)
}

/// Crop two masks on one grid to the bounding box of their union plus `pad_mm`.
fn crop_pair(kidney: &Mask, tumor: &Mask, pad_mm: f64) -> std::result::Result<(Mask, Mask), VolumeError> {
    let organ = Mask { geometry: kidney.geometry.clone(), data: kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| k | t).collect() };
    let (lo, hi) = organ.bbox().ok_or_else(|| VolumeError::Geometry("kidney and tumor are empty".into()))?;
    let sp = kidney.geometry.spacing_mm();
    let mut l = [0; 3];
    let mut h = [0; 3];
    for a in 0..3 {
        let p = (pad_mm / sp[a]).ceil() as usize;
        l[a] = lo[a].saturating_sub(p);
        h[a] = (hi[a] + p).min(kidney.geometry.dims[a]);
    }
    Ok((kidney.crop(l, h)?, tumor.crop(l, h)?))
}

impl Case {
    /// The built-in default: a procedural kidney phantom with a tumor.
    pub fn phantom(placement: &TumorPlacement, seed: u64, smoothing: usize) -> Result<Self> {
        let PhantomCase { kidney, tumor, collecting_system, .. } = crate::phantom::procedural_kidney(placement, seed)?;
        check_tumor_not_at_edge(&tumor)?;
        let source_geometry = kidney.geometry.clone();
        let mut case = Self::assemble(CaseSource::Phantom { seed, placement: *placement }, source_geometry, kidney, tumor, None, None, smoothing)?;
        if collecting_system.count() > 0 {
            let mask = crop_to_set(&collecting_system)?;
            case.structures.push(Structure { name: COLLECTING_SYSTEM.into(), tolerance: crate::config::DEFAULT_STRUCTURE_TOLERANCE, mask });
        }
        Ok(case)
    }

    /// Score the structures `specs` names instead of the case's own (none: keep those). A
    /// structure is the segment of its `file`, else of `segmentation` (the case's own), else
    /// (the built-in phantom) one of the case's structures by name.
    pub fn set_structures(&mut self, specs: &[crate::config::StructureSpec], segmentation: Option<&Path>) -> Result<()> {
        if specs.is_empty() {
            return Ok(());
        }
        let mut out = Vec::with_capacity(specs.len());
        for spec in specs {
            let mask = match spec.file.as_deref().or(segmentation) {
                Some(path) => {
                    let m = Segmentation::load(path)?.mask(&SegmentSelector::parse(&spec.segment))?;
                    if m.count() == 0 {
                        return Err(VolumeError::EmptySegment { path: path.to_path_buf(), what: format!("structure '{}'", spec.segment), label: 0 }.into());
                    }
                    crop_to_set(&m)?
                }
                None => match self.structures.iter().find(|s| s.name.eq_ignore_ascii_case(spec.segment.trim())) {
                    Some(s) => s.mask.clone(),
                    None => {
                        let have: Vec<&str> = self.structures.iter().map(|s| s.name.as_str()).collect();
                        return Err(VolumeError::Geometry(format!("no structure '{}' in this case (it has: {}); give its segmentation as the structure's file", spec.segment, if have.is_empty() { "none".to_string() } else { have.join(", ") })).into());
                    }
                },
            };
            out.push(Structure { name: spec.segment.trim().to_string(), tolerance: spec.tolerance, mask });
        }
        self.structures = out;
        Ok(())
    }

    /// From files: kidney (and tumor) segments of a segmentation, the tumor optionally from a
    /// second file, the organ surface optionally from an STL (image LPS mm).
    pub fn from_files(
        segmentation: &Path,
        kidney_segment: &SegmentSelector,
        tumor_file: Option<&Path>,
        tumor_segment: &SegmentSelector,
        surface_stl: Option<&Path>,
        smoothing: usize,
    ) -> Result<Self> {
        let seg = Segmentation::load(segmentation)?;
        let kidney = seg.mask(kidney_segment)?;
        let (tumor, tumor_source) = match tumor_file {
            None => {
                let t = seg.mask(tumor_segment)?;
                (t.clone(), t)
            }
            Some(p) => {
                let tseg = Segmentation::load(p)?;
                let t = tseg.mask(tumor_segment)?;
                check_tumor_not_at_edge(&t)?;
                if t.geometry == kidney.geometry {
                    (t.clone(), t)
                } else {
                    (crate::volume::resample::resample_covering(&t, &kidney.geometry), t)
                }
            }
        };
        if tumor.count() == 0 {
            return Err(VolumeError::EmptySegment { path: tumor_file.unwrap_or(segmentation).to_path_buf(), what: "tumor (inside the kidney image)".into(), label: 0 }.into());
        }
        check_tumor_not_at_edge(&tumor)?;
        let source_geometry = kidney.geometry.clone();
        let (kidney, tumor) = crop_pair(&kidney, &tumor, 10.0)?;
        drop(seg);
        let surface = match surface_stl {
            Some(p) => Some(crate::mesh::io::read_stl(p)?),
            None => None,
        };
        let source = CaseSource::Files {
            segmentation: segmentation.to_path_buf(),
            kidney_segment: kidney_segment.to_string(),
            tumor_file: tumor_file.unwrap_or(segmentation).to_path_buf(),
            tumor_segment: tumor_segment.to_string(),
            surface_stl: surface_stl.map(Path::to_path_buf),
        };
        let tumor_source = crop_to_set(&tumor_source)?;
        Self::assemble(source, source_geometry, kidney, tumor, Some(tumor_source), surface, smoothing)
    }

    /// From kidney and tumor masks already on one grid (e.g. a tumor implanted in memory).
    pub fn from_masks(source: CaseSource, kidney: Mask, tumor: Mask, smoothing: usize) -> Result<Self> {
        check_tumor_not_at_edge(&tumor)?;
        let source_geometry = kidney.geometry.clone();
        let (kidney, tumor) = crop_pair(&kidney, &tumor, 10.0)?;
        Self::assemble(source, source_geometry, kidney, tumor, None, None, smoothing)
    }

    /// `tumor_source`: the tumor at its own resolution (`None`: `tumor`, the kidney grid's).
    fn assemble(source: CaseSource, source_geometry: Geometry, kidney: Mask, tumor: Mask, tumor_source: Option<Mask>, surface: Option<TriMesh>, smoothing: usize) -> Result<Self> {
        let tumor_source = match tumor_source {
            Some(t) => t,
            None => crop_to_set(&tumor)?,
        };
        let surface = match surface {
            Some(s) => s,
            None => {
                let organ = Mask { geometry: kidney.geometry.clone(), data: kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| k | t).collect() };
                extract_surface(&organ, smoothing)
            }
        };
        if surface.is_empty() {
            return Err(VolumeError::Geometry("kidney surface is empty".into()).into());
        }
        Ok(Self { source, source_geometry, kidney, tumor, tumor_source, surface, structures: Vec::new() })
    }

    /// The working grid around the tumor ([`Roi::covering`]): the tumor from its own
    /// segmentation, grown by its partial-volume extent as configured.
    pub fn roi(&self, grid: &crate::config::GridConfig) -> std::result::Result<Roi, VolumeError> {
        Roi::covering(&self.tumor_source, Some(&self.kidney), grid.spacing_mm, grid.roi_padding_mm, grid.tumor_grow_voxels())
    }

    pub fn tumor_centre(&self) -> Point3 {
        self.tumor.centroid().unwrap_or_else(Point3::origin)
    }

    /// The tumor centre, then the tumor voxels farthest along −x, +x, −y, +y, −z and +z
    /// (where a registration's rotation moves the tumor most); just the centre for an empty
    /// tumor.
    pub fn tumor_probe_points(&self) -> Vec<Point3> {
        let mut out = vec![self.tumor_centre()];
        let mut ext: [Option<Point3>; 6] = [None; 6];
        for (idx, _) in self.tumor.data.iter().enumerate().filter(|(_, &v)| v != 0) {
            let p = self.tumor.geometry.world_of(idx);
            for a in 0..3 {
                if ext[2 * a].is_none_or(|q| p[a] < q[a]) {
                    ext[2 * a] = Some(p);
                }
                if ext[2 * a + 1].is_none_or(|q| p[a] > q[a]) {
                    ext[2 * a + 1] = Some(p);
                }
            }
        }
        out.extend(ext.into_iter().flatten());
        out
    }
}

/// Wall time per phase (s).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timings {
    pub target_s: f64,
    /// The global pose search (part of the nominal registration's time below).
    pub global_search_s: f64,
    pub nominal_registration_s: f64,
    /// The model check (its white-noise simulations).
    pub model_check_s: f64,
    pub ensemble_s: f64,
    pub distance_fields_s: f64,
    pub growth_s: Vec<(Method, f64)>,
    /// The structures' risks under every margin.
    pub structures_s: f64,
    /// The swab guidance map over the kidney surface.
    pub guidance_s: f64,
}

/// What plans of one case and one configuration (up to the ensemble's size, α, the methods
/// and the seed) share, made by the first plan that needs it and reused by the next: the
/// registration target, the working grid (ROI and its distance fields), and the ensemble's
/// distance grid, rebuilt when a swab's reach leaves it. The node's live previews keep one:
/// they re-plan a growing swab every hundred points or so.
#[derive(Default)]
pub struct RunCache {
    target: std::sync::OnceLock<(Box<dyn Target + Send + Sync>, usize)>,
    roi: std::sync::OnceLock<Roi>,
    grid: std::sync::Mutex<Option<(f64, crate::registration::grid::GridField)>>,
}

impl RunCache {
    /// How much further (mm) than a swab's reach a kept distance grid extends, so that the
    /// next previews' grown swabs still fit in it.
    pub const GRID_ROOM_MM: f64 = 10.0;
}

/// Where an ensemble's distance grid comes from.
#[derive(Clone, Copy)]
enum GridSource<'a> {
    /// Made for this swab's reach.
    Own,
    /// A run cache's, rebuilt when the swab's reach leaves it.
    Cache(&'a RunCache),
    /// Made already, when it covers the swab's reach (else made for this swab).
    Shared(&'a crate::registration::grid::GridField),
}

/// Registration quality, as reported.
#[derive(Debug, Clone, Serialize)]
pub struct RegistrationSummary {
    pub metric: IcpMetric,
    pub target_points: usize,
    pub swab_points: usize,
    pub nominal_rmse_mm: f64,
    pub nominal_iterations: usize,
    pub nominal_converged: bool,
    pub starts_tried: usize,
    pub best_start: usize,
    /// The distinct minima the starts reached, best first (the nominal registration), each
    /// with its distance from the best at the tumor and its flip probability.
    pub minima: Vec<crate::registration::Minimum>,
    pub members: usize,
    pub members_converged: usize,
    pub wrong_fits: usize,
    pub wrong_fits_excluded: bool,
    pub member_rmse_median_mm: f64,
    /// R² of the error displacement at the tumor centre on the perturbation parameters.
    pub r2_error_on_perturbation: f64,
    /// RMS of |E_i c − c| at the tumor centre (mm).
    pub error_rms_at_tumor_mm: f64,
    /// When the ground truth is known: |E_true c − c| of the nominal registration.
    pub true_error_at_tumor_mm: Option<f64>,
    /// When the ensemble used the distance grid: its calibration, at the tumor centre (0
    /// members: the raw grid).
    pub grid_calibration: Option<GridCalibration>,
    /// The measurement noise σ: estimated, configured, used.
    pub noise: NoiseEstimate,
    /// The model check of the nominal registration's residuals (`None`: switched off).
    pub model_check: Option<ModelCheck>,
    /// The surface offset estimated with the pose (`registration.icp.surface_offset_prior_mm`;
    /// `None`: not estimated).
    pub surface_offset: Option<SurfaceOffset>,
    /// The tool-tip offset estimated with the pose (`registration.icp.tool_offset_prior_mm`;
    /// `None`: not asked for).
    pub tool_offset: Option<ToolOffset>,
    /// When the swab carried the tool's orientations (`qx,qy,qz,qw` in the CSV): the angle
    /// (deg) within which the tool axis stayed. Set by the caller that read them.
    pub tool_axis_spread_deg: Option<f64>,
}

/// Below this spread of the tool axis (deg) a tool-tip offset along it moves every swab point
/// nearly alike: the swab cannot tell it from a translation (sin 10° ≈ 0.17 of the offset is
/// all that differs from point to point).
pub const TOOL_AXIS_SPREAD_DEG: f64 = 10.0;

/// A surface offset estimated jointly with the nominal pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SurfaceOffset {
    /// d (mm; positive: the swab lies outside the segmented surface).
    pub estimate_mm: f64,
    /// Its posterior standard deviation (mm).
    pub sd_mm: f64,
    /// The prior's τ (mm).
    pub prior_sd_mm: f64,
    /// The swab constrains d: its posterior standard deviation is below half the prior's.
    /// Otherwise the prior stands (d is near 0 and the ensemble's members spread it as the
    /// prior allows).
    pub constrained: bool,
}

impl SurfaceOffset {
    pub fn summary(&self) -> String {
        if self.constrained {
            format!("surface offset estimated with the pose: {:+.2} ± {:.2} mm (prior σ {} mm)", self.estimate_mm, self.sd_mm, self.prior_sd_mm)
        } else {
            format!(
                "surface offset: the swab does not constrain it ({:+.2} ± {:.2} mm against the prior's σ {} mm: the patch does not tell it from a translation); the prior stands",
                self.estimate_mm, self.sd_mm, self.prior_sd_mm
            )
        }
    }
}

/// A tool-tip offset along the tool axis estimated jointly with the nominal pose
/// (`registration.icp.tool_offset_prior_mm`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ToolOffset {
    /// ℓ (mm; positive: the tip reported deeper than it touched). 0 without orientations.
    pub estimate_mm: f64,
    /// Its posterior standard deviation (mm; the prior's without orientations).
    pub sd_mm: f64,
    /// The prior's τ (mm).
    pub prior_sd_mm: f64,
    /// The swab constrains ℓ: its posterior standard deviation is below half the prior's.
    /// Otherwise the prior stands: the members draw ℓ from it.
    pub constrained: bool,
    /// The swab had tool orientations. Without them ℓ is not estimated, and every member
    /// draws a constant tool-tip offset of σ = τ per axis instead
    /// (`ensemble.error_sources.tool_offset_sd_mm` at least τ).
    pub orientations: bool,
}

impl ToolOffset {
    pub fn summary(&self) -> String {
        if !self.orientations {
            format!("tool-tip offset: the swab has no tool orientations, so it cannot be estimated; every member draws a constant offset of σ {} mm per axis instead (the prior)", self.prior_sd_mm)
        } else if self.constrained {
            format!("tool-tip offset along the tool axis estimated with the pose: {:+.2} ± {:.2} mm (prior σ {} mm)", self.estimate_mm, self.sd_mm, self.prior_sd_mm)
        } else {
            format!(
                "tool-tip offset: the swab does not constrain it ({:+.2} ± {:.2} mm against the prior's σ {} mm: the tool axis turned too little to tell it from a translation); the prior stands, the members draw it from the prior",
                self.estimate_mm, self.sd_mm, self.prior_sd_mm
            )
        }
    }
}

/// An ensemble with how it was made.
pub struct EnsembleRun {
    pub ensemble: Ensemble,
    /// With the distance grid: its calibration (0 members: the raw grid).
    pub grid_calibration: Option<GridCalibration>,
    /// How σ was settled.
    pub noise: NoiseEstimate,
}

/// A structure's risk under one margin.
#[derive(Debug, Clone)]
pub struct StructureResult {
    pub name: String,
    pub tolerance: f64,
    pub method: Method,
    pub hits: StructureHits,
}

impl StructureResult {
    /// The margin that keeps the tumor's α enters the structure more often than tolerated:
    /// the one-sided 95 % upper bound of its risk exceeds the tolerance.
    pub fn conflict(&self) -> bool {
        self.hits.upper_95() > self.tolerance
    }
}

/// Every structure of `case` under every margin of `margins` (the displayed tumor ∪ margin
/// against the structure's voxels; [`crate::margin::structure`]), with the voxels that meet a
/// structure located where its tolerance is exceeded.
pub fn structure_results(case: &Case, roi: &Roi, model: &RiskModel, margins: &[GrowResult], criterion: crate::margin::Criterion) -> Vec<StructureResult> {
    let mut out = Vec::new();
    for st in &case.structures {
        let on_roi = crate::volume::resample::resample_covering(&st.mask, &roi.geometry).data;
        for r in margins {
            let solid: Vec<u8> = roi.tumor.iter().zip(&r.margin).map(|(&t, &m)| (t != 0 || m != 0) as u8).collect();
            let mut hits = structure_hits(roi, model, &solid, &on_roi, criterion, false);
            if hits.upper_95() > st.tolerance {
                hits = structure_hits(roi, model, &solid, &on_roi, criterion, true);
            }
            out.push(StructureResult { name: st.name.clone(), tolerance: st.tolerance, method: r.method, hits });
        }
    }
    out
}

/// Everything a run produced.
pub struct PlanResult {
    pub nominal: Nominal,
    pub ensemble: Ensemble,
    pub registration: RegistrationSummary,
    pub roi: Roi,
    pub model: RiskModel,
    pub margins: Vec<GrowResult>,
    /// Every structure under every margin.
    pub structures: Vec<StructureResult>,
    /// Where to swab next: for every vertex of the case's surface, how much one more swab point
    /// there would lower the expected squared registration error at the tumor centre (mm²;
    /// [`crate::registration::guidance`]); with that error now.
    pub guidance: Guidance,
    pub timings: Timings,
}

/// The swab guidance of a run.
#[derive(Debug, Clone, Default)]
pub struct Guidance {
    /// Per vertex of the case's surface (mm²).
    pub gain_mm2: Vec<f64>,
    /// The linearised RMS registration error at the tumor centre from the swab as it is (mm).
    pub error_rms_mm: f64,
    /// The swab it was computed from, registered (image frame).
    pub swab_image: Vec<Point3>,
}

impl PlanResult {
    /// The model check said the swab is not explained by the error model.
    pub fn inconsistent(&self) -> bool {
        self.registration.model_check.as_ref().is_some_and(|c| !c.consistent)
    }
}

/// A planning problem: the case, the swab (robot frame), the guess and the checked config.
pub struct Plan {
    pub case: Case,
    pub swab_robot: Vec<Point3>,
    /// The tool axis at each swab point (robot frame, unit, from the tool into the tissue: the
    /// z axis of the tool's orientation), or empty when the swab has no orientations. With
    /// `registration.icp.tool_offset_prior_mm` a tool-tip offset along it is estimated.
    pub swab_axes: Vec<Vector3>,
    /// Initial guess of `image_from_robot`.
    pub guess: Iso3,
    pub config: Config,
    /// Ground-truth `image_from_robot`, when simulated.
    pub truth: Option<Iso3>,
}

/// Variance (mm²) added to every axis of Σ(p) so that a degenerate ensemble (all members
/// translations along one axis, say) still has an invertible covariance: a 0.001 mm standard
/// deviation, far below any registration error.
pub const VARIANCE_FLOOR_MM2: f64 = 1e-6;

/// The risk model of an ensemble on a grid of `spacing_mm`: Σ(p) plus [`VARIANCE_FLOOR_MM2`],
/// or plus the voxel quantisation h²/12 with `quantisation_variance` (the earlier rule, from
/// when the risk was scored at voxel centres; the surface criterion models the voxels
/// exactly). Wrong fits are left out when asked; if every member was a wrong fit all are
/// kept rather than claim no risk.
pub fn risk_model(ens: &Ensemble, exclude_wrong_fits: bool, spacing_mm: f64, quantisation_variance: bool) -> RiskModel {
    let mut affines = ens.true_from_displayed(exclude_wrong_fits);
    if affines.is_empty() {
        affines = ens.true_from_displayed(false);
    }
    RiskModel::new(affines, if quantisation_variance { spacing_mm.powi(2) / 12.0 } else { VARIANCE_FLOOR_MM2 })
}

/// Salt of the deformation fields' seed (a stream of its own: the registrations' draws do not
/// change when the deformation is switched on).
const DEFORMATION_SEED: u64 = 0x6465_666f_726d_6564;

/// The risk model of `ens` as `config` asks: its members (wrong fits excluded or not), the
/// voxel quantisation variance, and, when `ensemble.error_sources.deformation_sd_mm` is set,
/// a deformation field per member drawn from `config.seed`.
pub fn risk_model_of(ens: &Ensemble, config: &Config) -> RiskModel {
    let m = &config.margin;
    let model = risk_model(ens, m.exclude_wrong_fits, config.grid.spacing_mm, m.quantisation_variance);
    match config.ensemble.error_sources.deformation() {
        Some(prior) => model.with_deformation(&prior, config.seed ^ DEFORMATION_SEED),
        None => model,
    }
}

/// A margin that reached the edge of the region of interest because the ensemble's error at
/// the tumor is many millimetres is a registration problem, not a padding problem: say so,
/// with the error (the margin needs several standard deviations beyond the tumor; when three
/// RMS errors exceed the padding, no reasonable padding would do).
pub fn explain_roi_edge(e: MarginError, ens: &Ensemble, probes: &[Point3]) -> MarginError {
    let MarginError::RoiExhausted { iterations, risk, padding_mm } = e else { return e };
    let n = ens.len().max(1) as f64;
    let (mut rms, mut max) = (0.0f64, 0.0f64);
    for p in probes {
        let d: Vec<f64> = ens.members.iter().map(|m| (m.error * p - p).norm()).collect();
        rms = rms.max((d.iter().map(|x| x * x).sum::<f64>() / n).sqrt());
        max = d.iter().copied().fold(max, f64::max);
    }
    if 3.0 * rms > padding_mm {
        MarginError::UncertainRegistration { iterations, risk, padding_mm, error_rms_mm: rms, error_max_mm: max }
    } else {
        MarginError::RoiExhausted { iterations, risk, padding_mm }
    }
}

impl Plan {
    /// The registration target for the configured metric.
    pub fn target(&self) -> Result<(Box<dyn Target>, usize)> {
        let (t, n) = self.target_shared()?;
        Ok((t, n))
    }

    /// [`Plan::target`], shareable between threads (a [`RunCache`] keeps it).
    fn target_shared(&self) -> Result<(Box<dyn Target + Send + Sync>, usize)> {
        let reg = &self.config.registration;
        Ok(match reg.icp.metric {
            IcpMetric::PointToPoint => {
                let keep = reg.target_points.resolve(self.case.surface.vertices.len());
                let (p, n) = downsample_vertices(&self.case.surface, keep, self.config.seed);
                let len = p.len();
                (Box::new(PointTarget::new(p, n)?), len)
            }
            IcpMetric::PointToPlane => (Box::new(MeshTarget::new(&self.case.surface)?), self.case.surface.vertices.len()),
        })
    }

    /// The swab has a tool axis for every point.
    pub fn has_axes(&self) -> bool {
        !self.swab_axes.is_empty() && self.swab_axes.len() == self.swab_robot.len()
    }

    /// II-A: nominal registration: multi-start ICP around the guess and from the global
    /// search's best poses; refused when no fit is plausible or rival minima tie.
    pub fn register(&self, target: &dyn Target) -> Result<Nominal> {
        self.register_from(target, &self.global_starts()?)
    }

    /// The global search's starts (none when it is off).
    pub fn global_starts(&self) -> Result<Vec<Iso3>> {
        let reg = &self.config.registration;
        Ok(if reg.global_search.enabled { crate::registration::global::search(&self.case.surface, &self.swab_robot, &self.guess, &reg.global_search)?.starts } else { Vec::new() })
    }

    /// The multi-start registration from the guess, its rotations and `extra` starts.
    pub fn register_from(&self, target: &dyn Target, extra: &[Iso3]) -> Result<Nominal> {
        let reg = &self.config.registration;
        Ok(crate::registration::register_nominal_with(&self.swab_robot, &self.swab_axes, target, &self.guess, extra, &self.case.tumor_probe_points(), &reg.icp, &reg.nominal)?)
    }

    /// The model check of `nominal` ([`crate::registration::check`]); `None` when it is off.
    /// With `on_inconsistent: refuse`, an inconsistent swab is an error.
    pub fn model_check(&self, target: &dyn Target, nominal: &Nominal) -> Result<Option<ModelCheck>> {
        let reg = &self.config.registration;
        if !reg.model_check.enabled {
            return Ok(None);
        }
        let c = crate::registration::check::check(&self.swab_robot, &nominal.image_from_robot, nominal.fit.surface_offset_mm, (&self.swab_axes, nominal.fit.tool_offset_mm), target, &self.case.surface, &reg.icp, &reg.model_check, self.config.seed)?;
        if !c.consistent && reg.model_check.on_inconsistent == crate::registration::check::OnInconsistent::Refuse {
            return Err(crate::error::RegistrationError::InconsistentModel { summary: c.summary() }.into());
        }
        Ok(Some(c))
    }

    /// The region the ensemble's swab can reach (mm beyond the registered swab): the
    /// largest perturbation displacement over the swab plus 4σ of noise (and of the per-member
    /// error sources) plus 3 mm.
    pub fn ensemble_reach_mm(&self, swab_image: &[Point3], noise_sd_mm: f64) -> f64 {
        let c = crate::registration::centroid(swab_image);
        let r = swab_image.iter().map(|p| (p - c).norm()).fold(0.0, f64::max);
        let e = &self.config.ensemble;
        let rot = crate::math::Vector3::from(e.perturb_rotation_deg).norm().to_radians();
        let tr = crate::math::Vector3::from(e.perturb_translation_mm).norm();
        let icp = &self.config.registration.icp;
        // The offsets a member draws (error sources) or re-estimates (priors; without
        // orientations the tool prior is drawn as an error source), each at most their σ.
        let tool = e.error_sources.tool_offset_sd_mm.max(icp.tool_offset_prior_mm.unwrap_or(0.0));
        let extra = tool * 3f64.sqrt() + e.error_sources.segmentation_offset_sd_mm + icp.surface_offset_prior_mm.unwrap_or(0.0);
        rot * r + tr + 4.0 * (noise_sd_mm + extra) + 3.0
    }

    /// The ensemble's draws for this swab: σ settled from the nominal registration
    /// ([`crate::config::EnsembleConfig::noise`]) and, when the segmentation offset is drawn,
    /// the surface's outward normals at the swab points (the normal of the nearest vertex).
    pub fn ensemble_options(&self, nominal: &Nominal, swab_image: &[Point3]) -> (EnsembleOptions, NoiseEstimate) {
        let e = &self.config.ensemble;
        let noise = e.noise(nominal.fit.rmse_mm, swab_image.len());
        let normals = match self.case.surface.nearest_vertex_normal() {
            Some(vn) if e.error_sources.segmentation_offset_sd_mm > 0.0 => swab_image.iter().map(|p| vn.at(p)).collect(),
            _ => Vec::new(),
        };
        let mut opts = e.options(noise.used_mm, normals);
        opts.rival_starts = nominal.rival_starts();
        if let Some(tau) = self.config.registration.icp.tool_offset_prior_mm {
            if self.has_axes() {
                opts.tool_axes = self.swab_axes.iter().map(|a| nominal.image_from_robot.rotation * a).collect();
            } else {
                // No orientations: the offset cannot be estimated; its prior reaches the
                // margin as a constant offset per member along any axis.
                opts.tool_offset_sd_mm = opts.tool_offset_sd_mm.max(tau);
            }
        }
        (opts, noise)
    }

    /// II-B: the registration ensemble around the nominal registration. σ is settled first
    /// (from the residuals by default). With point-to-plane ICP and `ensemble_grid_mm` set,
    /// members query the O(1) nearest-triangle grid, and the first
    /// `ensemble_grid_calibration` of them also the exact search: the ensemble is then the
    /// calibrated grid ensemble ([`ensemble::calibrate`]; the exact ensemble, no grid built,
    /// when the calibration covers Nr; the raw grid when it is 0), returned with its
    /// diagnostics.
    pub fn ensemble(&self, target: &dyn Target, nominal: &Nominal, progress: &dyn Progress) -> Result<EnsembleRun> {
        self.ensemble_cached(target, nominal, progress, None)
    }

    /// [`Plan::ensemble`] on a distance grid made already (`field`, over the same surface),
    /// when it has this configuration's cell and covers this swab's reach; else on one made
    /// for this swab. On a grid of another lattice or extent the grid members differ by the
    /// two grids' interpolation errors, which the exact calibration members measure either
    /// way (`validate` shares one grid per case).
    pub fn ensemble_on(&self, target: &dyn Target, nominal: &Nominal, progress: &dyn Progress, field: Option<&crate::registration::grid::GridField>) -> Result<EnsembleRun> {
        match field {
            Some(f) => self.ensemble_from(target, nominal, progress, GridSource::Shared(f)),
            None => self.ensemble_from(target, nominal, progress, GridSource::Own),
        }
    }

    /// [`Plan::ensemble`], the distance grid taken from `cache` when it covers this swab's
    /// reach (else built, with room to spare, and kept there).
    fn ensemble_cached(&self, target: &dyn Target, nominal: &Nominal, progress: &dyn Progress, cache: Option<&RunCache>) -> Result<EnsembleRun> {
        self.ensemble_from(target, nominal, progress, cache.map_or(GridSource::Own, GridSource::Cache))
    }

    fn ensemble_from(&self, target: &dyn Target, nominal: &Nominal, progress: &dyn Progress, source: GridSource<'_>) -> Result<EnsembleRun> {
        let swab_image: Vec<Point3> = self.swab_robot.iter().map(|p| nominal.image_from_robot * p).collect();
        let reg = &self.config.registration;
        let (opts, noise) = self.ensemble_options(nominal, &swab_image);
        let (icp, seed) = (&reg.icp, self.config.seed);
        // A calibration that covers every member is the exact ensemble: no grid to build.
        let t = std::time::Instant::now();
        let grid = match (reg.icp.metric, reg.ensemble_grid_mm) {
            (IcpMetric::PointToPlane, Some(h)) if reg.ensemble_grid_calibration < opts.n_registrations => {
                use crate::registration::grid::{reach_box, GridField, GridTarget};
                let reach = self.ensemble_reach_mm(&swab_image, noise.used_mm);
                // A grid made already serves when it has this cell and covers the swab's reach.
                let (lo, hi) = reach_box(&swab_image, reach);
                let fits = |cell: f64, g: &GridField| cell == h && g.covers(&lo, &hi);
                match source {
                    GridSource::Own => Some(GridTarget::around(&self.case.surface, &swab_image, reach, h, target)?),
                    GridSource::Shared(f) if fits(f.cell_mm(), f) => Some(GridTarget::from_field(f.clone(), target)),
                    GridSource::Shared(_) => {
                        tracing::debug!("ensemble: the shared distance grid does not cover this swab's reach ({reach:.1} mm): a grid of its own");
                        Some(GridTarget::around(&self.case.surface, &swab_image, reach, h, target)?)
                    }
                    GridSource::Cache(c) => {
                        let mut kept = c.grid.lock().unwrap_or_else(|e| e.into_inner());
                        match kept.as_ref().filter(|(cell, g)| fits(*cell, g)) {
                            Some((_, g)) => Some(GridTarget::from_field(g.clone(), target)),
                            None => {
                                // Room for the swab to grow: RunCache::GRID_ROOM_MM more on every side.
                                let (lo, hi) = reach_box(&swab_image, reach + RunCache::GRID_ROOM_MM);
                                let g = GridTarget::new(&self.case.surface, lo, hi, h, target)?;
                                *kept = Some((h, g.field()));
                                Some(g)
                            }
                        }
                    }
                }
            }
            _ => None,
        };
        let calibration = grid.as_ref().map_or(0, |_| reg.ensemble_grid_calibration.min(opts.n_registrations));
        check_cancelled(progress)?;
        progress.phase("ensemble", (opts.n_registrations + calibration) as u64);
        let tick = || {
            progress.tick();
            go_on(progress)
        };
        let (ensemble, grid_calibration) = match &grid {
            Some(g) => {
                let built = t.elapsed().as_secs_f64();
                // The grid members and their exact twins side by side: the twins are a few
                // batches of LOCKSTEP members, which alone would leave cores idle (the
                // members do not depend on the schedule).
                let (raw, exact) = rayon::join(
                    || ensemble::run(&swab_image, g, &opts, icp, nominal.fit.rmse_mm, seed, true, Some(&tick)),
                    || match calibration {
                        0 => Ok(Ensemble::default()),
                        m => ensemble::run(&swab_image, target, &EnsembleOptions { n_registrations: m, ..opts.clone() }, icp, nominal.fit.rmse_mm, seed, true, Some(&tick)),
                    },
                );
                let (raw, exact) = (raw?, exact?);
                tracing::debug!("ensemble: grid built in {built:.3} s ({} cells), {} members on it and {calibration} exact {:.3} s", g.cells(), opts.n_registrations, t.elapsed().as_secs_f64() - built);
                let (e, c) = ensemble::calibrate(&raw, &exact, seed, &self.case.tumor_probe_points());
                (e, Some(c))
            }
            None => (ensemble::run(&swab_image, target, &opts, icp, nominal.fit.rmse_mm, seed, true, Some(&tick))?, None),
        };
        progress.done();
        Ok(EnsembleRun { ensemble, grid_calibration, noise })
    }

    /// Where to swab next ([`Guidance`]): the registered swab's point-to-plane information
    /// against `target`, the gain of one more point at every surface vertex.
    pub fn guidance(&self, target: &dyn Target, nominal: &Nominal, sigma_mm: f64) -> Result<Guidance> {
        let swab_image: Vec<Point3> = self.swab_robot.iter().map(|p| nominal.image_from_robot * p).collect();
        let info = crate::registration::guidance::of_registered_swab(&swab_image, target, &self.case.tumor_centre(), sigma_mm)?;
        Ok(Guidance { gain_mm2: crate::registration::guidance::surface_gains(&info, &self.case.surface), error_rms_mm: info.error_ms_mm2().sqrt(), swab_image })
    }

    /// The whole pipeline.
    pub fn run(&self, progress: &dyn Progress) -> Result<PlanResult> {
        self.run_cached(progress, None)
    }

    /// [`Plan::run`], with what plans of this case and configuration share taken from `cache`
    /// ([`RunCache`]) when given.
    pub fn run_cached(&self, progress: &dyn Progress, cache: Option<&RunCache>) -> Result<PlanResult> {
        self.run_registered(progress, cache, None)
    }

    /// The registration target, from `cache` when given (made there by the first plan).
    pub fn cached_target<'c>(&self, cache: &'c RunCache) -> Result<(&'c dyn Target, usize)> {
        if cache.target.get().is_none() {
            let t = self.target_shared()?;
            let _ = cache.target.set(t);
        }
        let (t, n) = cache.target.get().ok_or_else(|| MarginError::Invalid("the run cache lost its target".into()))?;
        Ok((t.as_ref() as &dyn Target, *n))
    }

    /// [`Plan::run_cached`] from a nominal registration made already (against the cache's
    /// target, [`Plan::cached_target`]), when given.
    pub fn run_registered(&self, progress: &dyn Progress, cache: Option<&RunCache>, registered: Option<Nominal>) -> Result<PlanResult> {
        self.run_gated(progress, cache, registered, None)
    }

    /// [`Plan::run_registered`] that stops before the growth, with
    /// [`MarginError::TooUncertain`], when the ensemble's RMS error at the tumor centre exceeds
    /// `max_error_rms_mm` (the live preview's gate: a margin that thick takes long to grow).
    pub fn run_gated(&self, progress: &dyn Progress, cache: Option<&RunCache>, registered: Option<Nominal>, max_error_rms_mm: Option<f64>) -> Result<PlanResult> {
        self.config.validate()?;
        let mut timings = Timings::default();
        let t0 = Instant::now();
        let made;
        let (target, target_points): (&dyn Target, usize) = match cache {
            Some(c) => self.cached_target(c)?,
            None => {
                made = self.target()?;
                (made.0.as_ref(), made.1)
            }
        };
        timings.target_s = t0.elapsed().as_secs_f64();
        check_cancelled(progress)?;

        let t = Instant::now();
        let nominal = match registered {
            Some(n) => n,
            None => {
                let starts = self.global_starts()?;
                timings.global_search_s = t.elapsed().as_secs_f64();
                self.register_from(target, &starts)?
            }
        };
        timings.nominal_registration_s = t.elapsed().as_secs_f64();
        check_cancelled(progress)?;
        let t = Instant::now();
        let model_check = self.model_check(target, &nominal)?;
        timings.model_check_s = t.elapsed().as_secs_f64();
        check_cancelled(progress)?;

        let t = Instant::now();
        let EnsembleRun { ensemble: ens, grid_calibration, noise } = self.ensemble_cached(target, &nominal, progress, cache)?;
        timings.ensemble_s = t.elapsed().as_secs_f64();
        let c = self.case.tumor_centre();
        let err_rms = (ens.members.iter().map(|m| (m.error * c - c).norm_squared()).sum::<f64>() / ens.len().max(1) as f64).sqrt();
        if let Some(limit_mm) = max_error_rms_mm.filter(|&l| !(err_rms <= l)) {
            return Err(MarginError::TooUncertain { error_rms_mm: err_rms, limit_mm }.into());
        }

        let t = Instant::now();
        let guidance = self.guidance(target, &nominal, noise.used_mm)?;
        timings.guidance_s = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let grid = &self.config.grid;
        let roi: Roi = match cache {
            Some(c) => {
                if c.roi.get().is_none() {
                    let r = self.case.roi(grid)?;
                    let _ = c.roi.set(r);
                }
                c.roi.get().ok_or_else(|| MarginError::Invalid("the run cache lost its working grid".into()))?.clone()
            }
            None => self.case.roi(grid)?,
        };
        let model = risk_model_of(&ens, &self.config);
        timings.distance_fields_s = t.elapsed().as_secs_f64();
        check_cancelled(progress)?;

        let methods: &[Method] = match self.config.margin.methods {
            Methods::Variable => &[Method::Variable],
            Methods::Uniform => &[Method::Uniform],
            Methods::Both => &[Method::Variable, Method::Uniform],
        };
        let opts = self.config.margin.grow_options();
        // Both margins share what is a property of a voxel under this ensemble.
        let cache = GrowCache::new(&roi, &opts);
        let mut margins = Vec::new();
        for &m in methods {
            let t = Instant::now();
            progress.phase(&format!("{m} margin"), 0);
            check_cancelled(progress)?;
            let cb = |r: f64| {
                progress.growth(m, r);
                go_on(progress)
            };
            margins.push(grow_with(&roi, &model, m, &opts, Some(&cb), &cache).map_err(|e| explain_roi_edge(e, &ens, &self.case.tumor_probe_points()))?);
            progress.done();
            timings.growth_s.push((m, t.elapsed().as_secs_f64()));
        }

        let t = Instant::now();
        check_cancelled(progress)?;
        let structures = structure_results(&self.case, &roi, &model, &margins, self.config.margin.criterion);
        timings.structures_s = t.elapsed().as_secs_f64();

        let mut rmses: Vec<f64> = ens.members.iter().map(|m| m.rmse_mm).collect();
        rmses.sort_by(f64::total_cmp);
        let registration = RegistrationSummary {
            metric: self.config.registration.icp.metric,
            target_points,
            swab_points: self.swab_robot.len(),
            nominal_rmse_mm: nominal.fit.rmse_mm,
            nominal_iterations: nominal.fit.iterations,
            nominal_converged: nominal.fit.converged,
            starts_tried: nominal.starts_tried,
            best_start: nominal.best_start,
            minima: nominal.minima.clone(),
            members: ens.len(),
            members_converged: ens.members.iter().filter(|m| m.converged).count(),
            wrong_fits: ens.wrong_fits(),
            wrong_fits_excluded: self.config.margin.exclude_wrong_fits,
            member_rmse_median_mm: rmses.get(rmses.len() / 2).copied().unwrap_or(f64::NAN),
            r2_error_on_perturbation: ens.r2_on_perturbation(&c),
            error_rms_at_tumor_mm: err_rms,
            true_error_at_tumor_mm: self.truth.map(|truth| {
                // Displayed position of c is nominal·truth⁻¹·c.
                let e = nominal.image_from_robot * truth.inverse();
                (e * c - c).norm()
            }),
            grid_calibration,
            noise,
            model_check,
            surface_offset: self.config.registration.icp.surface_offset_prior_mm.map(|tau| SurfaceOffset {
                estimate_mm: nominal.fit.surface_offset_mm,
                sd_mm: nominal.fit.surface_offset_sd_mm,
                prior_sd_mm: tau,
                constrained: nominal.fit.surface_offset_sd_mm < 0.5 * tau,
            }),
            tool_offset: self.config.registration.icp.tool_offset_prior_mm.map(|tau| {
                let with = self.has_axes() && nominal.fit.tool_offset_sd_mm.is_finite();
                ToolOffset {
                    estimate_mm: if with { nominal.fit.tool_offset_mm } else { 0.0 },
                    sd_mm: if with { nominal.fit.tool_offset_sd_mm } else { tau },
                    prior_sd_mm: tau,
                    constrained: with && nominal.fit.tool_offset_sd_mm < 0.5 * tau,
                    orientations: self.has_axes(),
                }
            }),
            tool_axis_spread_deg: if self.has_axes() { crate::registration::io::axis_spread_deg(&self.swab_axes) } else { None },
        };
        Ok(PlanResult { nominal, ensemble: ens, registration, roi, model, margins, structures, guidance, timings })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{simulate_swab, SwabOptions};
    use std::sync::atomic::{AtomicU64, Ordering};

    /// Asks to stop after `ticks` ensemble members, or at growth iteration `iterations`.
    struct StopAt {
        ticks: u64,
        iterations: u64,
        ticked: AtomicU64,
        grown: AtomicU64,
    }
    impl Progress for StopAt {
        fn tick(&self) {
            self.ticked.fetch_add(1, Ordering::Relaxed);
        }
        fn growth(&self, _m: Method, _r: f64) {
            self.grown.fetch_add(1, Ordering::Relaxed);
        }
        fn cancelled(&self) -> bool {
            self.ticked.load(Ordering::Relaxed) >= self.ticks || self.grown.load(Ordering::Relaxed) >= self.iterations
        }
    }

    /// A cancel stops the ensemble within a few of its batches (not after all Nr members) and
    /// the growth at the iteration it was asked in; the error says cancelled; without a
    /// cancel the same plan completes.
    #[test]
    fn a_cancel_stops_the_ensemble_and_the_growth_where_it_was_asked() {
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let mut config = Config::default();
        config.ensemble.n_registrations = 2000;
        config.margin.alpha = 0.05;
        config.margin.methods = Methods::Variable;
        let plan = Plan { case, swab_robot: swab.points_robot, swab_axes: swab.tool_axes_robot, guess: swab.initial_guess, config, truth: None };
        let run = |ticks, iterations| {
            let p = StopAt { ticks, iterations, ticked: AtomicU64::new(0), grown: AtomicU64::new(0) };
            let r = plan.run(&p);
            (r, p.ticked.into_inner(), p.grown.into_inner())
        };
        let (r, ticked, grown) = run(100, u64::MAX);
        assert!(r.as_ref().is_err_and(|e| e.is_cancelled()), "{:?}", r.err());
        // Every thread finishes the batch of 32 it is in, and may start one more.
        assert!((100..100 + 4 * 32 * rayon::current_num_threads() as u64).contains(&ticked) && grown == 0, "{ticked} members, {grown} iterations");
        let (r, ticked, grown) = run(u64::MAX, 3);
        assert!(matches!(r, Err(crate::Error::Margin(crate::error::MarginError::Cancelled { iterations: 2 }))), "{:?}", r.err());
        assert_eq!((ticked, grown), (2250, 3), "the whole ensemble (2000 + 250 exact), three iterations");
        let (r, _, grown) = run(u64::MAX, u64::MAX);
        let r = r.unwrap();
        assert_eq!(grown as usize, r.margins[0].log.len());
        assert!(r.margins[0].risk_upper <= 0.05);
    }

    /// The guidance map against the ICP ensemble: on the demo's swab (half the exposed
    /// surface), 40 more points where the map says (greedily, each taken into the
    /// information) shrink the ensemble's error at the tumor more than 40 at random surface
    /// vertices, each with the same 1 mm noise, seeded; and the map is highest away from the
    /// patch.
    #[test]
    fn points_where_the_guidance_map_says_shrink_the_ensembles_error_more_than_random_ones() {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let mut config = Config::default();
        config.ensemble.n_registrations = 400;
        config.registration.model_check.enabled = false;
        let truth = swab.robot_from_image;
        let plan_of = |pts: Vec<Point3>| Plan { case: case.clone(), swab_robot: pts, swab_axes: Vec::new(), guess: swab.initial_guess, config: config.clone(), truth: None };
        let base = plan_of(swab.points_robot.clone());
        let (target, _) = base.target().unwrap();
        let nominal = base.register(target.as_ref()).unwrap();
        let g = base.guidance(target.as_ref(), &nominal, 1.0).unwrap();
        let verts = &case.surface.vertices;
        assert_eq!(g.gain_mm2.len(), verts.len());
        assert!(g.gain_mm2.iter().all(|x| x.is_finite() && *x >= 0.0));
        // Highest away from the patch: vertices within 3 mm of a swab point gain less, on
        // average, than those 30 mm from every one.
        let tree = kiddo::ImmutableKdTree::<f64, 3>::new_from_slice(&g.swab_image.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>());
        let d = |p: &Point3| tree.nearest_one::<kiddo::SquaredEuclidean>(&[p.x, p.y, p.z]).distance.sqrt();
        let mean = |keep: &dyn Fn(f64) -> bool| {
            let v: Vec<f64> = verts.iter().zip(&g.gain_mm2).filter(|(p, _)| keep(d(p))).map(|(_, &x)| x).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let (near, far) = (mean(&|x| x < 3.0), mean(&|x| x > 30.0));
        assert!(far > 3.0 * near, "gain near the patch {near}, far from it {far}");
        // 40 points where the map says, and 40 at random vertices, swabbed with 1 mm noise.
        let normals = case.surface.vertex_normals();
        let swab_image: Vec<Point3> = g.swab_image.clone();
        let hint: Vec<Vector3> = swab_image.iter().map(|p| target.closest(p).1).collect();
        let mut info = crate::registration::guidance::SwabInformation::new(&swab_image, &hint, &case.tumor_centre(), 1.0).unwrap();
        let mut guided = Vec::new();
        for _ in 0..40 {
            let best = (0..verts.len()).max_by(|&a, &b| info.gain_mm2(&verts[a], &normals[a]).total_cmp(&info.gain_mm2(&verts[b], &normals[b]))).unwrap();
            info.add_point(&verts[best], &normals[best]);
            guided.push(best);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let random: Vec<usize> = (0..40).map(|_| rng.random_range(0..verts.len())).collect();
        let noise = Normal::new(0.0, 1.0).unwrap();
        let error_at_tumor = |extra: &[usize], seed: u64| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut pts = swab.points_robot.clone();
            pts.extend(extra.iter().map(|&i| truth * verts[i] + Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng))));
            let plan = plan_of(pts);
            let nominal = plan.register(target.as_ref()).unwrap();
            let ens = plan.ensemble(target.as_ref(), &nominal, &()).unwrap().ensemble;
            let c = case.tumor_centre();
            (ens.members.iter().map(|m| (m.error * c - c).norm_squared()).sum::<f64>() / ens.len() as f64).sqrt()
        };
        let (before, with_guided, with_random) = (error_at_tumor(&[], 9), error_at_tumor(&guided, 9), error_at_tumor(&random, 9));
        eprintln!("ensemble error at the tumor: swab {before:.3} mm, +40 guided {with_guided:.3} mm, +40 random {with_random:.3} mm (linearised now {:.3} mm)", g.error_rms_mm);
        assert!(with_guided < with_random && with_guided < before, "guided {with_guided}, random {with_random}, before {before}");
    }

    /// The default phantom and swab (seed 1), and a configuration of Nr `nr` with
    /// `calibration` exact members and no model check.
    fn phantom_swab_config(nr: usize, calibration: usize) -> (Case, crate::phantom::SimulatedSwab, Config) {
        let case = Case::phantom(&TumorPlacement::default(), 1, Config::default().surface.smoothing_iterations).unwrap();
        let swab = simulate_swab(&case.surface, &SwabOptions::default(), 1).unwrap();
        let mut config = Config::default();
        config.ensemble.n_registrations = nr;
        config.registration.ensemble_grid_calibration = calibration;
        config.registration.model_check.enabled = false;
        (case, swab, config)
    }

    /// A run cache (the live preview's) serves a growing swab: the second run reuses the
    /// distance grid the first built with room to spare, and both agree with uncached runs of
    /// the same swabs (the same target and working grid; the ensemble on a grid of another
    /// extent) within Monte-Carlo error at the tumor.
    #[test]
    fn a_run_cache_serves_a_growing_swab_like_fresh_runs() {
        let (case, swab, mut config) = phantom_swab_config(400, 50);
        config.margin.methods = Methods::Variable;
        config.margin.alpha = 0.1;
        let plan_of = |n: usize| Plan { case: case.clone(), swab_robot: swab.points_robot[..n].to_vec(), swab_axes: Vec::new(), guess: swab.initial_guess, config: config.clone(), truth: None };
        let cache = RunCache::default();
        let cells = |c: &RunCache| c.grid.lock().unwrap().as_ref().map(|(_, g)| g.cells());
        let mut kept = None;
        for n in [450, swab.points_robot.len()] {
            let cached = plan_of(n).run_cached(&(), Some(&cache)).unwrap();
            let fresh = plan_of(n).run(&()).unwrap();
            let (a, b) = (cached.registration.error_rms_at_tumor_mm, fresh.registration.error_rms_at_tumor_mm);
            assert!((a - b).abs() < 0.1 * b, "{n} points: error at the tumor {a} cached, {b} fresh");
            assert_eq!(cached.roi.tumor, fresh.roi.tumor);
            assert_eq!(cached.nominal.image_from_robot, fresh.nominal.image_from_robot, "the same target and registration");
            let (ra, rb) = (cached.margins[0].risk, fresh.margins[0].risk);
            assert!(ra <= 0.1 && rb <= 0.1, "{ra} {rb}");
            match kept {
                None => kept = cells(&cache),
                Some(c) => assert_eq!(cells(&cache), Some(c), "the grid kept, not rebuilt"),
            }
        }
        assert!(kept.is_some_and(|c| c > 0));
    }

    #[test]
    fn an_ensemble_on_a_shared_grid_is_the_ensemble_on_its_own_when_the_grid_is_the_same_and_close_when_larger() {
        use crate::registration::grid::{reach_box, GridTarget};
        let (case, swab, config) = phantom_swab_config(120, 40);
        let plan = Plan { case: case.clone(), swab_robot: swab.points_robot.clone(), swab_axes: Vec::new(), guess: swab.initial_guess, config, truth: None };
        let (target, _) = plan.target().unwrap();
        let nominal = plan.register(target.as_ref()).unwrap();
        let own = plan.ensemble(target.as_ref(), &nominal, &()).unwrap();
        let swab_image: Vec<Point3> = plan.swab_robot.iter().map(|p| nominal.image_from_robot * p).collect();
        let (_, noise) = plan.ensemble_options(&nominal, &swab_image);
        let reach = plan.ensemble_reach_mm(&swab_image, noise.used_mm);
        let h = plan.config.registration.ensemble_grid_mm.unwrap();
        let errors = |e: &EnsembleRun| e.ensemble.members.iter().map(|m| m.error).collect::<Vec<_>>();
        // The grid the swab would make itself, passed in: the same ensemble, bit for bit.
        let same = GridTarget::around(&case.surface, &swab_image, reach, h, target.as_ref()).unwrap().field();
        assert_eq!(errors(&plan.ensemble_on(target.as_ref(), &nominal, &(), Some(&same)).unwrap()), errors(&own));
        // One that does not cover the swab's reach is not used.
        let (lo, hi) = reach_box(&swab_image[..1], 2.0);
        let small = GridTarget::new(&case.surface, lo, hi, h, target.as_ref()).unwrap().field();
        assert_eq!(errors(&plan.ensemble_on(target.as_ref(), &nominal, &(), Some(&small)).unwrap()), errors(&own));
        // The whole surface's grid, on another lattice: the exact calibration members are the
        // same, the grid members move by the two lattices' difference in interpolation error
        // (measured: up to 0.18 mm at the tumor centre, the exact-to-grid difference being
        // 0.06-0.07 mm RMS), and the ensemble's mean and spread there stay put.
        let (lo, hi) = reach_box(&case.surface.vertices, 30.0);
        let whole = GridTarget::new(&case.surface, lo, hi, h, target.as_ref()).unwrap().field();
        let shared = plan.ensemble_on(target.as_ref(), &nominal, &(), Some(&whole)).unwrap();
        assert_eq!(errors(&shared)[..40], errors(&own)[..40]);
        assert_ne!(errors(&shared), errors(&own), "the whole surface's grid was not used");
        let c = case.tumor_centre();
        let stats = |e: &EnsembleRun| {
            let u: Vec<Vector3> = e.ensemble.members.iter().map(|m| m.error * c - c).collect();
            let mean = u.iter().fold(Vector3::zeros(), |a, x| a + x) / u.len() as f64;
            (mean, (u.iter().map(|x| (x - mean).norm_squared()).sum::<f64>() / u.len() as f64).sqrt())
        };
        let ((mo, so), (ms, ss)) = (stats(&own), stats(&shared));
        assert!((ss / so - 1.0).abs() < 0.1, "spread at the tumor centre: own grid {so} mm, shared {ss} mm");
        assert!((ms - mo).norm() < 0.15 * so, "mean at the tumor centre: own grid {mo:?}, shared {ms:?} (spread {so} mm)");
    }
}
