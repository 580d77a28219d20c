//! The swab journal: every accepted swab point is appended, as it arrives, to a rosbag2 MCAP
//! bag (`geometry_msgs/msg/PoseStamped`, metres, robot frame, with the tool's orientation when
//! the sample had one, else the zero quaternion) written in durable mode; journals of the
//! earlier `geometry_msgs/msg/PointStamped` topic are read too. A
//! node killed mid-swab resumes from the newest journal with the same points; clearing the
//! swab starts a new journal and keeps the old one.

use std::path::{Path, PathBuf};

use crate::bag::{qos_yaml, read_bag, BagWriter, TopicSpec};
use crate::error::BagError;
use crate::math::{Point3, UnitQuat};
use crate::ros::msgs::{decode_cdr, definitions, encode_cdr, Header, Point, PointStamped, Pose, PoseStamped, Quaternion, Time};

/// The journal's topic: one PoseStamped per accepted point.
pub const JOURNAL_TOPIC: &str = "/safemargin/swab_journal_pose";
/// The topic of journals written before orientations were kept (PointStamped).
pub const JOURNAL_TOPIC_POINTS: &str = "/safemargin/swab_journal";

/// Marker file inside a journal that is still re-recording an older one.
const COPYING: &str = "COPYING";

pub struct SwabJournal {
    dir: PathBuf,
    writer: BagWriter,
}

fn spec() -> Vec<TopicSpec> {
    vec![TopicSpec { name: JOURNAL_TOPIC.into(), type_name: "geometry_msgs/msg/PoseStamped".into(), schema: definitions::pose_stamped(), qos_yaml: qos_yaml(true, false, 100) }]
}

/// Journal bags are `swab_NNNNNN` directories; the newest has the largest number.
fn journals(root: &Path) -> Vec<(u64, PathBuf)> {
    let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(root)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            name.strip_prefix("swab_").and_then(|n| n.parse::<u64>().ok()).map(|n| (n, e.path()))
        })
        .collect();
    v.sort();
    v
}

/// A recovered point: stamp (ns), position (robot mm), the tool's orientation if it had one.
pub type JournalPoint = (i64, Point3, Option<UnitQuat>);

/// Points recovered from a journal, and their frame.
pub struct Recovered {
    pub frame: Option<String>,
    pub points: Vec<JournalPoint>,
    pub truncated: bool,
    pub from: Option<PathBuf>,
}

impl SwabJournal {
    /// Open the journal directory: recover the newest journal's points (if any) and continue
    /// in a fresh bag that first re-records them, so the newest journal is always complete.
    pub fn open(root: &Path) -> Result<(Self, Recovered), BagError> {
        std::fs::create_dir_all(root).map_err(|e| BagError::Io { path: root.to_path_buf(), source: e })?;
        let existing = journals(root);
        let mut rec = Recovered { frame: None, points: Vec::new(), truncated: false, from: None };
        // A journal still marked COPYING was cut short while it re-recorded an older one
        // (a kill right after a restart): the newest complete journal is the source.
        if let Some((_, p)) = existing.iter().rev().find(|(_, p)| !p.join(COPYING).exists()) {
            match read_bag(p) {
                Ok((info, msgs)) => {
                    rec.truncated = info.truncated;
                    rec.from = Some(p.clone());
                    for m in &msgs {
                        let got = if m.topic == JOURNAL_TOPIC {
                            decode_cdr::<PoseStamped>(&m.data).ok().map(|ps| {
                                let s = crate::ros::convert::tool_sample(&ps);
                                (ps.header, s.position_mm, s.orientation)
                            })
                        } else if m.topic == JOURNAL_TOPIC_POINTS {
                            decode_cdr::<PointStamped>(&m.data).ok().map(|ps| (ps.header, Point3::new(ps.point.x * 1000.0, ps.point.y * 1000.0, ps.point.z * 1000.0), None))
                        } else {
                            None
                        };
                        if let Some((header, pt, q)) = got {
                            if pt.coords.iter().all(|c| c.is_finite()) {
                                rec.frame.get_or_insert(header.frame_id.clone());
                                rec.points.push((header.stamp.to_ns(), pt, q));
                            }
                        }
                    }
                }
                Err(e) => tracing::warn!("journal {} unreadable, starting fresh: {e}", p.display()),
            }
        }
        let next = existing.last().map_or(0, |(n, _)| n + 1);
        let dir = root.join(format!("swab_{next:06}"));
        let mut j = Self { dir: root.to_path_buf(), writer: BagWriter::create(&dir, &spec(), true)? };
        let marker = dir.join(COPYING);
        std::fs::write(&marker, b"re-recording an older journal; incomplete while this file exists\n").map_err(|e| BagError::Io { path: marker.clone(), source: e })?;
        let frame = rec.frame.clone().unwrap_or_default();
        for (s, p, q) in &rec.points {
            j.append(*s, &frame, p, q.as_ref())?;
        }
        // Every point is in the new journal (durable writes): it is now the complete one.
        std::fs::remove_file(&marker).map_err(|e| BagError::Io { path: marker, source: e })?;
        Ok((j, rec))
    }

