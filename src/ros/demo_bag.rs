//! Bags of the built-in phantom: a dVRK-like `PSM1/measured_cp` stream (PoseStamped,
//! metres, 100 Hz, frame `PSM1_base`) tracing the simulated swab patch, with coag pedal
//! events (`sensor_msgs/msg/Joy`), a few invalid (stamp 0) samples as dVRK publishes them,
//! and approach motion before the pedal is pressed.

use std::path::Path;

use crate::bag::{qos_yaml, BagInfo, BagWriter, TopicSpec};
use crate::error::Result;
use crate::math::Point3;
use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::Case;
use crate::ros::convert::header;
use crate::ros::msgs::{definitions, encode_cdr, Joy, Point, Pose, PoseStamped, Quaternion};

pub const POSE_TOPIC: &str = "/PSM1/measured_cp";
pub const PEDAL_TOPIC: &str = "/console/coag";
pub const FRAME: &str = "PSM1_base";

/// Order points into a path (greedy nearest neighbour from the first point).
fn path_order(points: &[Point3]) -> Vec<Point3> {
    let mut left: Vec<Point3> = points.to_vec();
    let mut out = Vec::with_capacity(points.len());
    if left.is_empty() {
        return out;
    }
    let mut cur = left.swap_remove(0);
    out.push(cur);
    while !left.is_empty() {
        let (i, _) = left.iter().enumerate().map(|(i, p)| (i, (p - cur).norm_squared())).fold((0, f64::MAX), |a, b| if b.1 < a.1 { b } else { a });
        cur = left.swap_remove(i);
        out.push(cur);
    }
    out
}

fn pose_msg(stamp_ns: i64, p_mm: &Point3) -> PoseStamped {
    PoseStamped { header: header(FRAME, stamp_ns), pose: Pose { position: Point { x: p_mm.x / 1000.0, y: p_mm.y / 1000.0, z: p_mm.z / 1000.0 }, orientation: Quaternion::default() } }
}

/// Write the phantom swab bag for `case_seed` into `out` (a new rosbag2 directory).
pub fn write_phantom_bag(out: &Path, case_seed: u64) -> Result<BagInfo> {
    let case = Case::phantom(&TumorPlacement::default(), case_seed, crate::config::Config::default().surface.smoothing_iterations)?;
    let swab = simulate_swab(&case.surface, &SwabOptions::default(), case_seed)?;
    let path = path_order(&swab.points_robot);
    let topics = vec![
        TopicSpec { name: POSE_TOPIC.into(), type_name: "geometry_msgs/msg/PoseStamped".into(), schema: definitions::pose_stamped(), qos_yaml: qos_yaml(true, false, 5) },
        TopicSpec { name: PEDAL_TOPIC.into(), type_name: "sensor_msgs/msg/Joy".into(), schema: definitions::joy(), qos_yaml: qos_yaml(true, true, 100) },
    ];
    let mut w = BagWriter::create(out, &topics, false)?;
    let t0: i64 = 1_765_000_000_000_000_000; // a fixed wall-clock-like start, for reproducibility
    let dt = 10_000_000; // 100 Hz
    let mut t = t0;
    let pose = |w: &mut BagWriter, t: i64, stamp: i64, p: &Point3| -> Result<()> {
        let data = encode_cdr(&pose_msg(stamp, p)).map_err(|e| crate::error::BagError::Invalid { path: out.to_path_buf(), msg: e })?;
        Ok(w.write(POSE_TOPIC, t as u64, t as u64, &data)?)
    };
    let pedal = |w: &mut BagWriter, t: i64, b: i32| -> Result<()> {
        let data = encode_cdr(&Joy { header: header("", t), axes: vec![], buttons: vec![b] }).map_err(|e| crate::error::BagError::Invalid { path: out.to_path_buf(), msg: e })?;
        Ok(w.write(PEDAL_TOPIC, t as u64, t as u64, &data)?)
    };
    // Pedal released at the start (latched state), then 1 s of approach from 30 mm above the
    // first point, with 5 invalid samples (stamp 0) as an unhomed arm would publish.
    pedal(&mut w, t, 0)?;
    let first = path[0];
    let above = first + crate::math::Vector3::new(0.0, 0.0, 30.0);
    for i in 0..100 {
        let p = above + (first - above) * (i as f64 / 100.0);
        pose(&mut w, t, if i < 5 { 0 } else { t }, &p)?;
        t += dt;
    }
    pedal(&mut w, t, 1)?;
    for p in &path {
        pose(&mut w, t, t, p)?;
        t += dt;
    }
    pedal(&mut w, t, 0)?;
    for i in 0..50 {
        pose(&mut w, t, t, &(path[path.len() - 1] + crate::math::Vector3::new(0.0, 0.0, i as f64)))?;
        t += dt;
    }
    w.finish()?;
    Ok(crate::bag::read_bag(out)?.0)
}
