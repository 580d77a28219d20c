//! The ROS 2 node end to end, each scenario inside its own private network namespace
//! (`launch_scripts/netns.sh`): bag replay → swab → compute → latched outputs; fault
//! injection and refused requests; SIGKILL mid-swab and restart; unreadable plan files.

mod common;
use common::python;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// One scenario at a time: several assert on timing-sensitive behaviour (1 kHz without a
/// lost sample, computations answered within a window) that a concurrent scenario's
/// computation on the same two cores can starve (it failed a CI run that way).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Run `tests/ros/<name>.sh` in a network namespace; collect its `RESULT key json` lines.
fn scenario(name: &str) -> HashMap<String, Value> {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bin = Path::new(env!("CARGO_BIN_EXE_safemargin_node")).parent().unwrap();
    let out = Command::new(root.join("launch_scripts/netns.sh"))
        .arg("bash")
        .arg(root.join(format!("tests/ros/{name}.sh")))
        .env("SAFEMARGIN_BIN", bin)
        // The scenario's work folder (mktemp -d) under Cargo's target folder, not a system
        // temporary folder that may be small.
        .env("TMPDIR", env!("CARGO_TARGET_TMPDIR"))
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
    // Our action client (`safemargin_node action compute_margin`): feedback up to the whole
    // ensemble (Nr 400 and 250 exact) and a result within α; a goal cancelled after 2 s ends
    // canceled with its ensemble stopped.
    let a = &r["action"];
    assert_eq!(a["status"], "succeeded", "{a}");
    assert!(a["result"]["overall_risk_upper"].as_f64().unwrap() <= 0.05 && a["feedback_received"].as_u64().unwrap() > 0, "{a}");
    let f = &a["last_feedback"];
    assert_eq!((f["members_done"].as_u64(), f["members_total"].as_u64()), (Some(650), Some(650)), "{a}");
    let c = &r["action_cancel"];
    assert_eq!((c["status"].as_str(), c["result"]["message"].as_str()), (Some("canceled"), Some("cancelled")), "{c}");
    assert!(c["cancel_to_result_s"].is_f64() && c["last_feedback"]["members_done"].as_u64().unwrap() < 50_000, "{c}");
    let l = &r["latched"];
    let pts = l["margin_mesh_points"].as_u64().unwrap();
    assert!(pts > 0 && pts.is_multiple_of(3), "TRIANGLE_LIST with {pts} points");
    assert_eq!(l["margin_mesh_type"], 11);
    assert_eq!(l["margin_mesh_frame"], "PSM1_base", "frame taken from the kinematics");
    let risk = &l["risk"];
    assert!(risk["overall_risk"].as_f64().unwrap() <= risk["tolerance"].as_f64().unwrap());
    assert_eq!(risk["vertex_values"].as_u64().unwrap(), pts, "per-vertex values aligned with the mesh points");
    // ~/registration is the nominal registration, in metres: compare with the phantom's truth.
    let reg = &l["registration"];
    assert_eq!(reg[0], "PSM1_base");
    assert_eq!(reg[1], "ct");
    let truth = safemargin::phantom::ground_truth_robot_from_image(1);
    let t = truth.translation.vector / 1000.0;
    for a in 0..3 {
        assert!((reg[2][a].as_f64().unwrap() - t[a]).abs() < 2e-3, "translation {} vs {} m", reg[2], t);
    }
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(reg[3][3].as_f64().unwrap(), reg[3][0].as_f64().unwrap(), reg[3][1].as_f64().unwrap(), reg[3][2].as_f64().unwrap()));
    let published = nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(reg[2][0].as_f64().unwrap() * 1000.0, reg[2][1].as_f64().unwrap() * 1000.0, reg[2][2].as_f64().unwrap() * 1000.0), q);
    // A swab patch constrains rotation about its normal weakly (about 1 deg here); what the
    // surgeon sees is the tumor: it must land within the registration's error there.
    let case = safemargin::pipeline::Case::phantom(&safemargin::phantom::TumorPlacement::default(), 1, 10).unwrap();
    let c = case.tumor_centre();
    let off = (published * c - truth * c).norm();
    assert!(off < 1.5, "tumor centre {off} mm off in the robot frame");
    assert!(q.angle_to(&truth.rotation).to_degrees() < 3.0, "rotation off by {} deg", q.angle_to(&truth.rotation).to_degrees());
    // 703 poses in the bag: 100 approach samples before the pedal (5 with stamp 0), 553 on
    // the swab, 50 after release. Recording is gated by the pedal.
    let st = &r["status"];
    let n = st["points"].as_u64().unwrap();
    assert!((500..=553).contains(&n), "accepted {n} of 553 swab samples");
    assert_eq!(st["state"], "done");
    assert_eq!(l["swab_points"].as_u64(), Some(n), "~/swab carries the accumulated points");
    assert_eq!(r["node_errors"], 0, "the node logged errors (printed above)");
}

