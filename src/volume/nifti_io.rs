//! NIfTI-1 labelmaps through the `nifti` crate. NIfTI world coordinates are RAS; they are
//! converted to LPS on read and back on write. The sform is preferred, then the qform, then
//! the voxel sizes alone (the NIfTI "method 1").

use std::path::Path;

use nifti::{IntoNdArray, NiftiHeader, NiftiObject, NiftiType, ReaderOptions};

use crate::error::{OutputError, VolumeError};
use crate::math::{Matrix3, Matrix4, UnitQuat};
use crate::volume::{Geometry, LabelData, LabelVolume, MAX_VOXELS};

fn nerr(path: &Path, msg: impl Into<String>) -> VolumeError {
    VolumeError::Nifti { path: path.to_path_buf(), msg: msg.into() }
}

/// The RAS affine a header describes.
pub fn ras_affine(h: &NiftiHeader) -> Matrix4 {
    let mut m = Matrix4::identity();
    if h.sform_code > 0 {
        for c in 0..4 {
            m[(0, c)] = h.srow_x[c] as f64;
            m[(1, c)] = h.srow_y[c] as f64;
            m[(2, c)] = h.srow_z[c] as f64;
        }
    } else if h.qform_code > 0 {
        let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let r = nalgebra::Quaternion::new(a, b, c, d);
        let rot = UnitQuat::from_quaternion(r).to_rotation_matrix().into_inner();
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let s = [h.pixdim[1] as f64, h.pixdim[2] as f64, h.pixdim[3] as f64 * qfac];
        for r_ in 0..3 {
            for c_ in 0..3 {
                m[(r_, c_)] = rot[(r_, c_)] * s[c_];
            }
        }
        m[(0, 3)] = h.quatern_x as f64;
        m[(1, 3)] = h.quatern_y as f64;
        m[(2, 3)] = h.quatern_z as f64;
    } else {
        for a in 0..3 {
            m[(a, a)] = h.pixdim[a + 1] as f64;
        }
    }
    m
}

fn ras_lps_flip() -> Matrix4 {
    Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0))
}

/// The nifti crate's error as ours: I/O errors keep their kind.
fn nifti_err(path: &Path, e: nifti::NiftiError) -> VolumeError {
    match e {
        nifti::NiftiError::Io(io) => VolumeError::Io { path: path.to_path_buf(), source: io },
        other => nerr(path, other.to_string()),
    }
}

/// Read a NIfTI labelmap (integer types; float types only if every value is a non-negative
/// integer).
pub fn read(path: &Path) -> Result<LabelVolume, VolumeError> {
    check_header_before_reading(path)?;
    let obj = ReaderOptions::new().read_file(path).map_err(|e| nifti_err(path, e))?;
    let h = obj.header().clone();
    let dim = h.dim().map_err(|e| nerr(path, format!("dim: {e}")))?.to_vec();
    if dim.len() < 3 || dim.len() > 4 || (dim.len() == 4 && dim[3] != 1) {
        return Err(nerr(path, format!("dim {dim:?}: only 3-D labelmaps are supported")));
    }
    let dims = [dim[0] as usize, dim[1] as usize, dim[2] as usize];
    if dims.iter().product::<usize>() > MAX_VOXELS {
        return Err(nerr(path, format!("dim {dims:?} exceeds the limit of {MAX_VOXELS} voxels")));
    }
    let lps = ras_lps_flip() * ras_affine(&h);
    let geometry = Geometry::from_affine(dims, lps).map_err(|e| nerr(path, format!("geometry: {e}")))?;
    let dtype = h.data_type().map_err(|e| nerr(path, format!("datatype: {e}")))?;
    let vol = obj.into_volume();
    // Compressed files are only measured once inflated: the volume must hold what the
    // header declares before it is converted (the crate panics otherwise).
    let need = geometry.len().saturating_mul(dtype.size_of());
    if vol.raw_data().len() < need {
        return Err(nerr(path, format!("truncated: the volume holds {} bytes, the header declares {need}", vol.raw_data().len())));
    }
    // Fortran-order (i fastest) array, as our storage.
    let arr = vol.into_ndarray::<f64>().map_err(|e| nerr(path, format!("data: {e}")))?;
    let n = geometry.len();
    if arr.len() != n {
        return Err(nerr(path, format!("data holds {} values, dim says {n}", arr.len())));
    }
    let mut out = vec![0u32; n];
    for (ijk, &v) in arr.indexed_iter() {
        let idx = ijk[0] + dims[0] * (ijk[1] + dims[1] * ijk[2]);
        if !(v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64) {
            return Err(nerr(path, format!("voxel {ijk:?} has value {v} ({dtype:?}); a labelmap needs non-negative integers")));
        }
        out[idx] = v as u32;
    }
    let max = out.iter().copied().max().unwrap_or(0);
    let data = if max <= u8::MAX as u32 {
        LabelData::U8(out.into_iter().map(|v| v as u8).collect())
    } else if max <= u16::MAX as u32 {
        LabelData::U16(out.into_iter().map(|v| v as u16).collect())
    } else {
        LabelData::U32(out)
    };
    Ok(LabelVolume { geometry, layers: vec![data] })
}

