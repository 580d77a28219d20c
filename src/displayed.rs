//! What is displayed is what is scored: the cut surfaces a surgeon is shown (in the files, in
//! report.html, on the console over ROS), made from the voxel regions the risk was scored on
//! and moved outward until they enclose them ([`enclose`]). The report, the ROS node and
//! `validate`'s truth (a positive margin is tumor outside this surface) all take their
//! surfaces from here.

use crate::config::Config;
use crate::error::Result;
use crate::margin::grow::GrowResult;
use crate::margin::risk::point_risk;
use crate::margin::Roi;
use crate::math::{Point3, Vector3};
use crate::mesh::{extract_surface, TriMesh};
use crate::pipeline::PlanResult;
use crate::registration::target::{MeshTarget, Target};
use crate::volume::Mask;

/// Outer surface of tumor ∪ margin with per-vertex local thickness and point risk.
pub struct MarginSurface {
    pub mesh: TriMesh,
    pub thickness_mm: Vec<f64>,
    pub point_risk: Vec<f64>,
    /// How the extracted surface was moved to enclose the scored region.
    pub enclosure: Enclosure,
}

fn solid_mask(roi: &Roi, margin: &[u8]) -> Mask {
    Mask { geometry: roi.geometry.clone(), data: roi.tumor.iter().zip(margin).map(|(&t, &m)| t | m).collect() }
}

/// The displayed surface of a voxel region: extracted (surface nets, 5 Taubin rounds), then
/// moved outward where it cut into the region ([`enclose`]), so that it encloses every voxel
/// the risk was scored on.
pub fn surface(region: &Mask) -> (TriMesh, Enclosure) {
    let mut mesh = extract_surface(region, 5);
    let step = region.geometry.spacing_mm()[0] / 40.0;
    let e = enclose(&mut mesh, region, step);
    tracing::debug!("displayed surface: {} vertices, {} moved outward by up to {:.3} mm in {} rounds; {:.1} mm³ of voxels, {:.1} mm³ enclosed", mesh.vertices.len(), e.vertices_moved, e.max_move_mm, e.rounds, region.volume_mm3(), mesh.signed_volume());
    (mesh, e)
}

/// Tumor surface on the working grid (enclosing the segmented tumor's voxels; the
/// partial-volume band around them belongs to the displayed margin).
pub fn tumor_surface(roi: &Roi) -> TriMesh {
    surface(&Mask { geometry: roi.geometry.clone(), data: roi.segmented_tumor.clone() }).0
}

/// A margin as displayed: the grown voxels and the partial-volume band (tissue the cut
/// removes beyond the segmented tumor).
pub fn margin_voxels(roi: &Roi, margin: &[u8]) -> Vec<u8> {
    margin.iter().zip(roi.partial_volume_band()).map(|(&m, b)| m | b as u8).collect()
}

/// The margin's outer surface (enclosing tumor ∪ margin, the resected region that was
/// scored), its thickness (distance to the tumor surface) and point risk at every vertex.
pub fn margin_surface(roi: &Roi, result: &GrowResult, tumor_target: &MeshTarget, plan: &PlanResult, config: &Config) -> MarginSurface {
    let (mesh, enclosure) = surface(&solid_mask(roi, &result.margin));
    with_values(mesh, enclosure, roi, tumor_target, plan, config)
}

/// A margin surface with its thickness (distance to the tumor surface) and point risk at
/// every vertex.
fn with_values(mesh: TriMesh, enclosure: Enclosure, roi: &Roi, tumor_target: &MeshTarget, plan: &PlanResult, config: &Config) -> MarginSurface {
    use rayon::prelude::*;
    let thickness_mm = mesh.vertices.par_iter().map(|v| (tumor_target.closest(v).0 - v).norm()).collect();
    let point_risk = mesh.vertices.par_iter().map(|v| point_risk(roi.mahalanobis_d2_point(&plan.model, v, config.margin.nearest_rule))).collect();
    MarginSurface { mesh, thickness_mm, point_risk, enclosure }
}

/// Error bound of the console meshes' simplification (mm); the enclosing step after it may
/// move vertices out a little more, and the measured deviation is reported.
pub const CONSOLE_SIMPLIFY_MM: f64 = 0.05;

/// The meshes a surgeon console receives over the network: the tumor and the (first)
/// margin surface simplified ([`crate::mesh::decimate`], error bound
/// [`CONSOLE_SIMPLIFY_MM`]) and then made to enclose their voxels again
/// ([`enclose`]), so the console too never shows the cut surface inside what was
/// scored; the files keep full resolution. `deviation_mm` is the largest distance between a
/// console mesh and its full-resolution surface (at the vertices, both ways).
pub struct ConsoleMeshes {
    pub tumor: TriMesh,
    pub margin: MarginSurface,
    pub deviation_mm: f64,
}