/// Without pedal gating the swab includes the tool's approach: the registration refuses it
/// with its RMSE, and nothing is published. Before that the node sat idle for 5 s: it must
/// have slept (under 1 % of a core, DDS threads included; polling every millisecond cost
/// 2.2 %) and still answer the first request.
#[test]
fn an_ungated_swab_with_the_approach_motion_is_refused_clearly() {
    let r = scenario("ungated");
    let idle = &r["idle_cpu"];
    let share = idle["ticks"].as_f64().unwrap() / idle["hz"].as_f64().unwrap() / idle["seconds"].as_f64().unwrap();
    assert!(share < 0.01, "an idle node used {:.1} % of a core", share * 100.0);
    assert_eq!(r["start"]["success"], true, "{}", r["start"]);
    let c = &r["compute"];
    let msg = c["message"].as_str().unwrap_or_default();
    assert_eq!(c["success"], false, "{c}");
    assert!(msg.contains("does not fit the kidney surface") && msg.contains("RMSE"), "{msg}");
    // More points than the 553 on the surface: the approach samples were recorded.
    let points = r["status"]["points"].as_u64().unwrap();
    assert!(points > 553, "{}", r["status"]);
    assert!(r["status"]["message"].as_str().unwrap_or_default().contains("does not fit"), "{}", r["status"]);
    assert!(r["latched"].is_null() || r["latched"]["margin_mesh_points"].as_u64().unwrap_or(0) == 0, "published after a refusal: {}", r["latched"]);
}

#[test]
fn bad_samples_and_bad_requests_are_refused_and_the_node_keeps_serving() {
    python();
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
    // The restarted node holds every journaled point. A computation on that partial swab (the
    // first part of the path) is planned from all of them, or refused because so short a
    // strip leaves the pose undetermined (the registration's rival-minima refusal): never
    // planned from fewer points.
    assert_eq!(r["status_after_restart"]["points"].as_u64().unwrap(), journaled);
    let c = &r["compute_after_restart"];
    let msg = c["message"].as_str().unwrap();
    if c["success"] == true {
        assert!(msg.contains(&format!("from {journaled} swab points")), "{msg}");
    } else {
        assert!(msg.contains("the swab does not determine the pose") && msg.contains("Swab more"), "{msg}");
    }
}

/// SIGKILL at seeded random points, repeated, during the swab, right after a restart and
/// during computations (`tests/ros/kill_repeat.sh`).
#[test]
fn repeated_sigkill_during_swab_and_compute_loses_no_accepted_point() {
    let r = scenario("kill_repeat");
    let restarts = r["restarts"].as_array().unwrap();
    assert_eq!(restarts.len(), 8, "{restarts:?}");
    let get = |x: &Value, k: &str| x[k].as_u64().unwrap_or_else(|| panic!("{k} in {x}"));
    for (i, x) in restarts.iter().enumerate() {
        // The new node resumed exactly the newest complete journal, and reports it.
        assert_eq!(get(x, "resumed"), get(x, "journaled"), "restart {i}: {x}");
        assert!(get(x, "status_points") >= get(x, "resumed"), "restart {i}: {x}");
        // Everything the previous node reported as accepted was in the journal at the kill.
        if i > 0 {
            assert!(get(&restarts[i - 1], "status_points") <= get(x, "journaled"), "points lost between restarts {} and {i}: {:?} then {x}", i - 1, restarts[i - 1]);
        }
    }
    let swab: Vec<u64> = restarts.iter().filter(|x| x["when"] == "swab").map(|x| get(x, "journaled")).collect();
    assert!(swab.windows(2).filter(|w| w[1] > w[0]).count() >= 3, "the kills were not mid-swab: {swab:?}");
    for x in restarts.iter().filter(|x| x["when"] == "compute") {
        assert_eq!(x["killed_computing"], true, "killed outside its computation: {x}");
    }
    let last = get(restarts.last().unwrap(), "status_points");
    let fin = r["final_journaled"].as_u64().unwrap();
    assert_eq!(fin, last);
    let c = &r["final_compute"];
    assert_eq!(c["success"], true, "{c}");
    assert!(c["message"].as_str().unwrap().contains(&format!("from {fin} swab points")), "{c}");
}

#[test]
fn unreadable_plan_files_are_reported_and_the_node_keeps_serving() {
    let r = scenario("bad_plan");
    assert_eq!(r["start"]["success"], true);
    assert_eq!(r["compute"]["success"], false);
    assert!(r["compute"]["message"].as_str().unwrap().contains("/nonexistent/kidney.seg.nrrd"));
    assert!(r["status"]["message"].as_str().unwrap().contains("plan not loaded"));
}

#[test]
fn a_cyclonedds_client_calls_the_services_and_joins_late() {
    python();
    let r = scenario("cyclone_client");
    assert_eq!(r["start"]["success"], true, "Trigger through rmw_cyclonedds-style request/reply");
    assert_eq!(r["stop"]["success"], true);
    assert_eq!(r["compute"]["success"], true, "{}", r["compute"]);
    let late = &r["late"];
    assert_eq!(late["marker_type"], 11);
    let pts = late["marker_points"].as_u64().unwrap();
    assert!(pts > 0 && pts.is_multiple_of(3));
    assert!(late["risk"].as_f64().unwrap() <= late["tolerance"].as_f64().unwrap());
    assert_eq!(late["vertex_values"].as_u64().unwrap(), pts);
}

