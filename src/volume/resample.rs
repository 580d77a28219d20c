//! Resampling between grids: isotropic axis-aligned region-of-interest grids around a
//! structure, and nearest-neighbour transfer of masks between geometries.

use rayon::prelude::*;

use crate::error::VolumeError;
use crate::math::{Matrix4, Point3};
use crate::volume::{Geometry, Mask};

/// World-space (LPS mm) axis-aligned bounding box of a mask's set voxel centres.
pub fn world_bbox(mask: &Mask) -> Option<(Point3, Point3)> {
    let (lo, hi) = mask.bbox()?;
    let g = &mask.geometry;
    let mut mn = Point3::new(f64::MAX, f64::MAX, f64::MAX);
    let mut mx = Point3::new(f64::MIN, f64::MIN, f64::MIN);
    for &x in &[lo[0], hi[0] - 1] {
        for &y in &[lo[1], hi[1] - 1] {
            for &z in &[lo[2], hi[2] - 1] {
                let p = g.world([x as f64, y as f64, z as f64]);
                for a in 0..3 {
                    mn[a] = mn[a].min(p[a]);
                    mx[a] = mx[a].max(p[a]);
                }
            }
        }
    }
    // Include the voxel extent (half a voxel diagonal on each side, conservatively).
    let d = g.directions();
    for a in 0..3 {
        let half = 0.5 * (d[(a, 0)].abs() + d[(a, 1)].abs() + d[(a, 2)].abs());
        mn[a] -= half;
        mx[a] += half;
    }
    Some((mn, mx))
}

/// An isotropic LPS-aligned grid covering `[lo, hi]` with `spacing_mm`.
pub fn grid_covering(lo: Point3, hi: Point3, spacing_mm: f64) -> Result<Geometry, VolumeError> {
    if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
        return Err(VolumeError::Geometry(format!("grid spacing {spacing_mm} mm must be positive")));
    }
    let mut dims = [0usize; 3];
    for a in 0..3 {
        let ext = (hi[a] - lo[a]).max(0.0);
        let n = (ext / spacing_mm).ceil() + 1.0;
        if !(n.is_finite() && n < 1e5) {
            return Err(VolumeError::Geometry(format!("grid of {ext} mm at {spacing_mm} mm is too large")));
        }
        dims[a] = n as usize;
    }
    Geometry::axis_aligned(dims, lo, spacing_mm)
}

/// Affine mapping destination indices to source indices.
fn index_map(src: &Geometry, dst: &Geometry) -> Matrix4 {
    src.world_from_index.try_inverse().unwrap_or_else(Matrix4::identity) * dst.world_from_index
}

/// Nearest-neighbour resampling of a mask onto `dst` (0 outside the source).
pub fn resample_nearest(src: &Mask, dst: &Geometry) -> Mask {
    let m = index_map(&src.geometry, dst);
    let sd = src.geometry.dims;
    let [nx, ny, _] = dst.dims;
    let mut data = vec![0u8; dst.len()];
    data.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slab)| {
        for j in 0..ny {
            for i in 0..nx {
                let (fi, fj, fk) = (i as f64, j as f64, k as f64);
                let mut idx = [0usize; 3];
                let mut inside = true;
                for a in 0..3 {
                    let c = m[(a, 0)] * fi + m[(a, 1)] * fj + m[(a, 2)] * fk + m[(a, 3)];
                    let r = c.round();
                    if !(r >= 0.0 && r < sd[a] as f64) {
                        inside = false;
                        break;
                    }
                    idx[a] = r as usize;
                }
                if inside {
                    slab[i + nx * j] = src.data[src.geometry.linear(idx[0], idx[1], idx[2])];
                }
            }
        }
    });
    Mask { geometry: dst.clone(), data }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Matrix3;

    #[test]
    fn resampling_a_box_preserves_its_physical_extent() {
        // Source: anisotropic, flipped axes, a 10 x 10 x 10 mm cube at world [0,10]^3.
        let dirs = Matrix3::new(-0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0);
        let g = Geometry::new([80, 80, 40], Point3::new(20.0, -10.0, 20.0), dirs).unwrap();
        let mut m = Mask::empty(g.clone());
        for idx in 0..g.len() {
            let p = g.world_of(idx);
            if (0.0..10.0).contains(&p.x) && (0.0..10.0).contains(&p.y) && (0.0..10.0).contains(&p.z) {
                m.data[idx] = 1;
            }
        }
        let (lo, hi) = world_bbox(&m).unwrap();
        let dst = grid_covering(lo - crate::math::Vector3::repeat(2.0), hi + crate::math::Vector3::repeat(2.0), 0.25).unwrap();
        let r = resample_nearest(&m, &dst);
        let vol = r.volume_mm3();
        assert!((vol - 1000.0).abs() < 80.0, "volume {vol}");
        assert_eq!(r.at_world(&Point3::new(5.0, 5.0, 5.0)), 1);
        assert_eq!(r.at_world(&Point3::new(11.0, 5.0, 5.0)), 0);
    }
}
