//! The planning report in a real browser, the calibration run, and reproducibility across
//! thread counts.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_safemargin"))
}

fn ok(cmd: &mut Command) -> String {
    let o = cmd.output().expect("spawn");
    assert!(o.status.success(), "{cmd:?} failed:\nstdout: {}\nstderr: {}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn demo(out: &Path, threads: usize) {
    // Nr 2000 at α 0.01 (α·Nr = 20): the calibrated grid ensemble, 250 exact members and 1750
    // grid members moved by their exact differences.
    ok(bin().env("RAYON_NUM_THREADS", threads.to_string()).args(["demo", "--nr", "2000", "--quiet", "--overwrite", "--out"]).arg(out));
}

/// The names a headless Chromium goes by: Debian's package (`chromium`), Ubuntu's
/// (`chromium-browser`) and Google's (`google-chrome`, `google-chrome-stable`).
const CHROMIUM_NAMES: [&str; 4] = ["chromium", "chromium-browser", "google-chrome", "google-chrome-stable"];

/// `SAFEMARGIN_CHROMIUM` if set, else the first of [`CHROMIUM_NAMES`] on `PATH`.
fn find_chromium(env: Option<std::ffi::OsString>, path: Option<std::ffi::OsString>) -> Option<PathBuf> {
    if let Some(p) = env.filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let dirs: Vec<PathBuf> = std::env::split_paths(&path.unwrap_or_default()).collect();
    CHROMIUM_NAMES.iter().find_map(|n| dirs.iter().map(|d| d.join(n)).find(|p| p.is_file()))
}

fn chromium() -> PathBuf {
    find_chromium(std::env::var_os("SAFEMARGIN_CHROMIUM"), std::env::var_os("PATH")).unwrap_or_else(|| {
        panic!("no Chromium found (looked for SAFEMARGIN_CHROMIUM, then {} on PATH): scripts/test.sh installs it (scripts/setup-debian.sh)", CHROMIUM_NAMES.join(", "))
    })
}

#[test]
fn chromium_is_found_under_each_name_debian_and_ubuntu_use() {
    let dir = common::tempdir();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let path = std::env::join_paths([&a, &b]).unwrap();
    assert_eq!(find_chromium(None, Some(path.clone())), None, "empty directories");
    for name in CHROMIUM_NAMES {
        let p = b.join(name);
        std::fs::write(&p, "").unwrap();
        assert_eq!(find_chromium(None, Some(path.clone())), Some(p.clone()), "{name}");
        std::fs::remove_file(&p).unwrap();
    }
    // Debian's name wins over Ubuntu's; the environment variable over both.
    std::fs::write(b.join("chromium-browser"), "").unwrap();
    std::fs::write(b.join("chromium"), "").unwrap();
    assert_eq!(find_chromium(None, Some(path.clone())), Some(b.join("chromium")));
    assert_eq!(find_chromium(Some("/opt/x/chrome".into()), Some(path)), Some(PathBuf::from("/opt/x/chrome")));
}

/// Pixels that are clearly coloured (not white, grey or black): figure content.
fn coloured_pixels(png_path: &Path) -> usize {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png_path).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let ch = info.color_type.samples();
    assert!(ch >= 3, "screenshot colour type {:?}", info.color_type);
    buf[..info.buffer_size()]
        .chunks(ch)
        .filter(|p| {
            let (mx, mn) = (p[0].max(p[1]).max(p[2]) as i32, p[0].min(p[1]).min(p[2]) as i32);
            mx - mn > 60
        })
        .count()
}

