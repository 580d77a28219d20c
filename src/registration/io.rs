//! Registration inputs: the swab CSV (robot-frame points in mm) and rigid transform files.
//!
//! Swab CSV: a header naming the columns (`x,y,z`, or `x_mm,y_mm,z_mm`; other columns such
//! as a time stamp are ignored), then one point per row. Optionally the tool's orientation
//! at each point, as four more columns `qx,qy,qz,qw`: the unit quaternion of the tool-tip
//! frame in the robot frame (what a dVRK `measured_cp` PoseStamped carries; the tool axis is
//! that frame's z axis). All four or none; each row's must be finite and of unit length
//! (within 1e-3; it is normalised).
//!
//! Transform files (`image_from_robot` unless said otherwise), either
//! * JSON `{"matrix": [[r00,r01,r02,t0],[…],[…],[0,0,0,1]]}` or
//!   `{"translation": [x,y,z], "quaternion": [qx,qy,qz,qw]}`, or
//! * text with 16 numbers (row-major 4×4) or 7 numbers (tx ty tz qx qy qz qw).

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{InputError, OutputError};
use crate::math::{iso_from_matrix, Iso3, Matrix4, Point3, UnitQuat, Vector3};

/// Largest swab accepted.
pub const MAX_SWAB_POINTS: usize = 1_000_000;

/// A swab as read: the points and, when the file has them, the tool's orientation at each.
#[derive(Debug, Clone, PartialEq)]
pub struct Swab {
    pub points: Vec<Point3>,
    /// `robot_from_tool` per point (the tool axis is its z axis), when the file gave them.
    pub orientations: Option<Vec<UnitQuat>>,
}

impl Swab {
    /// The angle (deg) within which the tool axis stayed: the largest angle of any point's
    /// axis from the mean axis (`None` without orientations). A tool-tip offset along the
    /// axis can be told from a translation only when this is large.
    pub fn tool_axis_spread_deg(&self) -> Option<f64> {
        self.orientations.as_ref()?;
        axis_spread_deg(&self.tool_axes())
    }

    /// The tool axis at each point (the orientations' z axes; empty without orientations).
    pub fn tool_axes(&self) -> Vec<Vector3> {
        self.orientations.as_ref().map_or_else(Vec::new, |q| q.iter().map(|r| r * Vector3::z()).collect())
    }

    /// A swab whose orientations are the shortest rotations taking z onto `axes` (the roll
    /// about the axis is not known and does not matter).
    pub fn with_axes(points: Vec<Point3>, axes: &[Vector3]) -> Self {
        let orientations = (axes.len() == points.len() && !axes.is_empty()).then(|| axes.iter().map(orientation_of_axis).collect());
        Swab { points, orientations }
    }
}

/// The shortest rotation taking z onto the tool axis `a` (half a turn about x for −z).
pub fn orientation_of_axis(a: &Vector3) -> UnitQuat {
    UnitQuat::rotation_between(&Vector3::z(), a).unwrap_or_else(|| UnitQuat::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI))
}

/// The largest angle (deg) of any tool axis from their mean (`None` for no axes): a tool-tip
/// offset along the axis can be told from a translation only when the axis turns.
pub fn axis_spread_deg(axes: &[Vector3]) -> Option<f64> {
    let mean = axes.iter().fold(Vector3::zeros(), |a, v| a + v);
    let m = mean.try_normalize(1e-12)?;
    Some(axes.iter().map(|a| a.dot(&m).clamp(-1.0, 1.0).acos().to_degrees()).fold(0.0, f64::max))
}

pub fn read_swab_csv(path: &Path) -> Result<Vec<Point3>, InputError> {
    Ok(read_swab(path)?.points)
}

/// The swab and its orientations (see the module's documentation).
pub fn read_swab(path: &Path) -> Result<Swab, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::Io { path: path.to_path_buf(), source: e })?;
    parse_swab(&text, path)
}

pub fn parse_swab_csv(text: &str, path: &Path) -> Result<Vec<Point3>, InputError> {
    Ok(parse_swab(text, path)?.points)
}

