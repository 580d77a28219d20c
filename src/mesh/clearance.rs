//! Live clearance of the tool tip: the signed distance from a point to the planned cut
//! surface and to the tumor surface (closed, outward-oriented meshes; parry's BVH with
//! pseudo-normals for the sign: negative inside).

use parry3d_f64::query::PointQueryWithLocation;
use parry3d_f64::shape::TriMeshFlags;

use super::TriMesh;
use crate::math::{Iso3, Point3};

/// Signed distance to one closed surface.
pub struct SignedDistance {
    shape: parry3d_f64::shape::TriMesh,
}

impl SignedDistance {
    /// `mesh` must be closed and oriented outward (as the displayed surfaces are).
    pub fn new(mesh: &TriMesh) -> Result<Self, String> {
        let shape = parry3d_f64::shape::TriMesh::with_flags(mesh.vertices.clone(), mesh.triangles.clone(), TriMeshFlags::ORIENTED | TriMeshFlags::MERGE_DUPLICATE_VERTICES)
            .map_err(|e| format!("surface for the clearance: {e:?}"))?;
        Ok(Self { shape })
    }

    /// Distance (mm) from `p` to the surface: positive outside, negative inside.
    pub fn at(&self, p: &Point3) -> f64 {
        let (proj, _) = self.shape.project_local_point_and_get_location(p, false);
        let d = (proj.point - p).norm();
        if proj.is_inside {
            -d
        } else {
            d
        }
    }
}

/// Where the tool tip is against the plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClearanceAt {
    /// Signed distance to the planned cut surface (tumor ∪ margin as displayed), mm:
    /// positive outside the resection, negative inside it.
    pub to_cut_surface_mm: f64,
    /// Signed distance to the tumor surface, mm: negative inside the tumor.
    pub to_tumor_mm: f64,
}

/// The planned cut surface and the tumor, and the registration that maps the robot frame
/// into the image frame they are in.
pub struct Clearance {
    cut: SignedDistance,
    tumor: SignedDistance,
    image_from_robot: Iso3,
}

impl Clearance {
    pub fn new(cut_surface: &TriMesh, tumor: &TriMesh, image_from_robot: Iso3) -> Result<Self, String> {
        Ok(Self { cut: SignedDistance::new(cut_surface)?, tumor: SignedDistance::new(tumor)?, image_from_robot })
    }

    /// The clearance of a tool tip given in the robot frame (mm).
    pub fn at_robot(&self, tip_robot_mm: &Point3) -> ClearanceAt {
        let p = self.image_from_robot * tip_robot_mm;
        ClearanceAt { to_cut_surface_mm: self.cut.at(&p), to_tumor_mm: self.tumor.at(&p) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vector3;

    /// An axis-aligned box [-h, h]³ with outward triangles.
    fn cube(h: f64) -> TriMesh {
        let v: Vec<Point3> = (0..8).map(|i| Point3::new(if i & 1 == 0 { -h } else { h }, if i & 2 == 0 { -h } else { h }, if i & 4 == 0 { -h } else { h })).collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let mut t = Vec::new();
        for q in quads {
            t.push([q[0], q[1], q[2]]);
            t.push([q[0], q[2], q[3]]);
        }
        TriMesh { vertices: v, triangles: t }
    }

    #[test]
    fn signed_distances_to_a_box_match_the_exact_ones_inside_and_out() {
        let c = cube(10.0);
        // Orientation check: outward normals (the divergence theorem gives +volume).
        let vol: f64 = (0..c.triangles.len()).map(|i| { let [a, b, d] = c.triangle(i); a.coords.dot(&b.coords.cross(&d.coords)) / 6.0 }).sum();
        assert!((vol - 8000.0).abs() < 1e-9, "{vol}");
        let sd = SignedDistance::new(&c).unwrap();
        let exact = |p: &Point3| {
            let q = p.coords.map(|x| x.abs() - 10.0);
            let outside = q.map(|x| x.max(0.0)).norm();
            outside + q.max().min(0.0)
        };
        let mut rng = 7u64;
        let mut next = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng >> 11) as f64 / (1u64 << 53) as f64 * 40.0 - 20.0
        };
        for _ in 0..2000 {
            let p = Point3::new(next(), next(), next());
            assert!((sd.at(&p) - exact(&p)).abs() < 1e-9, "{p} {} {}", sd.at(&p), exact(&p));
        }
        // Through the registration: a tip 3 mm outside the tumor face, 1 mm inside the cut.
        let clear = Clearance::new(&cube(4.0), &cube(1.0), Iso3::translation(-100.0, 0.0, 0.0)).unwrap();
        let at = clear.at_robot(&(Point3::new(104.0, 0.0, 0.0) - Vector3::new(0.0, 0.0, 0.0)));
        assert!((at.to_tumor_mm - 3.0).abs() < 1e-9 && (at.to_cut_surface_mm + 0.0).abs() < 1e-9, "{at:?}");
        let at = clear.at_robot(&Point3::new(103.0, 0.0, 0.0));
        assert!((at.to_tumor_mm - 2.0).abs() < 1e-9 && (at.to_cut_surface_mm + 1.0).abs() < 1e-9, "{at:?}");
    }
}
