//! NRRD reading and writing (header written and parsed by hand: the format is a short text
//! header, and no maintained Rust crate covers `space directions` with `none` list axes,
//! key/value pairs and gzip payloads together).
//!
//! Supported: `NRRD0001`–`NRRD0005`, dimension 3 (labelmap) or 4 with a leading `list` axis
//! (layered `.seg.nrrd`), integer voxel types up to 32 bit, `raw` and `gzip` encodings, both
//! endians, `byte skip` ≥ 0 for raw data, `space` LPS / RAS / LAS (converted to LPS), or
//! `space dimension: 3` with no named space (taken as LPS).

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::error::VolumeError;
use crate::math::{Matrix3, Point3};
use crate::volume::{Geometry, LabelData, LabelVolume, MAX_VOXELS};

/// Longest header accepted.
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// A parsed NRRD header: basic fields and `key:=value` pairs, both in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NrrdHeader {
    pub fields: Vec<(String, String)>,
    pub key_values: Vec<(String, String)>,
}

impl NrrdHeader {
    pub fn field(&self, name: &str) -> Option<&str> {
        self.fields.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }
    pub fn key_value(&self, name: &str) -> Option<&str> {
        self.key_values.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum VoxelType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
}

impl VoxelType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "signed char" | "int8" | "int8_t" | "char" => VoxelType::I8,
            "uchar" | "unsigned char" | "uint8" | "uint8_t" => VoxelType::U8,
            "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => VoxelType::I16,
            "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => VoxelType::U16,
            "int" | "signed int" | "int32" | "int32_t" => VoxelType::I32,
            "uint" | "unsigned int" | "uint32" | "uint32_t" => VoxelType::U32,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            VoxelType::I8 | VoxelType::U8 => 1,
            VoxelType::I16 | VoxelType::U16 => 2,
            VoxelType::I32 | VoxelType::U32 => 4,
        }
    }
}

fn herr(path: &Path, field: &str, msg: impl Into<String>) -> VolumeError {
    VolumeError::Header { path: path.to_path_buf(), field: field.to_string(), msg: msg.into() }
}

/// Split the header from the payload. Returns the header and the payload offset.
pub fn parse_header(bytes: &[u8], path: &Path) -> Result<(NrrdHeader, usize), VolumeError> {
    if !bytes.starts_with(b"NRRD000") || bytes.len() < 9 || !(b'1'..=b'5').contains(&bytes[7]) {
        return Err(VolumeError::NotNrrd { path: path.to_path_buf() });
    }
    let limit = bytes.len().min(MAX_HEADER_BYTES);
    let mut pos = 0usize;
    let mut header = NrrdHeader::default();
    let mut first = true;
    loop {
        let Some(nl) = bytes[pos..limit].iter().position(|&b| b == b'\n') else {
            if limit == MAX_HEADER_BYTES {
                return Err(herr(path, "header", format!("longer than {MAX_HEADER_BYTES} bytes")));
            }
            // Header without a blank line and without data: allowed only with a detached file.
            return Err(herr(path, "header", "no blank line ending the header (file truncated?)"));
        };
        let raw = &bytes[pos..pos + nl];
        pos += nl + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| herr(path, "header", format!("line at byte {} is not UTF-8", pos - nl - 1)))?
            .trim_end_matches('\r');
        if first {
            first = false;
            continue;
        }
        if line.is_empty() {
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            header.key_values.push((k.to_string(), v.to_string()));
        } else if let Some((k, v)) = line.split_once(": ") {
            header.fields.push((k.trim().to_lowercase(), v.trim().to_string()));
        } else if let Some(k) = line.strip_suffix(':') {
            header.fields.push((k.trim().to_lowercase(), String::new()));
        } else {
            return Err(herr(path, "header", format!("cannot parse line '{}'", truncate(line))));
        }
    }
    Ok((header, pos))
}

fn truncate(s: &str) -> String {
    if s.len() > 80 {
        let mut end = 80;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}…", &s[..end])
    } else {
        s.to_string()
    }
}

