//! ROS 2 message types as serde structs (field order = wire order, CDR). Standard types
//! follow `common_interfaces` (Humble and later layouts); ours follow `msg/` (a test checks
//! the field lists against the `.msg` / `.srv` files).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_ns(ns: i64) -> Self {
        let sec = ns.div_euclid(1_000_000_000);
        Time { sec: sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }
    pub fn to_ns(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
    pub fn is_zero(&self) -> bool {
        self.sec == 0 && self.nanosec == 0
    }
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/msg/PoseStamped` (dVRK `measured_cp`, metres).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// `geometry_msgs/msg/PointStamped` (swab journal entries, metres).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointStamped {
    pub header: Header,
    pub point: Point,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `rosgraph_msgs/msg/Clock` (`/clock`, ROS simulated time).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}

/// `tf2_msgs/msg/TFMessage` (`/tf`, `/tf_static`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `sensor_msgs/msg/JointState` (dVRK `measured_js`: rad, and m for prismatic joints).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/msg/DiagnosticArray` (`/diagnostics`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// `sensor_msgs/msg/Joy` (dVRK pedals: `buttons[0]` 0 released, 1 pressed, 2 clicked).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Joy {
    pub header: Header,
    pub axes: Vec<f32>,
    pub buttons: Vec<i32>,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: Vec<u8>,
    pub is_dense: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ColorRGBA {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Duration {
    pub sec: i32,
    pub nanosec: u32,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UVCoordinate {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/msg/Marker`, Humble … Rolling layout.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    pub r#type: i32,
    pub action: i32,
    pub pose: Pose,
    pub scale: Vector3,
    pub color: ColorRGBA,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub points: Vec<Point>,
    pub colors: Vec<ColorRGBA>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UVCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

/// `sensor_msgs/msg/CompressedImage` (inside Marker).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

impl Marker {
    pub const SPHERE: i32 = 2;
    pub const POINTS: i32 = 8;
    pub const TRIANGLE_LIST: i32 = 11;
    pub const ADD: i32 = 0;
    pub const DELETEALL: i32 = 3;
}

/// `visualization_msgs/msg/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}

/// `safemargin/msg/MarginRisk`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MarginRisk {
    pub header: Header,
    pub tolerance: f64,
    pub overall_risk: f64,
    pub overall_risk_upper: f64,
    pub n_registrations: u32,
    pub method: String,
    pub margin_volume_cm3: f64,
    pub kidney_in_margin_cm3: f64,
    pub mahalanobis_mean: f64,
    pub mahalanobis_std: f64,
    pub registration_rmse_mm: f64,
    pub compute_time_s: f64,
    pub vertex_thickness_mm: Vec<f32>,
    pub vertex_point_risk: Vec<f32>,
    /// The model check: the swab is explained by the error model.
    pub model_consistent: bool,
    /// Its p-value (NaN: the check is off).
    pub model_check_p: f64,
    /// The verdict in words.
    pub model_check: String,
    /// The structures at risk under this margin, one entry each.
    pub structure_names: Vec<String>,
    pub structure_tolerances: Vec<f64>,
    pub structure_risks: Vec<f64>,
    pub structure_risk_uppers: Vec<f64>,
    pub structure_conflicts: Vec<bool>,
    /// The swab the margin was computed from, and the ensemble's RMS error at the tumor.
    pub swab_points: u32,
    pub error_rms_at_tumor_mm: f64,
}

/// `safemargin/msg/SwabConvergence`: one entry per preview since the swab began.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SwabConvergence {
    pub header: Header,
    pub swab_points: Vec<u32>,
    pub error_rms_at_tumor_mm: Vec<f64>,
    pub predicted_error_rms_mm: Vec<f64>,
    pub overall_risk_upper: Vec<f64>,
    pub margin_volume_cm3: Vec<f64>,
    pub compute_time_s: Vec<f64>,
}

/// `safemargin/msg/Status`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Status {
    pub header: Header,
    pub state: String,
    pub points: u32,
    pub dropped: u32,
    pub received: u32,
    pub progress: f32,
    pub message: String,
    pub preview_running: bool,
    pub previews: u32,
}

/// `safemargin/msg/ToolClearance`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ToolClearance {
    pub header: Header,
    pub to_cut_surface_mm: f64,
    pub to_tumor_mm: f64,
}

