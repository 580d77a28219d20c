//! Mesh files: binary STL (through `stl_io`) and binary little-endian PLY with per-vertex
//! scalar properties (written by hand: a dozen lines of header, and no PLY crate writes
//! arbitrary named float properties as simply).

use std::io::Write;
use std::path::Path;

use crate::error::{InputError, OutputError};
use crate::math::Point3;
use crate::mesh::TriMesh;

/// Largest STL accepted (triangles).
pub const MAX_STL_TRIANGLES: usize = 20_000_000;

pub fn write_stl(path: &Path, mesh: &TriMesh) -> Result<(), OutputError> {
    let tris: Vec<stl_io::Triangle> = (0..mesh.triangles.len())
        .map(|t| {
            let n = mesh.face_normal(t);
            let l = n.norm().max(1e-30);
            let [a, b, c] = mesh.triangle(t);
            let v = |p: Point3| stl_io::Vector::new([p.x as f32, p.y as f32, p.z as f32]);
            stl_io::Triangle {
                normal: stl_io::Vector::new([(n.x / l) as f32, (n.y / l) as f32, (n.z / l) as f32]),
                vertices: [v(a), v(b), v(c)],
            }
        })
        .collect();
    let f = std::fs::File::create(path).map_err(|e| OutputError::io(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    stl_io::write_stl(&mut w, tris.iter()).map_err(|e| OutputError::io(path, e))?;
    w.flush().map_err(|e| OutputError::io(path, e))
}

pub fn read_stl(path: &Path) -> Result<TriMesh, InputError> {
    let bytes = std::fs::read(path).map_err(|e| InputError::Io { path: path.to_path_buf(), source: e })?;
    parse_stl(&bytes, path)
}

pub fn parse_stl(bytes: &[u8], path: &Path) -> Result<TriMesh, InputError> {
    let invalid = |msg: String| InputError::Invalid { path: path.to_path_buf(), msg };
    // Binary STL: 80-byte header + u32 count + 50 bytes per triangle; check the count
    // against the file size before letting the reader allocate.
    if bytes.len() >= 84 && !bytes.starts_with(b"solid") {
        let count = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if count > MAX_STL_TRIANGLES || 84 + count * 50 != bytes.len() {
            return Err(invalid(format!("binary STL declares {count} triangles but holds {} bytes", bytes.len())));
        }
    }
    let mut cur = std::io::Cursor::new(bytes);
    let m = stl_io::read_stl(&mut cur).map_err(|e| invalid(format!("not a valid STL: {e}")))?;
    let vertices: Vec<Point3> = m.vertices.iter().map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64)).collect();
    if vertices.iter().any(|p| !p.coords.iter().all(|c| c.is_finite())) {
        return Err(invalid("non-finite vertex coordinate".into()));
    }
    let triangles: Vec<[u32; 3]> = m
        .faces
        .iter()
        .map(|f| [f.vertices[0] as u32, f.vertices[1] as u32, f.vertices[2] as u32])
        .collect();
    if triangles.is_empty() {
        return Err(invalid("no triangles".into()));
    }
    Ok(TriMesh { vertices, triangles })
}

/// Write a binary PLY with `float` vertex properties in addition to x, y, z.
pub fn write_ply(path: &Path, mesh: &TriMesh, properties: &[(&str, &[f64])]) -> Result<(), OutputError> {
    for (name, vals) in properties {
        if vals.len() != mesh.vertices.len() {
            return Err(OutputError::Other {
                path: path.to_path_buf(),
                msg: format!("property {name} has {} values for {} vertices", vals.len(), mesh.vertices.len()),
            });
        }
    }
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\ncomment safemargin margin surface, image (LPS) mm\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        mesh.vertices.len()
    );
    for (name, _) in properties {
        h.push_str(&format!("property float {name}\n"));
    }
    h.push_str(&format!("element face {}\nproperty list uchar int vertex_indices\nend_header\n", mesh.triangles.len()));
    let mut out = h.into_bytes();
    for (i, p) in mesh.vertices.iter().enumerate() {
        for c in [p.x, p.y, p.z] {
            out.extend_from_slice(&(c as f32).to_le_bytes());
        }
        for (_, vals) in properties {
            out.extend_from_slice(&(vals[i] as f32).to_le_bytes());
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for &v in t {
            out.extend_from_slice(&(v as i32).to_le_bytes());
        }
    }
    std::fs::write(path, out).map_err(|e| OutputError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> TriMesh {
        TriMesh {
            vertices: vec![Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0), Point3::new(0.0, 1.0, 0.0), Point3::new(0.0, 0.0, 1.0)],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        }
    }

    #[test]
    fn stl_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.stl");
        let m = tetra();
        write_stl(&p, &m).unwrap();
        let r = read_stl(&p).unwrap();
        assert_eq!(r.triangles.len(), 4);
        assert!((r.signed_volume() - m.signed_volume()).abs() < 1e-6);
        assert!((m.signed_volume() - 1.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn broken_stl_is_an_error() {
        let mut b = vec![0u8; 84];
        b[80] = 200; // claims 200 triangles, has none
        let e = parse_stl(&b, Path::new("b.stl")).unwrap_err().to_string();
        assert!(e.contains("b.stl") && e.contains("200"), "{e}");
    }

    #[test]
    fn ply_header_and_size() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.ply");
        let m = tetra();
        let th = [1.0, 2.0, 3.0, 4.0];
        write_ply(&p, &m, &[("thickness_mm", &th)]).unwrap();
        let b = std::fs::read(&p).unwrap();
        let end = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        assert_eq!(b.len() - end, 4 * 16 + 4 * 13);
        let first_thickness = f32::from_le_bytes([b[end + 12], b[end + 13], b[end + 14], b[end + 15]]);
        assert_eq!(first_thickness, 1.0);
        assert!(write_ply(&p, &m, &[("bad", &th[..2])]).is_err());
    }
}