fn parse_vector(s: &str, path: &Path, field: &str) -> Result<Option<[f64; 3]>, VolumeError> {
    let t = s.trim();
    if t == "none" {
        return Ok(None);
    }
    let inner = t
        .strip_prefix('(')
        .and_then(|x| x.strip_suffix(')'))
        .ok_or_else(|| herr(path, field, format!("expected '(x,y,z)' or 'none', got '{}'", truncate(t))))?;
    let parts: Vec<&str> = inner.split(',').collect();
    if parts.len() != 3 {
        return Err(herr(path, field, format!("expected 3 components, got {} in '{}'", parts.len(), truncate(t))));
    }
    let mut v = [0.0; 3];
    for (a, p) in parts.iter().enumerate() {
        v[a] = p
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| herr(path, field, format!("'{}' is not a finite number", truncate(p.trim()))))?;
    }
    Ok(Some(v))
}

fn split_vectors(s: &str) -> Vec<&str> {
    // "(a,b,c) (d,e,f) none" -> ["(a,b,c)", "(d,e,f)", "none"]
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        if rest.starts_with('(') {
            match rest.find(')') {
                Some(e) => {
                    out.push(&rest[..=e]);
                    rest = rest[e + 1..].trim_start();
                }
                None => {
                    out.push(rest);
                    break;
                }
            }
        } else {
            let e = rest.find(char::is_whitespace).unwrap_or(rest.len());
            out.push(&rest[..e]);
            rest = rest[e..].trim_start();
        }
    }
    out
}

/// Geometry and layout described by a header.
struct Layout {
    geometry: Geometry,
    layers: usize,
    voxel_type: VoxelType,
    gzip: bool,
    big_endian: bool,
    byte_skip: usize,
}