/// Read only the header and refuse, before the volume is allocated, dimensions over the
/// voxel limit or (uncompressed files) a file too short for the data its header declares:
/// a 348-byte header may not make the reader allocate gigabytes.
fn check_header_before_reading(path: &Path) -> Result<(), VolumeError> {
    let h = NiftiHeader::from_file(path).map_err(|e| nifti_err(path, e))?;
    let nd = h.dim[0];
    if !(1..=7).contains(&nd) {
        return Err(nerr(path, format!("dim[0] = {nd}: must be 1..7")));
    }
    let mut n: u64 = 1;
    for &d in &h.dim[1..=nd as usize] {
        if d == 0 {
            return Err(nerr(path, format!("dim {:?} has a zero extent", &h.dim[1..=nd as usize])));
        }
        n = n.saturating_mul(d as u64);
    }
    if n > MAX_VOXELS as u64 {
        return Err(nerr(path, format!("dim {:?} exceeds the limit of {MAX_VOXELS} voxels", &h.dim[1..=nd as usize])));
    }
    // The datatype decides how the volume is read; bitpix must agree with it (a mismatch
    // made the nifti crate panic on a short volume — found by fuzzing).
    let dtype = h.data_type().map_err(|e| nerr(path, format!("datatype: {e}")))?;
    let bytes_per_voxel = dtype.size_of() as u64;
    if h.bitpix as u64 != 8 * bytes_per_voxel {
        return Err(nerr(path, format!("bitpix {} does not match datatype {dtype:?} ({} bits)", h.bitpix, 8 * bytes_per_voxel)));
    }
    let gz = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("gz"));
    if !gz {
        let len = std::fs::metadata(path).map_err(|e| VolumeError::Io { path: path.to_path_buf(), source: e })?.len();
        let need = (h.vox_offset.max(352.0) as u64).saturating_add(n.saturating_mul(bytes_per_voxel));
        if len < need {
            return Err(nerr(path, format!("truncated: {len} bytes, the header declares {need}")));
        }
    }
    Ok(())
}

