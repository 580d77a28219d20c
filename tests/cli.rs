//! End-to-end tests of the `safemargin` binary: demo, phantom → plan on the shipped real
//! kidney, out-of-sample check, files re-read by independent Python readers, and bad input.

mod common;
use common::python;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_safemargin"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("spawn safemargin")
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(o.status.success(), "safemargin {args:?} failed:\nstdout: {}\nstderr: {}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Runs a command that must fail; returns stderr.
fn fails(args: &[&str]) -> String {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "safemargin {args:?} should have failed; stdout {}", String::from_utf8_lossy(&o.stdout));
    assert!(!err.contains("panicked"), "panic on {args:?}: {err}");
    err
}

/// The real kidney phantom's file `rel` (under `kidney_phantom/`) through the one data
/// setting: `SAFEMARGIN_DATA`, else `../shared/data` beside the repository. `None`, and a
/// line in the test output that says what was skipped and where the file was looked for, when
/// it is not there; a failure instead when `SAFEMARGIN_REQUIRE_DATA=1` (as `.ci/run` sets).
fn shared(test: &str, rel: &str) -> Option<PathBuf> {
    let dir = safemargin::data::data_dir().unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let path = dir.join("kidney_phantom").join(rel);
    if path.is_file() {
        return Some(path);
    }
    let why = format!("{test}: needs the real kidney phantom, not found at {} (set {}=DIR, the folder holding kidney_phantom/)", path.display(), safemargin::data::DATA_ENV);
    assert!(std::env::var("SAFEMARGIN_REQUIRE_DATA").as_deref() != Ok("1"), "{why}; SAFEMARGIN_REQUIRE_DATA=1 requires it");
    // Straight to the terminal: libtest captures print!/eprint!, not the stream itself.
    let _ = std::io::Write::write_all(&mut std::io::stderr(), format!("SKIPPED {why}\n").as_bytes());
    None
}

fn py_info(file: &Path) -> Value {
    let o = Command::new(python()).arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop/volume_info.py")).arg(file).output().unwrap();
    assert!(o.status.success(), "python reader failed on {}: {}", file.display(), String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The folder the tests of this file share ([`common::fresh_target_dir`]).
fn tmp() -> &'static Path {
    static T: OnceLock<PathBuf> = OnceLock::new();
    T.get_or_init(|| common::fresh_target_dir("cli"))
}

/// A phantom case made once: the procedural kidney, its swab, guess and truth.
fn phantom_case() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let out = tmp().join("case");
        ok(&["phantom", "--out", out.to_str().unwrap(), "--seed", "2"]);
        out
    })
}

