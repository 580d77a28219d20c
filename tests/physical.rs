//! The promise, physically, on the default demo (Nr 25 000 on the calibrated grid, the
//! surface criterion, stopping on the one-sided 95 % bound):
//! * an independent Python scorer (tests/interop/score_margin.py: pynrrd and numpy, its own
//!   shell, its own moved-cube test) reproduces the reported risk in sample, keeps it under α
//!   against a fresh ensemble, and finds no shell voxel touching the tumor;
//! * what is displayed is what is scored: the exported surfaces (STL) never lie inside the
//!   voxel region they stand for, and enclose it.

mod common;
use common::python;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use safemargin::math::Point3;
use safemargin::mesh::TriMesh;
use safemargin::volume::seg::{SegmentSelector, Segmentation};
use safemargin::volume::Mask;
use serde_json::Value;

fn ok(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_safemargin")).args(args).output().expect("spawn safemargin");
    assert!(o.status.success(), "safemargin {args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The folder the tests of this file share ([`common::fresh_target_dir`]).
fn tmp() -> &'static Path {
    static T: OnceLock<PathBuf> = OnceLock::new();
    T.get_or_init(|| common::fresh_target_dir("physical"))
}

/// The default demo, run once.
fn demo() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let out = tmp().join("demo");
        ok(&["demo", "--quiet", "--out", out.to_str().unwrap()]);
        out
    })
}

fn score(run: &Path, ensemble: &Path, segment: &str) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop/score_margin.py");
    let o = Command::new(python()).arg(script).arg(run).arg(ensemble).arg(segment).output().unwrap();
    assert!(o.status.success(), "score_margin.py failed: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn an_independent_scorer_reproduces_the_risk_in_sample_and_the_promise_holds_out_of_sample() {
    let run = demo();
    let report: Value = serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["config"]["margin"]["criterion"], "surface");
    let alpha = report["config"]["margin"]["alpha"].as_f64().unwrap();
    // A fresh ensemble of the same case: another seed (the uniform margin alone is enough to
    // get its ensemble.csv).
    let fresh = tmp().join("fresh");
    ok(&["demo", "--quiet", "--seed", "2", "--methods", "uniform", "--out", fresh.to_str().unwrap()]);
    // The four scorings (two margins, in sample and fresh) at once: each is one Python process.
    let segments = ["margin", "uniform margin"];
    let fresh_csv = fresh.join("ensemble.csv");
    let own_csv = run.join("ensemble.csv");
    let scored: Vec<(Value, Value)> = std::thread::scope(|sc| {
        let jobs: Vec<_> = segments.iter().map(|segment| (sc.spawn(|| score(run, &own_csv, segment)), sc.spawn(|| score(run, &fresh_csv, segment)))).collect();
        jobs.into_iter().map(|(a, b)| (a.join().unwrap(), b.join().unwrap())).collect()
    });
    for (i, (segment, (own, out))) in segments.iter().zip(scored).enumerate() {
        let m = &report["margins"][i];
        let n = own["members"].as_u64().unwrap();
        assert_eq!(n, 25_000);
        assert_eq!(own["positives"].as_u64(), m["hits"].as_u64(), "{segment}: the independent scorer and the engine count different members");
        assert_eq!(own["risk"].as_f64(), m["risk"].as_f64());
        assert!(own["risk"].as_f64().unwrap() <= alpha, "{segment}: {own}");
        assert_eq!(own["touching"].as_u64(), Some(0), "{segment}: a shell voxel touches the tumor: the cut surface meets it with no error at all");
        let r = out["risk"].as_f64().unwrap();
        let limit = alpha + 3.0 * (alpha * (1.0 - alpha) / n as f64).sqrt();
        eprintln!("{segment}: in sample {} (reported {}), fresh ensemble {r} (limit {limit:.4})", own["risk"], m["risk"]);
        assert!(r <= limit, "{segment}: risk {r} under a fresh ensemble exceeds α + 3 SE = {limit}");
    }
}

/// Signed solid angle of triangle (a, b, c) seen from p (Van Oosterom & Strackee).
fn solid_angle(p: &Point3, t: [Point3; 3]) -> f64 {
    let (a, b, c) = (t[0] - p, t[1] - p, t[2] - p);
    let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
    let num = a.dot(&b.cross(&c));
    let den = la * lb * lc + a.dot(&b) * lc + a.dot(&c) * lb + b.dot(&c) * la;
    2.0 * num.atan2(den)
}

/// The largest depth (mm) by which sample points of the surface lie inside a voxel cube of
/// `region`: each triangle sampled on a barycentric lattice of 10 steps per edge, each sample
/// tested against the cube of the voxel that contains it.
fn deepest_inside(mesh: &TriMesh, region: &Mask) -> f64 {
    let g = &region.geometry;
    let h = g.spacing_mm()[0];
    let n = 10;
    let mut deepest = f64::NEG_INFINITY;
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        for i in 0..=n {
            for j in 0..=n - i {
                let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                let p = a + (b - a) * u + (c - a) * v;
                if let Some(idx) = g.nearest_voxel(&p) {
                    if region.data[idx] != 0 {
                        // Depth inside this cube: positive inside, 0 on its faces.
                        let depth = h / 2.0 - (p - g.world_of(idx)).abs().max();
                        deepest = deepest.max(depth);
                    }
                }
            }
        }
    }
    deepest
}

#[test]
fn the_displayed_surfaces_never_lie_inside_what_was_scored_and_enclose_it() {
    let run = demo();
    let seg = Segmentation::load(&run.join("margin.seg.nrrd")).unwrap();
    let tumor = seg.mask(&SegmentSelector::Name("tumor".into())).unwrap();
    // Tolerance: the float32 coordinates of STL files, 7.6e-6 mm of rounding below 128 mm.
    let tolerance = 2e-5;
    for (stl, segment) in [("margin.stl", Some("margin")), ("margin_uniform.stl", Some("uniform margin")), ("tumor.stl", None)] {
        let mesh = safemargin::mesh::io::read_stl(&run.join(stl)).unwrap();
        let mut region = tumor.clone();
        if let Some(s) = segment {
            let m = seg.mask(&SegmentSelector::Name(s.into())).unwrap();
            for (r, &v) in region.data.iter_mut().zip(&m.data) {
                *r |= v;
            }
        }
        let deepest = deepest_inside(&mesh, &region);
        eprintln!("{stl}: largest inward deviation {:.1e} mm (0: no sample inside or on a face)", deepest.max(0.0));
        assert!(deepest <= tolerance, "{stl} lies {deepest} mm inside the region it shows");
        // And it encloses the region: every boundary voxel of the region (a 6-neighbour
        // outside it) has winding number 1, checked on every 5th such voxel.
        let g = &region.geometry;
        let boundary: Vec<usize> = (0..region.data.len())
            .filter(|&v| {
                if region.data[v] == 0 {
                    return false;
                }
                let [i, j, k] = g.unlinear(v);
                [(1i64, 0i64, 0i64), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
                    .iter()
                    .any(|(a, b, c)| region.data[g.linear((i as i64 + a) as usize, (j as i64 + b) as usize, (k as i64 + c) as usize)] == 0)
            })
            .step_by(5)
            .collect();
        assert!(boundary.len() > 500, "{}", boundary.len());
        for &v in &boundary {
            let p = g.world_of(v);
            let w: f64 = (0..mesh.triangles.len()).map(|t| solid_angle(&p, mesh.triangle(t))).sum::<f64>() / (4.0 * std::f64::consts::PI);
            assert!((w - 1.0).abs() < 1e-6, "{stl}: voxel {v} at {p} has winding number {w}");
        }
    }
}