#[test]
fn report_html_is_self_contained_and_renders_its_figures_offline_in_chromium() {
    let dir = common::tempdir();
    let out = dir.path().join("demo");
    demo(&out, 2);
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    for section in ["Registration quality", "Table II", "margin volume (cm³)", "final positive-margin probability", "Mahalanobis", "kidney tissue in margin", "thickness", "Parameters", "starting offset", "Structures at risk", "collecting system"] {
        assert!(html.contains(section), "report.html lacks '{section}'");
    }
    // Nothing from the network: every src is an inlined data URI, no links to resources.
    assert_eq!(html.matches("src=\"").count(), 4, "four inlined figures");
    assert_eq!(html.matches("src=\"data:image/png;base64,").count(), 4);
    assert!(!html.contains("http://") && !html.contains("https://"), "external reference in report.html");
    assert!(!html.contains("<script"), "no scripts");

    // Render it with no network at all (a private network namespace without interfaces).
    let shot = dir.path().join("shot.png");
    let profile = dir.path().join("profile");
    let st = Command::new("unshare")
        .arg("-n")
        .arg(chromium())
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--window-size=1300,6400"])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", out.join("report.html").display()))
        .output()
        .expect("run chromium");
    assert!(st.status.success() && shot.exists(), "chromium failed: {}", String::from_utf8_lossy(&st.stderr));
    let rendered = coloured_pixels(&shot);
    // The four figures hold this many coloured pixels on their own; a page whose images
    // failed to load shows almost none (text and tables are black and grey).
    let in_figures: usize = ["slices.png", "risk.png", "thickness.png", "guidance.png"].iter().map(|f| coloured_pixels(&out.join(f))).sum();
    eprintln!("coloured pixels: screenshot {rendered}, figures {in_figures}");
    assert!(in_figures > 50_000, "{in_figures}");
    assert!(rendered as f64 > 0.5 * in_figures as f64, "screenshot has {rendered} coloured pixels, the figures {in_figures}");

    // The same page with its figures removed renders (nearly) no coloured pixels: the check
    // above measures the figures.
    let stripped = dir.path().join("stripped.html");
    let mut s = html.clone();
    while let Some(a) = s.find("data:image/png;base64,") {
        let b = a + s[a..].find('"').unwrap();
        s.replace_range(a..b, "missing.png");
    }
    std::fs::write(&stripped, s).unwrap();
    let shot2 = dir.path().join("shot2.png");
    let st = Command::new("unshare")
        .arg("-n")
        .arg(chromium())
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1300,6400"])
        .arg(format!("--user-data-dir={}", dir.path().join("profile2").display()))
        .arg(format!("--screenshot={}", shot2.display()))
        .arg(format!("file://{}", stripped.display()))
        .output()
        .unwrap();
    assert!(st.status.success());
    let bare = coloured_pixels(&shot2);
    assert!(bare * 20 < rendered, "without figures {bare}, with {rendered}");
}

/// `safemargin validate ARGS --json` into a temporary directory: its exit code and summary.
fn validate(dir: &Path, name: &str, args: &[&str]) -> (i32, Value) {
    let out = dir.join(name);
    let o = bin().arg("validate").args(args).args(["--json", "--out"]).arg(&out).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    let j: Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("validate {args:?}: {e}; stderr {stderr}"));
    (o.status.code().unwrap_or(-1), j)
}

fn refuted_rows(j: &Value, method: &str) -> usize {
    j["calibration"].as_array().unwrap().iter().filter(|c| c["method"] == method && c["verdict"] == "refuted").count()
}

