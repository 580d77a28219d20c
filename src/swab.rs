//! Swab accumulation from tool-tip kinematics, independent of ROS: validates each sample
//! (dVRK marks invalid samples with stamp 0), keeps the workspace box, a minimum spacing
//! between accepted points and a maximum count, and counts what it drops and why. The ROS
//! node, the bag replay and the tests all feed this same type.

use serde::{Deserialize, Serialize};

use crate::math::{Point3, UnitQuat, Vector3};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SwabFilterConfig {
    /// Workspace box in the robot frame (mm); samples outside are dropped.
    pub workspace_min_mm: [f64; 3],
    pub workspace_max_mm: [f64; 3],
    /// A sample closer than this to the last accepted point is dropped (mm).
    pub min_spacing_mm: f64,
    /// Accepted points beyond this are dropped.
    pub max_points: usize,
    /// Only accept this frame (`""`: the frame of the first accepted sample).
    pub frame_id: String,
}

impl Default for SwabFilterConfig {
    fn default() -> Self {
        Self { workspace_min_mm: [-1000.0; 3], workspace_max_mm: [1000.0; 3], min_spacing_mm: 0.5, max_points: 20_000, frame_id: String::new() }
    }
}

/// One tool-tip sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolSample {
    /// Header stamp (ns); 0 marks an invalid sample (dVRK ≥ 2.4 / cisst-ros 4).
    pub stamp_ns: i64,
    pub frame_id: String,
    pub position_mm: Point3,
    /// The tool's orientation (`robot_from_tool`, the tool axis its z axis), when the sample
    /// carried a valid one.
    pub orientation: Option<UnitQuat>,
}

/// What happened to a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Accepted,
    NotRecording,
    InvalidStamp,
    NonFinite,
    WrongFrame,
    OutsideWorkspace,
    TooClose,
    Full,
}

/// Counts of dropped samples by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct DropCounts {
    pub not_recording: u64,
    pub invalid_stamp: u64,
    pub non_finite: u64,
    pub wrong_frame: u64,
    pub outside_workspace: u64,
    pub too_close: u64,
    pub full: u64,
}

impl DropCounts {
    /// Drops that indicate bad data (not gating or spacing).
    pub fn rejected(&self) -> u64 {
        self.invalid_stamp + self.non_finite + self.wrong_frame + self.outside_workspace + self.full
    }
    pub fn total(&self) -> u64 {
        self.rejected() + self.not_recording + self.too_close
    }
}

/// The accumulating swab.
#[derive(Debug, Clone)]
pub struct SwabRecorder {
    pub config: SwabFilterConfig,
    points: Vec<Point3>,
    orientations: Vec<Option<UnitQuat>>,
    stamps_ns: Vec<i64>,
    frame: Option<String>,
    recording: bool,
    pub dropped: DropCounts,
}

impl SwabRecorder {
    pub fn new(config: SwabFilterConfig) -> Self {
        let frame = (!config.frame_id.is_empty()).then(|| config.frame_id.clone());
        Self { config, points: Vec::new(), orientations: Vec::new(), stamps_ns: Vec::new(), frame, recording: false, dropped: DropCounts::default() }
    }

    pub fn set_recording(&mut self, on: bool) {
        self.recording = on;
    }
    pub fn is_recording(&self) -> bool {
        self.recording
    }
    pub fn points(&self) -> &[Point3] {
        &self.points
    }
    /// The tool axis at every point (the orientations' z axes), or empty unless every point
    /// had an orientation.
    pub fn tool_axes(&self) -> Vec<Vector3> {
        if self.orientations.is_empty() || self.orientations.iter().any(Option::is_none) {
            return Vec::new();
        }
        self.orientations.iter().flatten().map(|q| q * Vector3::z()).collect()
    }

    pub fn frame(&self) -> Option<&str> {
        self.frame.as_deref()
    }

    /// Forget the points (the frame choice and counts are reset too).
    pub fn clear(&mut self) {
        self.points.clear();
        self.orientations.clear();
        self.stamps_ns.clear();
        self.frame = (!self.config.frame_id.is_empty()).then(|| self.config.frame_id.clone());
        self.dropped = DropCounts::default();
    }

