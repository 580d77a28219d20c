//! Node parameters in the ROS 2 params-file format (`safemargin: ros__parameters: …`, or
//! `/**:`), plus the small `--ros-args` subset we parse ourselves (ros2-client has none):
//! `-r __ns:=NS`, `-r __node:=NAME`, `-r from:=to`, `-p name:=value` (dotted names for nested
//! keys), `--params-file FILE`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::swab::SwabFilterConfig;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlanParams {
    /// Segmentation file; empty = the built-in phantom (`phantom_seed`).
    pub segmentation: String,
    pub kidney_segment: String,
    pub tumor_segment: String,
    /// Tumor from a second file (empty: from `segmentation`).
    pub tumor_file: String,
    /// Kidney surface STL (empty: extracted).
    pub surface: String,
    /// Initial guess of image_from_robot (empty with the phantom: the phantom's guess).
    pub initial_guess: String,
    pub phantom_seed: u64,
}

impl Default for PlanParams {
    fn default() -> Self {
        Self { segmentation: String::new(), kidney_segment: "kidney".into(), tumor_segment: "tumor".into(), tumor_file: String::new(), surface: String::new(), initial_guess: String::new(), phantom_seed: 1 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeParams {
    pub plan: PlanParams,
    /// safemargin engine YAML (empty: defaults).
    pub engine_config: String,
    /// Defaults for `~/compute_margin` requests that leave a field at 0 / "".
    pub risk_tolerance: f64,
    pub n_registrations: u32,
    pub method: String,
    pub seed: u64,
    pub measured_cp_topic: String,
    /// Recording gate (`sensor_msgs/msg/Joy`), e.g. `/console/coag`; empty: services only.
    pub gate_topic: String,
    pub gate_button: u32,
    /// Frame of the published meshes; empty: the kinematics' frame.
    pub frame_id: String,
    /// Child frame of `~/registration`.
    pub image_frame: String,
    /// `auto` (from RMW_IMPLEMENTATION), `cyclone` or `enhanced` (FastDDS).
    pub service_mapping: String,
    pub journal_dir: String,
    pub swab: SwabFilterConfig,
    /// Fewest swab points `~/compute_margin` accepts.
    pub min_points: usize,
    /// Stamp the outputs from `/clock` (ROS simulated time) instead of the system clock.
    pub use_sim_time: bool,
}

impl Default for NodeParams {
    fn default() -> Self {
        Self {
            plan: PlanParams::default(),
            engine_config: String::new(),
            risk_tolerance: 0.01,
            n_registrations: 25_000,
            method: "both".into(),
            seed: 1,
            measured_cp_topic: "/PSM1/measured_cp".into(),
            gate_topic: String::new(),
            gate_button: 0,
            frame_id: String::new(),
            image_frame: "ct".into(),
            service_mapping: "auto".into(),
            journal_dir: "safemargin_journal".into(),
            swab: SwabFilterConfig::default(),
            min_points: 20,
            use_sim_time: false,
        }
    }
}

/// Everything from the command line.
#[derive(Debug, Clone, Default)]
pub struct RosArgs {
    pub namespace: Option<String>,
    pub node_name: Option<String>,
    pub remaps: BTreeMap<String, String>,
    pub params: Vec<(String, String)>,
    pub params_files: Vec<PathBuf>,
    /// Arguments outside `--ros-args … --`.
    pub rest: Vec<String>,
}

pub fn parse_ros_args(args: &[String]) -> Result<RosArgs, ConfigError> {
    let mut out = RosArgs::default();
    let mut i = 0;
    let mut in_ros = false;
    let bad = |a: &str, m: &str| ConfigError::field("--ros-args", a, m);
    while i < args.len() {
        let a = &args[i];
        if a == "--ros-args" {
            in_ros = true;
        } else if a == "--" && in_ros {
            in_ros = false;
        } else if in_ros {
            match a.as_str() {
                "-r" | "--remap" | "-p" | "--param" | "--params-file" => {
                    let v = args.get(i + 1).ok_or_else(|| bad(a, "needs a value"))?;
                    i += 1;
                    if a == "--params-file" {
                        out.params_files.push(PathBuf::from(v));
                        i += 1;
                        continue;
                    }
                    let (k, val) = v.split_once(":=").ok_or_else(|| bad(v, "expected name:=value"))?;
                    if a == "-r" || a == "--remap" {
                        match k {
                            "__ns" => out.namespace = Some(val.to_string()),
                            "__node" | "__name" => out.node_name = Some(val.to_string()),
                            _ => {
                                out.remaps.insert(k.to_string(), val.to_string());
                            }
                        }
                    } else {
                        out.params.push((k.to_string(), val.to_string()));
                    }
                }
                other => return Err(bad(other, "unsupported (use -r, -p or --params-file)")),
            }
        } else {
            out.rest.push(a.clone());
        }
        i += 1;
    }
    Ok(out)
}

fn set_dotted(root: &mut serde_yaml_ng::Value, key: &str, value: serde_yaml_ng::Value) {
    use serde_yaml_ng::{Mapping, Value};
    match key.split_once('.') {
        None => {
            if !root.is_mapping() {
                *root = Value::Mapping(Mapping::new());
            }
            if let Value::Mapping(m) = root {
                m.insert(Value::String(key.to_string()), value);
            }
        }
        Some((head, rest)) => {
            if !root.is_mapping() {
                *root = Value::Mapping(Mapping::new());
            }
            if let Value::Mapping(m) = root {
                let child = m.entry(Value::String(head.to_string())).or_insert_with(|| Value::Mapping(Mapping::new()));
                set_dotted(child, rest, value);
            }
        }
    }
}

/// The merged parameters as [`NodeParams`], or serde's error with the key's path.
fn typed(merged: &serde_yaml_ng::Value) -> Result<NodeParams, String> {
    crate::config::with_key_path(merged.clone())
}

/// Parameters: defaults ← params files (section of `node_name` or `/**`) ← `-p` overrides.
pub fn load_params(files: &[PathBuf], overrides: &[(String, String)], node_name: &str) -> Result<NodeParams, ConfigError> {
    let mut merged = serde_yaml_ng::to_value(NodeParams::default()).map_err(|e| ConfigError::field("params", "", e.to_string()))?;
    for f in files {
        let text = std::fs::read_to_string(f).map_err(|e| ConfigError::File { path: f.clone(), msg: e.to_string() })?;
        let doc: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).map_err(|e| ConfigError::File { path: f.clone(), msg: e.to_string() })?;
        let mut found = false;
        for section in ["/**", node_name, &format!("/{node_name}")] {
            if let Some(p) = doc.get(section).and_then(|s| s.get("ros__parameters")) {
                crate::app::merge_yaml(&mut merged, p.clone());
                found = true;
            }
        }
        if !found {
            return Err(ConfigError::File { path: f.clone(), msg: format!("no '{node_name}: ros__parameters:' (or '/**:') section") });
        }
        // Name the file that breaks the parameters, not just "parameters".
        typed(&merged).map_err(|msg| ConfigError::File { path: f.clone(), msg })?;
    }
    for (k, v) in overrides {
        let val: serde_yaml_ng::Value = serde_yaml_ng::from_str(v).unwrap_or(serde_yaml_ng::Value::String(v.clone()));
        set_dotted(&mut merged, k, val);
        // Name the override that breaks them (an empty value is YAML null, not "").
        typed(&merged).map_err(|e| {
            let hint = if v.trim().is_empty() { format!(" (an empty value is null; for an empty string write -p {k}:=\"''\")") } else { String::new() };
            ConfigError::field(&format!("-p {k}"), v, format!("{e}{hint}"))
        })?;
    }
    let p = typed(&merged).map_err(|e| ConfigError::field("parameters", "", e))?;
    p.validate()?;
    Ok(p)
}

impl NodeParams {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.risk_tolerance > 0.0 && self.risk_tolerance < 1.0) {
            return Err(ConfigError::field("risk_tolerance", self.risk_tolerance, "must be in (0, 1)"));
        }
        if self.n_registrations == 0 || self.n_registrations > 1_000_000 {
            return Err(ConfigError::field("n_registrations", self.n_registrations, "must be in [1, 1000000]"));
        }
        if !matches!(self.method.as_str(), "variable" | "uniform" | "both") {
            return Err(ConfigError::field("method", &self.method, "variable | uniform | both"));
        }
        if !matches!(self.service_mapping.as_str(), "auto" | "cyclone" | "enhanced") {
            return Err(ConfigError::field("service_mapping", &self.service_mapping, "auto | cyclone | enhanced"));
        }
        if !self.measured_cp_topic.starts_with('/') {
            return Err(ConfigError::field("measured_cp_topic", &self.measured_cp_topic, "must be an absolute topic name"));
        }
        if !(self.swab.min_spacing_mm >= 0.0) || self.swab.max_points == 0 {
            return Err(ConfigError::field("swab", format!("{:?}", self.swab), "min_spacing_mm >= 0 and max_points >= 1"));
        }
        Ok(())
    }

