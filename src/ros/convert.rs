//! Conversions between ROS messages and core types (the only place they meet).

use crate::math::{Iso3, Point3};
use crate::mesh::TriMesh;
use crate::ros::msgs::*;
use crate::swab::ToolSample;

/// `measured_cp` (metres) → a tool sample (mm).
pub fn tool_sample(p: &PoseStamped) -> ToolSample {
    let q = &p.pose.position;
    ToolSample { stamp_ns: p.header.stamp.to_ns(), frame_id: p.header.frame_id.clone(), position_mm: Point3::new(q.x * 1000.0, q.y * 1000.0, q.z * 1000.0), orientation: orientation(&p.pose.orientation) }
}

/// A message's orientation as a unit quaternion: `None` unless finite and of unit length
/// within 1e-3 (the zero quaternion marks none; a broken one is not guessed at).
pub fn orientation(o: &crate::ros::msgs::Quaternion) -> Option<crate::math::UnitQuat> {
    let q = nalgebra::Quaternion::new(o.w, o.x, o.y, o.z);
    let n = q.norm();
    (n.is_finite() && (n - 1.0).abs() <= 1e-3).then(|| nalgebra::UnitQuaternion::from_quaternion(q))
}

/// A pose (metres) as an isometry in mm.
pub fn pose_iso_mm(p: &Pose) -> Iso3 {
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z));
    Iso3::from_parts(nalgebra::Translation3::new(p.position.x * 1000.0, p.position.y * 1000.0, p.position.z * 1000.0), q)
}

/// The transform from `measured`'s frame to `local`'s, from one tool tip seen in both
/// (a dVRK arm's `measured_cp` and `local/measured_cp` of the same stamp): ref_from_base =
/// ref_from_tip · (base_from_tip)⁻¹. `None` when a pose is not finite or a frame is empty.
pub fn base_transform(measured: &PoseStamped, local: &PoseStamped) -> Option<TransformStamped> {
    if measured.header.frame_id.is_empty() || local.header.frame_id.is_empty() || measured.header.frame_id == local.header.frame_id {
        return None;
    }
    let t = pose_iso_mm(&measured.pose) * pose_iso_mm(&local.pose).inverse();
    let (v, q) = (t.translation.vector / 1000.0, t.rotation);
    let finite = v.iter().chain(q.coords.iter()).all(|c| c.is_finite());
    finite.then(|| TransformStamped {
        header: Header { stamp: measured.header.stamp, frame_id: measured.header.frame_id.clone() },
        child_frame_id: local.header.frame_id.clone(),
        transform: Transform { translation: Vector3 { x: v.x, y: v.y, z: v.z }, rotation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } },
    })
}

pub fn header(frame_id: &str, stamp_ns: i64) -> Header {
    Header { stamp: Time::from_ns(stamp_ns), frame_id: frame_id.to_string() }
}

fn pt_m(p: &Point3) -> Point {
    Point { x: p.x / 1000.0, y: p.y / 1000.0, z: p.z / 1000.0 }
}

/// Thickness colour map: red at 0 mm through yellow to green at `full_mm` and beyond.
pub fn thickness_colour(t_mm: f64, full_mm: f64) -> ColorRGBA {
    let u = (t_mm / full_mm).clamp(0.0, 1.0) as f32;
    if u < 0.5 {
        ColorRGBA { r: 1.0, g: 2.0 * u, b: 0.1, a: 1.0 }
    } else {
        ColorRGBA { r: 2.0 * (1.0 - u), g: 1.0, b: 0.1, a: 1.0 }
    }
}

/// A TRIANGLE_LIST marker of `mesh` (image mm) in the robot frame (metres), through
/// `robot_from_image`. Per-vertex colours from `vertex_values` (one per mesh vertex) when
/// given; then `color.a` stays 1 (RViz multiplies the alphas).
#[allow(clippy::too_many_arguments)]
pub fn triangle_marker(mesh: &TriMesh, robot_from_image: &Iso3, frame_id: &str, stamp_ns: i64, ns: &str, id: i32, color: ColorRGBA, vertex_colours: Option<&[ColorRGBA]>) -> Marker {
    let mut points = Vec::with_capacity(mesh.triangles.len() * 3);
    let mut colors = Vec::new();
    for t in &mesh.triangles {
        for &v in t {
            points.push(pt_m(&(robot_from_image * mesh.vertices[v as usize])));
            if let Some(c) = vertex_colours {
                colors.push(c[v as usize]);
            }
        }
    }
    Marker {
        header: header(frame_id, stamp_ns),
        ns: ns.into(),
        id,
        r#type: Marker::TRIANGLE_LIST,
        action: Marker::ADD,
        pose: Pose::default(),
        scale: Vector3 { x: 1.0, y: 1.0, z: 1.0 },
        color,
        points,
        colors,
        ..Default::default()
    }
}

/// Per-marker-point values (3 per triangle) from per-vertex values.
pub fn per_marker_point(mesh: &TriMesh, values: &[f64]) -> Vec<f32> {
    mesh.triangles.iter().flat_map(|t| t.iter().map(|&v| values[v as usize] as f32)).collect()
}

/// Swab points (robot mm) as a POINTS marker.
pub fn points_marker(points_mm: &[Point3], frame_id: &str, stamp_ns: i64) -> Marker {
    Marker {
        header: header(frame_id, stamp_ns),
        ns: "swab".into(),
        id: 2,
        r#type: Marker::POINTS,
        action: Marker::ADD,
        pose: Pose::default(),
        scale: Vector3 { x: 0.001, y: 0.001, z: 0.0 },
        color: ColorRGBA { r: 0.2, g: 0.6, b: 1.0, a: 1.0 },
        points: points_mm.iter().map(pt_m).collect(),
        ..Default::default()
    }
}