    /// Append one accepted point (robot mm) and the tool's orientation, if it had one (the
    /// zero quaternion marks none).
    pub fn append(&mut self, stamp_ns: i64, frame_id: &str, p_mm: &Point3, orientation: Option<&UnitQuat>) -> Result<(), BagError> {
        let orientation = orientation.map_or(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 }, |q| {
            let c = q.quaternion().coords;
            Quaternion { x: c.x, y: c.y, z: c.z, w: c.w }
        });
        let msg = PoseStamped { header: Header { stamp: Time::from_ns(stamp_ns), frame_id: frame_id.into() }, pose: Pose { position: Point { x: p_mm.x / 1000.0, y: p_mm.y / 1000.0, z: p_mm.z / 1000.0 }, orientation } };
        let data = encode_cdr(&msg).map_err(|e| BagError::Invalid { path: self.writer.path().to_path_buf(), msg: e })?;
        let t = stamp_ns.max(0) as u64;
        self.writer.write(JOURNAL_TOPIC, t, t, &data)
    }

    /// Start a new, empty journal (the old one is finished and kept).
    pub fn rotate(self) -> Result<Self, BagError> {
        let dir = self.dir.clone();
        self.writer.finish()?;
        let next = journals(&dir).last().map_or(0, |(n, _)| n + 1);
        Ok(Self { dir: dir.clone(), writer: BagWriter::create(&dir.join(format!("swab_{next:06}")), &spec(), true)? })
    }

    pub fn path(&self) -> &Path {
        self.writer.path()
    }

    /// The current journal's bag directory (`swab_NNNNNN`).
    pub fn bag_dir(&self) -> &Path {
        self.writer.path().parent().unwrap_or(&self.dir)
    }

    /// Finish the current journal (MCAP footer and summary, final `metadata.yaml`): what a
    /// clean shutdown (SIGINT, SIGTERM) leaves. Its points were on disk already.
    pub fn finish(self) -> Result<PathBuf, BagError> {
        self.writer.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn killed_journal_resumes_with_every_point_and_clear_starts_a_new_one() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("journal");
        let (mut j, rec) = SwabJournal::open(&root).unwrap();
        assert!(rec.points.is_empty());
        for i in 0..100 {
            j.append(1_000 + i, "PSM1_base", &Point3::new(i as f64, 2.0, 3.0), (i % 2 == 0).then(|| UnitQuat::from_euler_angles(0.1 * i as f64, 0.2, 0.0)).as_ref()).unwrap();
        }
        // "Kill": drop without finishing (no footer, no final metadata).
        std::mem::forget(j);
        let (j2, rec) = SwabJournal::open(&root).unwrap();
        assert_eq!(rec.points.len(), 100);
        assert!(rec.truncated);
        assert_eq!(rec.frame.as_deref(), Some("PSM1_base"));
        assert!((rec.points[42].1 - Point3::new(42.0, 2.0, 3.0)).norm() < 1e-9);
        assert_eq!(rec.points[42].0, 1_042);
        // The orientations come back where they were given, and only there.
        let q = rec.points[42].2.expect("point 42 had an orientation");
        assert!(q.angle_to(&UnitQuat::from_euler_angles(4.2, 0.2, 0.0)) < 1e-9);
        assert!(rec.points[43].2.is_none());
        // Clear: a new empty journal; the old ones are kept.
        let j3 = j2.rotate().unwrap();
        drop(j3);
        let (_, rec) = SwabJournal::open(&root).unwrap();
        assert_eq!(rec.points.len(), 0);
        assert!(journals(&root).len() >= 3);
    }

    /// A journal of the earlier PointStamped topic resumes with its points (no orientations).
    #[test]
    fn a_journal_of_points_only_still_resumes() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("journal");
        let old = root.join("swab_000000");
        let topics = vec![TopicSpec { name: JOURNAL_TOPIC_POINTS.into(), type_name: "geometry_msgs/msg/PointStamped".into(), schema: definitions::point_stamped(), qos_yaml: qos_yaml(true, false, 100) }];
        let mut w = BagWriter::create(&old, &topics, true).unwrap();
        for i in 0..20i64 {
            let msg = encode_cdr(&PointStamped { header: Header { stamp: Time::from_ns(5_000 + i), frame_id: "PSM1_base".into() }, point: Point { x: i as f64 / 1000.0, y: 0.0, z: 0.0 } }).unwrap();
            w.write(JOURNAL_TOPIC_POINTS, 5_000 + i as u64, 5_000 + i as u64, &msg).unwrap();
        }
        w.finish().unwrap();
        let (_, rec) = SwabJournal::open(&root).unwrap();
        assert_eq!(rec.points.len(), 20);
        assert!((rec.points[7].1 - Point3::new(7.0, 0.0, 0.0)).norm() < 1e-9 && rec.points[7].2.is_none());
    }

    #[test]
    fn a_kill_while_a_journal_is_re_recorded_loses_nothing() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("journal");
        let (mut j, _) = SwabJournal::open(&root).unwrap();
        for i in 0..50 {
            j.append(1_000 + i, "PSM1_base", &Point3::new(i as f64, 0.0, 0.0), None).unwrap();
        }
        std::mem::forget(j);
        // A restart killed while copying: a newer journal with only some points, still
        // marked COPYING.
        let partial = root.join("swab_000001");
        let mut w = BagWriter::create(&partial, &spec(), true).unwrap();
        std::fs::write(partial.join(COPYING), b"x").unwrap();
        let msg = encode_cdr(&PoseStamped { header: Header { stamp: Time::from_ns(1_000), frame_id: "PSM1_base".into() }, pose: Pose::default() }).unwrap();
        w.write(JOURNAL_TOPIC, 1_000, 1_000, &msg).unwrap();
        std::mem::forget(w);
        let (j2, rec) = SwabJournal::open(&root).unwrap();
        assert_eq!(rec.points.len(), 50, "recovered from the complete journal, not the partial copy");
        assert!(!j2.path().join(COPYING).exists(), "the new journal is complete");
        drop(j2);
        let (_, rec) = SwabJournal::open(&root).unwrap();
        assert_eq!(rec.points.len(), 50);
    }
}