#[test]
fn bags_interoperate_with_rosbags_and_mcap_ros2() {
    let py = python();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let script = root.join("tests/interop/bag_interop.py");
    // Ours, read by rosbags and by mcap + mcap_ros2.
    let out = Command::new(py).arg(&script).arg("read").arg(root.join("bags/phantom_swab")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let (info, msgs) = safemargin::bag::read_bag(&root.join("bags/phantom_swab")).unwrap();
    let first: safemargin::ros::msgs::PoseStamped = msgs.iter().find(|m| m.topic == "/PSM1/measured_cp").map(|m| safemargin::ros::msgs::decode_cdr(&m.data).unwrap()).unwrap();
    for reader in ["rosbags", "mcap"] {
        for (topic, _, n) in &info.topics {
            assert_eq!(v[reader]["counts"][topic].as_u64(), Some(*n), "{reader} {topic}");
        }
        let fp = &v[reader]["first_pose"];
        assert_eq!(fp[0].as_f64().unwrap(), first.pose.position.x, "{reader}");
        assert_eq!(fp[3], "PSM1_base");
    }
    // Written by rosbags (zstd chunks, NAME.mcap), read by us.
    let dir = common::tempdir();
    let bag = dir.path().join("pybag");
    let out = Command::new(py).arg(&script).arg("write").arg(&bag).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (info, msgs) = safemargin::bag::read_bag(&bag).unwrap();
    assert_eq!(info.messages, 102);
    let poses: Vec<safemargin::ros::msgs::PoseStamped> = msgs.iter().filter(|m| m.type_name == "geometry_msgs/msg/PoseStamped").map(|m| safemargin::ros::msgs::decode_cdr(&m.data).unwrap()).collect();
    assert_eq!(poses.len(), 100);
    assert!((poses[42].pose.position.x - 0.042).abs() < 1e-12);
    assert_eq!(poses[42].header.frame_id, "PSM1_base");
    let joys: Vec<safemargin::ros::msgs::Joy> = msgs.iter().filter(|m| m.type_name == "sensor_msgs/msg/Joy").map(|m| safemargin::ros::msgs::decode_cdr(&m.data).unwrap()).collect();
    assert_eq!(joys.iter().map(|j| j.buttons.clone()).collect::<Vec<_>>(), vec![vec![1], vec![0]]);
}

#[test]
fn the_node_replays_a_bag_through_the_live_code_path() {
    let r = scenario("replay");
    assert_eq!(r["compute"]["success"], true, "{}", r["compute"]);
    // The bag fed in log-time order through the library's recorder with the same gate and
    // filter gives exactly the node's count.
    use safemargin::ros::msgs::{decode_cdr, Joy, PoseStamped};
    let (_, msgs) = safemargin::bag::read_bag(&Path::new(env!("CARGO_MANIFEST_DIR")).join("bags/phantom_swab")).unwrap();
    let mut rec = safemargin::swab::SwabRecorder::new(safemargin::ros::params::NodeParams::default().swab);
    for m in &msgs {
        if m.topic == "/console/coag" {
            let j: Joy = decode_cdr(&m.data).unwrap();
            rec.set_recording(j.buttons[0] == 1);
        } else {
            rec.offer(&safemargin::ros::convert::tool_sample(&decode_cdr::<PoseStamped>(&m.data).unwrap()));
        }
    }
    let expect = rec.points().len();
    assert!(expect > 500);
    assert!(r["compute"]["message"].as_str().unwrap().contains(&format!("from {expect} swab points")), "{} (expected {expect})", r["compute"]["message"]);
    // σ was settled from the data and the reply says so.
    assert!(r["compute"]["message"].as_str().unwrap().contains("swab noise sigma") && r["compute"]["message"].as_str().unwrap().contains("estimated from the residuals"), "{}", r["compute"]["message"]);
}

#[test]
fn bag_record_captures_a_played_bag_completely() {
    let r = scenario("record");
    let topics = r["recorded"]["topics"].as_array().unwrap();
    let count = |name: &str| topics.iter().find(|t| t[0] == name).map(|t| t[2].as_u64().unwrap()).unwrap_or(0);
    assert_eq!(count("/PSM1/measured_cp"), 703, "every reliable sample recorded: {topics:?}");
    assert_eq!(count("/console/coag"), 3);
}

/// Kinematics at 1 kHz with repeated computations, garbage, a vanishing client and removed
/// plan files (`tests/ros/soak.sh`; SOAK_SECONDS=600 for the long run).
#[test]
fn soak_at_1khz_with_faults_keeps_every_sample_and_flat_memory() {
    let r = scenario("soak");
    // The figures the README quotes (shown with --nocapture).
    for k in ["played", "injected", "calls", "memory", "status"] {
        eprintln!("soak {k}: {}", r[k]);
    }
    let played = &r["played"];
    let poses = played["poses"].as_u64().unwrap();
    let secs = played["seconds"].as_f64().unwrap();
    assert!(poses as f64 / secs > 900.0, "{poses} poses in {secs:.1} s is not 1 kHz");
    let injected = r["injected"]["sent"].as_u64().unwrap();
    let s = &r["status"];
    // Every sample published reached the node (the kinematics QoS is best effort, but on
    // loopback nothing is lost), and each was accepted or counted.
    let received = s["received"].as_u64().unwrap();
    assert_eq!(received, poses + injected, "received {received} of {poses} poses + {injected} injected");
    assert_eq!(s["points"].as_u64(), Some(1500), "swab capped at swab.max_points");
    // Dropped = the injected garbage + samples beyond the cap.
    assert!(s["dropped"].as_u64().unwrap() >= injected);
    assert_eq!(r["alive"], 1);
    let c = &r["calls"];
    assert_eq!(c["answered"], c["calls"], "every call answered: {c}");
    assert!(c["succeeded"].as_u64().unwrap() >= 3, "{c}");
    // Memory flat: the node runs with a fixed glibc mmap threshold (soak.sh), so RSS is live
    // memory (about 40 MB). The least-squares slope of RSS over the computations must stay
    // under 1 MiB per computation: the RustDDS writer-cache leak this test once found added
    // about 15 MB per computation, and any kept copy of a result (its meshes alone are
    // megabytes) would exceed it. Measured: over the first 40–60 s (12–20 computations) RSS
    // rises by 180–520 KiB per computation (330 on the code before the growth's shift
    // tables, the same setting), ±0.7 MB around the line; over the 600 s run 39.8 → 53.3 MB over 169 computations (80 KiB
    // each; about what each new DDS participant — every CLI call here is one — costs the
    // node without any computation, README). The bound was 512 KiB over 20 s (6 points):
    // within the noise of that early slope, it failed a CI run; 40 s gives about 12 points.
    let rss: Vec<f64> = r["memory"]["rss_after_each_success_kib"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(rss.len() >= 3, "too few computations to judge memory: {rss:?}");
    let n = rss.len() as f64;
    let (mx, my) = ((n - 1.0) / 2.0, rss.iter().sum::<f64>() / n);
    let slope = rss.iter().enumerate().map(|(i, y)| (i as f64 - mx) * (y - my)).sum::<f64>() / (0..rss.len()).map(|i| (i as f64 - mx).powi(2)).sum::<f64>();
    assert!(slope < 1024.0, "RSS grows by {slope:.0} KiB per computation: {rss:?}");
    assert_eq!(r["final_compute"]["success"], true, "{}", r["final_compute"]);
}

/// `--help`, `--version` and a mistyped option answer and exit without starting the node
/// (in a namespace all the same: a regression would otherwise start DDS discovery here).
#[test]
fn help_version_and_unknown_options_do_not_start_the_node() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let node = env!("CARGO_BIN_EXE_safemargin_node");
    let run = |args: &[&str]| {
        Command::new(root.join("launch_scripts/netns.sh")).arg("timeout").arg("20").arg(node).args(args).output().expect("run the node binary in a network namespace")
    };
    let help = run(&["--help"]);
    let text = String::from_utf8_lossy(&help.stdout);
    assert!(help.status.success() && text.contains("Usage:") && text.contains("call") && text.contains("--replay"), "{help:?}");
    let call_help = run(&["call", "compute_margin", "--help"]);
    let text = String::from_utf8_lossy(&call_help.stdout);
    assert!(call_help.status.success() && text.contains("--alpha") && text.contains("--nr"), "{call_help:?}");
    let v = run(&["--version"]);
    assert!(v.status.success() && String::from_utf8_lossy(&v.stdout).starts_with("safemargin_node "), "{v:?}");
    // Usage errors exit 2 from the node itself, not 124 from `timeout` (which would mean it
    // started or waited for a peer).
    for bad in [&["--replya", "bags/phantom_swab"][..], &["call", "compute_margin", "--alpah", "0.05"], &["call", "compute_margin", "--alpha", "2"]] {
        let out = run(bad);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad:?}: {err}");
        assert!(err.contains(bad[bad.len() - 2]) && !err.contains("on domain"), "{bad:?}: {err}");
    }
}