pub fn parse_swab(text: &str, path: &Path) -> Result<Swab, InputError> {
    let perr = |line: usize, msg: String| InputError::Parse { path: path.to_path_buf(), line, msg };
    // RFC 4180 with the csv crate: quoted fields (commas and quotes inside), a UTF-8 byte
    // order mark, blank lines and '#' comment lines.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut rdr = csv::ReaderBuilder::new().has_headers(true).comment(Some(b'#')).trim(csv::Trim::All).from_reader(text.as_bytes());
    // The file's own line of a byte offset: the csv crate's line count leaves out blank and
    // comment lines. Counted only for an error.
    // A record's position is where the reader started looking for it: the blank and comment
    // lines it passed over are skipped first.
    let line_at = |byte: u64| {
        let mut at = (byte as usize).min(text.len());
        while let Some(rest) = text.get(at..) {
            let line = rest.split('\n').next().unwrap_or("");
            if rest.len() > line.len() && (line.trim().is_empty() || line.trim_start().starts_with('#')) {
                at += line.len() + 1;
            } else {
                break;
            }
        }
        text.as_bytes()[..at.min(text.len())].iter().filter(|&&b| b == b'\n').count() + 1
    };
    let line_of = |e: &csv::Error| e.position().map_or(0, |p| line_at(p.byte()));
    let header = rdr.headers().map_err(|e| perr(line_of(&e), e.to_string()))?.clone();
    if header.is_empty() || header.iter().all(str::is_empty) {
        return Err(InputError::Invalid { path: path.to_path_buf(), msg: "empty swab file (expected a header 'x,y,z')".into() });
    }
    let names: Vec<String> = header.iter().map(str::to_lowercase).collect();
    let col = |want: &str| names.iter().position(|n| n == want || *n == format!("{want}_mm"));
    let (Some(cx), Some(cy), Some(cz)) = (col("x"), col("y"), col("z")) else {
        let shown: String = names.join(",").chars().take(100).collect();
        return Err(perr(header.position().map_or(1, |p| p.line() as usize), format!("header must name columns x,y,z (in mm), got '{shown}'")));
    };
    let quat: Vec<Option<usize>> = ["qx", "qy", "qz", "qw"].iter().map(|q| names.iter().position(|n| n == q)).collect();
    let qcols: Option<Vec<usize>> = match quat.iter().filter(|c| c.is_some()).count() {
        0 => None,
        4 => Some(quat.iter().flatten().copied().collect()),
        _ => {
            let have: Vec<&str> = ["qx", "qy", "qz", "qw"].iter().zip(&quat).filter(|(_, c)| c.is_some()).map(|(n, _)| *n).collect();
            return Err(perr(header.position().map_or(1, |p| p.line() as usize), format!("orientation columns must be all of qx,qy,qz,qw or none; the header has only {}", have.join(","))));
        }
    };
    let mut pts = Vec::new();
    let mut orientations = Vec::new();
    let mut record = csv::StringRecord::new();
    loop {
        match rdr.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => {
                let msg = match e.kind() {
                    csv::ErrorKind::UnequalLengths { len, expected_len, .. } => format!("{len} fields, the header has {expected_len}"),
                    _ => e.to_string(),
                };
                return Err(perr(line_of(&e), msg));
            }
        }
        let at = record.position().map_or(0, |p| p.byte());
        let rerr = |msg: String| perr(line_at(at), msg);
        let mut v = [0.0; 3];
        for (a, &c) in [cx, cy, cz].iter().enumerate() {
            let s = record.get(c).unwrap_or_default();
            let x: f64 = s.parse().map_err(|_| rerr(format!("column {} '{}' is not a number", names[c], s.chars().take(40).collect::<String>())))?;
            if !x.is_finite() {
                return Err(rerr(format!("column {} is {x}: coordinates must be finite", names[c])));
            }
            v[a] = x;
        }
        pts.push(Point3::new(v[0], v[1], v[2]));
        if let Some(qc) = &qcols {
            let mut q = [0.0f64; 4];
            for (a, &c) in qc.iter().enumerate() {
                let s = record.get(c).unwrap_or_default();
                q[a] = s.parse().map_err(|_| rerr(format!("column {} '{}' is not a number", names[c], s.chars().take(40).collect::<String>())))?;
            }
            let qn = nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]);
            let n = qn.norm();
            if !(n.is_finite() && (n - 1.0).abs() <= 1e-3) {
                return Err(rerr(format!("orientation (qx, qy, qz, qw) = {q:?} must be a finite unit quaternion (its norm is {n})")));
            }
            orientations.push(UnitQuat::from_quaternion(qn));
        }
        if pts.len() > MAX_SWAB_POINTS {
            return Err(InputError::Invalid { path: path.to_path_buf(), msg: format!("more than {MAX_SWAB_POINTS} swab points") });
        }
    }
    Ok(Swab { points: pts, orientations: qcols.map(|_| orientations) })
}

