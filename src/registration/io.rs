//! Registration inputs: the swab CSV (robot-frame points in mm) and rigid transform files.
//!
//! Swab CSV: a header naming the columns (`x,y,z`, or `x_mm,y_mm,z_mm`; other columns such
//! as a time stamp are ignored), then one point per row.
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

pub fn read_swab_csv(path: &Path) -> Result<Vec<Point3>, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::Io { path: path.to_path_buf(), source: e })?;
    parse_swab_csv(&text, path)
}

pub fn parse_swab_csv(text: &str, path: &Path) -> Result<Vec<Point3>, InputError> {
    let perr = |line: usize, msg: String| InputError::Parse { path: path.to_path_buf(), line, msg };
    // RFC 4180 with the csv crate: quoted fields (commas and quotes inside), a UTF-8 byte
    // order mark, blank lines and '#' comment lines.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut rdr = csv::ReaderBuilder::new().has_headers(true).comment(Some(b'#')).trim(csv::Trim::All).from_reader(text.as_bytes());
    let line_of = |e: &csv::Error| e.position().map_or(0, |p| p.line() as usize);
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
    let mut pts = Vec::new();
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
        let ln = record.position().map_or(0, |p| p.line() as usize);
        let mut v = [0.0; 3];
        for (a, &c) in [cx, cy, cz].iter().enumerate() {
            let s = record.get(c).unwrap_or_default();
            let x: f64 = s.parse().map_err(|_| perr(ln, format!("column {} '{}' is not a number", names[c], s.chars().take(40).collect::<String>())))?;
            if !x.is_finite() {
                return Err(perr(ln, format!("column {} is {x}: coordinates must be finite", names[c])));
            }
            v[a] = x;
        }
        pts.push(Point3::new(v[0], v[1], v[2]));
        if pts.len() > MAX_SWAB_POINTS {
            return Err(InputError::Invalid { path: path.to_path_buf(), msg: format!("more than {MAX_SWAB_POINTS} swab points") });
        }
    }
    Ok(pts)
}

pub fn write_swab_csv(path: &Path, points: &[Point3]) -> Result<(), OutputError> {
    let mut s = String::from("x,y,z\n");
    for p in points {
        s.push_str(&format!("{},{},{}\n", p.x, p.y, p.z));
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
        assert_eq!(pts, vec![Point3::new(1.0, 2.0, 3.0)]);
        let e = parse_swab_csv("x,y,z\n1,2,3\n\"1,2\",3\n", p).unwrap_err().to_string();
        assert!(e.contains("swab.csv:3") && e.contains("2 fields"), "{e}");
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