/// The tool tip as a sphere (robot mm → m), coloured by its clearance to the tumor: red
/// under 1 mm (or inside), amber under 3 mm, green beyond.
pub fn tool_marker(tip_mm: &Point3, to_tumor_mm: f64, frame_id: &str, stamp_ns: i64) -> Marker {
    let color = if to_tumor_mm < 1.0 {
        ColorRGBA { r: 0.95, g: 0.1, b: 0.1, a: 1.0 }
    } else if to_tumor_mm < 3.0 {
        ColorRGBA { r: 1.0, g: 0.7, b: 0.0, a: 1.0 }
    } else {
        ColorRGBA { r: 0.1, g: 0.85, b: 0.2, a: 1.0 }
    };
    let pose = Pose { position: pt_m(tip_mm), orientation: Quaternion { w: 1.0, ..Default::default() } };
    Marker { header: header(frame_id, stamp_ns), ns: "tool".into(), id: 3, r#type: Marker::SPHERE, action: Marker::ADD, pose, scale: Vector3 { x: 0.002, y: 0.002, z: 0.002 }, color, ..Default::default() }
}

/// Points (robot mm) as an x, y, z float32 PointCloud2 in metres.
pub fn point_cloud(points_mm: &[Point3], frame_id: &str, stamp_ns: i64) -> PointCloud2 {
    let mut data = Vec::with_capacity(points_mm.len() * 12);
    for p in points_mm {
        for c in [p.x, p.y, p.z] {
            data.extend_from_slice(&((c / 1000.0) as f32).to_le_bytes());
        }
    }
    let field = |name: &str, offset| PointField { name: name.into(), offset, datatype: 7, count: 1 };
    PointCloud2 {
        header: header(frame_id, stamp_ns),
        height: 1,
        width: points_mm.len() as u32,
        fields: vec![field("x", 0), field("y", 4), field("z", 8)],
        is_bigendian: false,
        point_step: 12,
        row_step: 12 * points_mm.len() as u32,
        data,
        is_dense: true,
    }
}

/// `image_from_robot` as a TransformStamped (parent = robot frame, child = `image_frame`):
/// it maps image coordinates into the robot frame, i.e. it is robot_from_image in tf terms.
pub fn registration_transform(image_from_robot: &Iso3, robot_frame: &str, image_frame: &str, stamp_ns: i64) -> TransformStamped {
    let robot_from_image = image_from_robot.inverse();
    let t = robot_from_image.translation.vector / 1000.0;
    let q = robot_from_image.rotation;
    TransformStamped {
        header: header(robot_frame, stamp_ns),
        child_frame_id: image_frame.into(),
        transform: Transform { translation: Vector3 { x: t.x, y: t.y, z: t.z }, rotation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vector3 as V3;

    #[test]
    fn marker_points_are_in_metres_through_the_registration() {
        let mesh = TriMesh { vertices: vec![Point3::new(0.0, 0.0, 0.0), Point3::new(10.0, 0.0, 0.0), Point3::new(0.0, 10.0, 0.0)], triangles: vec![[0, 1, 2]] };
        let image_from_robot = Iso3::translation(100.0, 0.0, 0.0);
        let m = triangle_marker(&mesh, &image_from_robot.inverse(), "PSM1_base", 5, "margin", 0, ColorRGBA { a: 1.0, ..Default::default() }, None);
        assert_eq!(m.points.len(), 3);
        assert!((m.points[1].x - (-0.09)).abs() < 1e-12, "{:?}", m.points[1]);
        let tf = registration_transform(&image_from_robot, "PSM1_base", "ct", 5);
        assert!((tf.transform.translation.x + 0.1).abs() < 1e-12);
        let s = tool_sample(&PoseStamped { header: header("PSM1_base", 7), pose: Pose { position: Point { x: 0.01, y: 0.02, z: -0.03 }, ..Default::default() } });
        assert!((s.position_mm - Point3::new(10.0, 20.0, -30.0)).norm() < 1e-9);
        let pc = point_cloud(&[Point3::from(V3::new(1.0, 2.0, 3.0))], "f", 0);
        assert_eq!(pc.data.len(), 12);
        assert_eq!(f32::from_le_bytes([pc.data[8], pc.data[9], pc.data[10], pc.data[11]]), 0.003);
    }

    /// ECM → PSM1_base from the tip seen in both frames: applying it to the local pose gives
    /// the measured one.
    #[test]
    fn the_base_transform_maps_the_local_tip_onto_the_measured_one() {
        let base = Iso3::new(V3::new(10.0, -20.0, 30.0), V3::new(0.1, 0.2, -0.3));
        let tip_local = Iso3::new(V3::new(1.0, 2.0, 50.0), V3::new(-0.4, 0.0, 0.2));
        let msg = |t: &Iso3, frame: &str| {
            let (v, q) = (t.translation.vector / 1000.0, t.rotation);
            PoseStamped { header: header(frame, 9), pose: Pose { position: Point { x: v.x, y: v.y, z: v.z }, orientation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } } }
        };
        let tf = base_transform(&msg(&(base * tip_local), "ECM"), &msg(&tip_local, "PSM1_base")).unwrap();
        assert_eq!((tf.header.frame_id.as_str(), tf.child_frame_id.as_str(), tf.header.stamp.to_ns()), ("ECM", "PSM1_base", 9));
        assert!((tf.transform.translation.x * 1000.0 - 10.0).abs() < 1e-9 && (tf.transform.translation.z * 1000.0 - 30.0).abs() < 1e-9, "{tf:?}");
        assert!(base_transform(&msg(&tip_local, "PSM1_base"), &msg(&tip_local, "PSM1_base")).is_none(), "same frame: nothing to publish");
    }
}
