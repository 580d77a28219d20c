//! `safemargin_node`: the ROS 2 node (pure Rust, ros2-client, DDS), and small service /
//! topic tools for scripts. Usage: [`USAGE`] (`safemargin_node --help`).

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use safemargin::ros::msgs::ComputeMarginRequest;
use safemargin::ros::node::{tools, NodeCore, RunOptions};
use safemargin::ros::params::{load_params, parse_ros_args};

fn flag<T: std::str::FromStr>(rest: &[String], name: &str) -> Result<Option<T>, String> {
    match rest.iter().position(|a| a == name) {
        None => Ok(None),
        Some(i) => {
            let v = rest.get(i + 1).ok_or(format!("{name} needs a value"))?;
            v.parse::<T>().map(Some).map_err(|_| format!("{name}: '{v}' is not valid"))
        }
    }
}

const USAGE: &str = "\
safemargin_node: the safemargin ROS 2 node, and small DDS tools for scripts

usage:
  safemargin_node [--replay BAG] [--rate R] [--ros-args -r __ns:=NS -r __node:=NAME -r from:=to -p k:=v --params-file F]
  safemargin_node call start_swab|stop_swab|clear_swab [--node /safemargin] [--timeout S]
  safemargin_node call compute_margin [--alpha A] [--nr N] [--method M] [--seed S] [--node /safemargin] [--timeout S]
  safemargin_node latched [--node /safemargin] [--timeout S]
  safemargin_node status [--node /safemargin] [--timeout S]
  safemargin_node inject [--topic /PSM1/measured_cp] [--frame PSM1_base] [--oversized]
  safemargin_node --help | --version

Parameters, topics and services: see the README's \"ROS 2 node\" section.
DDS discovery uses multicast: run it where that is allowed (launch_scripts/netns.sh gives a
private loopback-only namespace).";

/// The node's own options, each taking a value (everything else must come after
/// `--ros-args`).
const NODE_FLAGS: [&str; 2] = ["--replay", "--rate"];

/// Refuse anything in `rest` the node does not know, before any DDS traffic.
fn check_node_options(rest: &[String]) -> Result<(), String> {
    let mut i = 0;
    while i < rest.len() {
        let a = rest[i].as_str();
        if NODE_FLAGS.contains(&a) {
            i += 2;
            continue;
        }
        return Err(format!("unknown node option '{a}' (node options: --replay BAG, --rate R; ROS arguments go after --ros-args; tools: call, latched, status, inject; see --help)"));
    }
    Ok(())
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let ros_start = args.iter().position(|a| a == "--ros-args").unwrap_or(args.len());
    if args[..ros_start].iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return Ok(());
    }
    if args[..ros_start].iter().any(|a| a == "--version" || a == "-V") {
        println!("safemargin_node {}", env!("CARGO_PKG_VERSION"));
        return Ok(());
    }
    let ra = parse_ros_args(&args).map_err(|e| e.to_string())?;
    let rest = &ra.rest;
    let filter = tracing_subscriber::EnvFilter::try_from_env("SAFEMARGIN_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,rustdds=error,ros2_client=error"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).try_init();
    let node = flag::<String>(rest, "--node")?.unwrap_or_else(|| "/safemargin".into());
    let timeout = Duration::from_secs_f64(flag::<f64>(rest, "--timeout")?.unwrap_or(120.0));
    let mapping = flag::<String>(rest, "--mapping")?.unwrap_or_else(|| "auto".into());
    match rest.first().map(String::as_str) {
        Some("call") => {
            let svc = rest.get(1).ok_or("call needs a service name")?;
            let full = format!("{}/{svc}", node.trim_end_matches('/'));
            let json = if svc == "compute_margin" {
                let req = ComputeMarginRequest {
                    risk_tolerance: flag(rest, "--alpha")?.unwrap_or(0.0),
                    n_registrations: flag(rest, "--nr")?.unwrap_or(0),
                    method: flag(rest, "--method")?.unwrap_or_default(),
                    seed: flag(rest, "--seed")?.unwrap_or(0),
                };
                serde_json::to_string(&tools::call_compute(&full, &mapping, req, timeout)?).map_err(|e| e.to_string())?
            } else {
                serde_json::to_string(&tools::call_trigger(&full, &mapping, timeout)?).map_err(|e| e.to_string())?
            };
            println!("{json}");
            Ok(())
        }
        Some("status") => {
            let st = tools::read_status(&node, timeout)?;
            println!("{}", serde_json::to_string(&st).map_err(|e| e.to_string())?);
            Ok(())
        }
        Some("inject") => {
            let topic = flag::<String>(rest, "--topic")?.unwrap_or_else(|| "/PSM1/measured_cp".into());
            let frame = flag::<String>(rest, "--frame")?.unwrap_or_else(|| "PSM1_base".into());
            let oversized = rest.iter().any(|a| a == "--oversized");
            let n = tools::inject_bad_samples(&topic, &frame, timeout, oversized)?;
            println!("{{\"sent\":{n}}}");
            Ok(())
        }
        Some("latched") => {
            let out = tools::read_latched(&node, timeout)?;
            println!("{}", serde_json::to_string(&out).map_err(|e| e.to_string())?);
            Ok(())
        }
        Some(other) if !other.starts_with("--") => Err(format!("unknown command '{other}' (call, latched, or node options)")),
        _ => {
            check_node_options(rest)?;
            let node_name = ra.node_name.clone().unwrap_or_else(|| "safemargin".into());
            let params = load_params(&ra.params_files, &ra.params, &node_name).map_err(|e| e.to_string())?;
            let base_dir = ra.params_files.last().and_then(|p| p.parent()).map(PathBuf::from);
            let core = NodeCore::new(params, base_dir.as_deref());
            let opts = RunOptions {
                namespace: ra.namespace.clone().unwrap_or_else(|| "/".into()),
                node_name,
                remaps: ra.remaps.clone(),
                replay: flag::<PathBuf>(rest, "--replay")?,
                replay_rate: flag::<f64>(rest, "--rate")?.unwrap_or(1.0),
                base_dir,
            };
            safemargin::ros::node::dds::run(core, opts)
        }
    }
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