fn layout(h: &NrrdHeader, path: &Path) -> Result<Layout, VolumeError> {
    let req = |name: &str| h.field(name).ok_or_else(|| herr(path, name, "missing"));
    let ty_s = req("type")?;
    let voxel_type = VoxelType::parse(ty_s)
        .ok_or_else(|| herr(path, "type", format!("'{ty_s}' is not an integer label type (uchar, short, ushort, int, uint, ...)")))?;
    let dim: usize = req("dimension")?
        .parse()
        .map_err(|_| herr(path, "dimension", "not an integer"))?;
    if dim != 3 && dim != 4 {
        return Err(herr(path, "dimension", format!("{dim} (only 3-D labelmaps or 4-D layered segmentations are supported)")));
    }
    let sizes: Vec<usize> = req("sizes")?
        .split_whitespace()
        .map(|s| s.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| herr(path, "sizes", "not a list of non-negative integers"))?;
    if sizes.len() != dim {
        return Err(herr(path, "sizes", format!("{} values for dimension {dim}", sizes.len())));
    }
    if sizes.contains(&0) {
        return Err(herr(path, "sizes", format!("{sizes:?} has a zero size")));
    }
    let total = sizes.iter().try_fold(1usize, |a, &s| a.checked_mul(s)).filter(|&n| n <= MAX_VOXELS);
    if total.is_none() {
        return Err(herr(path, "sizes", format!("{sizes:?} exceeds the limit of {MAX_VOXELS} voxels")));
    }
    let (layers, dims) = if dim == 4 {
        if let Some(kinds) = h.field("kinds") {
            let first = kinds.split_whitespace().next().unwrap_or("");
            if !matches!(first, "list" | "vector" | "none" | "???") {
                return Err(herr(path, "kinds", format!("4-D file must have a leading list axis, got '{first}'")));
            }
        }
        (sizes[0], [sizes[1], sizes[2], sizes[3]])
    } else {
        (1, [sizes[0], sizes[1], sizes[2]])
    };

    // Space: LPS native; RAS and LAS converted to LPS by flipping axes.
    let flip = match h.field("space").map(|s| s.to_lowercase()) {
        None => {
            if h.field("space dimension").is_some_and(|v| v.trim() != "3") {
                return Err(herr(path, "space dimension", "must be 3"));
            }
            [1.0, 1.0, 1.0]
        }
        Some(s) => match s.as_str() {
            "left-posterior-superior" | "lps" | "3d-right-handed" => [1.0, 1.0, 1.0],
            "right-anterior-superior" | "ras" => [-1.0, -1.0, 1.0],
            "left-anterior-superior" | "las" => [1.0, -1.0, 1.0],
            other => return Err(herr(path, "space", format!("'{other}' is not supported (use LPS, RAS or LAS)"))),
        },
    };
    let mut directions = Matrix3::identity();
    if let Some(sd) = h.field("space directions") {
        let parts = split_vectors(sd);
        if parts.len() != dim {
            return Err(herr(path, "space directions", format!("{} entries for dimension {dim}", parts.len())));
        }
        let mut col = 0;
        for (axis, p) in parts.iter().enumerate() {
            match parse_vector(p, path, "space directions")? {
                None => {
                    if !(dim == 4 && axis == 0) {
                        return Err(herr(path, "space directions", format!("'none' on spatial axis {axis}")));
                    }
                }
                Some(v) => {
                    if dim == 4 && axis == 0 {
                        return Err(herr(path, "space directions", "the list axis of a 4-D file must be 'none'"));
                    }
                    for r in 0..3 {
                        directions[(r, col)] = v[r] * flip[r];
                    }
                    col += 1;
                }
            }
        }
    } else if let Some(sp) = h.field("spacings") {
        let vals: Vec<f64> = sp
            .split_whitespace()
            .filter(|s| *s != "nan" && *s != "NaN")
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| herr(path, "spacings", "not a list of numbers"))?;
        if vals.len() != 3 {
            return Err(herr(path, "spacings", format!("{} spatial spacings (need 3)", vals.len())));
        }
        for a in 0..3 {
            directions[(a, a)] = vals[a] * flip[a];
        }
    }
    let origin = match h.field("space origin") {
        Some(o) => parse_vector(o, path, "space origin")?
            .ok_or_else(|| herr(path, "space origin", "must not be 'none'"))?,
        None => [0.0; 3],
    };
    let origin = Point3::new(origin[0] * flip[0], origin[1] * flip[1], origin[2] * flip[2]);
    let geometry = Geometry::new(dims, origin, directions).map_err(|e| herr(path, "space directions", e.to_string()))?;

    let encoding = req("encoding")?.to_lowercase();
    let gzip = match encoding.as_str() {
        "raw" => false,
        "gzip" | "gz" => true,
        other => return Err(herr(path, "encoding", format!("'{other}' is not supported (raw, gzip)"))),
    };
    let big_endian = match h.field("endian") {
        None => false,
        Some("little") => false,
        Some("big") => true,
        Some(other) => return Err(herr(path, "endian", format!("'{other}' (little or big)"))),
    };
    if h.field("data file").is_some() || h.field("datafile").is_some() {
        return Err(herr(path, "data file", "detached data files are not supported; save as a single .nrrd/.seg.nrrd"));
    }
    if h.field("line skip").is_some_and(|v| v.trim() != "0") {
        return Err(herr(path, "line skip", "only 0 is supported"));
    }
    let byte_skip = match h.field("byte skip") {
        None => 0,
        Some(v) => {
            let n: i64 = v.trim().parse().map_err(|_| herr(path, "byte skip", format!("'{v}' is not an integer")))?;
            if n < 0 || (gzip && n != 0) {
                return Err(herr(path, "byte skip", format!("{n} is not supported here")));
            }
            n as usize
        }
    };
    Ok(Layout { geometry, layers, voxel_type, gzip, big_endian, byte_skip })
}