#[test]
fn validate_keeps_the_promise_nominally_and_refutes_a_misstated_model() {
    let dir = common::tempdir();
    let quick = ["--surgeries", "8", "--registrations", "400", "--alphas", "0.1,0.05", "--out-of-sample", "0"];
    // Nominal, told half the swab noise (σ from the residuals, --sigma a floor): not refuted,
    // exit 0, the files written. (8 surgeries cannot keep a row: 0 of 8 has an upper end of
    // 0.369 > 2α; the rows are inconclusive.)
    let nominal = ["--surgeries", "8", "--registrations", "400", "--alphas", "0.1,0.05", "--out-of-sample", "1", "--sigma", "0.5"];
    let (code, j) = validate(dir.path(), "nominal", &nominal);
    assert_eq!(code, 0, "{j}");
    assert_eq!(j["scenario"]["name"], "nominal");
    assert_eq!((j["refuted"].as_bool(), j["kept"].as_bool()), (Some(false), Some(false)), "{}", j["calibration"]);
    assert!(j["mean_sigma_used_mm"].as_f64().unwrap() > 0.9, "σ from the residuals: {j}");
    let cal = j["calibration"].as_array().unwrap();
    assert_eq!(cal.len(), 4, "2 methods × 2 α");
    for c in cal {
        let (alpha, lo, hi, rate) = (c["alpha"].as_f64().unwrap(), c["ci_low"].as_f64().unwrap(), c["ci_high"].as_f64().unwrap(), c["rate"].as_f64().unwrap());
        assert_eq!(c["surgeries"].as_u64(), Some(8));
        assert!(lo <= rate && rate <= hi && lo <= alpha, "{c}");
        assert_eq!(c["verdict"], if hi < 2.0 * alpha { "kept" } else { "inconclusive" }, "{c}");
    }
    // The ensemble against the truth: RMS against RMS, at the centre and the boundary.
    for at in ["error_ratio_centre", "error_ratio_boundary"] {
        let r = &j[at];
        assert!(r["ratio"].as_f64().unwrap() > 0.2 && r["ratio"].as_f64().unwrap() < 2.0, "{at}: {r}");
    }
    let out = dir.path().join("nominal");
    let csv = std::fs::read_to_string(out.join("calibration.csv")).unwrap();
    assert!(csv.starts_with("scenario,method,alpha,n_registrations,surgeries,refused,positives,rate,ci_low,ci_high,mean_volume_cm3,verdict\n"));
    assert_eq!(csv.lines().count(), 5);
    assert_eq!(std::fs::read_to_string(out.join("surgeries.csv")).unwrap().lines().count(), 1 + 8 * 4);
    assert!(std::fs::metadata(out.join("calibration.png")).unwrap().len() > 10_000);
    assert_eq!(j["out_of_sample"].as_array().unwrap().len(), 4);
    // An existing output directory of another campaign, named explicitly, needs --overwrite.
    let again = bin().args(["validate", "--surgeries", "1", "--registrations", "400", "--alphas", "0.1", "--out"]).arg(&out).output().unwrap();
    assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("exists"), "{}", String::from_utf8_lossy(&again.stderr));

    // Twice the swab noise, the ensemble told a tenth of it as given: the model is misstated,
    // the run refutes the promise it was asked to keep, and exits 3. A 120-point swab: with
    // 553 points the true error at the tumor (0.3–0.5 mm) mostly stays inside the
    // partial-volume band the margin includes anyway, and 8 surgeries show nothing.
    let mut misstated = quick.to_vec();
    misstated.extend(["--scenario", "noise-2x", "--sigma", "0.2", "--sigma-as-given", "--swab-points", "120"]);
    let (code, j) = validate(dir.path(), "misstated", &misstated);
    assert!(refuted_rows(&j, "variable") > 0, "{}", j["calibration"]);
    assert_eq!((code, j["failed"].as_bool()), (3, Some(true)));
    assert!(j["error_ratio_centre"]["ratio"].as_f64().unwrap() > 1.5, "{}", j["error_ratio_centre"]);

    // A scenario expected to break (a 1 mm tool-tip offset the model does not know) is
    // refuted, and exits 0 (it was not asked to hold); with the error source in the model,
    // it holds. (With the partial-volume band in the margin, 8 surgeries refute at least one
    // of the two α rows: 3 of 8 positive refutes α = 0.05, not yet α = 0.1.)
    let mut offset = quick.to_vec();
    offset.extend(["--scenario", "tool-offset-1mm"]);
    let (code, j) = validate(dir.path(), "offset", &offset);
    assert_eq!(code, 0);
    assert!(refuted_rows(&j, "variable") >= 1 && j["refuted"] == true, "{}", j["calibration"]);
    let last = offset.len() - 1;
    offset[last] = "tool-offset-1mm-modelled";
    let (code, j) = validate(dir.path(), "offset-modelled", &offset);
    assert_eq!((code, j["refuted"].as_bool()), (0, Some(false)), "{}", j["calibration"]);

    // The evidence goes into a planning report on request.
    let run = dir.path().join("run");
    ok(bin().args(["demo", "--nr", "200", "--alpha", "0.1", "--quiet", "--out"]).arg(&run).arg("--calibration").arg(out.join("validate.json")));
    let html = std::fs::read_to_string(run.join("report.html")).unwrap();
    assert!(html.contains("8 simulated surgeries, scenario 'nominal'"), "calibration evidence missing from report.html");
    let e = String::from_utf8(bin().args(["demo", "--nr", "200", "--alpha", "0.1", "--quiet", "--calibration", "/nonexistent/validate.json", "--out"]).arg(dir.path().join("x")).output().unwrap().stderr).unwrap();
    assert!(e.contains("report.calibration"), "{e}");
}

