//! Seed corpora for the fuzz targets (fuzz/), made by our own writers so they are small and
//! valid: `cargo run --release --example fuzz_seeds -- fuzz/corpus`.

use std::path::{Path, PathBuf};

use safemargin::math::{Iso3, Point3};
use safemargin::mesh::TriMesh;
use safemargin::ros::msgs::*;
use safemargin::volume::seg::{write_seg_nrrd, SegmentOut};
use safemargin::volume::Geometry;

fn put(dir: &Path, target: &str, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let d = dir.join(target);
    std::fs::create_dir_all(&d)?;
    std::fs::write(d.join(name), bytes)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "fuzz/corpus".into()));
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir()?;
    let g = Geometry::axis_aligned([4, 3, 2], Point3::new(-1.0, 2.0, 3.0), 0.5)?;
    let a: Vec<u8> = (0..g.len()).map(|i| (i % 3 == 0) as u8).collect();
    let b: Vec<u8> = (0..g.len()).map(|i| (i % 5 == 1) as u8).collect();
    // NRRD: raw, one and two layers, with key/value pairs; then the gzip .seg.nrrd.
    put(&out, "nrrd", "raw1", &safemargin::volume::nrrd::to_bytes(&g, &[&a], &[]))?;
    let kv = vec![("Segment0_Name".to_string(), "kidney".to_string()), ("Segment0_LabelValue".to_string(), "1".to_string())];
    put(&out, "nrrd", "raw2", &safemargin::volume::nrrd::to_bytes(&g, &[&a, &b], &kv))?;
    let seg = tmp.path().join("s.seg.nrrd");
    write_seg_nrrd(&seg, &g, &[SegmentOut { name: "kidney", color: [0.8, 0.5, 0.4], mask: &a }, SegmentOut { name: "tumor", color: [0.9, 0.1, 0.1], mask: &b }])?;
    let segb = std::fs::read(&seg)?;
    put(&out, "nrrd", "seg_gzip", &segb)?;
    put(&out, "seg_nrrd", "seg_gzip", &segb)?;
    put(&out, "seg_nrrd", "raw2", &safemargin::volume::nrrd::to_bytes(&g, &[&a, &b], &kv))?;
    // NIfTI (uncompressed .nii).
    let nii = tmp.path().join("l.nii");
    safemargin::volume::nifti_io::write_labelmap(&nii, &g, &a)?;
    put(&out, "nifti", "labelmap", &std::fs::read(&nii)?)?;
    // STL: a tetrahedron, binary; and ASCII.
    let mesh = TriMesh { vertices: vec![Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0), Point3::new(0.0, 1.0, 0.0), Point3::new(0.0, 0.0, 1.0)], triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]] };
    let stl = tmp.path().join("t.stl");
    safemargin::mesh::io::write_stl(&stl, &mesh)?;
    put(&out, "stl", "binary", &std::fs::read(&stl)?)?;
    put(&out, "stl", "ascii", b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n")?;
    // Swab CSV and transforms.
    let csv = tmp.path().join("s.csv");
    safemargin::registration::io::write_swab_csv(&csv, &[Point3::new(1.0, 2.0, 3.0), Point3::new(-4.5, 0.25, 1e3)])?;
    put(&out, "swab_csv", "two", &std::fs::read(&csv)?)?;
    let t = Iso3::new(nalgebra::Vector3::new(1.0, -2.0, 3.0), nalgebra::Vector3::new(0.1, 0.2, -0.3));
    put(&out, "transform_json", "t", safemargin::registration::io::transform_json(&t, "image_from_robot").as_bytes())?;
    // Configurations and node parameters: our shipped files.
    for f in ["default.yaml", "advanced.yaml"] {
        put(&out, "config_yaml", f, &std::fs::read(root.join("config").join(f))?)?;
    }
    for f in ["node.yaml", "node_advanced.yaml"] {
        put(&out, "node_params", f, &std::fs::read(root.join("config").join(f))?)?;
    }
    // CDR: one of each subscribed message and service request, type byte first.
    let header = Header { stamp: Time::from_ns(1_700_000_000_123_456_789), frame_id: "PSM1_base".into() };
    let msgs: Vec<(u8, Vec<u8>)> = vec![
        (0, encode_cdr(&PoseStamped { header: header.clone(), ..Default::default() })?),
        (1, encode_cdr(&PointStamped { header: header.clone(), ..Default::default() })?),
        (2, encode_cdr(&Joy { header, axes: vec![0.5], buttons: vec![1, 0] })?),
        (3, encode_cdr(&ComputeMarginRequest { risk_tolerance: 0.01, n_registrations: 2000, method: "both".into(), seed: 7 })?),
        (4, encode_cdr(&TriggerRequest::default())?),
    ];
    for (k, m) in msgs {
        let mut v = vec![k];
        v.extend(m);
        put(&out, "cdr", &format!("type{k}"), &v)?;
    }
    // rosbag2: the shipped phantom bag, metadata.yaml + separator + MCAP.
    let bag = root.join("bags/phantom_swab");
    let mut v = std::fs::read(bag.join("metadata.yaml"))?;
    v.extend_from_slice(b"\n---mcap---\n");
    v.extend(std::fs::read(bag.join("phantom_swab_0.mcap"))?);
    put(&out, "bag", "phantom_swab", &v)?;
    put(&out, "bag", "mcap_only", &std::fs::read(bag.join("phantom_swab_0.mcap"))?)?;
    println!("seed corpora in {}", out.display());
    Ok(())
}
