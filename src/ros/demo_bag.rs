//! Bags of the built-in phantom: a dVRK-like `PSM1/measured_cp` stream (PoseStamped,
//! metres, 100 Hz, frame `PSM1_base`) tracing the simulated swab patch, with coag pedal
//! events (`sensor_msgs/msg/Joy`), a few invalid (stamp 0) samples as dVRK publishes them,
//! and approach motion before the pedal is pressed.

use std::path::Path;

use crate::bag::{qos_yaml, BagInfo, BagWriter, TopicSpec};
use crate::error::Result;
use crate::math::{Point3, UnitQuat};
use crate::phantom::{simulate_swab, SwabOptions, TumorPlacement};
use crate::pipeline::Case;
use crate::ros::convert::header;
use crate::ros::msgs::{definitions, encode_cdr, Header, Joy, Point, Pose, PoseStamped, Quaternion};

pub const POSE_TOPIC: &str = "/PSM1/measured_cp";
pub const PEDAL_TOPIC: &str = "/console/coag";
pub const FRAME: &str = "PSM1_base";

fn pose_msg(stamp_ns: i64, p_mm: &Point3, q: &UnitQuat) -> PoseStamped {
    let c = q.quaternion().coords;
    PoseStamped { header: header(FRAME, stamp_ns), pose: Pose { position: Point { x: p_mm.x / 1000.0, y: p_mm.y / 1000.0, z: p_mm.z / 1000.0 }, orientation: Quaternion { x: c.x, y: c.y, z: c.z, w: c.w } } }
}

/// How a phantom bag's swab departs from the model (all zero: the model's own swab).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BagReality {
    /// A tool-tip calibration error along the tool axis (mm; the tip reported deeper).
    pub tool_offset_mm: f64,
    /// The wrist turns the tip's axis from the shaft's by up to this angle (deg).
    pub wrist_tilt_deg: f64,
    /// A smooth deformation between CT and swab: its peak (mm), 40 mm wavelength, crest at the
    /// tumor.
    pub deformation_mm: f64,
}

/// Write the phantom swab bag for `case_seed` into `out` (a new rosbag2 directory): the
/// model's own swab.
pub fn write_phantom_bag(out: &Path, case_seed: u64) -> Result<BagInfo> {
    write_phantom_bag_with(out, case_seed, &BagReality::default())
}

/// [`write_phantom_bag`] of a swab that departs from the model by `reality`: a swab of the
/// phantom's true continuous surface ([`crate::phantom::simulate_swab_with`]) with the tool
/// offset, wrist tilt and deformation given. Every pose carries the tool's orientation (its z
/// axis the tool axis, the shaft through a port 150 mm away).
pub fn write_phantom_bag_with(out: &Path, case_seed: u64, reality: &BagReality) -> Result<BagInfo> {
    let placement = TumorPlacement::default();
    let case = Case::phantom(&placement, case_seed, crate::config::Config::default().surface.smoothing_iterations)?;
    let opts = SwabOptions { wrist_tilt_deg: reality.wrist_tilt_deg, ..SwabOptions::default() };
    let simulate = |opts: &SwabOptions| -> Result<crate::phantom::SimulatedSwab> {
        Ok(if *reality == BagReality::default() {
            simulate_swab(&case.surface, opts, case_seed)?
        } else {
        if !(reality.tool_offset_mm.is_finite() && reality.deformation_mm.is_finite() && reality.deformation_mm >= 0.0) {
            return Err(crate::error::MarginError::Invalid("bag make: the tool offset and the deformation must be finite, the deformation ≥ 0".into()).into());
        }
        let shapes = crate::phantom::procedural_kidney(&placement, case_seed)?;
        let (k, t) = (shapes.kidney_shape.clone(), shapes.tumor_shape.clone());
        let inside = move |p: &Point3| k.inside(p) || t.inside(p);
        let deformation = (reality.deformation_mm > 0.0).then(|| crate::phantom::Deformation::seeded(reality.deformation_mm, 40.0, case.tumor_centre(), case_seed));
        let truth = crate::phantom::TrueSurface { inside: &inside, reality: crate::phantom::SwabReality { tool_offset_mm: reality.tool_offset_mm, deformation, ..Default::default() } };
            crate::phantom::simulate_swab_with(&case.surface, opts, case_seed, Some(&truth))?
        })
    };
    let swab = simulate(&opts)?;
    // The path is traced over the tissue, not over the noise: ordered by the noise-free twin
    // (the same draws with σ = 0). Chaining the noisy points by nearest neighbour would pair
    // points whose noise moved them alike, a serial correlation no swab has.
    let clean = simulate(&SwabOptions { noise_sd_mm: 0.0, ..opts })?;
    let order = crate::phantom::path_order(&clean.points_robot);
    let path: Vec<Point3> = order.iter().map(|&k| swab.points_robot[k]).collect();
    let quats: Vec<UnitQuat> = order.iter().map(|&k| crate::registration::io::orientation_of_axis(&swab.tool_axes_robot[k])).collect();
    let topics = vec![
        TopicSpec { name: POSE_TOPIC.into(), type_name: "geometry_msgs/msg/PoseStamped".into(), schema: definitions::pose_stamped(), qos_yaml: qos_yaml(true, false, 5) },
        TopicSpec { name: PEDAL_TOPIC.into(), type_name: "sensor_msgs/msg/Joy".into(), schema: definitions::joy(), qos_yaml: qos_yaml(true, true, 100) },
    ];
    let mut w = BagWriter::create(out, &topics, false)?;
    let t0: i64 = 1_765_000_000_000_000_000; // a fixed wall-clock-like start, for reproducibility
    let dt = 10_000_000; // 100 Hz
    let mut t = t0;
    let pose = |w: &mut BagWriter, t: i64, stamp: i64, p: &Point3, q: &UnitQuat| -> Result<()> {
        let data = encode_cdr(&pose_msg(stamp, p, q)).map_err(|e| crate::error::BagError::Invalid { path: out.to_path_buf(), msg: e })?;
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
        pose(&mut w, t, if i < 5 { 0 } else { t }, &p, &quats[0])?;
        t += dt;
    }
    pedal(&mut w, t, 1)?;
    for (p, q) in path.iter().zip(&quats) {
        pose(&mut w, t, t, p, q)?;
        t += dt;
    }
    pedal(&mut w, t, 0)?;
    for i in 0..50 {
        pose(&mut w, t, t, &(path[path.len() - 1] + crate::math::Vector3::new(0.0, 0.0, i as f64)), &quats[quats.len() - 1])?;
        t += dt;
    }
    w.finish()?;
    Ok(crate::bag::read_bag(out)?.0)
}