/// A dVRK lab's graph in real rclpy (rmw_fastrtps_cpp), the node started from
/// launch_scripts/safemargin.launch.xml as launch_ros would and found through the ament index
/// in the package colcon installed: its start-up line on /rosout, /diagnostics (with the
/// model check's slot), a swab spanning a camera motion split as documented, the margin mesh
/// transformable by a tf2-style buffer 30 s after it was published, and a SIGTERM mid-swab
/// that leaves a finished journal the next start resumes whole.
#[test]
fn a_lab_graph_sees_rosout_diagnostics_camera_motion_tf_and_sigterm() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let st = Command::new(root.join("scripts/setup-ros.sh")).env("SAFEMARGIN_BIN", Path::new(env!("CARGO_BIN_EXE_safemargin_node")).parent().unwrap()).status().expect("run scripts/setup-ros.sh");
    assert!(st.success(), "scripts/setup-ros.sh failed");
    let r = &scenario("lab")["lab"];
    // Found as `ros2 run` finds it: in the package colcon installed.
    let cmd = r["command"][0].as_str().unwrap();
    assert!(cmd.ends_with("target/ros_ws/install/safemargin/lib/safemargin/safemargin_node"), "{cmd}");
    let log = &r["rosout_startup"];
    assert_eq!((log[0].as_u64(), log[1].as_str()), (Some(20), Some("safemargin")), "an INFO line from the node's logger: {log}");
    assert!(log[2].as_str().unwrap().contains("node /safemargin on domain 0"), "{log}");
    let names = |d: &Value| d.as_array().unwrap().iter().map(|s| s[1].as_str().unwrap().to_string()).collect::<Vec<_>>();
    assert_eq!(names(&r["diagnostics"]), ["safemargin: swab", "safemargin: last computation", "safemargin: model check", "safemargin: DDS"], "{}", r["diagnostics"]);
    let model = &r["diagnostics"][2];
    assert_eq!((model[0].as_u64(), model[2].as_str()), (Some(3), Some("not available")), "STALE until the library reports a verdict");
    assert_eq!(r["diagnostics"][3][3]["kinematics topic"], "/PSM1/measured_cp");
    assert_eq!(r["diagnostics"][3][3]["frame watch topic"], "/ECM/measured_cp");
    // The camera moved 20 mm after 30 % of the swab: the swab was split there and the
    // computation used the points after it, and says so.
    let (samples, moved) = (r["swab_samples"].as_u64().unwrap(), r["moved_at"].as_u64().unwrap());
    let after = &r["status_after_swab"];
    let points = after["points"].as_u64().unwrap();
    assert!(points > 0 && points <= samples - moved, "{points} points, {} samples after the motion", samples - moved);
    assert!(after["message"].as_str().unwrap().contains("swab split at a frame motion (/ECM/measured_cp moved 20.0 mm"), "{after}");
    let c = &r["compute"];
    assert_eq!(c["success"], true, "{c}");
    let msg = c["message"].as_str().unwrap();
    assert!(msg.contains(&format!("from {points} swab points")) && msg.contains("split at a frame motion (1 time(s))"), "{msg}");
    let d = r["diagnostics_after"].as_array().unwrap();
    assert_eq!(d[0][3]["splits at a frame motion"], "1", "{}", d[0]);
    assert_eq!((d[1][0].as_u64(), d[1][3]["success"].as_str()), (Some(0), Some("true")), "{}", d[1]);
    // After it, the model check's verdict on that swab: OK or ERROR, never STALE, in words.
    assert!(matches!(d[2][0].as_u64(), Some(0 | 2)) && d[2][2].as_str().unwrap().starts_with("model check:"), "{}", d[2]);
    // The mesh, 30 s of simulated time later, with a 10 s tf cache: transformable because its
    // stamp is zero (and frame_locked); at the computation's stamp it would not be.
    let m = &r["marker"];
    assert_eq!((m["stamp_ns"].as_i64(), m["frame_locked"].as_bool(), m["frame"].as_str()), (Some(0), Some(true), Some("PSM1_base")), "{m}");
    assert!(m["points"].as_u64().unwrap() > 0);
    assert_eq!(m["transformable_30s_later"], true, "{m}");
    assert_eq!(m["transformable_at_the_computation_stamp"], false, "the check can fail: {m}");
    assert!(m["tf_cache_s"].as_f64().unwrap() <= 10.0, "{m}");
    // SIGTERM mid-swab: a clean exit, a finished journal with every point, resumed whole.
    assert_eq!(r["exit_code"], 0, "{r}");
    let before = r["points_before_sigterm"].as_u64().unwrap();
    let j = &r["journal_after_sigterm"];
    assert_eq!((j["messages"].as_u64(), j["truncated"].as_bool()), (Some(before), Some(false)), "{j}");
    let resumed = r["resumed_line"].as_str().unwrap_or_default();
    assert!(resumed.contains(&format!("resumed {before} swab points")), "{resumed}");
    assert_eq!(r["exit_code_sigint"], 0);
}