/// `safemargin/srv/ComputeMargin` request.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ComputeMarginRequest {
    pub risk_tolerance: f64,
    pub n_registrations: u32,
    pub method: String,
    pub seed: u64,
}

/// `safemargin/srv/ComputeMargin` response.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ComputeMarginResponse {
    pub success: bool,
    pub message: String,
    pub overall_risk: f64,
    pub overall_risk_upper: f64,
    pub margin_volume_cm3: f64,
    pub registration_rmse_mm: f64,
    pub elapsed_s: f64,
    /// The model check's verdict and p-value (see [`MarginRisk`]).
    pub model_consistent: bool,
    pub model_check_p: f64,
}

/// `safemargin/action/ComputeMargin` goal: the service's request.
pub type ComputeMarginGoal = ComputeMarginRequest;
/// `safemargin/action/ComputeMargin` result: the service's response.
pub type ComputeMarginResult = ComputeMarginResponse;

/// `safemargin/action/ComputeMargin` feedback.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ComputeMarginFeedback {
    pub stage: String,
    pub progress: f32,
    pub members_done: u32,
    pub members_total: u32,
    pub iterations: u32,
    pub current_risk: f64,
}

/// `std_srvs/srv/Trigger` request (an empty ROS message carries one dummy byte).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TriggerRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `std_srvs/srv/Trigger` response.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}

/// Largest CDR payload decoded from the network or a bag (16 MiB).
pub const MAX_CDR_BYTES: usize = 16 << 20;

/// Decode a CDR payload with its 4-byte encapsulation header (CDR_LE `00 01`, CDR_BE
/// `00 00`). Never panics: malformed input is an error.
pub fn decode_cdr<T: serde::de::DeserializeOwned>(d: &[u8]) -> Result<T, String> {
    if d.len() < 4 {
        return Err(format!("CDR payload of {} bytes is shorter than its 4-byte header", d.len()));
    }
    if d.len() > MAX_CDR_BYTES {
        return Err(format!("CDR payload of {} bytes exceeds the {MAX_CDR_BYTES}-byte limit", d.len()));
    }
    match (d[0], d[1]) {
        (0, 1) => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(&d[4..]).map(|v| v.0).map_err(|e| e.to_string()),
        (0, 0) => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(&d[4..]).map(|v| v.0).map_err(|e| e.to_string()),
        (a, b) => Err(format!("CDR encapsulation {a:02x}{b:02x} is not supported (CDR_LE or CDR_BE)")),
    }
}

/// Encode as CDR_LE with the encapsulation header (the bytes rosbag2 stores).
pub fn encode_cdr<T: Serialize>(v: &T) -> Result<Vec<u8>, String> {
    let mut out = vec![0u8, 1, 0, 0];
    out.extend(cdr_encoding::to_vec::<T, byteorder::LittleEndian>(v).map_err(|e| e.to_string())?);
    Ok(out)
}

/// `.msg` definitions (rosbag2 `ros2msg` schemas: the type's text, then each nested type
/// once after a line of 80 `=` and `MSG: pkg/Type`).
pub mod definitions {
    pub const TIME: &str = "int32 sec\nuint32 nanosec\n";
    pub const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
    pub const POINT: &str = "float64 x\nfloat64 y\nfloat64 z\n";
    pub const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
    pub const POSE: &str = "Point position\nQuaternion orientation\n";
    pub const POSE_STAMPED: &str = "std_msgs/Header header\nPose pose\n";
    pub const POINT_STAMPED: &str = "std_msgs/Header header\nPoint point\n";
    pub const JOY: &str = "std_msgs/Header header\nfloat32[] axes\nint32[] buttons\n";

    fn section(name: &str, text: &str) -> String {
        format!("\n{}\nMSG: {name}\n{text}", "=".repeat(80))
    }