pub fn write_swab_csv(path: &Path, points: &[Point3]) -> Result<(), OutputError> {
    write_swab(path, &Swab { points: points.to_vec(), orientations: None })
}

/// Write a swab (with its orientation columns when it has them); [`read_swab`] reads it back
/// exactly (shortest round-trip formatting of every number).
pub fn write_swab(path: &Path, swab: &Swab) -> Result<(), OutputError> {
    if let Some(o) = swab.orientations.as_ref().filter(|o| o.len() != swab.points.len()) {
        return Err(OutputError::Other { path: path.to_path_buf(), msg: format!("{} orientations for {} swab points", o.len(), swab.points.len()) });
    }
    let mut s = String::from(if swab.orientations.is_some() { "x,y,z,qx,qy,qz,qw\n" } else { "x,y,z\n" });
    for (i, p) in swab.points.iter().enumerate() {
        s.push_str(&format!("{},{},{}", p.x, p.y, p.z));
        if let Some(q) = swab.orientations.as_ref().and_then(|o| o.get(i)) {
            let c = q.quaternion().coords;
            s.push_str(&format!(",{},{},{},{}", c.x, c.y, c.z, c.w));
        }
        s.push('\n');
    }
    std::fs::write(path, s).map_err(|e| OutputError::io(path, e))
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TransformJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frame: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    matrix: Option<[[f64; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    translation: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    quaternion: Option<[f64; 4]>,
}

fn from_translation_quaternion(t: [f64; 3], q: [f64; 4], path: &Path) -> Result<Iso3, InputError> {
    let qn = nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]);
    let n = qn.norm();
    if !(n.is_finite() && (n - 1.0).abs() < 1e-3) || !t.iter().all(|v| v.is_finite()) {
        return Err(InputError::Invalid { path: path.to_path_buf(), msg: format!("quaternion {q:?} must be finite and of unit length (x, y, z, w)") });
    }
    Ok(Iso3::from_parts(Vector3::from(t).into(), UnitQuat::from_quaternion(qn)))
}

fn from_matrix(m: [[f64; 4]; 4], path: &Path) -> Result<Iso3, InputError> {
    let mm = Matrix4::from_fn(|r, c| m[r][c]);
    iso_from_matrix(&mm, 1e-4).ok_or_else(|| InputError::Invalid {
        path: path.to_path_buf(),
        msg: "the 4×4 matrix is not a rigid transform (rotation block must be orthonormal with det +1, last row 0 0 0 1)".into(),
    })
}

pub fn read_transform(path: &Path) -> Result<Iso3, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::Io { path: path.to_path_buf(), source: e })?;
    parse_transform(&text, path)
}