/// Real ROS 2 Jazzy (rclpy on rmw_fastrtps_cpp, from PyPI) with our msg/ built by rosidl:
/// the kinematics and pedal in, ROS 2 parameters, simulated time, the services and
/// ComputeMargin, and every output (with /tf_static) to an early and a late-joining console,
/// checked for content (not for time: bench/delivery.sh).
#[test]
fn a_real_rclpy_graph_on_fastdds_swabs_computes_and_receives_every_output() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let st = Command::new(root.join("scripts/setup-ros.sh")).status().expect("run scripts/setup-ros.sh");
    assert!(st.success(), "scripts/setup-ros.sh failed");
    let all = scenario("rclpy");
    let r = &all["rclpy"];
    // The swab of a deformed kidney (bags/phantom_swab_deformed): the model check's verdict
    // "not explained" reaches rclpy in the reply, in words, and on both consoles' risk message;
    // the consistent bag's verdict is asserted below.
    let d = &all["rclpy_deformed"];
    let dc = &d["compute"];
    assert_eq!((dc["success"].as_bool(), dc["model_consistent"].as_bool()), (Some(true), Some(false)), "{dc}");
    assert!(dc["message"].as_str().unwrap().contains(safemargin::registration::check::NOT_A_GUARANTEE), "{dc}");
    for who in ["early", "late"] {
        let m = &d[who]["margin_risk"];
        assert_eq!((m["model_consistent"].as_bool(), m["model_check_p"].as_f64()), (Some(false), dc["model_check_p"].as_f64()), "deformed, {who}: {m}");
        assert!(m["model_check"].as_str().unwrap().contains("INCONSISTENT"), "deformed, {who}: {m}");
    }
    assert!(r["sent"]["/PSM1/measured_cp"].as_u64().unwrap() > 500, "{}", r["sent"]);
    for t in r["triggers"].as_array().unwrap() {
        assert_eq!(t[1], true, "{t}");
    }
    // ROS 2 parameters through rclpy's parameter client (what `ros2 param` uses): every one
    // declared; the runtime ones set and validated; the rest refused with a reason.
    let pm = &r["parameters"];
    let names: Vec<&str> = pm["names"].as_array().unwrap().iter().filter_map(|v| v.as_str()).collect();
    for n in ["risk_tolerance", "n_registrations", "method", "seed", "plan.segmentation", "swab.min_spacing_mm", "gate_topic", "use_sim_time"] {
        assert!(names.contains(&n), "parameter {n} not listed: {names:?}");
    }
    assert_eq!(pm["initial"], serde_json::json!([0.01, 25000, "both", true]), "defaults, and -p use_sim_time:=true");
    let set = &pm["set"];
    for ok in ["risk_tolerance=0.05", "n_registrations=2000", "method=variable"] {
        assert_eq!(set[ok][0], true, "{ok}: {}", set[ok]);
    }
    for (bad, why) in [("n_registrations=100", "at least 20"), ("plan.segmentation=/tmp/other.seg.nrrd", "start-up only"), ("risk_tolerance=1.5", "(0, 1)")] {
        assert_eq!(set[bad][0], false, "{bad} was accepted");
        assert!(set[bad][1].as_str().unwrap().contains(why), "{bad}: {}", set[bad][1]);
    }
    assert_eq!(pm["after"], serde_json::json!([0.05, 2000, "variable"]));
    // ~/tool_clearance: one per kinematics sample, its stamp kept; a tip at the tumor mesh's
    // centroid is inside the tumor and deeper inside the resection; one 10 mm beyond the
    // tumor's farthest +x vertex is outside both, 10 mm from the tumor (the nearest vertex of
    // the console mesh, within its 0.1 mm deviation from the full surface) and nearer the cut.
    let cl = &r["clearance"];
    let samples = cl["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 10, "{cl}");
    let nearest = cl["outside_nearest_tumor_vertex_mm"].as_f64().unwrap();
    for (k, x) in samples.iter().enumerate() {
        let (stamp, cut, tumor) = (x[0].as_i64().unwrap(), x[1].as_f64().unwrap(), x[2].as_f64().unwrap());
        assert_eq!(stamp, 2000 + k as i64);
        if k % 2 == 0 {
            assert!(tumor < -5.0 && cut < tumor, "inside: {x}");
        } else {
            assert!(tumor <= nearest + 0.1 && tumor > nearest - 1.0 && cut > 0.0 && cut < tumor, "outside: {x}, nearest vertex {nearest} mm");
        }
    }
    // The request left every field at 0 / "": the parameters as set took effect.
    let c = &r["compute"];
    assert_eq!(c["success"], true, "{c}");
    assert!(c["message"].as_str().unwrap().contains("variable margin") && c["message"].as_str().unwrap().contains("Nr 2000"), "{c}");
    let alpha = 0.05;
    assert!(c["overall_risk"].as_f64().unwrap() <= alpha && c["overall_risk_upper"].as_f64().unwrap() <= alpha, "{c}");
    // The model check's verdict reaches rclpy: in the reply and on ~/margin_risk, the same
    // verdict and p-value, and in words on the latched risk message.
    let p = c["model_check_p"].as_f64().unwrap();
    assert!(p > 0.0 && p <= 1.0 && c["model_consistent"] == true, "the model's own swab: {c}");
    for who in ["early", "late"] {
        let m = &r[who]["margin_risk"];
        assert_eq!((m["model_consistent"].as_bool(), m["model_check_p"].as_f64()), (c["model_consistent"].as_bool(), Some(p)), "{who}: {m}");
        assert!(m["model_check"].as_str().unwrap().starts_with("model check:"), "{who}: {m}");
        // The phantom's collecting system, as a structure at risk, in rclpy's MarginRisk.
        assert_eq!(m["structure_names"], serde_json::json!(["collecting system"]), "{who}: {m}");
        let upper = m["structure_risk_uppers"][0].as_f64().unwrap();
        assert!(upper > 0.0 && upper < 1.0 && m["structure_conflicts"][0].is_boolean(), "{who}: {m}");
    }
    for who in ["early", "late"] {
        let g = &r[who];
        let m = &g["margin_mesh"];
        let n = m["points"].as_u64().unwrap();
        assert_eq!(m["type"], 11, "{who}: a TRIANGLE_LIST");
        assert!(n > 0 && n.is_multiple_of(3) && m["colors"].as_u64() == Some(n), "{who}: {m}");
        let tn = g["tumor_mesh"]["points"].as_u64().unwrap();
        assert!(tn > 0 && tn.is_multiple_of(3), "{who}: {}", g["tumor_mesh"]);
        for k in ["margin_mesh", "tumor_mesh", "margin_risk", "swab"] {
            assert_eq!(g[k]["frame"], "PSM1_base", "{who} {k}");
        }
        let k = &g["margin_risk"];
        assert_eq!(k["tolerance"].as_f64(), Some(alpha));
        assert!(k["overall_risk"].as_f64().unwrap() <= alpha && k["n_registrations"] == 2000, "{who}: {k}");
        assert_eq!(k["thickness_values"].as_u64(), Some(n), "{who}: per-vertex values align with the mesh");
        let ov = g["overlay"]["markers"].as_array().unwrap();
        assert_eq!(ov[0][2], 3, "{who}: the overlay starts with DELETEALL");
        let pts = |ns: &str| ov.iter().find(|x| x[0] == ns).map(|x| x[3].as_u64().unwrap());
        assert_eq!((pts("tumor"), pts("margin")), (Some(tn), Some(n)), "{who}: overlay = the mesh topics");
        // The phantom's collecting system in the overlay, and where to swab next.
        assert!(pts("structure: collecting system").is_some_and(|p| p > 0 && p.is_multiple_of(3)), "{who}: {ov:?}");
        if who == "late" {
            let gd = &g["swab_guidance"];
            let gp = gd["points"].as_u64().unwrap_or(0);
            assert!(gd["type"] == 11 && gp > 3000 && gp.is_multiple_of(3) && gd["colors"].as_u64() == Some(gp) && gd["frame"] == "PSM1_base" && gd["frame_locked"] == true, "{who}: {gd}");
        }
        let s = &g["status"];
        let sw = &g["swab"];
        assert_eq!(s["state"], "done");
        assert_eq!(sw["width"], s["points"], "{who}: ~/swab carries the accumulated points");
        assert_eq!(pts("swab"), s["points"].as_u64());
        assert_eq!((sw["point_step"].as_u64(), sw["fields"].clone()), (Some(12), serde_json::json!(["x", "y", "z"])));
        let reg = &g["registration"];
        assert_eq!((reg["parent"].as_str(), reg["child"].as_str()), (Some("PSM1_base"), Some("ct")), "{who}: {reg}");
        // The registration on /tf_static (tf2_msgs/TFMessage), robot frame → image frame,
        // stamped from /clock (use_sim_time: the dVRK side publishes 1000 s).
        let tf = &g["tf_static"]["transforms"];
        assert_eq!(tf.as_array().map(Vec::len), Some(1), "{who}: {tf}");
        assert_eq!((tf[0][0].as_str(), tf[0][1].as_str(), tf[0][2].as_i64()), (Some("PSM1_base"), Some("ct"), Some(1000)), "{who}: {tf}");
        assert_eq!(tf[0][3], reg["translation"], "{who}: /tf_static carries ~/registration");
        assert_eq!(m["stamp_sec"], 0, "{who}: stamp zero (transformed with the newest tf, tests/interop/rclpy_lab.py)");
    }
    // The ComputeMargin action from rclpy's ActionClient: feedback through the stages in
    // order, with progress that never goes back, ending with the whole ensemble and a risk
    // within α; the result is the service's.
    let a = &r["action"];
    assert_eq!((a["accepted"].as_bool(), a["status"].as_i64()), (Some(true), Some(4)), "SUCCEEDED: {a}");
    let res = &a["result"];
    assert!(res["success"] == true && res["message"].as_str().unwrap().contains("Nr 2000") && res["overall_risk_upper"].as_f64().unwrap() <= alpha, "{res}");
    let fb = a["feedback"].as_array().unwrap();
    let stages = ["registration", "ensemble", "variable margin", "surfaces"];
    let order: Vec<usize> = fb.iter().map(|f| stages.iter().position(|s| f[0] == *s).unwrap_or_else(|| panic!("unknown stage in {f}"))).collect();
    assert!(order.windows(2).all(|w| w[0] <= w[1]) && order.contains(&1), "stages out of order: {fb:?}");
    let progress: Vec<f64> = fb.iter().map(|f| f[1].as_f64().unwrap()).collect();
    assert!(progress.windows(2).all(|w| w[0] <= w[1]) && progress.iter().all(|p| (0.0..=1.0).contains(p)), "{progress:?}");
    let last = fb.last().unwrap();
    assert_eq!((last[2].as_u64(), last[3].as_u64()), (Some(2250), Some(2250)), "Nr 2000 and 250 exact: {last}");
    assert!(last[4].as_u64().unwrap() > 0 && last[5].as_f64().unwrap() <= alpha, "{last}");
    // Cancelled once the ensemble ran: CANCELED, and the ensemble stopped far short of its
    // 200 250 members (running to the end would take about a minute).
    let c = &r["cancel"];
    assert_eq!((c["return_code"].as_i64(), c["canceling"].clone()), (Some(0), serde_json::json!([c["goal"]])), "{c}");
    assert_eq!((c["status"].as_i64(), c["result"]["success"].as_bool(), c["result"]["message"].as_str()), (Some(5), Some(false), Some("cancelled")), "CANCELED: {c}");
    let (at, end) = (&c["feedback_at_cancel"], &c["feedback_last"]);
    assert_eq!((at[0].as_str(), at[3].as_u64()), (Some("ensemble"), Some(200_250)), "{c}");
    assert!(end[2].as_u64().unwrap() < 50_000, "the ensemble went on after the cancel: {c}");
    eprintln!("action cancel → cancelled result {:.3} s (bench/delivery.sh measures it)", c["cancel_to_result_s"]);
    // A goal the service would refuse: accepted, then ABORTED with the reason.
    let f = &r["refused"];
    assert_eq!((f["accepted"].as_bool(), f["status"].as_i64()), (Some(true), Some(6)), "{f}");
    assert!(f["result"]["message"].as_str().unwrap().contains("at least 20"), "{f}");
}

