//! The ROS 2 node end to end, each scenario inside its own private network namespace
//! (`launch_scripts/netns.sh`): bag replay → swab → compute → latched outputs; fault
//! injection and refused requests; SIGKILL mid-swab and restart; unreadable plan files.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// Run `tests/ros/<name>.sh` in a network namespace; collect its `RESULT key json` lines.
fn scenario(name: &str) -> HashMap<String, Value> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bin = Path::new(env!("CARGO_BIN_EXE_safemargin_node")).parent().unwrap();
    let out = Command::new(root.join("launch_scripts/netns.sh"))
        .arg("bash")
        .arg(root.join(format!("tests/ros/{name}.sh")))
        .env("SAFEMARGIN_BIN", bin)
        .output()
        .expect("run the scenario in a network namespace");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "scenario {name} failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    stdout
        .lines()
        .filter_map(|l| l.strip_prefix("RESULT "))
        .map(|l| {
            let (k, v) = l.split_once(' ').unwrap();
            (k.to_string(), serde_json::from_str(v).unwrap_or_else(|e| panic!("{name}/{k}: {e}: {v}")))
        })
        .collect()
}

#[test]
fn bag_replay_compute_and_late_console() {
    let r = scenario("e2e");
    let c = &r["compute"];
    assert_eq!(c["success"], true, "{c}");
    assert!(c["overall_risk"].as_f64().unwrap() <= 0.05);
    let l = &r["latched"];
    let pts = l["margin_mesh_points"].as_u64().unwrap();
    assert!(pts > 0 && pts % 3 == 0, "TRIANGLE_LIST with {pts} points");
    assert_eq!(l["margin_mesh_type"], 11);
    assert_eq!(l["margin_mesh_frame"], "PSM1_base", "frame taken from the kinematics");
    let risk = &l["risk"];
    assert!(risk["overall_risk"].as_f64().unwrap() <= risk["tolerance"].as_f64().unwrap());
    assert_eq!(risk["vertex_values"].as_u64().unwrap(), pts, "per-vertex values aligned with the mesh points");
    // 703 poses in the bag: 100 approach samples before the pedal (5 with stamp 0), 553 on
    // the swab, 50 after release. Recording is gated by the pedal.
    let st = &r["status"];
    let n = st["points"].as_u64().unwrap();
    assert!((500..=553).contains(&n), "accepted {n} of 553 swab samples");
    assert_eq!(st["state"], "done");
}

#[test]
fn bad_samples_and_bad_requests_are_refused_and_the_node_keeps_serving() {
    let r = scenario("faults");
    assert_eq!(r["inject"]["sent"], 25);
    let st = &r["status_after_inject"];
    assert_eq!(st["points"], 0, "no bad sample accepted: {st}");
    assert_eq!(st["dropped"], 25, "malformed CDR, NaN, inf, stamp 0 and wrong frame all counted: {st}");
    for (k, needle) in [("too_few", "too few swab points"), ("bad_alpha", "risk_tolerance 1.5"), ("bad_method", "banana"), ("second", "already running")] {
        assert_eq!(r[k]["success"], false, "{k}");
        assert!(r[k]["message"].as_str().unwrap().contains(needle), "{k}: {}", r[k]["message"]);
    }
    assert_eq!(r["stop_while_computing"]["success"], true, "other services answer during a computation");
    assert_eq!(r["first"]["success"], true);
    assert!(r["first"]["overall_risk"].as_f64().unwrap() <= 0.05);
}

#[test]
fn sigkill_mid_swab_then_restart_keeps_every_accepted_point() {
    let r = scenario("kill_restart");
    let journaled = r["journal_before"]["messages"].as_u64().unwrap();
    assert!(journaled > 50 && journaled < 553, "killed mid-swab after {journaled} points");
    let msg = r["compute_after_restart"]["message"].as_str().unwrap();
    assert!(msg.contains(&format!("from {journaled} swab points")), "{msg}");
    assert_eq!(r["status_after_restart"]["points"].as_u64().unwrap(), journaled);
}

#[test]
fn unreadable_plan_files_are_reported_and_the_node_keeps_serving() {
    let r = scenario("bad_plan");
    assert_eq!(r["start"]["success"], true);
    assert_eq!(r["compute"]["success"], false);
    assert!(r["compute"]["message"].as_str().unwrap().contains("/nonexistent/kidney.seg.nrrd"));
    assert!(r["status"]["message"].as_str().unwrap().contains("plan not loaded"));
}