fn report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn demo_prints_the_comparison_and_keeps_the_tolerance() {
    let out = tmp().join("demo");
    let stdout = ok(&["demo", "--out", out.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet"]);
    for row in ["margin volume (cm³)", "kidney tissue in margin", "positive-margin risk", "variable", "uniform"] {
        assert!(stdout.contains(row), "missing '{row}' in:\n{stdout}");
    }
    let r = report(&out);
    let margins = r["margins"].as_array().unwrap();
    assert_eq!(margins.len(), 2);
    for m in margins {
        assert!(m["risk"].as_f64().unwrap() <= 0.05);
        assert!(m["margin_volume_cm3"].as_f64().unwrap() > 0.0);
        assert!(m["thickness_max_mm"].as_f64().unwrap() >= m["thickness_mean_mm"].as_f64().unwrap());
    }
    assert_eq!(r["registration"]["members"].as_u64(), Some(400));
    // The built-in phantom's collecting system is scored under both margins, printed, and
    // written as a segment.
    assert!(stdout.contains("collecting system (tolerance 0.05): risk"), "{stdout}");
    let st = r["structures"].as_array().unwrap();
    assert_eq!(st.iter().map(|s| (s["name"].as_str().unwrap(), s["method"].as_str().unwrap())).collect::<Vec<_>>(), [("collecting system", "variable"), ("collecting system", "uniform")]);
    for s in st {
        let (k, n) = (s["hits"].as_u64().unwrap(), s["members"].as_u64().unwrap());
        assert_eq!(n, 400);
        assert!(s["risk_upper_95"].as_f64().unwrap() >= k as f64 / n as f64);
        assert!(s["clearance_mm"].as_f64().unwrap() > 0.0, "the phantom's tumor is clear of its collecting system: {s}");
        assert_eq!(s["conflict"].as_bool().unwrap(), s["risk_upper_95"].as_f64().unwrap() > 0.05);
    }
    let seg = safemargin::volume::seg::Segmentation::load(&out.join("margin.seg.nrrd")).unwrap();
    assert!(seg.mask(&safemargin::volume::seg::SegmentSelector::parse("collecting system")).unwrap().count() > 1000);
    for f in ["margin.seg.nrrd", "margin.nii.gz", "tumor.stl", "margin.stl", "margin.ply", "ensemble.csv", "iterations.csv", "slices.png", "risk.png", "guidance.png"] {
        assert!(out.join(f).metadata().unwrap().len() > 0, "{f}");
    }
    let ens = std::fs::read_to_string(out.join("ensemble.csv")).unwrap();
    assert!(ens.starts_with("r00,r01,r02,r10,r11,r12,r20,r21,r22,t0,t1,t2,rmse_mm,iterations,converged\n"));
    assert_eq!(ens.lines().count(), 401);
    // --json summary, same numbers as the report.
    let out2 = tmp().join("demo-json");
    let j: Value = serde_json::from_str(&ok(&["demo", "--out", out2.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--json"])).unwrap();
    assert_eq!(j["margins"][0]["margin_voxels"], margins[0]["margin_voxels"], "same seed, same margin");
    // `check --method both` against the run's own ensemble reproduces both in-sample risks.
    let both: Value = serde_json::from_str(&ok(&["check", out.to_str().unwrap(), "--ensemble", out.join("ensemble.csv").to_str().unwrap(), "--method", "both", "--json"])).unwrap();
    let both = both.as_array().expect("an array for both methods");
    assert_eq!(both.len(), 2);
    for (c, m) in both.iter().zip(margins) {
        assert_eq!(c["risk"].as_f64(), m["risk"].as_f64(), "{} vs {}", c["segment"], m["method"]);
    }
    assert_eq!((both[0]["segment"].as_str(), both[1]["segment"].as_str()), (Some("margin"), Some("uniform margin")));
    // The default run is on the calibrated grid and says so; an exact run carries no grid
    // note; a run on the raw grid says it under-reports the risk, one calibrated otherwise
    // says how, in the terminal and in the report (text, JSON diagnostics, HTML).
    let caveat = "under-reports the positive-margin risk";
    assert!(stdout.contains("calibrated by 250 exact registrations") && r["notes"].to_string().contains("calibrated by 250 exact registrations"), "{stdout}");
    let exact_cfg = tmp().join("exact.yaml");
    std::fs::write(&exact_cfg, "registration:\n  ensemble_grid_mm: null\n").unwrap();
    let exact = tmp().join("demo-exact");
    let e = ok(&["demo", "--out", exact.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet", "--config", exact_cfg.to_str().unwrap()]);
    assert!(!e.contains("distance grid") && !report(&exact)["notes"].to_string().contains("distance grid"), "{e}");
    assert!(report(&exact)["registration"]["grid_calibration"].is_null());
    let calibrated = "calibrated by 100 exact registrations";
    for (name, calibration, note) in [("raw", 0, caveat), ("calibrated", 100, calibrated)] {
        let grid_cfg = tmp().join(format!("grid-{name}.yaml"));
        std::fs::write(&grid_cfg, format!("registration:\n  ensemble_grid_mm: 1.0\n  ensemble_grid_calibration: {calibration}\n")).unwrap();
        let out3 = tmp().join(format!("demo-grid-{name}"));
        let g = ok(&["demo", "--out", out3.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet", "--config", grid_cfg.to_str().unwrap()]);
        assert!(g.contains("note: the ensemble used the") && g.contains(note), "{g}");
        assert_eq!(g.contains(caveat), calibration == 0, "{g}");
        let rep = report(&out3);
        let notes = rep["notes"].to_string();
        assert!(notes.contains(note), "{notes}");
        let cal = &rep["registration"]["grid_calibration"];
        assert_eq!(cal["members"].as_u64(), Some(calibration as u64), "{}", rep["registration"]);
        // Measured when calibrated (over the tumor's probe points), null (NaN) for the raw grid.
        assert_eq!(cal["variance_missed_fraction"].as_f64().is_some_and(f64::is_finite), calibration > 0, "{cal}");
        assert!(std::fs::read_to_string(out3.join("report.html")).unwrap().contains(note));
    }
}

#[test]
fn out_of_sample_risk_stays_within_binomial_noise() {
    let (nr, alpha) = (1000usize, 0.05f64);
    let a = tmp().join("oos-a");
    let b = tmp().join("oos-b");
    let nrs = nr.to_string();
    let al = alpha.to_string();
    ok(&["demo", "--out", a.to_str().unwrap(), "--seed", "11", "--nr", &nrs, "--alpha", &al, "--methods", "variable", "--quiet"]);
    ok(&["demo", "--out", b.to_str().unwrap(), "--seed", "12", "--nr", &nrs, "--alpha", &al, "--methods", "variable", "--quiet"]);
    let j: Value = serde_json::from_str(&ok(&["check", a.to_str().unwrap(), "--ensemble", b.join("ensemble.csv").to_str().unwrap(), "--json"])).unwrap();
    let j = &j[0];
    assert_eq!(j["criterion"], "surface");
    let risk = j["risk"].as_f64().unwrap();
    let limit = alpha + 3.0 * (alpha * (1.0 - alpha) / nr as f64).sqrt();
    assert_eq!(j["members"].as_u64(), Some(nr as u64));
    assert!(risk <= limit, "out-of-sample risk {risk} > {limit}");
    // Checked against its own ensemble the margin reproduces its in-sample risk exactly.
    let own: Value = serde_json::from_str(&ok(&["check", a.to_str().unwrap(), "--ensemble", a.join("ensemble.csv").to_str().unwrap(), "--json"])).unwrap();
    assert_eq!(own[0]["risk"].as_f64().unwrap(), report(&a)["margins"][0]["risk"].as_f64().unwrap());
}

#[test]
fn shipped_segmentation_geometry_matches_pynrrd() {
    let Some(path) = shared("shipped_segmentation_geometry_matches_pynrrd", "Kidney_Segmentation.seg.nrrd") else { return };
    let seg = safemargin::volume::seg::Segmentation::load(&path).unwrap();
    let py = py_info(&path);
    let g = seg.geometry();
    assert_eq!(py["sizes"], serde_json::json!([512, 512, 324]));
    assert_eq!(g.dims, [512, 512, 324]);
    let d = g.directions();
    for c in 0..3 {
        for r in 0..3 {
            assert_eq!(d[(r, c)], py["space_directions"][c][r].as_f64().unwrap());
        }
    }
    let o = g.origin();
    for a in 0..3 {
        assert_eq!(o[a], py["space_origin"][a].as_f64().unwrap());
    }
    assert_eq!(seg.segments[0].name, py["segments"][0]["name"].as_str().unwrap());
    let kidney = seg.mask(&safemargin::volume::seg::SegmentSelector::Name("right kidney".into())).unwrap();
    assert_eq!(kidney.count() as u64, py["counts"]["0"]["1"].as_u64().unwrap());
    assert!((g.spacing_mm()[0] - 0.509765625).abs() < 1e-12 && g.spacing_mm()[2] == 1.0);
}

#[test]
fn real_kidney_with_implanted_tumor_end_to_end() {
    let case = tmp().join("real-case");
    let Some(kidney) = shared("real_kidney_with_implanted_tumor_end_to_end", "Kidney_Segmentation.seg.nrrd") else { return };
    let s = ok(&["phantom", "--kidney-from", kidney.to_str().unwrap(), "--kidney-segment", "right kidney", "--tumor-diameter", "25", "--out", case.to_str().unwrap(), "--seed", "5", "--json"]);
    let s: Value = serde_json::from_str(&s).unwrap();
    let tv = s["tumor_volume_cm3"].as_f64().unwrap();
    assert!((tv - 8.18).abs() < 0.8, "25 mm tumor volume {tv} cm3");
    // The written case reloads in pynrrd with the input's geometry and both segments.
    let py = py_info(&case.join("phantom.seg.nrrd"));
    let src = py_info(&kidney);
    assert_eq!(py["space_origin"], src["space_origin"]);
    assert_eq!(py["space_directions"].as_array().unwrap().last(), src["space_directions"].as_array().unwrap().last());
    let names: Vec<&str> = py["segments"].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["kidney", "tumor"]);

    let out = tmp().join("real-run");
    let c = |f: &str| case.join(f).to_str().unwrap().to_string();
    let stdout = ok(&[
        "plan", "--segmentation", &c("phantom.seg.nrrd"), "--swab", &c("swab.csv"), "--guess", &c("initial_guess.json"), "--truth", &c("ground_truth.json"),
        "--out", out.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet",
    ]);
    assert!(stdout.contains("ground truth"), "{stdout}");
    let r = report(&out);
    assert!(r["registration"]["nominal_rmse_mm"].as_f64().unwrap() < 1.5);
    assert!(r["registration"]["true_error_at_tumor_mm"].as_f64().unwrap() < 1.5);
    for m in r["margins"].as_array().unwrap() {
        assert!(m["risk"].as_f64().unwrap() <= 0.05);
    }
    // Outputs reload in pynrrd / nibabel with LPS geometry and the segment names.
    let py = py_info(&out.join("margin.seg.nrrd"));
    assert_eq!(py["space"], "left-posterior-superior");
    let names: Vec<&str> = py["segments"].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap()).collect();
    // The CT's 0.51 × 0.51 × 1 mm voxels leave a partial-volume band, written as its own segment.
    assert_eq!(names, ["tumor", "margin", "uniform margin", "kidney", safemargin::report::BAND_SEGMENT]);
    let ours = safemargin::volume::seg::Segmentation::load(&out.join("margin.seg.nrrd")).unwrap();
    for (a, v) in py["space_origin"].as_array().unwrap().iter().enumerate() {
        assert!((v.as_f64().unwrap() - ours.geometry().origin()[a]).abs() < 1e-9);
    }
    let margin_voxels = r["margins"][0]["margin_voxels"].as_u64().unwrap();
    let seg0 = &py["segments"][1];
    let layer = seg0["layer"].as_u64().unwrap().to_string();
    let label = seg0["label"].as_u64().unwrap().to_string();
    assert_eq!(py["counts"][&layer][&label].as_u64().unwrap(), margin_voxels, "margin voxels in the file = reported");
    let nii = py_info(&out.join("margin.nii.gz"));
    assert_eq!(nii["counts"]["3"].as_u64().unwrap(), margin_voxels);
    // NIfTI affine is RAS: x and y flipped relative to our LPS origin.
    assert!((nii["affine_ras"][0][3].as_f64().unwrap() + ours.geometry().origin().x).abs() < 1e-3);

    // The real kidney's calyces, from their own segmentation on its own grid, as a
    // structure at risk: scored under both margins, reported and written; the same run as
    // above otherwise (same seed: the same margins).
    let Some(calyx) = shared("real_kidney_with_implanted_tumor_end_to_end", "Calyx_Segmentation.seg.nrrd") else { return };
    let out = tmp().join("real-run-calyces");
    let stdout = ok(&[
        "plan", "--segmentation", &c("phantom.seg.nrrd"), "--swab", &c("swab.csv"), "--guess", &c("initial_guess.json"), "--truth", &c("ground_truth.json"),
        "--out", out.to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet", "--structure", "calyces:0.01", "--structures-from", calyx.to_str().unwrap(),
    ]);
    assert!(stdout.contains("calyces (tolerance 0.01): risk"), "{stdout}");
    let rc = report(&out);
    assert_eq!(rc["margins"][0]["margin_voxels"], r["margins"][0]["margin_voxels"]);
    let st = rc["structures"].as_array().unwrap();
    assert_eq!(st.len(), 2);
    assert!(st.iter().all(|s| s["name"] == "calyces" && s["members"] == 400 && s["clearance_mm"].as_f64().is_some()));
    let names: Vec<String> = safemargin::volume::seg::Segmentation::load(&out.join("margin.seg.nrrd")).unwrap().segments.iter().map(|s| s.name.clone()).collect();
    assert!(names.iter().any(|n| n == "calyces"), "{names:?}");
    // A structure the segmentation does not have is refused by name.
    let bad = fails(&[
        "plan", "--segmentation", &c("phantom.seg.nrrd"), "--swab", &c("swab.csv"), "--guess", &c("initial_guess.json"),
        "--out", tmp().join("real-run-bad").to_str().unwrap(), "--nr", "400", "--alpha", "0.05", "--quiet", "--structure", "ureter",
    ]);
    assert!(bad.contains("ureter"), "{bad}");
}

/// A phantom case with one file replaced.
fn case_copy(name: &str, edit: impl Fn(&Path)) -> PathBuf {
    let dst = tmp().join(name);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(phantom_case()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    edit(&dst);
    dst
}

fn plan_args(case: &Path, out: &Path) -> Vec<String> {
    let c = |f: &str| case.join(f).to_str().unwrap().to_string();
    vec!["plan".into(), "--segmentation".into(), c("phantom.seg.nrrd"), "--swab".into(), c("swab.csv"), "--guess".into(), c("initial_guess.json"), "--out".into(), out.to_str().unwrap().into(), "--nr".into(), "200".into(), "--alpha".into(), "0.1".into(), "--quiet".into()]
}

fn plan_fails(case: &Path, extra: &[&str], expect: &[&str]) {
    // A parent of its own: other tests write (and briefly hold partial directories) in tmp().
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let parent = tmp().join(format!("fails-{}", N.fetch_add(1, std::sync::atomic::Ordering::SeqCst)));
    std::fs::create_dir_all(&parent).unwrap();
    let out = parent.join(format!("out-{}", case.file_name().unwrap().to_str().unwrap()));
    let mut args = plan_args(case, &out);
    // Flags given in `extra` replace the defaults.
    for flag in extra.iter().filter(|a| a.starts_with("--")) {
        if let Some(i) = args.iter().position(|a| a == flag) {
            args.drain(i..i + 2);
        }
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let err = fails(&a);
    for e in expect {
        assert!(err.contains(e), "expected '{e}' in: {err}");
    }
    assert!(!out.exists(), "no output directory after a failure");
    let partial = std::fs::read_dir(&parent).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(".safemargin-partial")).count();
    assert_eq!(partial, 0, "no partial directory left behind");
}

fn rewrite_nrrd(dir: &Path, f: impl Fn(Vec<u8>) -> Vec<u8>) {
    let p = dir.join("phantom.seg.nrrd");
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, f(b)).unwrap();
}

fn header_end(b: &[u8]) -> usize {
    b.windows(2).position(|w| w == b"\n\n").unwrap() + 2
}

#[test]
fn bad_segmentations_are_reported_clearly() {
    let c = case_copy("missing-seg", |_| {});
    plan_fails(&c, &["--kidney-segment", "liver"], &["liver", "phantom.seg.nrrd", "kidney"]);
    let c = case_copy("corrupt-gzip", |d| rewrite_nrrd(d, |mut b| {
        let h = header_end(&b);
        let mid = h + (b.len() - h) / 2;
        for x in &mut b[mid..mid + 64] {
            *x ^= 0x5a;
        }
        b
    }));
    plan_fails(&c, &[], &["phantom.seg.nrrd", "payload"]);
    let c = case_copy("truncated", |d| rewrite_nrrd(d, |b| b[..b.len() * 2 / 3].to_vec()));
    plan_fails(&c, &[], &["phantom.seg.nrrd"]);
    let c = case_copy("size-mismatch", |d| rewrite_nrrd(d, |b| {
        let h = header_end(&b);
        let text = String::from_utf8(b[..h].to_vec()).unwrap();
        let line = text.lines().find(|l| l.starts_with("sizes:")).unwrap().to_string();
        let mut parts: Vec<String> = line.split_whitespace().map(String::from).collect();
        let last = parts.len() - 1;
        parts[last] = (parts[last].parse::<usize>().unwrap() + 7).to_string();
        let mut out = text.replace(&line, &parts.join(" ")).into_bytes();
        out.extend_from_slice(&b[h..]);
        out
    }));
    plan_fails(&c, &[], &["phantom.seg.nrrd", "truncated"]);
}

#[test]
fn empty_and_edge_touching_tumors_are_rejected() {
    use safemargin::volume::seg::{write_seg_nrrd, SegmentOut, Segmentation, SegmentSelector};
    let src = Segmentation::load(&phantom_case().join("phantom.seg.nrrd")).unwrap();
    let g = src.geometry().clone();
    let kidney = src.mask(&SegmentSelector::Name("kidney".into())).unwrap();
    let empty = vec![0u8; g.len()];
    let c = case_copy("empty-tumor", |d| {
        write_seg_nrrd(&d.join("phantom.seg.nrrd"), &g, &[SegmentOut { name: "kidney", color: [1.0, 0.0, 0.0], mask: &kidney.data }, SegmentOut { name: "tumor", color: [0.0, 1.0, 0.0], mask: &empty }]).unwrap();
    });
    plan_fails(&c, &[], &["tumor", "empty"]);
    let mut edge = vec![0u8; g.len()];
    for j in 10..20 {
        for k in 10..20 {
            edge[g.linear(0, j, k)] = 1;
            edge[g.linear(1, j, k)] = 1;
        }
    }
    let c = case_copy("edge-tumor", |d| {
        write_seg_nrrd(&d.join("phantom.seg.nrrd"), &g, &[SegmentOut { name: "kidney", color: [1.0, 0.0, 0.0], mask: &kidney.data }, SegmentOut { name: "tumor", color: [0.0, 1.0, 0.0], mask: &edge }]).unwrap();
    });
    plan_fails(&c, &[], &["image edge"]);
}

#[test]
fn bad_swabs_are_reported_clearly() {
    let c = case_copy("nan-swab", |d| {
        let s = std::fs::read_to_string(d.join("swab.csv")).unwrap();
        let mut lines: Vec<String> = s.lines().map(String::from).collect();
        lines[7] = "1.0,NaN,2.0,0,0,0,1".into();
        std::fs::write(d.join("swab.csv"), lines.join("\n")).unwrap();
    });
    plan_fails(&c, &[], &["swab.csv:8", "finite"]);
    let c = case_copy("text-swab", |d| {
        let s = std::fs::read_to_string(d.join("swab.csv")).unwrap();
        std::fs::write(d.join("swab.csv"), s.replacen('\n', "\n1.0,abc,2.0,0,0,0,1\n", 1)).unwrap();
    });
    plan_fails(&c, &[], &["swab.csv:2", "abc"]);
    let c = case_copy("few-swab", |d| {
        let s = std::fs::read_to_string(d.join("swab.csv")).unwrap();
        std::fs::write(d.join("swab.csv"), s.lines().take(6).collect::<Vec<_>>().join("\n")).unwrap();
    });
    plan_fails(&c, &[], &["too few swab points", "5"]);
    let c = case_copy("misfit-swab", |d| {
        let mut s = String::from("x,y,z\n");
        for i in 0..300 {
            s.push_str(&format!("{},{},{}\n", (i % 20) as f64 * 6.0, (i / 20) as f64 * 6.0, ((i * 37) % 11) as f64 * 5.0));
        }
        std::fs::write(d.join("swab.csv"), s).unwrap();
    });
    plan_fails(&c, &[], &["does not fit", "RMSE"]);
}

#[test]
fn bad_parameters_and_unwritable_output_are_reported() {
    let c = phantom_case();
    plan_fails(c, &["--alpha", "1.5"], &["margin.alpha", "1.5"]);
    plan_fails(c, &["--alpha", "0"], &["margin.alpha"]);
    plan_fails(c, &["--nr", "0"], &["ensemble.n_registrations", "0"]);
    // Too few members for the tolerance: α·Nr < 20 names both.
    plan_fails(c, &["--nr", "150"], &["ensemble.n_registrations", "150", "α = 0.1", "α·Nr = 15.0", "at least 20", "Nr ≥ 200"]);
    // An output path below a regular file cannot be created (root ignores permission bits).
    let file = tmp().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let args = plan_args(c, &file.join("run"));
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let err = fails(&a);
    assert!(err.contains("a-file"), "{err}");
    // Unknown config keys are errors naming the key.
    let cfg = tmp().join("bad.yaml");
    std::fs::write(&cfg, "margin:\n  alpah: 0.1\n").unwrap();
    plan_fails(c, &["--config", cfg.to_str().unwrap()], &["alpah", "bad.yaml"]);
}

#[test]
fn plan_accepts_a_nifti_labelmap_a_separate_tumor_file_and_an_stl_surface() {
    use safemargin::volume::seg::{write_seg_nrrd, SegmentOut, Segmentation, SegmentSelector};
    let case = phantom_case();
    let src = Segmentation::load(&case.join("phantom.seg.nrrd")).unwrap();
    let g = src.geometry().clone();
    let kidney = src.mask(&SegmentSelector::Name("kidney".into())).unwrap();
    let tumor = src.mask(&SegmentSelector::Name("tumor".into())).unwrap();
    let dir = tmp().join("formats");
    std::fs::create_dir_all(&dir).unwrap();
    // NIfTI labelmap: kidney 1, tumor 2 (RAS on disk, converted back to LPS on read).
    let labels: Vec<u8> = kidney.data.iter().zip(&tumor.data).map(|(&k, &t)| if t != 0 { 2 } else { k }).collect();
    let nii = dir.join("labels.nii.gz");
    safemargin::volume::nifti_io::write_labelmap(&nii, &g, &labels).unwrap();
    // Tumor alone in a second file.
    let tumor_file = dir.join("tumor_only.seg.nrrd");
    write_seg_nrrd(&tumor_file, &g, &[SegmentOut { name: "lesion", color: [1.0, 0.0, 0.0], mask: &tumor.data }]).unwrap();
    let c = |f: &str| case.join(f).to_str().unwrap().to_string();
    let common = ["--swab", &c("swab.csv"), "--guess", &c("initial_guess.json"), "--nr", "200", "--alpha", "0.1", "--quiet", "--methods", "variable", "--json"];
    let run_json = |extra: &[&str], out: &str| -> Value {
        let out = dir.join(out);
        let mut a: Vec<&str> = vec!["plan", "--out", out.to_str().unwrap()];
        a.extend_from_slice(extra);
        a.extend_from_slice(&common);
        serde_json::from_str(&ok(&a)).unwrap()
    };
    let from_nifti = run_json(&["--segmentation", nii.to_str().unwrap(), "--kidney-segment", "1", "--tumor-segment", "2"], "nii");
    let from_seg = run_json(&["--segmentation", &c("phantom.seg.nrrd")], "seg");
    let from_two = run_json(&["--segmentation", &c("phantom.seg.nrrd"), "--tumor-file", tumor_file.to_str().unwrap(), "--tumor-segment", "lesion"], "two");
    let with_stl = run_json(&["--segmentation", &c("phantom.seg.nrrd"), "--surface", &c("kidney_surface.stl")], "stl");
    // Same masks from three encodings. The tumor in a second file gives the same margin voxel
    // for voxel; NIfTI stores its affine in float32, so that geometry (and the margin) differ
    // slightly.
    let voxels = |v: &Value| v["margins"][0]["margin_voxels"].as_u64().unwrap() as f64;
    assert_eq!(voxels(&from_two), voxels(&from_seg));
    assert!((voxels(&from_nifti) / voxels(&from_seg) - 1.0).abs() < 0.03, "{} vs {}", voxels(&from_nifti), voxels(&from_seg));
    let nii_vol = safemargin::volume::seg::Segmentation::load(&nii).unwrap();
    assert!((nii_vol.geometry().world_from_index - g.world_from_index).abs().max() < 1e-4);
    assert_eq!(nii_vol.mask(&SegmentSelector::Label(2)).unwrap().data, tumor.data);
    assert!(with_stl["margins"][0]["risk"].as_f64().unwrap() <= 0.1);
    assert!(with_stl["registration"]["nominal_rmse_mm"].as_f64().unwrap() < 1.5);
    // A missing label value in a plain labelmap names the labels that exist.
    let out = dir.join("bad");
    let err = fails(&["plan", "--out", out.to_str().unwrap(), "--segmentation", nii.to_str().unwrap(), "--kidney-segment", "1", "--tumor-segment", "7", "--swab", &c("swab.csv"), "--guess", &c("initial_guess.json")]);
    assert!(err.contains("label 7") && err.contains("label 2"), "{err}");
}

/// SIGKILL at seeded random points of `demo --overwrite`, repeated: the output directory is
/// always a whole run (the previous one or the new one), never half-written or missing.
#[test]
fn sigkill_during_a_run_never_leaves_a_half_written_output() {
    let parent = common::tempdir();
    let out = parent.path().join("run");
    let args = |o: &Path| -> Vec<String> { ["demo", "--nr", "400", "--alpha", "0.05", "--overwrite", "--out", o.to_str().unwrap()].map(String::from).to_vec() };
    let whole = |dir: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    };
    ok(&args(&out).iter().map(String::as_str).collect::<Vec<_>>());
    let files = whole(&out);
    assert!(files.len() >= 10 && files.contains(&"report.json".to_string()), "{files:?}");
    let mut state = 0x5eed_u64;
    let mut finished = 0;
    for k in 0..6 {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let delay_ms = 200 + (state >> 33) % 4500;
        let mut child = bin().args(args(&out)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        let _ = child.kill(); // SIGKILL
        if child.wait().unwrap().success() {
            finished += 1;
        }
        assert!(out.is_dir(), "kill {k} at {delay_ms} ms left no output directory");
        assert_eq!(whole(&out), files, "kill {k} at {delay_ms} ms left a different file set");
        let r = report(&out);
        assert_eq!(r["margins"].as_array().map(Vec::len), Some(2), "kill {k}: report.json {r}");
        assert_eq!(r["registration"]["members"].as_u64(), Some(400));
    }
    assert!(finished < 6, "every run finished before its kill; the kills tested nothing");
    // A fresh target killed mid-run does not appear at all.
    let fresh = parent.path().join("fresh");
    let mut child = bin().args(args(&fresh)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let _ = child.kill();
    let _ = child.wait();
    assert!(!fresh.exists(), "a run killed at 1.5 s left its output directory");
}

/// `safemargin preview`: the node's live preview replayed on the phantom's traced swab. The
/// first strokes get no margin (the registration refused, or the error at the tumor above the
/// limit), the whole swab one within the preview's α; the error at the tumor falls from the
/// first margin to the last; the figures are written.
#[test]
fn preview_replays_the_live_preview_on_the_traced_swab() {
    let d = common::tempdir();
    let out = d.path().join("pv");
    let o = run(&["preview", "--every", "125", "--out", out.to_str().unwrap(), "--json", "--quiet"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let steps = s["steps"].as_array().unwrap();
    let points: Vec<u64> = steps.iter().map(|x| x["swab_points"].as_u64().unwrap()).collect();
    assert_eq!(points, [125, 250, 375, 500, 553], "{s}");
    assert_eq!(steps[0]["margin"], false, "125 points of one stroke: {}", steps[0]);
    assert!(steps[0]["refused"].is_string() || steps[0]["stopped_at_error_rms_mm"].as_f64().unwrap() > s["limit_mm"].as_f64().unwrap(), "{}", steps[0]);
    let margins: Vec<&serde_json::Value> = steps.iter().filter(|x| x["margin"] == true).collect();
    assert!(margins.len() >= 2 && steps.last().unwrap()["margin"] == true, "{s}");
    for m in &margins {
        assert!(m["overall_risk_upper"].as_f64().unwrap() <= 0.05 && m["margin_volume_cm3"].as_f64().unwrap() > 0.0, "{m}");
    }
    let (first, last) = (margins[0]["error_rms_at_tumor_mm"].as_f64().unwrap(), margins.last().unwrap()["error_rms_at_tumor_mm"].as_f64().unwrap());
    assert!(last < first, "the error at the tumor falls as the swab grows: {first} → {last}");
    for f in ["preview.json", "preview.png", "preview-guidance.png"] {
        assert!(std::fs::metadata(out.join(f)).is_ok_and(|m| m.len() > 1000), "{f}");
    }
}