/// The campaign path of docs/validation.md on one machine: two slices run by GNU parallel,
/// merged, equal the unsharded run byte for byte (every output but the journal and the
/// timings); a killed slice resumes and merges to the same; the merge refuses a gap.
#[test]
fn validate_shards_run_by_gnu_parallel_merge_into_the_unsharded_run_byte_for_byte() {
    let has_parallel = Command::new("parallel").arg("--version").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("GNU parallel"));
    assert!(has_parallel, "GNU parallel is missing: scripts/setup-debian.sh installs it (Debian package parallel)");
    let dir = common::tempdir();
    let d = dir.path();
    let exe = env!("CARGO_BIN_EXE_safemargin");
    let args = ["--surgeries", "3", "--registrations", "200", "--alphas", "0.1", "--out-of-sample", "1", "--quiet"];
    ok(bin().arg("validate").args(args).arg("--out").arg(d.join("whole")));
    // One thread per slice, two slices at once: the slices also run at another thread count.
    let st = Command::new("parallel")
        .env("RAYON_NUM_THREADS", "1")
        .args(["--halt", "now,fail=1", exe, "validate"])
        .args(args)
        .args(["--jobs", "1", "--shard", "{}/2", "--out"])
        .arg(d.join("shard-{}"))
        .args([":::", "1", "2"])
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let merge = |out: &str, dirs: &[&str]| bin().args(["validate", "merge", "--out"]).arg(d.join(out)).args(dirs.iter().map(|x| d.join(x))).output().unwrap();
    let m = merge("merged", &["shard-1", "shard-2"]);
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    let same = |a: &str, b: &str| {
        for f in ["calibration.csv", "surgeries.csv", "registrations.csv", "validate.json", "calibration.png"] {
            let (x, y) = (std::fs::read(d.join(a).join(f)).unwrap(), std::fs::read(d.join(b).join(f)).unwrap());
            assert!(x == y, "{a}/{f} differs from {b}/{f}");
        }
    };
    same("whole", "merged");
    let v: Value = serde_json::from_slice(&std::fs::read(d.join("merged/validate.json")).unwrap()).unwrap();
    assert_eq!(v["outcomes"].as_array().unwrap().len(), 3 * 2);
    assert_eq!(v["out_of_sample"].as_array().unwrap().len(), 2, "surgery 0's check travels with its slice");
    // A gap: shard 2 alone.
    let m = merge("gap", &["shard-2"]);
    assert!(!m.status.success() && String::from_utf8_lossy(&m.stderr).contains("miss"), "{}", String::from_utf8_lossy(&m.stderr));
    // Kill shard 1 after its first surgery (its journal cut back to the header, the start and
    // surgery 0's lines, and half a line): started again, it runs surgery 2 only.
    let journal = d.join("shard-1/journal.jsonl");
    let text = std::fs::read_to_string(&journal).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let keep: Vec<&str> = lines.iter().copied().filter(|l| !l.contains("\"surgery\":2,")).collect();
    assert_eq!(keep.len(), lines.len() - 1, "surgery 2's line is in shard 1");
    std::fs::write(&journal, keep.join("\n") + "\n{\"surgery\":{\"surgery\":2,\"ca").unwrap();
    let o = bin().arg("validate").args(args).args(["--shard", "1/2", "--out"]).arg(d.join("shard-1")).output().unwrap();
    assert!(o.status.success() && String::from_utf8_lossy(&o.stderr).contains("resumed 1 finished surgeries"), "{}", String::from_utf8_lossy(&o.stderr));
    let m = merge("merged-again", &["shard-2", "shard-1"]);
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    same("whole", "merged-again");
}

fn without_timings(v: &mut Value) {
    match v {
        Value::Object(m) => {
            // Timings vary, and the command line names the output directory.
            m.retain(|k, _| !k.ends_with("seconds") && !k.ends_with("_s") && k != "timings" && k != "command");
            m.values_mut().for_each(without_timings);
        }
        Value::Array(a) => a.iter_mut().for_each(without_timings),
        _ => {}
    }
}

#[test]
fn outputs_are_byte_identical_across_runs_and_thread_counts() {
    let dir = common::tempdir();
    let runs: Vec<PathBuf> = [(1, "a"), (2, "b"), (2, "c")]
        .iter()
        .map(|(t, n)| {
            let out = dir.path().join(n);
            demo(&out, *t);
            out
        })
        .collect();
    let mut names: Vec<String> = std::fs::read_dir(&runs[0]).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    for want in ["margin.seg.nrrd", "margin.nii.gz", "margin.stl", "margin.ply", "tumor.stl", "ensemble.csv", "iterations.csv", "slices.png", "thickness.png"] {
        assert!(names.iter().any(|n| n == want), "{want} missing");
    }
    for name in &names {
        let a = std::fs::read(runs[0].join(name)).unwrap();
        for other in &runs[1..] {
            let b = std::fs::read(other.join(name)).unwrap();
            if name == "report.json" {
                let (mut x, mut y): (Value, Value) = (serde_json::from_slice(&a).unwrap(), serde_json::from_slice(&b).unwrap());
                without_timings(&mut x);
                without_timings(&mut y);
                assert_eq!(x, y, "report numbers differ ({})", other.display());
            } else if name != "report.html" {
                assert!(a == b, "{name} differs between {} and {}", runs[0].display(), other.display());
            }
        }
    }
}