/// Parse a whole NRRD file held in memory.
pub fn parse(bytes: &[u8], path: &Path) -> Result<(NrrdHeader, LabelVolume), VolumeError> {
    let (header, offset) = parse_header(bytes, path)?;
    let lay = layout(&header, path)?;
    let n_vox = lay.geometry.len();
    let total_values = n_vox * lay.layers;
    let need = total_values * lay.voxel_type.size();
    let payload_err = |msg: String| VolumeError::Payload { path: path.to_path_buf(), msg };
    let raw: Vec<u8> = if lay.gzip {
        let mut dec = flate2::read::GzDecoder::new(&bytes[offset..]);
        let mut buf = vec![0u8; need];
        let mut filled = 0usize;
        while filled < need {
            match dec.read(&mut buf[filled..]) {
                Ok(0) => {
                    return Err(payload_err(format!(
                        "truncated: gzip stream ended after {filled} of {need} bytes that the header's sizes and type require"
                    )))
                }
                Ok(n) => filled += n,
                Err(e) => return Err(payload_err(format!("corrupted gzip data after {filled} bytes: {e}"))),
            }
        }
        let mut extra = [0u8; 1];
        match dec.read(&mut extra) {
            Ok(0) => {}
            Ok(_) => {
                return Err(payload_err(format!(
                    "header/size mismatch: the gzip stream holds more than the {need} bytes the header describes"
                )))
            }
            Err(e) => return Err(payload_err(format!("corrupted gzip data (checksum or trailer): {e}"))),
        }
        buf
    } else {
        let start = offset + lay.byte_skip;
        let avail = bytes.len().saturating_sub(start);
        if avail < need {
            return Err(payload_err(format!("truncated: {avail} bytes of raw data, the header requires {need}")));
        }
        if avail > need && lay.byte_skip == 0 {
            return Err(payload_err(format!(
                "header/size mismatch: {avail} bytes of raw data, the header describes {need}"
            )));
        }
        bytes[start..start + need].to_vec()
    };
    let mut layers: Vec<LabelData> = Vec::with_capacity(lay.layers);
    // Layer l of a 4-D file holds values at positions l, l+L, l+2L, ... (list axis fastest).
    let value = |idx: usize| -> i64 {
        let s = lay.voxel_type.size();
        let b = &raw[idx * s..idx * s + s];
        match (lay.voxel_type, lay.big_endian) {
            (VoxelType::I8, _) => b[0] as i8 as i64,
            (VoxelType::U8, _) => b[0] as i64,
            (VoxelType::I16, false) => i16::from_le_bytes([b[0], b[1]]) as i64,
            (VoxelType::I16, true) => i16::from_be_bytes([b[0], b[1]]) as i64,
            (VoxelType::U16, false) => u16::from_le_bytes([b[0], b[1]]) as i64,
            (VoxelType::U16, true) => u16::from_be_bytes([b[0], b[1]]) as i64,
            (VoxelType::I32, false) => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64,
            (VoxelType::I32, true) => i32::from_be_bytes([b[0], b[1], b[2], b[3]]) as i64,
            (VoxelType::U32, false) => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64,
            (VoxelType::U32, true) => u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as i64,
        }
    };
    for l in 0..lay.layers {
        if lay.voxel_type == VoxelType::U8 && lay.layers == 1 {
            layers.push(LabelData::U8(raw.clone()));
            continue;
        }
        let mut out8: Vec<u8> = Vec::new();
        let mut out16: Vec<u16> = Vec::new();
        let mut out32: Vec<u32> = Vec::new();
        let width = lay.voxel_type.size();
        for v in 0..n_vox {
            let x = value(v * lay.layers + l);
            if x < 0 {
                return Err(payload_err(format!("negative label value {x} at voxel {v}")));
            }
            match width {
                1 => out8.push(x as u8),
                2 => out16.push(x as u16),
                _ => out32.push(x as u32),
            }
        }
        layers.push(match width {
            1 => LabelData::U8(out8),
            2 => LabelData::U16(out16),
            _ => LabelData::U32(out32),
        });
    }
    Ok((header, LabelVolume { geometry: lay.geometry, layers }))
}