pub fn parse_transform(text: &str, path: &Path) -> Result<Iso3, InputError> {
    let invalid = |msg: String| InputError::Invalid { path: path.to_path_buf(), msg };
    if text.trim_start().starts_with('{') {
        let j: TransformJson = serde_json::from_str(text).map_err(|e| invalid(format!("transform JSON: {e}")))?;
        return match (j.matrix, j.translation, j.quaternion) {
            (Some(m), _, _) => from_matrix(m, path),
            (None, Some(t), Some(q)) => from_translation_quaternion(t, q, path),
            _ => Err(invalid("transform JSON needs 'matrix' or 'translation' + 'quaternion'".into())),
        };
    }
    let nums: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>().map_err(|_| invalid(format!("'{}' is not a number", s.chars().take(40).collect::<String>()))))
        .collect::<Result<_, _>>()?;
    match nums.len() {
        16 => from_matrix([[nums[0], nums[1], nums[2], nums[3]], [nums[4], nums[5], nums[6], nums[7]], [nums[8], nums[9], nums[10], nums[11]], [nums[12], nums[13], nums[14], nums[15]]], path),
        7 => from_translation_quaternion([nums[0], nums[1], nums[2]], [nums[3], nums[4], nums[5], nums[6]], path),
        n => Err(invalid(format!("{n} numbers: expected 16 (4×4 matrix) or 7 (tx ty tz qx qy qz qw)"))),
    }
}

pub fn transform_json(t: &Iso3, frame: &str) -> String {
    let m = t.to_homogeneous();
    let q = t.rotation;
    let j = TransformJson {
        frame: Some(frame.to_string()),
        matrix: Some([[m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(0, 3)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)], m[(1, 3)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)], m[(2, 3)]], [0.0, 0.0, 0.0, 1.0]]),
        translation: Some([m[(0, 3)], m[(1, 3)], m[(2, 3)]]),
        quaternion: Some([q.i, q.j, q.k, q.w]),
    };
    serde_json::to_string_pretty(&j).unwrap_or_default()
}