/// What [`write_lab_bag`] wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LabBag {
    pub bytes: u64,
    pub messages: u64,
    pub seconds: f64,
    pub topics: Vec<(String, String, u64)>,
}

/// A bag shaped like a dVRK lab's recording, for the replay benchmark: 1 kHz kinematics
/// (`/PSM1/measured_cp`, `/PSM1/local/measured_cp`, `/PSM1/measured_js`), the camera arm
/// (`/ECM/measured_cp`, 100 Hz), `/tf` (50 Hz), a 640×480 RGB camera (`/camera/left/image_raw`,
/// 30 Hz, incompressible pixels) and the pedals, until the files reach `target_bytes`, split
/// into files of at most `file_bytes` as `ros2 bag record --max-bag-size` does (uncompressed
/// chunks, rosbag2's default). The tool tip traces a circle; the pedal is pressed for the
/// middle third.
pub fn write_lab_bag(out: &Path, target_bytes: u64, file_bytes: u64) -> Result<LabBag> {
    use crate::ros::msgs::{Image, JointState, TFMessage, Time, Transform, TransformStamped, Vector3};
    let spec = |name: &str, ty: &str, schema: String, latched: bool| TopicSpec { name: name.into(), type_name: ty.into(), schema, qos_yaml: qos_yaml(true, latched, if latched { 100 } else { 5 }) };
    let topics = vec![
        spec("/PSM1/measured_cp", "geometry_msgs/msg/PoseStamped", definitions::pose_stamped(), false),
        spec("/PSM1/local/measured_cp", "geometry_msgs/msg/PoseStamped", definitions::pose_stamped(), false),
        spec("/PSM1/measured_js", "sensor_msgs/msg/JointState", definitions::joint_state(), false),
        spec("/ECM/measured_cp", "geometry_msgs/msg/PoseStamped", definitions::pose_stamped(), false),
        spec("/tf", "tf2_msgs/msg/TFMessage", definitions::tf_message(), false),
        spec("/camera/left/image_raw", "sensor_msgs/msg/Image", definitions::image(), false),
        spec("/footpedals/bicoag", "sensor_msgs/msg/Joy", definitions::joy(), true),
    ];
    std::fs::create_dir_all(out).map_err(|e| crate::error::BagError::Io { path: out.to_path_buf(), source: e })?;
    let name = out.file_name().and_then(|n| n.to_str()).unwrap_or("lab").to_string();
    let enc = |v: &dyn erased_cdr::Cdr| v.cdr().map_err(|e| crate::error::BagError::Invalid { path: out.to_path_buf(), msg: e });
    let t0: i64 = 1_765_000_000_000_000_000;
    let (mut total_bytes, mut messages, mut ms) = (0u64, 0u64, 0i64);
    let mut counts = vec![0u64; topics.len()];
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut pixels = vec![0u8; 640 * 480 * 3];
    let mut files = Vec::new();
    // The duration a target size takes (images dominate: 30 Hz × 921 600 B).
    let total_ms = ((target_bytes as f64 / (30.0 * 921_600.0 + 1000.0 * 300.0)) * 1000.0) as i64;
    while total_bytes < target_bytes {
        let file = out.join(format!("{name}_{}.mcap", files.len()));
        let tmp_dir = out.join(format!(".part{}", files.len()));
        let mut w = BagWriter::create_with(&tmp_dir, &topics, false, false)?;
        let start_bytes = total_bytes;
        while total_bytes - start_bytes < file_bytes && total_bytes < target_bytes {
            let t = t0 + ms * 1_000_000;
            let stamp = crate::ros::convert::header("", t).stamp;
            let a = ms as f64 / 2000.0;
            let tip = Point3::new(30.0 * a.cos(), 30.0 * a.sin(), -120.0);
            let mut put = |w: &mut BagWriter, k: usize, data: Vec<u8>| -> Result<()> {
                total_bytes += data.len() as u64 + 40;
                messages += 1;
                counts[k] += 1;
                Ok(w.write(&topics[k].name, t as u64, t as u64, &data)?)
            };
            let mut local = pose_msg(t, &tip, &UnitQuat::identity());
            local.header.frame_id = "PSM1_base".into();
            let mut ecm = pose_msg(t, &(tip + crate::math::Vector3::new(0.0, 0.0, 100.0)), &UnitQuat::identity());
            ecm.header.frame_id = "ECM".into();
            put(&mut w, 0, enc(&ecm)?)?;
            put(&mut w, 1, enc(&local)?)?;
            let js = JointState { header: Header { stamp, frame_id: String::new() }, name: (1..=6).map(|j| format!("joint_{j}")).collect(), position: (0..6).map(|j| a.sin() * 0.1 * j as f64).collect(), velocity: vec![0.0; 6], effort: vec![0.0; 6] };
            put(&mut w, 2, enc(&js)?)?;
            if ms % 10 == 0 {
                let cam = PoseStamped { header: Header { stamp, frame_id: "Cart".into() }, pose: Pose { position: Point { x: 0.0, y: 0.0, z: 0.3 }, orientation: Quaternion::default() } };
                put(&mut w, 3, enc(&cam)?)?;
            }
            if ms % 20 == 0 {
                let tf = TFMessage { transforms: vec![TransformStamped { header: Header { stamp, frame_id: "ECM".into() }, child_frame_id: "PSM1_base".into(), transform: Transform { translation: Vector3 { x: 0.1, y: 0.0, z: 0.0 }, rotation: Quaternion::default() } }] };
                put(&mut w, 4, enc(&tf)?)?;
            }
            if ms % 33 == 0 {
                for b in pixels.chunks_mut(8) {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    let bytes = rng.to_le_bytes();
                    b.copy_from_slice(&bytes[..b.len()]);
                }
                let img = Image { header: Header { stamp, frame_id: "camera_left".into() }, height: 480, width: 640, encoding: "rgb8".into(), is_bigendian: 0, step: 640 * 3, data: pixels.clone() };
                put(&mut w, 5, enc(&img)?)?;
            }
            if ms == 0 || ms == total_ms / 3 || ms == 2 * total_ms / 3 {
                let pressed = i32::from(ms == total_ms / 3);
                put(&mut w, 6, enc(&Joy { header: Header { stamp: Time::default(), frame_id: String::new() }, axes: vec![], buttons: vec![pressed] })?)?;
            }
            ms += 1;
        }
        w.finish()?;
        std::fs::rename(tmp_dir.join(format!(".part{}_0.mcap", files.len())), &file).map_err(|e| crate::error::BagError::Io { path: file.clone(), source: e })?;
        let _ = std::fs::remove_dir_all(&tmp_dir);
        files.push(file);
    }
    // metadata.yaml naming every file, as rosbag2 writes it for a split bag.
    let yaml = format!(
        "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  relative_file_paths:\n{}  message_count: {messages}\n",
        files.iter().map(|f| format!("    - {}\n", f.file_name().and_then(|n| n.to_str()).unwrap_or_default())).collect::<String>()
    );
    std::fs::write(out.join("metadata.yaml"), yaml).map_err(|e| crate::error::BagError::Io { path: out.to_path_buf(), source: e })?;
    let bytes = files.iter().filter_map(|f| std::fs::metadata(f).ok()).map(|m| m.len()).sum();
    Ok(LabBag { bytes, messages, seconds: ms as f64 / 1000.0, topics: topics.iter().zip(counts).map(|(t, n)| (t.name.clone(), t.type_name.clone(), n)).collect() })
}

/// CDR encoding of the lab bag's message types through one signature.
mod erased_cdr {
    pub trait Cdr {
        fn cdr(&self) -> Result<Vec<u8>, String>;
    }
    impl<T: serde::Serialize> Cdr for T {
        fn cdr(&self) -> Result<Vec<u8>, String> {
            crate::ros::msgs::encode_cdr(self)
        }
    }
}