/// Read a NRRD file from disk.
pub fn read(path: &Path) -> Result<(NrrdHeader, LabelVolume), VolumeError> {
    let bytes = std::fs::read(path).map_err(|e| VolumeError::Io { path: path.to_path_buf(), source: e })?;
    parse(&bytes, path)
}

fn fmt_num(v: f64) -> String {
    // Shortest representation that round-trips.
    let s = format!("{v}");
    if s == "-0" {
        "0".into()
    } else {
        s
    }
}

fn fmt_vec(v: [f64; 3]) -> String {
    format!("({},{},{})", fmt_num(v[0]), fmt_num(v[1]), fmt_num(v[2]))
}

/// Serialise a labelmap (one layer: 3-D; several: 4-D layered) as a gzip NRRD in LPS.
pub fn to_bytes(geometry: &Geometry, layers: &[&[u8]], key_values: &[(String, String)]) -> Vec<u8> {
    let d = geometry.directions();
    let o = geometry.origin();
    let dirs: Vec<String> = (0..3).map(|c| fmt_vec([d[(0, c)], d[(1, c)], d[(2, c)]])).collect();
    let mut h = String::from("NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\n");
    h.push_str("type: unsigned char\n");
    let [nx, ny, nz] = geometry.dims;
    if layers.len() == 1 {
        h.push_str("dimension: 3\nspace: left-posterior-superior\n");
        h.push_str(&format!("sizes: {nx} {ny} {nz}\n"));
        h.push_str(&format!("space directions: {} {} {}\n", dirs[0], dirs[1], dirs[2]));
        h.push_str("kinds: domain domain domain\n");
    } else {
        h.push_str("dimension: 4\nspace: left-posterior-superior\n");
        h.push_str(&format!("sizes: {} {nx} {ny} {nz}\n", layers.len()));
        h.push_str(&format!("space directions: none {} {} {}\n", dirs[0], dirs[1], dirs[2]));
        h.push_str("kinds: list domain domain domain\n");
    }
    h.push_str("encoding: gzip\n");
    h.push_str(&format!("space origin: {}\n", fmt_vec([o.x, o.y, o.z])));
    for (k, v) in key_values {
        h.push_str(&format!("{k}:={v}\n"));
    }
    h.push('\n');
    let mut interleaved = Vec::with_capacity(geometry.len() * layers.len());
    if layers.len() == 1 {
        interleaved.extend_from_slice(layers[0]);
    } else {
        for v in 0..geometry.len() {
            for l in layers {
                interleaved.push(l[v]);
            }
        }
    }
    let mut out = h.into_bytes();
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(6));
    use std::io::Write;
    // Writing to a Vec cannot fail.
    let _ = enc.write_all(&interleaved);
    let gz = enc.finish().unwrap_or_default();
    out.extend_from_slice(&gz);
    out
}