    pub fn pose_stamped() -> String {
        let mut s = POSE_STAMPED.to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s += &section("geometry_msgs/Pose", POSE);
        s += &section("geometry_msgs/Point", POINT);
        s += &section("geometry_msgs/Quaternion", QUATERNION);
        s
    }

    pub fn point_stamped() -> String {
        let mut s = POINT_STAMPED.to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s += &section("geometry_msgs/Point", POINT);
        s
    }

    pub fn transform_stamped() -> String {
        let mut s = "std_msgs/Header header\nstring child_frame_id\nTransform transform\n".to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s += &section("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n");
        s += &section("geometry_msgs/Vector3", POINT);
        s += &section("geometry_msgs/Quaternion", QUATERNION);
        s
    }

    pub fn tf_message() -> String {
        let mut s = "geometry_msgs/TransformStamped[] transforms\n".to_string();
        s += &section("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n");
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s += &section("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n");
        s += &section("geometry_msgs/Vector3", POINT);
        s += &section("geometry_msgs/Quaternion", QUATERNION);
        s
    }

    pub fn joint_state() -> String {
        let mut s = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n".to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s
    }

    pub fn image() -> String {
        let mut s = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n".to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s
    }

    pub fn joy() -> String {
        let mut s = JOY.to_string();
        s += &section("std_msgs/Header", HEADER);
        s += &section("builtin_interfaces/Time", TIME);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdr_round_trip_and_known_bytes() {
        let p = PoseStamped { header: Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "PSM1_base".into() }, pose: Pose { position: Point { x: 0.1, y: -0.2, z: 0.3 }, orientation: Quaternion::default() } };
        let b = encode_cdr(&p).unwrap();
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        // stamp (8) + string length (4) + "PSM1_base\0" (10) + pad to 8 (2) + 7 f64 (56)
        assert_eq!(b.len(), 4 + 8 + 4 + 10 + 2 + 56);
        let back: PoseStamped = decode_cdr(&b).unwrap();
        assert_eq!(back, p);
        let m = Marker { r#type: Marker::TRIANGLE_LIST, points: vec![Point::default(); 3], ..Default::default() };
        assert_eq!(decode_cdr::<Marker>(&encode_cdr(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn malformed_cdr_is_an_error() {
        assert!(decode_cdr::<PoseStamped>(&[0, 1]).is_err());
        assert!(decode_cdr::<PoseStamped>(&[7, 7, 0, 0, 1, 2, 3]).is_err());
        let mut b = encode_cdr(&PoseStamped::default()).unwrap();
        b.truncate(b.len() - 9);
        assert!(decode_cdr::<PoseStamped>(&b).is_err());
        // A string length far beyond the payload.
        let evil = [0u8, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0xff, 0xff, 0xff, 0x7f];
        assert!(decode_cdr::<PoseStamped>(&evil).is_err());
    }

    /// Field names of a `.msg` (or one half of a `.srv`) file, in order.
    fn fields(text: &str) -> Vec<String> {
        text.lines()
            .map(|l| l.split('#').next().unwrap_or("").trim())
            .filter(|l| !l.is_empty() && !l.contains('='))
            .map(|l| l.split_whitespace().nth(1).unwrap_or("").to_string())
            .collect()
    }

    fn serde_fields<T: Serialize + Default>() -> Vec<String> {
        // A serializer that records the top-level field names in declaration order.
        struct Names(Vec<String>);
        impl serde::Serializer for &mut Names {
            type Ok = ();
            type Error = serde::de::value::Error;
            type SerializeSeq = serde::ser::Impossible<(), Self::Error>;
            type SerializeTuple = serde::ser::Impossible<(), Self::Error>;
            type SerializeTupleStruct = serde::ser::Impossible<(), Self::Error>;
            type SerializeTupleVariant = serde::ser::Impossible<(), Self::Error>;
            type SerializeMap = serde::ser::Impossible<(), Self::Error>;
            type SerializeStruct = Self;
            type SerializeStructVariant = serde::ser::Impossible<(), Self::Error>;
            fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self, Self::Error> {
                Ok(self)
            }
            fn serialize_bool(self, _: bool) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_i8(self, _: i8) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_i16(self, _: i16) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_i32(self, _: i32) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_i64(self, _: i64) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_u8(self, _: u8) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_u16(self, _: u16) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_u32(self, _: u32) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_u64(self, _: u64) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_f32(self, _: f32) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_f64(self, _: f64) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_char(self, _: char) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_str(self, _: &str) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_bytes(self, _: &[u8]) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_none(self) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_some<T: ?Sized + Serialize>(self, _: &T) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_unit(self) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_unit_struct(self, _: &'static str) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_unit_variant(self, _: &'static str, _: u32, _: &'static str) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_newtype_struct<T: ?Sized + Serialize>(self, _: &'static str, _: &T) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_newtype_variant<T: ?Sized + Serialize>(self, _: &'static str, _: u32, _: &'static str, _: &T) -> Result<(), Self::Error> { Ok(()) }
            fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, Self::Error> { Err(serde::ser::Error::custom("seq")) }
            fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, Self::Error> { Err(serde::ser::Error::custom("tuple")) }
            fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeTupleStruct, Self::Error> { Err(serde::ser::Error::custom("tuple")) }
            fn serialize_tuple_variant(self, _: &'static str, _: u32, _: &'static str, _: usize) -> Result<Self::SerializeTupleVariant, Self::Error> { Err(serde::ser::Error::custom("tuple")) }
            fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, Self::Error> { Err(serde::ser::Error::custom("map")) }
            fn serialize_struct_variant(self, _: &'static str, _: u32, _: &'static str, _: usize) -> Result<Self::SerializeStructVariant, Self::Error> { Err(serde::ser::Error::custom("variant")) }
        }
        impl serde::ser::SerializeStruct for &mut Names {
            type Ok = ();
            type Error = serde::de::value::Error;
            fn serialize_field<T: ?Sized + Serialize>(&mut self, key: &'static str, _: &T) -> Result<(), Self::Error> {
                self.0.push(key.trim_start_matches("r#").to_string());
                Ok(())
            }
            fn end(self) -> Result<(), Self::Error> {
                Ok(())
            }
        }
        let mut n = Names(Vec::new());
        T::default().serialize(&mut n).unwrap();
        n.0
    }

    #[test]
    fn serde_structs_match_the_interface_files() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("msg");
        let read = |p: &str| std::fs::read_to_string(dir.join(p)).unwrap();
        assert_eq!(serde_fields::<MarginRisk>(), fields(&read("msg/MarginRisk.msg")));
        assert_eq!(serde_fields::<Status>(), fields(&read("msg/Status.msg")));
        assert_eq!(serde_fields::<ToolClearance>(), fields(&read("msg/ToolClearance.msg")));
        assert_eq!(serde_fields::<SwabConvergence>(), fields(&read("msg/SwabConvergence.msg")));
        let srv = read("srv/ComputeMargin.srv");
        let (req, resp) = srv.split_once("\n---\n").unwrap();
        assert_eq!(serde_fields::<ComputeMarginRequest>(), fields(req));
        assert_eq!(serde_fields::<ComputeMarginResponse>(), fields(resp));
        let action = read("action/ComputeMargin.action");
        let parts: Vec<&str> = action.split("\n---\n").collect();
        assert_eq!(parts.len(), 3, "goal, result, feedback");
        assert_eq!(serde_fields::<ComputeMarginGoal>(), fields(parts[0]));
        assert_eq!(serde_fields::<ComputeMarginResult>(), fields(parts[1]));
        assert_eq!(serde_fields::<ComputeMarginFeedback>(), fields(parts[2]));
        let cmake = read("CMakeLists.txt");
        for f in ["msg/MarginRisk.msg", "msg/Status.msg", "msg/ToolClearance.msg", "msg/SwabConvergence.msg", "srv/ComputeMargin.srv", "action/ComputeMargin.action"] {
            assert!(cmake.contains(f), "CMakeLists.txt must generate {f}");
        }
    }
}
