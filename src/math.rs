//! Type aliases and the frame / unit conventions used everywhere.
//!
//! * All lengths are **millimetres** unless a name says otherwise (`_m` for metres).
//! * The **image frame** is the physical space of the preoperative segmentation, expressed
//!   in **LPS** (DICOM / 3D Slicer NRRD convention). NIfTI inputs (RAS) are converted to LPS
//!   on load and back on write.
//! * The **robot frame** is the frame the tool-tip kinematics are expressed in.
//! * A transform is named `a_from_b`: it maps coordinates expressed in frame `b` to frame `a`
//!   (`p_a = a_from_b * p_b`). `image_from_robot` is therefore what registration estimates.
//! * Voxel indices are `[i, j, k]` with `i` fastest in memory; `world_from_index` maps a
//!   (continuous) index to LPS mm.

pub type Point3 = nalgebra::Point3<f64>;
pub type Vector3 = nalgebra::Vector3<f64>;
pub type Matrix3 = nalgebra::Matrix3<f64>;
pub type Matrix4 = nalgebra::Matrix4<f64>;
pub type Iso3 = nalgebra::Isometry3<f64>;
pub type UnitQuat = nalgebra::UnitQuaternion<f64>;

/// Rigid transform from a rotation vector (radians) and a translation, rotating about
/// `center` rather than the origin: x' = R (x − c) + c + t.
///
/// ```
/// use safemargin::math::{rigid_about, Point3, Vector3};
/// let c = Point3::new(10.0, 0.0, 0.0);
/// let t = rigid_about(&c, &Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2), &Vector3::zeros());
/// assert!((t * c - c).norm() < 1e-12);                       // the centre stays put
/// assert!((t * Point3::new(11.0, 0.0, 0.0) - Point3::new(10.0, 1.0, 0.0)).norm() < 1e-12);
/// ```
pub fn rigid_about(center: &Point3, rotvec: &Vector3, translation: &Vector3) -> Iso3 {
    let r = UnitQuat::from_scaled_axis(*rotvec);
    // x' = R (x - c) + c + t
    let t = center.coords - r * center.coords + translation;
    Iso3::from_parts(nalgebra::Translation3::from(t), r)
}

/// Convert a 4x4 homogeneous matrix into a rigid transform, checking that the upper-left
/// block is a rotation (orthonormal, det +1) within `tol`.
pub fn iso_from_matrix(m: &Matrix4, tol: f64) -> Option<Iso3> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let r: Matrix3 = m.fixed_view::<3, 3>(0, 0).into_owned();
    let should_be_identity = r.transpose() * r;
    if (should_be_identity - Matrix3::identity()).abs().max() > tol || (r.determinant() - 1.0).abs() > tol {
        return None;
    }
    if (m[(3, 0)].abs() + m[(3, 1)].abs() + m[(3, 2)].abs() + (m[(3, 3)] - 1.0).abs()) > tol {
        return None;
    }
    let rot = nalgebra::Rotation3::from_matrix_unchecked(r);
    let q = UnitQuat::from_rotation_matrix(&rot);
    let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Some(Iso3::from_parts(nalgebra::Translation3::from(t), q))
}

/// Rotation angle (degrees) and translation norm (mm) of a rigid transform.
pub fn magnitude(t: &Iso3) -> (f64, f64) {
    (t.rotation.angle().to_degrees(), t.translation.vector.norm())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_about_keeps_center_fixed_without_translation() {
        let c = Point3::new(10.0, -5.0, 3.0);
        let t = rigid_about(&c, &Vector3::new(0.1, -0.2, 0.3), &Vector3::zeros());
        assert!((t * c - c).norm() < 1e-12);
        let t2 = rigid_about(&c, &Vector3::new(0.1, -0.2, 0.3), &Vector3::new(1.0, 2.0, 3.0));
        assert!((t2 * c - c - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn matrix_round_trip_and_rejection() {
        let t = rigid_about(&Point3::new(1.0, 2.0, 3.0), &Vector3::new(0.3, 0.1, -0.2), &Vector3::new(4.0, 5.0, 6.0));
        let m = t.to_homogeneous();
        let back = iso_from_matrix(&m, 1e-9).unwrap();
        assert!((back.to_homogeneous() - m).abs().max() < 1e-12);
        let mut bad = m;
        bad[(0, 0)] *= 2.0;
        assert!(iso_from_matrix(&bad, 1e-6).is_none());
    }
}