/// Write bytes to a path.
pub fn write(path: &Path, bytes: &[u8]) -> Result<(), crate::error::OutputError> {
    std::fs::write(path, bytes).map_err(|e| crate::error::OutputError::io(PathBuf::from(path), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (Geometry, Vec<u8>) {
        let dirs = Matrix3::new(0.5, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0);
        let g = Geometry::new([4, 3, 2], Point3::new(-130.5, -30.647, 321.789), dirs).unwrap();
        let data: Vec<u8> = (0..24).map(|i| (i % 3) as u8).collect();
        (g, data)
    }

    #[test]
    fn gzip_round_trip_keeps_geometry_values_and_key_values() {
        let (g, data) = sample();
        let kv = vec![("Segment0_Name".to_string(), "right kidney".to_string())];
        let bytes = to_bytes(&g, &[&data], &kv);
        let (h, vol) = parse(&bytes, Path::new("mem.nrrd")).unwrap();
        assert_eq!(vol.geometry, g);
        assert_eq!(vol.layers.len(), 1);
        assert_eq!(vol.layers[0], LabelData::U8(data));
        assert_eq!(h.key_value("Segment0_Name"), Some("right kidney"));
    }

    #[test]
    fn layered_round_trip() {
        let (g, data) = sample();
        let other: Vec<u8> = data.iter().map(|v| 2 - v).collect();
        let bytes = to_bytes(&g, &[&data, &other], &[]);
        let (_, vol) = parse(&bytes, Path::new("mem.seg.nrrd")).unwrap();
        assert_eq!(vol.layers, vec![LabelData::U8(data), LabelData::U8(other)]);
        assert_eq!(vol.geometry, g);
    }

    fn raw_file(header_extra: &str, ty: &str, payload: &[u8]) -> Vec<u8> {
        let mut v = format!(
            "NRRD0004\ntype: {ty}\ndimension: 3\nsizes: 2 2 1\n{header_extra}encoding: raw\n\n"
        )
        .into_bytes();
        v.extend_from_slice(payload);
        v
    }

    #[test]
    fn raw_big_endian_ras_is_converted_to_lps() {
        let payload = [0u8, 1, 0, 2, 0, 3, 1, 0];
        let f = raw_file(
            "endian: big\nspace: right-anterior-superior\nspace directions: (2,0,0) (0,3,0) (0,0,4)\nspace origin: (10,20,30)\n",
            "ushort",
            &payload,
        );
        let (_, vol) = parse(&f, Path::new("x.nrrd")).unwrap();
        assert_eq!(vol.layers[0], LabelData::U16(vec![1, 2, 3, 256]));
        let o = vol.geometry.origin();
        assert_eq!((o.x, o.y, o.z), (-10.0, -20.0, 30.0));
        let d = vol.geometry.directions();
        assert_eq!((d[(0, 0)], d[(1, 1)], d[(2, 2)]), (-2.0, -3.0, 4.0));
    }

    #[test]
    fn malformed_inputs_give_errors_naming_the_field() {
        let p = Path::new("bad.nrrd");
        let e = parse(b"hello", p).unwrap_err().to_string();
        assert!(e.contains("not a NRRD"), "{e}");
        let f = raw_file("", "float", &[0; 16]);
        let e = parse(&f, p).unwrap_err().to_string();
        assert!(e.contains("'type'") && e.contains("float"), "{e}");
        let f = raw_file("", "uchar", &[0; 3]);
        let e = parse(&f, p).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let f = raw_file("", "uchar", &[0; 9]);
        let e = parse(&f, p).unwrap_err().to_string();
        assert!(e.contains("mismatch"), "{e}");
        let f = raw_file("space directions: (1,0) (0,1,0) (0,0,1)\n", "uchar", &[0; 4]);
        let e = parse(&f, p).unwrap_err().to_string();
        assert!(e.contains("space directions"), "{e}");
        let f = raw_file("space directions: (nan,0,0) (0,1,0) (0,0,1)\n", "uchar", &[0; 4]);
        assert!(parse(&f, p).is_err());
        let f = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 100000 100000 100000\nencoding: raw\n\n".to_vec();
        let e = parse(&f, p).unwrap_err().to_string();
        assert!(e.contains("sizes"), "{e}");
    }

    #[test]
    fn corrupted_and_truncated_gzip_are_reported() {
        let (g, data) = sample();
        let bytes = to_bytes(&g, &[&data], &[]);
        let (_, off) = parse_header(&bytes, Path::new("m")).unwrap();
        let mut corrupt = bytes.clone();
        let mid = off + (bytes.len() - off) / 2;
        corrupt[mid] ^= 0xff;
        corrupt[mid + 1] ^= 0x55;
        let e = parse(&corrupt, Path::new("c.nrrd")).unwrap_err().to_string();
        assert!(e.contains("c.nrrd") && (e.contains("corrupt") || e.contains("truncated") || e.contains("mismatch")), "{e}");
        let trunc = &bytes[..bytes.len() - 10];
        let e = parse(trunc, Path::new("t.nrrd")).unwrap_err().to_string();
        assert!(e.contains("t.nrrd"), "{e}");
    }
}