    /// Restore points from a journal (already validated when first accepted).
    pub fn restore(&mut self, frame: Option<String>, points: impl IntoIterator<Item = (i64, Point3, Option<UnitQuat>)>) {
        if self.frame.is_none() {
            self.frame = frame;
        }
        for (s, p, q) in points {
            self.stamps_ns.push(s);
            self.points.push(p);
            self.orientations.push(q);
        }
    }

    /// Judge and maybe keep a sample.
    pub fn offer(&mut self, s: &ToolSample) -> Verdict {
        let v = self.judge(s);
        match v {
            Verdict::Accepted => {
                if self.frame.is_none() {
                    self.frame = Some(s.frame_id.clone());
                }
                self.points.push(s.position_mm);
                self.orientations.push(s.orientation);
                self.stamps_ns.push(s.stamp_ns);
            }
            Verdict::NotRecording => self.dropped.not_recording += 1,
            Verdict::InvalidStamp => self.dropped.invalid_stamp += 1,
            Verdict::NonFinite => self.dropped.non_finite += 1,
            Verdict::WrongFrame => self.dropped.wrong_frame += 1,
            Verdict::OutsideWorkspace => self.dropped.outside_workspace += 1,
            Verdict::TooClose => self.dropped.too_close += 1,
            Verdict::Full => self.dropped.full += 1,
        }
        v
    }

    fn judge(&self, s: &ToolSample) -> Verdict {
        if !self.recording {
            return Verdict::NotRecording;
        }
        if s.stamp_ns == 0 {
            return Verdict::InvalidStamp;
        }
        let p = s.position_mm;
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Verdict::NonFinite;
        }
        if let Some(f) = &self.frame {
            if *f != s.frame_id {
                return Verdict::WrongFrame;
            }
        }
        let (lo, hi) = (self.config.workspace_min_mm, self.config.workspace_max_mm);
        if (0..3).any(|a| p[a] < lo[a] || p[a] > hi[a]) {
            return Verdict::OutsideWorkspace;
        }
        if self.points.len() >= self.config.max_points {
            return Verdict::Full;
        }
        if let Some(last) = self.points.last() {
            if (p - last).norm() < self.config.min_spacing_mm {
                return Verdict::TooClose;
            }
        }
        Verdict::Accepted
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(stamp: i64, frame: &str, x: f64) -> ToolSample {
        ToolSample { stamp_ns: stamp, frame_id: frame.into(), position_mm: Point3::new(x, 0.0, 0.0), orientation: None }
    }

    #[test]
    fn filters_and_counts() {
        let mut r = SwabRecorder::new(SwabFilterConfig { max_points: 3, workspace_max_mm: [100.0; 3], ..Default::default() });
        assert_eq!(r.offer(&s(1, "PSM1_base", 0.0)), Verdict::NotRecording);
        r.set_recording(true);
        assert_eq!(r.offer(&s(0, "PSM1_base", 0.0)), Verdict::InvalidStamp);
        assert_eq!(r.offer(&s(1, "PSM1_base", f64::NAN)), Verdict::NonFinite);
        assert_eq!(r.offer(&s(1, "PSM1_base", f64::INFINITY)), Verdict::NonFinite);
        assert_eq!(r.offer(&s(1, "PSM1_base", 0.0)), Verdict::Accepted);
        assert_eq!(r.frame(), Some("PSM1_base"));
        assert_eq!(r.offer(&s(2, "ECM", 5.0)), Verdict::WrongFrame);
        assert_eq!(r.offer(&s(2, "PSM1_base", 0.2)), Verdict::TooClose);
        assert_eq!(r.offer(&s(2, "PSM1_base", 500.0)), Verdict::OutsideWorkspace);
        assert_eq!(r.offer(&s(3, "PSM1_base", 1.0)), Verdict::Accepted);
        assert_eq!(r.offer(&s(4, "PSM1_base", 2.0)), Verdict::Accepted);
        assert_eq!(r.offer(&s(5, "PSM1_base", 3.0)), Verdict::Full);
        assert_eq!(r.points().len(), 3);
        assert_eq!(r.dropped, DropCounts { not_recording: 1, invalid_stamp: 1, non_finite: 2, wrong_frame: 1, outside_workspace: 1, too_close: 1, full: 1 });
        r.clear();
        assert!(r.points().is_empty() && r.frame().is_none());
    }
}