pub fn write_transform(path: &Path, t: &Iso3, frame: &str) -> Result<(), OutputError> {
    let mut f = std::fs::File::create(path).map_err(|e| OutputError::io(path, e))?;
    f.write_all(transform_json(t, frame).as_bytes()).map_err(|e| OutputError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rigid_about;

    #[test]
    fn swab_csv_parses_and_rejects_bad_rows() {
        let p = Path::new("swab.csv");
        let pts = parse_swab_csv("t,x,y,z\n0,1,2,3\n\n1,4.5,-6,7e1\n", p).unwrap();
        assert_eq!(pts, vec![Point3::new(1.0, 2.0, 3.0), Point3::new(4.5, -6.0, 70.0)]);
        let e = parse_swab_csv("x,y,z\n1,2,3\n1,NaN,3\n", p).unwrap_err().to_string();
        assert!(e.contains("swab.csv:3") && e.contains("finite"), "{e}");
        let e = parse_swab_csv("x,y,z\n1,2,abc\n", p).unwrap_err().to_string();
        assert!(e.contains("swab.csv:2") && e.contains("abc"), "{e}");
        let e = parse_swab_csv("a,b,c\n1,2,3\n", p).unwrap_err().to_string();
        assert!(e.contains("header"), "{e}");
        let e = parse_swab_csv("x,y,z\n1,2\n", p).unwrap_err().to_string();
        assert!(e.contains("2 fields"), "{e}");
        assert!(parse_swab_csv("", p).is_err());
        // RFC 4180: a byte order mark, quoted names, a quoted field with a comma and quotes
        // inside, a comment line.
        let pts = parse_swab_csv("\u{feff}\"note\",\"x_mm\",y,z\n# tip on the capsule\n\"a, \"\"b\"\"\",1,2,3\n", p).unwrap();
        // Lines are the file's own, blank and comment lines counted.
        let e = parse_swab_csv("x,y,z\n\n# a comment\n1,2,3\n\n1,2,x\n", p).unwrap_err().to_string();
        assert!(e.contains("swab.csv:6"), "{e}");
        assert_eq!(pts, vec![Point3::new(1.0, 2.0, 3.0)]);
        let e = parse_swab_csv("x,y,z\n1,2,3\n\"1,2\",3\n", p).unwrap_err().to_string();
        assert!(e.contains("swab.csv:3") && e.contains("2 fields"), "{e}");
    }

    /// The orientation columns: a round trip through the file, bit for bit; the tool axis's
    /// spread; bad values refused with their line; a header with some of the four refused.
    #[test]
    fn swab_orientation_columns_round_trip_and_bad_values_are_refused_with_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("swab.csv");
        let orientations: Vec<UnitQuat> = (0..5).map(|i| UnitQuat::from_scaled_axis(Vector3::new(0.1 * i as f64, -0.05 * i as f64, 0.3))).collect();
        let swab = Swab { points: (0..5).map(|i| Point3::new(i as f64 * 1.5, -2.0 / 3.0, 1e-3 * i as f64)).collect(), orientations: Some(orientations.clone()) };
        write_swab(&f, &swab).unwrap();
        let back = read_swab(&f).unwrap();
        assert_eq!(back.points, swab.points);
        for (a, b) in back.orientations.as_ref().unwrap().iter().zip(&orientations) {
            assert!(a.angle_to(b) < 1e-12, "{a:?} vs {b:?}");
        }
        // The axis turned by up to 0.4·√1.25 rad about axes across it: ~27°.
        let spread = back.tool_axis_spread_deg().unwrap();
        assert!((10.0..40.0).contains(&spread), "{spread}");
        let fixed = Swab { orientations: Some(vec![orientations[0]; 5]), ..swab.clone() };
        assert!(fixed.tool_axis_spread_deg().unwrap() < 1e-6);
        // Without the columns: none, and the file is the plain x,y,z one.
        write_swab(&f, &Swab { orientations: None, ..swab.clone() }).unwrap();
        assert_eq!(read_swab(&f).unwrap().orientations, None);
        assert!(std::fs::read_to_string(&f).unwrap().starts_with("x,y,z\n"));
        assert!(write_swab(&f, &Swab { orientations: Some(orientations[..2].to_vec()), ..swab }).is_err());
        let p = Path::new("swab.csv");
        let ok = parse_swab("x,y,z,qx,qy,qz,qw\n1,2,3,0,0,0,1\n", p).unwrap();
        assert_eq!(ok.orientations.unwrap()[0], UnitQuat::identity());
        for (text, line, what) in [
            ("x,y,z,qx,qy,qz,qw\n1,2,3,0,0,0,1\n1,2,3,0,0,0,2\n", 3, "unit quaternion"),
            ("x,y,z,qx,qy,qz,qw\n1,2,3,0,0,NaN,1\n", 2, "unit quaternion"),
            ("x,y,z,qx,qy,qz,qw\n1,2,3,0,0,0,1\n# a comment\n\n1,2,3,0,zero,0,1\n", 5, "'zero' is not a number"),
            ("x,y,z,qx,qy,qw\n1,2,3,0,0,1\n", 1, "all of qx,qy,qz,qw"),
        ] {
            let e = parse_swab(text, p).unwrap_err().to_string();
            assert!(e.contains(&format!("swab.csv:{line}")) && e.contains(what), "{e}");
        }
    }

    #[test]
    fn transforms_round_trip_in_every_format() {
        let t = rigid_about(&Point3::new(1.0, 2.0, 3.0), &Vector3::new(0.2, -0.1, 0.4), &Vector3::new(10.0, -20.0, 30.0));
        let p = Path::new("t.json");
        let back = parse_transform(&transform_json(&t, "image_from_robot"), p).unwrap();
        assert!((back.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
        let m = t.to_homogeneous();
        let txt: Vec<String> = (0..4).map(|r| (0..4).map(|c| m[(r, c)].to_string()).collect::<Vec<_>>().join(" ")).collect();
        let back = parse_transform(&txt.join("\n"), Path::new("t.txt")).unwrap();
        assert!((back.to_homogeneous() - m).abs().max() < 1e-12);
        let q = t.rotation;
        let tq = format!("{} {} {} {} {} {} {}", m[(0, 3)], m[(1, 3)], m[(2, 3)], q.i, q.j, q.k, q.w);
        let back = parse_transform(&tq, Path::new("t.txt")).unwrap();
        assert!((back.to_homogeneous() - m).abs().max() < 1e-12);
        assert!(parse_transform("1 2 3", Path::new("t.txt")).unwrap_err().to_string().contains("3 numbers"));
        assert!(parse_transform("2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", Path::new("t.txt")).is_err());
    }
}