pub fn console_meshes(plan: &PlanResult, surfaces: &Surfaces, config: &Config) -> Option<ConsoleMeshes> {
    console_meshes_within(plan, surfaces, config, CONSOLE_SIMPLIFY_MM)
}

/// [`console_meshes`] with another simplification bound (mm): the ROS node's
/// `console_mesh_error_mm`, lighter meshes for consoles on FastDDS's default settings.
pub fn console_meshes_within(plan: &PlanResult, surfaces: &Surfaces, config: &Config, bound_mm: f64) -> Option<ConsoleMeshes> {
    let full = surfaces.margins.first()?;
    let result = plan.margins.first()?;
    let roi = &plan.roi;
    let step = roi.spacing_mm / 40.0;
    let light = |m: &TriMesh, region: &Mask| {
        let (mut d, _) = crate::mesh::decimate(m, bound_mm);
        let e = enclose(&mut d, region, step);
        let (a, b) = crate::mesh::vertex_deviation(&d, m);
        (d, e, a.max(b))
    };
    let tumor_region = Mask { geometry: roi.geometry.clone(), data: roi.segmented_tumor.clone() };
    let (tumor, _, dt) = light(&surfaces.tumor, &tumor_region);
    let (mesh, enclosure, dm) = light(&full.mesh, &solid_mask(roi, &result.margin));
    let margin = with_values(mesh, enclosure, roi, &surfaces.tumor_target, plan, config);
    Some(ConsoleMeshes { tumor, margin, deviation_mm: dt.max(dm) })
}

/// The first margin's surface as the live preview shows it: extracted, simplified within
/// `bound_mm`, then made to enclose tumor ∪ margin again ([`enclose`], in steps of a tenth
/// of a voxel rather than a fortieth: a coarse mesh has further to go, and may end up to a
/// tenth of a voxel further out) and given its per-vertex values (`tumor_target`: the tumor
/// surface of this ROI, [`tumor_surface`]), without the full-resolution surface a plan's files
/// need. As with the console meshes, what is shown encloses what was scored.
pub fn preview_margin(plan: &PlanResult, config: &Config, bound_mm: f64, tumor_target: &MeshTarget) -> Option<MarginSurface> {
    let result = plan.margins.first()?;
    let roi = &plan.roi;
    let region = solid_mask(roi, &result.margin);
    let (mut mesh, _) = crate::mesh::decimate(&extract_surface(&region, 5), bound_mm);
    let enclosure = enclose(&mut mesh, &region, roi.spacing_mm / 10.0);
    Some(with_values(mesh, enclosure, roi, tumor_target, plan, config))
}

/// The tumor surface (and its closest-point search), and per grown margin its surface
/// (thickness, point risk), in the order of [`PlanResult::margins`].
pub struct Surfaces {
    pub tumor: TriMesh,
    pub tumor_target: MeshTarget,
    pub margins: Vec<MarginSurface>,
}

pub fn surfaces(plan: &PlanResult, config: &Config) -> Result<Surfaces> {
    surfaces_of(plan, config, plan.margins.len())
}

/// [`surfaces`] of the first `count` margins only.
pub fn surfaces_of(plan: &PlanResult, config: &Config, count: usize) -> Result<Surfaces> {
    let tumor_mesh = tumor_surface(&plan.roi);
    let tumor_target = MeshTarget::new(&tumor_mesh)?;
    let margins = plan.margins.iter().take(count).map(|r| margin_surface(&plan.roi, r, &tumor_target, plan, config)).collect();
    Ok(Surfaces { tumor: tumor_mesh, tumor_target, margins })
}

/// What [`enclose`] did.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Enclosure {
    /// Vertices moved outward.
    pub vertices_moved: usize,
    /// The largest outward move of a vertex (mm).
    pub max_move_mm: f64,
    /// Rounds of moves until no triangle met the region's interior.
    pub rounds: usize,
    /// Whether it got there (false only if `MAX_ROUNDS` were not enough).
    pub encloses: bool,
}

/// Rounds [`enclose`] tries before it gives up.
pub const ENCLOSE_MAX_ROUNDS: usize = 200;

