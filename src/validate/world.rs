//! The cases a scenario's surgeries run on, built once per scenario: the plan's kidney and
//! tumor (with the segmented surface possibly offset), its working grid and registration
//! target, the organ's true continuous surface and the true tumor's samples.

use std::path::Path;

use crate::config::Config;
use crate::error::Result;
use crate::margin::Roi;
use crate::math::{Iso3, Point3};
use crate::mesh::TriMesh;
use crate::phantom::{AnalyticTumor, TumorPlacement};
use crate::pipeline::{Case, CaseSource, Plan};
use crate::registration::grid::{reach_box, GridField, GridTarget};
use crate::registration::target::Target;
use crate::volume::Mask;

use super::scenario::{Kidney, Scenario, TumorTruth};
use super::truth::boundary_face_samples;

/// A continuous solid as an inside test.
pub(crate) type Solid = Box<dyn Fn(&Point3) -> bool + Sync>;

/// One case a scenario's surgeries run on: the plan (segmentation, possibly offset surface),
/// its working grid and registration target, the organ's true surface, the mesh to sample it
/// from, and the true tumor.
pub(crate) struct World {
    pub plan_case: Case,
    /// The organ surface extracted from the true masks (where swab samples start).
    pub true_mesh: TriMesh,
    pub organ: Solid,
    pub tumor_samples: Vec<Point3>,
    pub roi: Roi,
    pub target: Box<dyn Target>,
    /// The ensemble's distance grid over the whole plan surface, when the configuration
    /// uses one: made once here instead of once per surgery (a surgery whose swab reaches
    /// beyond it makes its own).
    pub grid: Option<GridField>,
}

/// How far (mm) the shared distance grid extends beyond the plan surface's box: an
/// ensemble's reach is its perturbation's displacement over the swab plus 4σ and 3 mm
/// (`Plan::ensemble_reach_mm`), about 20 mm with the default perturbation and 1 mm noise.
const SHARED_GRID_PAD_MM: f64 = 30.0;

/// `real_kidney`: the real kidney segmentation's path, when the run names one (else the data
/// setting, [`crate::data`]).
pub(crate) fn build_world(sc: &Scenario, placement: &TumorPlacement, config: &Config, seed: u64, offset_mm: f64, real_kidney: Option<&Path>) -> Result<World> {
    let smoothing = config.surface.smoothing_iterations;
    let (kidney, tumor_mask, tumor, organ): (Mask, Mask, AnalyticTumor, Solid) = match sc.kidney {
        Kidney::Procedural => {
            let c = crate::phantom::procedural_kidney(placement, seed)?;
            let (k, t) = (c.kidney_shape.clone(), c.tumor_shape.clone());
            (c.kidney, c.tumor, c.tumor_shape, Box::new(move |p: &Point3| k.inside(p) || t.inside(p)))
        }
        Kidney::Real => {
            let path = match real_kidney {
                Some(p) => p.to_path_buf(),
                None => crate::data::data_file(crate::data::REAL_KIDNEY, "--real-kidney").map_err(|e| crate::error::MarginError::Invalid(format!("scenario '{}': {e}", sc.name)))?,
            };
            let seg = crate::volume::seg::Segmentation::load(&path)?;
            let k = seg.mask(&crate::volume::seg::SegmentSelector::Name("right kidney".into()))?;
            let (t_mask, t) = crate::phantom::implant_tumor(&k, placement, seed)?;
            let mut kidney = k.clone();
            for (v, &tv) in kidney.data.iter_mut().zip(&t_mask.data) {
                if tv != 0 {
                    *v = 0;
                }
            }
            // Crop to the organ (the shipped volume is 512 × 512 × 324).
            let organ_mask = Mask { geometry: k.geometry.clone(), data: k.data.iter().zip(&t_mask.data).map(|(&a, &b)| a | b).collect() };
            let (lo, hi) = organ_mask.bbox().ok_or_else(|| crate::error::VolumeError::Geometry("empty kidney".into()))?;
            let pad = 12;
            let lo = [lo[0].saturating_sub(pad), lo[1].saturating_sub(pad), lo[2].saturating_sub(pad)];
            let hi = [(hi[0] + pad).min(k.geometry.dims[0]), (hi[1] + pad).min(k.geometry.dims[1]), (hi[2] + pad).min(k.geometry.dims[2])];
            let (kc, tc, oc) = (kidney.crop(lo, hi)?, t_mask.crop(lo, hi)?, organ_mask.crop(lo, hi)?);
            let t2 = t.clone();
            (kc, tc, t, Box::new(move |p: &Point3| t2.inside(p) || oc.interpolate(p) >= 0.5))
        }
    };
    let source = CaseSource::Phantom { seed, placement: *placement };
    let mut plan_case = Case::from_masks(source, kidney, tumor_mask.clone(), smoothing)?;
    let true_mesh = plan_case.surface.clone();
    if offset_mm != 0.0 {
        let normals = plan_case.surface.vertex_normals();
        for (v, n) in plan_case.surface.vertices.iter_mut().zip(normals) {
            *v += n * offset_mm;
        }
    }
    let tumor_samples = match sc.truth {
        TumorTruth::Segmentation => boundary_face_samples(&tumor_mask, 6),
        TumorTruth::Analytic => tumor.surface_points(150_000),
    };
    let grid = &config.grid;
    // The plan's own region: the tumor at its source resolution, with the partial-volume
    // extent when the configuration asks for it (as every CLI and node computation does).
    let roi = plan_case.roi(grid)?;
    let plan = Plan { case: plan_case.clone(), swab_robot: Vec::new(), swab_axes: Vec::new(), guess: Iso3::identity(), config: config.clone(), truth: None };
    let (target, _) = plan.target()?;
    let reg = &config.registration;
    let grid = match (reg.icp.metric, reg.ensemble_grid_mm) {
        (crate::registration::icp::IcpMetric::PointToPlane, Some(h)) => {
            // A grid too large to make (the node cap) leaves each surgery its own.
            let (lo, hi) = reach_box(&plan.case.surface.vertices, SHARED_GRID_PAD_MM);
            GridTarget::new(&plan.case.surface, lo, hi, h, target.as_ref()).ok().map(|g| g.field())
        }
        _ => None,
    };
    Ok(World { plan_case, true_mesh, organ, tumor_samples, roi, target, grid })
}