    /// Resolve a relative path in the parameters against the params file's directory.
    pub fn resolve(&self, p: &str, base: Option<&Path>) -> PathBuf {
        let pb = PathBuf::from(p);
        match base {
            Some(b) if pb.is_relative() => b.join(pb),
            _ => pb,
        }
    }
}


/// The parameters that `ros2 param set` may change while the node runs: the defaults of the
/// next `~/compute_margin` request. Every other one is read at start-up (the plan, the swab
/// filter, the topics): changing it mid-case could mix two plans or two swab filters.
pub const RUNTIME_PARAMETERS: [&str; 4] = ["risk_tolerance", "n_registrations", "method", "seed"];

/// Every parameter as a dotted name and its YAML value (`swab.min_spacing_mm`, …), in
/// declaration order, without `use_sim_time` (ros2-client declares that one itself).
pub fn flat_parameters(p: &NodeParams) -> Vec<(String, serde_yaml_ng::Value)> {
    fn walk(prefix: &str, v: &serde_yaml_ng::Value, out: &mut Vec<(String, serde_yaml_ng::Value)>) {
        match v {
            serde_yaml_ng::Value::Mapping(m) => {
                for (k, x) in m {
                    let k = k.as_str().unwrap_or_default();
                    walk(&if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") }, x, out);
                }
            }
            other => out.push((prefix.to_string(), other.clone())),
        }
    }
    let mut out = Vec::new();
    if let Ok(v) = serde_yaml_ng::to_value(p) {
        walk("", &v, &mut out);
    }
    out.retain(|(k, _)| k != "use_sim_time");
    out
}

/// `p` with runtime parameter `name` set to `value`, validated as a request with these
/// defaults would be (α in (0, 1), α·Nr ≥ 20, Nr ≤ 10⁶, a known method); or why not.
pub fn with_runtime_parameter(p: &NodeParams, name: &str, value: serde_yaml_ng::Value) -> Result<NodeParams, String> {
    if !RUNTIME_PARAMETERS.contains(&name) {
        return Err(format!("'{name}' is read at start-up only (restart the node with -p {name}:=VALUE); parameters that may be set while it runs: {}", RUNTIME_PARAMETERS.join(", ")));
    }
    let mut merged = serde_yaml_ng::to_value(p).map_err(|e| e.to_string())?;
    set_dotted(&mut merged, name, value);
    let q = typed(&merged)?;
    if !(q.risk_tolerance > 0.0 && q.risk_tolerance < 1.0) {
        return Err(format!("risk_tolerance {} must be in (0, 1)", q.risk_tolerance));
    }
    if q.n_registrations == 0 || q.n_registrations > 1_000_000 {
        return Err(format!("n_registrations {} must be in 1..=1000000", q.n_registrations));
    }
    crate::config::check_members_for_alpha(q.risk_tolerance, q.n_registrations as usize).map_err(|e| e.to_string())?;
    if !["variable", "uniform", "both"].contains(&q.method.as_str()) {
        return Err(format!("method '{}' must be variable, uniform or both", q.method.chars().take(40).collect::<String>()));
    }
    Ok(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runtime_parameters_are_validated_and_the_rest_refused_with_a_reason() {
        let p = NodeParams::default();
        let flat = flat_parameters(&p);
        assert!(flat.iter().any(|(k, _)| k == "swab.min_spacing_mm") && flat.iter().any(|(k, _)| k == "plan.segmentation"));
        assert!(!flat.iter().any(|(k, _)| k == "use_sim_time" || k == "swab"), "leaves only, use_sim_time left to ros2-client");
        let q = with_runtime_parameter(&p, "risk_tolerance", serde_yaml_ng::Value::from(0.05)).unwrap();
        assert_eq!((q.risk_tolerance, q.n_registrations), (0.05, 25_000));
        let q = with_runtime_parameter(&q, "method", serde_yaml_ng::Value::from("variable")).unwrap();
        assert_eq!(q.method, "variable");
        for (k, v, needle) in [
            ("risk_tolerance", serde_yaml_ng::Value::from(1.5), "(0, 1)"),
            ("n_registrations", serde_yaml_ng::Value::from(100), "at least 20"),
            ("method", serde_yaml_ng::Value::from("thick"), "variable, uniform or both"),
            ("seed", serde_yaml_ng::Value::from("x"), "seed"),
            ("plan.segmentation", serde_yaml_ng::Value::from("/tmp/k.seg.nrrd"), "start-up only"),
            ("swab.min_spacing_mm", serde_yaml_ng::Value::from(2.0), "start-up only"),
        ] {
            let e = with_runtime_parameter(&p, k, v).unwrap_err();
            assert!(e.contains(needle), "{k}: {e}");
        }
        assert!(load_params(&[], &[("use_sim_time".into(), "true".into())], "safemargin").unwrap().use_sim_time);
    }

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn ros_args_subset() {
        let a = parse_ros_args(&s(&["--replay", "b", "--ros-args", "-r", "__ns:=/lab", "-r", "__node:=sm", "-r", "/PSM1/measured_cp:=/PSM2/measured_cp", "-p", "risk_tolerance:=0.05", "--params-file", "x.yaml"])).unwrap();
        assert_eq!(a.namespace.as_deref(), Some("/lab"));
        assert_eq!(a.node_name.as_deref(), Some("sm"));
        assert_eq!(a.remaps.get("/PSM1/measured_cp").map(String::as_str), Some("/PSM2/measured_cp"));
        assert_eq!(a.params, vec![("risk_tolerance".to_string(), "0.05".to_string())]);
        assert_eq!(a.rest, s(&["--replay", "b"]));
        assert!(parse_ros_args(&s(&["--ros-args", "-x"])).is_err());
        assert!(parse_ros_args(&s(&["--ros-args", "-p", "novalue"])).is_err());
    }

    #[test]
    fn params_files_and_overrides() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("p.yaml");
        std::fs::write(&f, "safemargin:\n  ros__parameters:\n    risk_tolerance: 0.05\n    plan:\n      phantom_seed: 3\n").unwrap();
        let p = load_params(std::slice::from_ref(&f), &[("swab.min_spacing_mm".into(), "1.5".into()), ("n_registrations".into(), "500".into())], "safemargin").unwrap();
        assert_eq!(p.risk_tolerance, 0.05);
        assert_eq!(p.plan.phantom_seed, 3);
        assert_eq!(p.swab.min_spacing_mm, 1.5);
        assert_eq!(p.n_registrations, 500);
        assert!(load_params(std::slice::from_ref(&f), &[("risk_tolerance".into(), "2".into())], "safemargin").unwrap_err().to_string().contains("risk_tolerance"));
        assert!(load_params(std::slice::from_ref(&f), &[("nonsense".into(), "1".into())], "safemargin").unwrap_err().to_string().contains("-p nonsense"));
        // `-p gate_topic:=` (the shell ate the quotes): the error names the key and the fix;
        // `-p gate_topic:="''"` is the empty string.
        let e = load_params(std::slice::from_ref(&f), &[("gate_topic".into(), "".into())], "safemargin").unwrap_err().to_string();
        assert!(e.contains("-p gate_topic") && e.contains("-p gate_topic:=\"''\""), "{e}");
        assert_eq!(load_params(std::slice::from_ref(&f), &[("gate_topic".into(), "''".into())], "safemargin").unwrap().gate_topic, "");
        let bad = d.path().join("bad.yaml");
        std::fs::write(&bad, "safemargin:\n  ros__parameters:\n    n_registrations: many\n").unwrap();
        let e = load_params(&[f, bad.clone()], &[], "safemargin").unwrap_err().to_string();
        assert!(e.contains(&bad.display().to_string()) && e.contains("n_registrations"), "{e}");
        let g = d.path().join("q.yaml");
        std::fs::write(&g, "other:\n  ros__parameters: {}\n").unwrap();
        assert!(load_params(&[g], &[], "safemargin").is_err());
    }

    #[test]
    fn shipped_params_files_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        for f in ["node.yaml", "node_advanced.yaml"] {
            load_params(&[dir.join(f)], &[], "safemargin").unwrap_or_else(|e| panic!("{f}: {e}"));
        }
        let adv = load_params(&[dir.join("node_advanced.yaml")], &[], "safemargin").unwrap();
        assert_eq!(adv, NodeParams::default(), "node_advanced.yaml must list the defaults");
    }
}