/// Write a u8 labelmap as NIfTI-1 (`.nii` or `.nii.gz` by extension) with sform and qform.
pub fn write_labelmap(path: &Path, geometry: &Geometry, labels: &[u8]) -> Result<(), OutputError> {
    let ras = ras_lps_flip() * geometry.world_from_index;
    let mut h = NiftiHeader::default();
    let sp = geometry.spacing_mm();
    h.pixdim = [1.0, sp[0] as f32, sp[1] as f32, sp[2] as f32, 1.0, 1.0, 1.0, 1.0];
    h.sform_code = 2; // aligned anatomical
    h.qform_code = 2;
    for c in 0..4 {
        h.srow_x[c] = ras[(0, c)] as f32;
        h.srow_y[c] = ras[(1, c)] as f32;
        h.srow_z[c] = ras[(2, c)] as f32;
    }
    let mut r: Matrix3 = ras.fixed_view::<3, 3>(0, 0).into_owned();
    for c in 0..3 {
        let n = r.column(c).norm();
        r.column_mut(c).unscale_mut(n);
    }
    if r.determinant() < 0.0 {
        h.pixdim[0] = -1.0;
        let mut col = r.column_mut(2);
        col.neg_mut();
    }
    let q = UnitQuat::from_matrix(&r);
    let q = if q.w < 0.0 { UnitQuat::new_unchecked(-q.into_inner()) } else { q };
    h.quatern_b = q.i as f32;
    h.quatern_c = q.j as f32;
    h.quatern_d = q.k as f32;
    h.quatern_x = ras[(0, 3)] as f32;
    h.quatern_y = ras[(1, 3)] as f32;
    h.quatern_z = ras[(2, 3)] as f32;
    h.xyzt_units = 2; // mm
    h.descrip = b"safemargin labelmap".to_vec();
    let [nx, ny, nz] = geometry.dims;
    use ndarray::ShapeBuilder;
    let arr = ndarray::Array3::from_shape_vec((nx, ny, nz).f(), labels.to_vec())
        .map_err(|e| OutputError::Other { path: path.to_path_buf(), msg: e.to_string() })?;
    nifti::writer::WriterOptions::new(path)
        .reference_header(&h)
        .write_nifti_with_type(&arr, NiftiType::Uint8)
        .map_err(|e| OutputError::Other { path: path.to_path_buf(), msg: format!("NIfTI write: {e}") })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Point3;

    #[test]
    fn nifti_round_trip_keeps_lps_geometry_and_values() {
        let dirs = Matrix3::new(0.5, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0);
        let g = Geometry::new([5, 4, 3], Point3::new(-130.5, -30.6, 321.8), dirs).unwrap();
        let data: Vec<u8> = (0..g.len()).map(|i| (i % 4) as u8).collect();
        let dir = tempfile::tempdir().unwrap();
        for name in ["a.nii", "a.nii.gz"] {
            let p = dir.path().join(name);
            write_labelmap(&p, &g, &data).unwrap();
            let v = read(&p).unwrap();
            assert_eq!(v.geometry.dims, g.dims);
            assert!((v.geometry.world_from_index - g.world_from_index).abs().max() < 1e-4, "{name}");
            assert_eq!(v.layers[0], LabelData::U8(data.clone()));
        }
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.nii");
        std::fs::write(&p, vec![7u8; 400]).unwrap();
        assert!(read(&p).is_err());
    }

    /// A header whose dims claim more voxels than the file holds (or than the limit) is
    /// refused from the header alone, before any volume is allocated.
    #[test]
    fn absurd_or_truncated_dims_are_refused_before_allocation() {
        let g = Geometry::axis_aligned([4, 4, 4], Point3::new(0.0, 0.0, 0.0), 1.0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ok.nii");
        write_labelmap(&p, &g, &[0u8; 64]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        // dim[1..4] are i16 at offsets 42, 44, 46 (little-endian as we write them).
        let with_dims = |d: [i16; 3]| {
            let mut b = bytes.clone();
            for (k, v) in d.iter().enumerate() {
                b[42 + 2 * k..44 + 2 * k].copy_from_slice(&v.to_le_bytes());
            }
            b
        };
        let big = dir.path().join("big.nii");
        std::fs::write(&big, with_dims([32767, 32767, 32767])).unwrap();
        let e = read(&big).unwrap_err().to_string();
        assert!(e.contains("exceeds the limit"), "{e}");
        let short = dir.path().join("short.nii");
        std::fs::write(&short, with_dims([100, 100, 100])).unwrap();
        let e = read(&short).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let zero = dir.path().join("zero.nii");
        std::fs::write(&zero, with_dims([4, 0, 4])).unwrap();
        assert!(read(&zero).is_err());
    }

    /// Fuzzing found a header whose bitpix (2) disagreed with its datatype (INT32): the
    /// nifti crate then panicked on the short volume. Now a clear error.
    #[test]
    fn fuzz_regression_bitpix_disagreeing_with_datatype() {
        let g = Geometry::axis_aligned([4, 3, 2], Point3::new(0.0, 0.0, 0.0), 1.0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ok.nii");
        write_labelmap(&p, &g, &[1u8; 24]).unwrap();
        let mut b = std::fs::read(&p).unwrap();
        b[70..72].copy_from_slice(&8i16.to_le_bytes()); // datatype INT32
        b[72..74].copy_from_slice(&2i16.to_le_bytes()); // bitpix 2
        let bad = dir.path().join("bad.nii");
        std::fs::write(&bad, &b).unwrap();
        let e = read(&bad).unwrap_err().to_string();
        assert!(e.contains("bitpix"), "{e}");
        // Consistent INT32 header but the file holds only u8 data: truncated, not a panic.
        b[72..74].copy_from_slice(&32i16.to_le_bytes());
        std::fs::write(&bad, &b).unwrap();
        let e = read(&bad).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        // The same through gzip (only measurable after inflating).
        let gz = dir.path().join("bad.nii.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut enc, &b).unwrap();
        std::fs::write(&gz, enc.finish().unwrap()).unwrap();
        let e = read(&gz).unwrap_err().to_string();
        assert!(e.contains("truncated") || e.contains("incompatible"), "{e}");
    }
}