/// Triangle `t` (in the mask's index space) meets the interior of a voxel cube of `mask`
/// (the cube shrunk by 10⁻⁶ voxel, so touching does not count).
fn triangle_meets_mask(tri: &[Point3; 3], mask: &Mask) -> bool {
    use parry3d_f64::bounding_volume::Aabb;
    use parry3d_f64::query::details::intersection_test_aabb_triangle;
    use parry3d_f64::shape::Triangle;
    let d = mask.geometry.dims;
    let lo = tri[0].coords.inf(&tri[1].coords).inf(&tri[2].coords);
    let hi = tri[0].coords.sup(&tri[1].coords).sup(&tri[2].coords);
    let range = |a: usize| {
        let l = (lo[a] - 0.5).ceil().max(0.0);
        let h = (hi[a] + 0.5).floor().min(d[a] as f64 - 1.0);
        (l as i64)..=(h as i64)
    };
    let triangle = Triangle::new(tri[0], tri[1], tri[2]);
    let shrink = 0.5 - 1e-6;
    for k in range(2) {
        for j in range(1) {
            for i in range(0) {
                if mask.data[mask.geometry.linear(i as usize, j as usize, k as usize)] == 0 {
                    continue;
                }
                let c = Vector3::new(i as f64, j as f64, k as f64);
                let cube = Aabb::new(Point3::from(c.add_scalar(-shrink)), Point3::from(c.add_scalar(shrink)));
                if intersection_test_aabb_triangle(&cube, &triangle) {
                    return true;
                }
            }
        }
    }
    false
}

/// Make a closed surface around `mask` enclose its voxel region, so that nothing displayed
/// lies inside what was scored: every triangle that meets the interior of a voxel cube of
/// the mask (an exact separating-axis test, touching allowed) has its vertices moved outward
/// along their normals by `step_mm`, until no triangle does. A surface extracted from the
/// mask and smoothed cuts its convex edges and corners by up to a few tenths of a voxel; only
/// those places move.
pub fn enclose(mesh: &mut TriMesh, mask: &Mask, step_mm: f64) -> Enclosure {
    let g = &mask.geometry;
    let to_index = |p: &Point3| Point3::from(g.index_of(p));
    let mut out = Enclosure::default();
    let mut moved = vec![0.0f64; mesh.vertices.len()];
    // Triangles to test: all at first, then those around moved vertices.
    let mut by_vertex: Vec<Vec<u32>> = vec![Vec::new(); mesh.vertices.len()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for &v in tri {
            by_vertex[v as usize].push(t as u32);
        }
    }
    use rayon::prelude::*;
    // First every vertex inside a voxel cube of the mask walks out along its normal (a point
    // test per step); then the triangles that still cut the region are mended round by round.
    let normals = mesh.vertex_normals();
    let inside = |p: &Point3| {
        let f = g.index_of(p);
        let v = [0, 1, 2].map(|a| (f[a] + 0.5).floor());
        (0..3).all(|a| v[a] >= 0.0 && v[a] < g.dims[a] as f64) && mask.data[g.linear(v[0] as usize, v[1] as usize, v[2] as usize)] != 0
    };
    let walked: Vec<f64> = mesh
        .vertices
        .par_iter()
        .zip(&normals)
        .map(|(p, n)| {
            let mut d = 0.0;
            while inside(&(p + n * d)) && d < 50.0 * step_mm {
                d += step_mm;
            }
            d
        })
        .collect();
    for ((p, n), (d, m)) in mesh.vertices.iter_mut().zip(&normals).zip(walked.iter().zip(moved.iter_mut())) {
        *p += n * *d;
        *m += *d;
    }
    let mut todo: Vec<u32> = (0..mesh.triangles.len() as u32).collect();
    while !todo.is_empty() && out.rounds < ENCLOSE_MAX_ROUNDS {
        let bad: Vec<u32> = todo
            .par_iter()
            .copied()
            .filter(|&t| {
                let [a, b, c] = mesh.triangle(t as usize);
                triangle_meets_mask(&[to_index(&a), to_index(&b), to_index(&c)], mask)
            })
            .collect();
        if bad.is_empty() {
            todo.clear();
            break;
        }
        out.rounds += 1;
        let normals = mesh.vertex_normals();
        let mut verts: Vec<u32> = bad.iter().flat_map(|&t| mesh.triangles[t as usize]).collect();
        verts.sort_unstable();
        verts.dedup();
        for &v in &verts {
            mesh.vertices[v as usize] += normals[v as usize] * step_mm;
            moved[v as usize] += step_mm;
        }
        let mut next: Vec<u32> = verts.iter().flat_map(|&v| by_vertex[v as usize].iter().copied()).collect();
        next.sort_unstable();
        next.dedup();
        todo = next;
    }
    out.encloses = todo.is_empty();
    out.vertices_moved = moved.iter().filter(|&&m| m > 0.0).count();
    out.max_move_mm = moved.iter().copied().fold(0.0, f64::max);
    out
}