/// The live preview in real rclpy (rmw_fastrtps_cpp): while the bag plays, previews arrive
/// with their swab growing and their risk within the preview's α, each with its mesh, the
/// convergence of the error at the tumor and a refreshed ~/swab_guidance; at least two
/// before the final margin; a ComputeMargin asked while a preview runs is served, the preview
/// yielding to it (said in the reply) instead of finishing first.
#[test]
fn previews_arrive_while_swabbing_and_yield_to_compute_margin_in_rclpy() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let st = Command::new(root.join("scripts/setup-ros.sh")).status().expect("run scripts/setup-ros.sh");
    assert!(st.success(), "scripts/setup-ros.sh failed");
    let all = scenario("preview");
    let r = &all["preview"];
    eprintln!("node's previews: {}", all["preview_log"]);
    let risks = r["preview_risk"].as_array().unwrap();
    let final_t = r["final_risk"][0]["t"].as_f64().unwrap_or_else(|| panic!("no final margin: {r}"));
    let before: Vec<&Value> = risks.iter().filter(|p| p["t"].as_f64().unwrap() < final_t).collect();
    assert!(before.len() >= 2, "{} previews before the final margin: {r}", before.len());
    let points: Vec<u64> = risks.iter().map(|p| p["swab_points"].as_u64().unwrap()).collect();
    assert!(points.windows(2).all(|w| w[0] < w[1]) && points[0] >= 100, "previews of a growing swab: {points:?}");
    for p in risks {
        assert_eq!((p["n_registrations"].as_u64(), p["tolerance"].as_f64()), (Some(2000), Some(0.05)), "{p}");
        assert!(p["overall_risk_upper"].as_f64().unwrap() <= 0.05 && p["error_rms_at_tumor_mm"].as_f64().unwrap() > 0.0, "{p}");
    }
    let meshes = r["preview_mesh"].as_array().unwrap();
    assert!(meshes.len() >= 2, "{}", r["preview_mesh"]);
    for m in meshes {
        let n = m["points"].as_u64().unwrap();
        assert!(n > 0 && n.is_multiple_of(3) && m["colors"].as_u64() == Some(n) && m["ns"] == "preview margin" && m["frame_locked"] == true && m["frame"] == "PSM1_base", "{m}");
    }
    // The convergence: one entry per preview, in order; those with a margin carry the
    // ensemble's error at the tumor (the others null: the swab did not pin the pose down yet).
    let c = &r["convergence"];
    let cp: Vec<u64> = c["swab_points"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    let err = c["error_rms_at_tumor_mm"].as_array().unwrap();
    assert!(cp.len() >= 2 && cp.windows(2).all(|w| w[0] < w[1]) && err.len() == cp.len(), "{c}");
    let with_margin: Vec<u64> = cp.iter().zip(err).filter(|(_, e)| e.is_f64()).map(|(p, _)| *p).collect();
    assert!(!with_margin.is_empty() && with_margin.iter().all(|p| points.contains(p)), "{c}");
    // ~/swab_guidance while swabbing (from a preview), before the final computation.
    let g = r["guidance"].as_array().unwrap();
    assert!(g.first().is_some_and(|x| x["t"].as_f64().unwrap() < final_t && x["points"].as_u64().unwrap() > 3000), "{}", r["guidance"]);
    // ComputeMargin during a preview: served, the preview yielding.
    let attempts = r["attempts"].as_array().unwrap();
    let last = attempts.last().unwrap_or_else(|| panic!("ComputeMargin never asked during a preview: {r}"));
    assert_eq!(last["success"], true, "{last}");
    assert!(last["message"].as_str().unwrap().contains("yielded to this computation"), "no attempt met a running preview: {attempts:?}");
    assert!(r["status_preview_running_seen"] == true);
}
