//! Node parameters in the ROS 2 params-file format, in the shapes that hand-written files,
//! launch_ros and `ros2 param dump` use: a section per node (`safemargin:`, `/lab/safemargin:`,
//! wildcards `/**`, `/**/safemargin`, `/lab/*`), `ros__parameters` nested or with dotted keys
//! (`swab.min_spacing_mm: 1.0`), `use_sim_time`, and `qos_overrides` (kept for the topics the
//! node creates). Plus the `--ros-args` subset we parse ourselves (ros2-client has none):
//! `-r __ns:=NS`, `-r __node:=NAME`, `-r from:=to`, `-p name:=value` (dotted names for nested
//! keys), `--params-file FILE`, `--log-level [NAME:=]LEVEL` and the logging switches
//! (`--enable-/--disable-rosout-logs`, `-stdout-logs`, `-external-lib-logs`).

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
    /// Structures the cut must not enter, `SEGMENT[:TOLERANCE]` each (besides the engine
    /// config's `structures`); empty: the engine config's, or the phantom's collecting system.
    pub structures: Vec<String>,
    /// The segmentation holding `structures` (empty: `segmentation`).
    pub structures_file: String,
}

impl Default for PlanParams {
    fn default() -> Self {
        Self { segmentation: String::new(), kidney_segment: "kidney".into(), tumor_segment: "tumor".into(), tumor_file: String::new(), surface: String::new(), initial_guess: String::new(), phantom_seed: 1, structures: Vec::new(), structures_file: String::new() }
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
    /// The dVRK release whose topic names the `auto` defaults follow: `2.2`, `2.3` (console
    /// `dvrk_console_json`, raw pedals on `/footpedals/…`) or `2.4` and later (`dvrk_system`,
    /// only `/console/{operator_present,clutch,camera}`). A number is read as its text
    /// (`-p dvrk_release:=2.3` is YAML's 2.3).
    #[serde(deserialize_with = "text_or_number")]
    pub dvrk_release: String,
    pub measured_cp_topic: String,
    /// Recording gate (`sensor_msgs/msg/Joy`); `auto`: the release's free pedal
    /// ([`NodeParams::gate_topic_resolved`]); empty: services only.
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
    /// What moves the swab's frame, watched while recording (a swab spanning a motion is
    /// split or refused).
    pub frame_watch: FrameWatchParams,
    /// Publish on `/tf` the transform from the frame of `base_tf_topic` (the arm's
    /// `measured_cp`, e.g. `ECM` or a `base_frame` of the system JSON) to the swab's frame
    /// (`local/measured_cp`'s `PSM1_base`), from pairs of samples with the same stamp: the
    /// chain a console needs when the dVRK itself does not broadcast it (no SUJ).
    pub publish_base_tf: bool,
    /// `auto`: the non-local twin of `measured_cp_topic` (`/PSM1/measured_cp`).
    pub base_tf_topic: String,
    /// Error bound (mm) of the console meshes' simplification; they are then made to enclose
    /// every scored voxel again. Coarser = fewer bytes to a console (FastDDS's default
    /// socket buffer drops most of a megabyte-sized burst), but the enclosing step then moves
    /// the surface further out: at 0.25 mm the phantom's margin mesh went from 46 540 to
    /// 3 892 triangles and deviated up to 1.94 mm from the full surface (0.09 mm at 0.05). The
    /// files keep full resolution.
    pub console_mesh_error_mm: f64,
    /// The live preview while swabbing: a small ensemble on the points so far.
    pub preview: PreviewParams,
}

/// The live preview ([`crate::ros::node::compute_preview`]): while the swab is recorded, the
/// node recomputes a variable margin on the points so far each time `every_points` new points
/// have arrived (never two computations at once; a `~/compute_margin` request takes
/// precedence and the preview yields to it at once), and publishes it on `~/preview/…`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreviewParams {
    pub enabled: bool,
    /// Ensemble size Nr of a preview (α·Nr ≥ 20, as for every margin).
    pub n_registrations: u32,
    /// The preview's risk tolerance: looser than the plan's, so that a small ensemble allows it.
    pub alpha: f64,
    /// New swab points that start the next preview (the first once `min_points` are in).
    pub every_points: u32,
}

impl Default for PreviewParams {
    fn default() -> Self {
        Self { enabled: true, n_registrations: 2000, alpha: 0.05, every_points: 100 }
    }
}

fn text_or_number<'de, D: serde::Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum T {
        S(String),
        F(f64),
    }
    Ok(match T::deserialize(d)? {
        T::S(s) => s,
        T::F(f) => format!("{f}"),
    })
}

/// What moves the swab's frame during a swab: on the `measured_cp` path (frame `ECM` with
/// setup joints) the camera arm; on the `local/measured_cp` path (frame `PSM1_base`) the
/// PSM's setup joints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrameWatchParams {
    /// `geometry_msgs/msg/PoseStamped`, or `sensor_msgs/msg/JointState` for a name ending in
    /// `measured_js`; `auto`: `/ECM/measured_cp` for `/<ARM>/measured_cp`,
    /// `/SUJ/<ARM>/local/measured_cp` for `/<ARM>/local/measured_cp`; empty: not watched.
    pub topic: String,
    /// Largest motion of the watched pose (mm, degrees) within one swab; a JointState's every
    /// joint within the smaller of the two (as m or rad).
    pub tolerance_mm: f64,
    pub tolerance_deg: f64,
    /// `split`: the swab before the motion is kept in its own journal and recording goes on
    /// in a new one (the computation uses the newest); `refuse`: the computation is refused
    /// until the swab is cleared.
    pub on_motion: String,
}

impl Default for FrameWatchParams {
    fn default() -> Self {
        Self { topic: "auto".into(), tolerance_mm: 1.0, tolerance_deg: 0.5, on_motion: "split".into() }
    }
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
            dvrk_release: "2.4".into(),
            measured_cp_topic: "/PSM1/local/measured_cp".into(),
            gate_topic: "auto".into(),
            gate_button: 0,
            frame_id: String::new(),
            image_frame: "ct".into(),
            service_mapping: "auto".into(),
            journal_dir: "safemargin_journal".into(),
            swab: SwabFilterConfig::default(),
            min_points: 20,
            use_sim_time: false,
            frame_watch: FrameWatchParams::default(),
            publish_base_tf: false,
            base_tf_topic: "auto".into(),
            console_mesh_error_mm: 0.05,
            preview: PreviewParams::default(),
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
    /// `--log-level`: `(logger or "", level)` in order (rcl: a bare level is the default, a
    /// `name:=level` one logger's).
    pub log_levels: Vec<(String, String)>,
    /// `--enable-/--disable-rosout-logs` and `-stdout-logs` (default on).
    pub rosout_logs: bool,
    pub stdout_logs: bool,
    /// Arguments outside `--ros-args … --`.
    pub rest: Vec<String>,
}

/// rcl's severity names (case-insensitive), as tracing levels: FATAL is shown as ERROR.
pub fn log_level(name: &str) -> Option<tracing::Level> {
    match name.to_ascii_lowercase().as_str() {
        "debug" => Some(tracing::Level::DEBUG),
        "info" => Some(tracing::Level::INFO),
        "warn" | "warning" => Some(tracing::Level::WARN),
        "error" | "fatal" => Some(tracing::Level::ERROR),
        _ => None,
    }
}

impl RosArgs {
    /// The level `--log-level` sets for the logger `name` (the node's: its name, or its
    /// namespaced name with dots as rcl spells it), if any: a logger-specific one wins over
    /// the default.
    pub fn log_level_for(&self, names: &[&str]) -> Option<tracing::Level> {
        let specific = self.log_levels.iter().rev().find(|(n, _)| !n.is_empty() && names.contains(&n.as_str()));
        let default = self.log_levels.iter().rev().find(|(n, _)| n.is_empty());
        specific.or(default).and_then(|(_, l)| log_level(l))
    }
}

pub fn parse_ros_args(args: &[String]) -> Result<RosArgs, ConfigError> {
    let mut out = RosArgs { rosout_logs: true, stdout_logs: true, ..Default::default() };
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
                "-r" | "--remap" | "-p" | "--param" | "--params-file" | "--log-level" => {
                    let v = args.get(i + 1).ok_or_else(|| bad(a, "needs a value"))?;
                    i += 1;
                    if a == "--params-file" {
                        out.params_files.push(PathBuf::from(v));
                        i += 1;
                        continue;
                    }
                    if a == "--log-level" {
                        let (logger, level) = v.split_once(":=").unwrap_or(("", v.as_str()));
                        if log_level(level).is_none() {
                            return Err(bad(v, "log level must be debug, info, warn, error or fatal"));
                        }
                        out.log_levels.push((logger.to_string(), level.to_string()));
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
                "--enable-rosout-logs" => out.rosout_logs = true,
                "--disable-rosout-logs" => out.rosout_logs = false,
                "--enable-stdout-logs" => out.stdout_logs = true,
                "--disable-stdout-logs" => out.stdout_logs = false,
                // We write no log files and use no external logging library: nothing to switch.
                "--enable-external-lib-logs" | "--disable-external-lib-logs" => {}
                other => return Err(bad(other, "unsupported (use -r, -p, --params-file, --log-level or the --enable-/--disable-…-logs switches)")),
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

/// A `qos_overrides` entry of a params file: what the node applies to its own publisher or
/// subscription of one topic (rclcpp's names and values).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QosOverride {
    /// `reliable` | `best_effort`.
    pub reliability: Option<String>,
    /// `volatile` | `transient_local`.
    pub durability: Option<String>,
    /// `keep_last` | `keep_all`.
    pub history: Option<String>,
    pub depth: Option<usize>,
}

/// `qos_overrides./TOPIC.{publisher,subscription}.POLICY`, by topic.
pub type QosOverrides = BTreeMap<String, (QosOverride, QosOverride)>;

/// What [`load_params_for`] read: the checked parameters, the QoS overrides, and what it
/// ignored (for the log).
#[derive(Debug, Clone)]
pub struct LoadedParams {
    pub params: NodeParams,
    pub qos: QosOverrides,
    pub warnings: Vec<String>,
}

/// Does a params-file section name this node? rcl's rules: the fully qualified name, with
/// `*` for one name token and `**` for any number (`/**`, `/**/safemargin`, `/lab/*`); a name
/// without a leading `/` is taken as the node's own name, in whatever namespace.
pub fn section_matches(key: &str, namespace: &str, node: &str) -> bool {
    fn glob(p: &[&str], n: &[&str]) -> bool {
        match (p.first(), n.first()) {
            (None, None) => true,
            (Some(&"**"), _) => glob(&p[1..], n) || (!n.is_empty() && glob(p, &n[1..])),
            (Some(&"*"), Some(_)) => glob(&p[1..], &n[1..]),
            (Some(a), Some(b)) if a == b => glob(&p[1..], &n[1..]),
            _ => false,
        }
    }
    if !key.starts_with('/') {
        return key == node;
    }
    let fqn = format!("{}/{node}", namespace.trim_end_matches('/'));
    let p: Vec<&str> = key.split('/').filter(|t| !t.is_empty()).collect();
    let n: Vec<&str> = fqn.split('/').filter(|t| !t.is_empty()).collect();
    glob(&p, &n)
}

/// Leaves of a parameters mapping as dotted names (`plan.segmentation`), whether the file
/// nests them or spells them dotted, or both.
fn leaves(prefix: &str, v: &serde_yaml_ng::Value, out: &mut Vec<(String, serde_yaml_ng::Value)>) {
    match v {
        serde_yaml_ng::Value::Mapping(m) => {
            for (k, x) in m {
                let k = match k {
                    serde_yaml_ng::Value::String(s) => s.clone(),
                    other => serde_yaml_ng::to_string(other).unwrap_or_default().trim().to_string(),
                };
                leaves(&if prefix.is_empty() { k } else { format!("{prefix}.{k}") }, x, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

/// One `qos_overrides.TOPIC.ENTITY.POLICY` leaf into `qos`, or why not.
fn qos_leaf(qos: &mut QosOverrides, key: &str, v: &serde_yaml_ng::Value) -> Result<(), String> {
    let rest = key.strip_prefix("qos_overrides.").ok_or("not a qos override")?;
    let (topic, tail) = rest.rsplit_once('.').and_then(|(a, policy)| a.rsplit_once('.').map(|(t, entity)| (t, (entity, policy)))).ok_or_else(|| format!("'{key}' is not qos_overrides.TOPIC.publisher|subscription.POLICY"))?;
    let (entity, policy) = tail;
    let e = qos.entry(topic.to_string()).or_default();
    let o = match entity {
        "publisher" => &mut e.0,
        "subscription" => &mut e.1,
        _ => return Err(format!("'{key}': '{entity}' must be publisher or subscription")),
    };
    let word = |allowed: &[&str]| -> Result<Option<String>, String> {
        match v.as_str() {
            Some(w) if allowed.contains(&w) => Ok(Some(w.to_string())),
            _ => Err(format!("'{key}': {} must be one of {}", serde_yaml_ng::to_string(v).unwrap_or_default().trim(), allowed.join(", "))),
        }
    };
    match policy {
        "reliability" => o.reliability = word(&["reliable", "best_effort", "system_default"])?,
        "durability" => o.durability = word(&["volatile", "transient_local", "system_default"])?,
        "history" => o.history = word(&["keep_last", "keep_all", "system_default"])?,
        "depth" => o.depth = Some(v.as_u64().filter(|&d| d >= 1).ok_or_else(|| format!("'{key}' must be a positive integer"))? as usize),
        // Policies the node does not change (its own choices stand), accepted as written.
        "deadline" | "lifespan" | "liveliness" | "liveliness_lease_duration" => {}
        other => return Err(format!("'{key}': unknown QoS policy '{other}'")),
    }
    Ok(())
}

/// Parameters: defaults ← params files (section of `node_name` or `/**`) ← `-p` overrides.
pub fn load_params(files: &[PathBuf], overrides: &[(String, String)], node_name: &str) -> Result<NodeParams, ConfigError> {
    load_params_for(files, overrides, "/", node_name).map(|l| l.params)
}

/// Parameters of the node `namespace`/`node_name`: defaults ← every params-file section that
/// names it, in file order ← `-p` overrides; then checked. A key the node does not know is an
/// error in a section that names this node, and ignored with a warning in a wildcard one
/// (`/**` is shared by every node of a launch file). `qos_overrides` go to
/// [`LoadedParams::qos`].
pub fn load_params_for(files: &[PathBuf], overrides: &[(String, String)], namespace: &str, node_name: &str) -> Result<LoadedParams, ConfigError> {
    let defaults = NodeParams::default();
    let mut merged = serde_yaml_ng::to_value(&defaults).map_err(|e| ConfigError::field("params", "", e.to_string()))?;
    let known: std::collections::BTreeSet<String> = flat_parameters(&defaults).into_iter().map(|(k, _)| k).chain(["use_sim_time".to_string()]).collect();
    let mut qos = QosOverrides::new();
    let mut warnings = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).map_err(|e| ConfigError::File { path: f.clone(), msg: e.to_string() })?;
        let doc: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).map_err(|e| ConfigError::File { path: f.clone(), msg: e.to_string() })?;
        let ferr = |msg: String| ConfigError::File { path: f.clone(), msg };
        let sections = doc.as_mapping().ok_or_else(|| ferr("a params file is a mapping of node names to 'ros__parameters:'".into()))?;
        let mut found = false;
        for (key, section) in sections {
            let Some(key) = key.as_str() else { continue };
            if !section_matches(key, namespace, node_name) {
                continue;
            }
            let wildcard = key.contains('*');
            let Some(p) = section.get("ros__parameters") else {
                if wildcard {
                    continue;
                }
                return Err(ferr(format!("section '{key}' has no 'ros__parameters:'")));
            };
            found = true;
            let mut flat = Vec::new();
            leaves("", p, &mut flat);
            for (k, v) in flat {
                if k.is_empty() {
                    continue;
                }
                if k == "qos_overrides" || k.starts_with("qos_overrides.") {
                    qos_leaf(&mut qos, &k, &v).map_err(|m| ferr(format!("{key}: {m}")))?;
                } else if known.contains(&k) {
                    set_dotted(&mut merged, &k, v);
                } else if wildcard {
                    warnings.push(format!("{}: '{key}' sets '{k}', which this node does not have (ignored)", f.display()));
                } else {
                    return Err(ferr(format!("{key}: unknown parameter '{k}'")));
                }
            }
        }
        if !found {
            return Err(ferr(format!("no section names this node ('{node_name}:', '{}/{node_name}:' or a wildcard such as '/**:', each with 'ros__parameters:')", namespace.trim_end_matches('/'))));
        }
        // Name the file that breaks the parameters, not just "parameters".
        typed(&merged).map_err(ferr)?;
    }
    for (k, v) in overrides {
        let val: serde_yaml_ng::Value = serde_yaml_ng::from_str(v).unwrap_or(serde_yaml_ng::Value::String(v.clone()));
        if k.starts_with("qos_overrides.") {
            qos_leaf(&mut qos, k, &val).map_err(|m| ConfigError::field(&format!("-p {k}"), v, m))?;
            continue;
        }
        set_dotted(&mut merged, k, val);
        // Name the override that breaks them (an empty value is YAML null, not "").
        typed(&merged).map_err(|e| {
            let hint = if v.trim().is_empty() { format!(" (an empty value is null; for an empty string write -p {k}:=\"''\")") } else { String::new() };
            ConfigError::field(&format!("-p {k}"), v, format!("{e}{hint}"))
        })?;
    }
    let params = typed(&merged).map_err(|e| ConfigError::field("parameters", "", e))?;
    params.validate()?;
    Ok(LoadedParams { params, qos, warnings })
}

/// The dVRK release as (major, minor), e.g. "2.4" → (2, 4).
fn release(s: &str) -> Option<(u32, u32)> {
    let mut it = s.trim().trim_end_matches('+').split('.');
    let major = it.next()?.parse().ok()?;
    let minor = it.next().unwrap_or("0").parse().ok()?;
    Some((major, minor))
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
        match release(&self.dvrk_release) {
            Some(r) if r >= (2, 2) => {}
            Some(_) => return Err(ConfigError::field("dvrk_release", &self.dvrk_release, "dVRK releases before 2.2 have no ROS 2 support")),
            None => return Err(ConfigError::field("dvrk_release", &self.dvrk_release, "a release such as 2.2, 2.3 or 2.4")),
        }
        for (key, topic) in [("gate_topic", &self.gate_topic), ("frame_watch.topic", &self.frame_watch.topic), ("base_tf_topic", &self.base_tf_topic)] {
            if !(topic.is_empty() || topic == "auto" || topic.starts_with('/')) {
                return Err(ConfigError::field(key, topic, "an absolute topic name, auto, or empty"));
            }
        }
        if !(0.01..=1.0).contains(&self.console_mesh_error_mm) {
            return Err(ConfigError::field("console_mesh_error_mm", self.console_mesh_error_mm, "must be in [0.01, 1] mm"));
        }
        let pv = &self.preview;
        if !(pv.alpha > 0.0 && pv.alpha < 1.0) {
            return Err(ConfigError::field("preview.alpha", pv.alpha, "must be in (0, 1)"));
        }
        if pv.n_registrations > 1_000_000 || pv.every_points == 0 {
            return Err(ConfigError::field("preview", format!("n_registrations {}, every_points {}", pv.n_registrations, pv.every_points), "n_registrations at most 1000000, every_points at least 1"));
        }
        if crate::config::check_members_for_alpha(pv.alpha, pv.n_registrations as usize).is_err() {
            let need = (crate::config::MIN_EXPECTED_POSITIVES / pv.alpha).ceil();
            return Err(ConfigError::field("preview.n_registrations", pv.n_registrations, format!("preview.alpha·n_registrations must be at least {} (n_registrations ≥ {need} for alpha {})", crate::config::MIN_EXPECTED_POSITIVES, pv.alpha)));
        }
        let w = &self.frame_watch;
        if !(w.tolerance_mm > 0.0 && w.tolerance_deg > 0.0) {
            return Err(ConfigError::field("frame_watch", format!("{} mm, {} deg", w.tolerance_mm, w.tolerance_deg), "tolerance_mm and tolerance_deg must be positive"));
        }
        if !matches!(w.on_motion.as_str(), "split" | "refuse") {
            return Err(ConfigError::field("frame_watch.on_motion", &w.on_motion, "split | refuse"));
        }
        if self.publish_base_tf && self.base_tf_topic_resolved().is_empty() {
            return Err(ConfigError::field("base_tf_topic", &self.base_tf_topic, format!("publish_base_tf needs a measured_cp topic to pair with {} (auto works for /<ARM>/local/measured_cp)", self.measured_cp_topic)));
        }
        Ok(())
    }

    /// True for dVRK 2.4 and later (`dvrk_system`).
    pub fn dvrk_2_4_or_later(&self) -> bool {
        release(&self.dvrk_release).is_some_and(|r| r >= (2, 4))
    }

    /// The gate topic: `auto` is the release's free pedal. dVRK 2.2 and 2.3 publish the raw
    /// pedals on `/footpedals/<name>`, and with pedals only (no head sensor) the console takes
    /// `coag` as the operator-present switch, held through all teleoperation: the free pedal
    /// is `bicoag`. dVRK 2.4 publishes only `/console/{operator_present,clutch,camera}`
    /// (coag is operator-present, clutch and camera move the arms): no free pedal, so the
    /// swab is started and stopped with `~/start_swab` / `~/stop_swab` (or name a topic).
    pub fn gate_topic_resolved(&self) -> String {
        match self.gate_topic.as_str() {
            "auto" if self.dvrk_2_4_or_later() => String::new(),
            "auto" => "/footpedals/bicoag".into(),
            t => t.to_string(),
        }
    }

    /// The arm of a dVRK kinematics topic (`/PSM1/measured_cp` → PSM1) and whether it is the
    /// `local/` one.
    fn arm_of(topic: &str) -> Option<(&str, bool)> {
        let t = topic.strip_prefix('/')?;
        if let Some(arm) = t.strip_suffix("/local/measured_cp") {
            return (!arm.contains('/')).then_some((arm, true));
        }
        let arm = t.strip_suffix("/measured_cp")?;
        (!arm.contains('/')).then_some((arm, false))
    }

    /// The watched topic: `auto` is what moves the swab's frame on a dVRK with setup joints:
    /// the camera arm (`/ECM/measured_cp`) for `/<ARM>/measured_cp`, whose frame is the
    /// camera's; the arm's setup joints (`/SUJ/<ARM>/local/measured_cp`, its base in the cart)
    /// for `/<ARM>/local/measured_cp`; nothing for another topic.
    pub fn frame_watch_topic_resolved(&self) -> String {
        match self.frame_watch.topic.as_str() {
            "auto" => match Self::arm_of(&self.measured_cp_topic) {
                Some((_, false)) => "/ECM/measured_cp".into(),
                Some((arm, true)) => format!("/SUJ/{arm}/local/measured_cp"),
                None => String::new(),
            },
            t => t.to_string(),
        }
    }

    /// The topic paired with the kinematics for `publish_base_tf`: `auto` is the non-local
    /// twin of a `local/measured_cp` topic.
    pub fn base_tf_topic_resolved(&self) -> String {
        match self.base_tf_topic.as_str() {
            "auto" => match Self::arm_of(&self.measured_cp_topic) {
                Some((arm, true)) => format!("/{arm}/measured_cp"),
                _ => String::new(),
            },
            t => t.to_string(),
        }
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

    /// The shapes launch_ros and `ros2 param dump` write: a temporary file keyed `/**` with
    /// dotted keys (launch_ros flattens nested dicts), the namespaced node name, the dump's
    /// nested form with `use_sim_time` and `qos_overrides` (nested and dotted), wildcards.
    #[test]
    fn params_files_in_the_shapes_of_launch_ros_and_param_dump() {
        let d = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let f = d.path().join(name);
            std::fs::write(&f, text).unwrap();
            f
        };
        // launch_ros: Node(parameters=[{'swab': {'min_spacing_mm': 1.5}, 'risk_tolerance': 0.02}])
        // without name= is written as '/**' with the nested dict flattened to dotted keys.
        let launch = write("launch_params_x1", "/**:\n  ros__parameters:\n    swab.min_spacing_mm: 1.5\n    risk_tolerance: 0.02\n    some_other_node_param: 3\n");
        let l = load_params_for(std::slice::from_ref(&launch), &[], "/lab", "safemargin").unwrap();
        assert_eq!((l.params.swab.min_spacing_mm, l.params.risk_tolerance), (1.5, 0.02));
        assert!(l.warnings.len() == 1 && l.warnings[0].contains("some_other_node_param"), "{:?}", l.warnings);
        // With name= and namespace=: keyed by the fully qualified name.
        let named = write("launch_params_x2", "/lab/safemargin:\n  ros__parameters:\n    plan.phantom_seed: 4\n    swab:\n      frame_id: PSM1_base\n");
        let l = load_params_for(std::slice::from_ref(&named), &[], "/lab", "safemargin").unwrap();
        assert_eq!((l.params.plan.phantom_seed, l.params.swab.frame_id.as_str()), (4, "PSM1_base"));
        // …which does not name the same node in another namespace.
        assert!(load_params_for(std::slice::from_ref(&named), &[], "/", "safemargin").unwrap_err().to_string().contains("no section names this node"));
        // ros2 param dump (Jazzy): nested, use_sim_time, qos_overrides for rclcpp's topics
        // and ours.
        let dump = write(
            "dump.yaml",
            "/safemargin:\n  ros__parameters:\n    method: variable\n    plan:\n      segmentation: ''\n      phantom_seed: 2\n    qos_overrides:\n      /parameter_events:\n        publisher:\n          depth: 1000\n          durability: volatile\n          history: keep_last\n          reliability: reliable\n      /PSM1/local/measured_cp:\n        subscription:\n          reliability: best_effort\n          depth: 50\n    use_sim_time: true\n",
        );
        let l = load_params_for(std::slice::from_ref(&dump), &[("qos_overrides./safemargin/margin_mesh.publisher.depth".into(), "2".into())], "/", "safemargin").unwrap();
        assert_eq!((l.params.method.as_str(), l.params.plan.phantom_seed, l.params.use_sim_time), ("variable", 2, true));
        let cp = &l.qos["/PSM1/local/measured_cp"].1;
        assert_eq!((cp.reliability.as_deref(), cp.depth), (Some("best_effort"), Some(50)));
        assert_eq!(l.qos["/parameter_events"].0.depth, Some(1000));
        assert_eq!(l.qos["/safemargin/margin_mesh"].0.depth, Some(2));
        // launch_ros spells the overrides dotted.
        let dotted = write("launch_params_x3", "/**:\n  ros__parameters:\n    qos_overrides./tf.subscription.durability: transient_local\n");
        assert_eq!(load_params_for(std::slice::from_ref(&dotted), &[], "/", "safemargin").unwrap().qos["/tf"].1.durability.as_deref(), Some("transient_local"));
        // Wildcards: '/**/safemargin' and '/lab/*' name it, '/other/*' does not; a typo in a
        // section that names the node is an error, with the file and the key.
        for (key, ns, hit) in [("/**/safemargin", "/a/b", true), ("/lab/*", "/lab", true), ("/other/*", "/lab", false), ("/*", "/", true), ("/*", "/lab", false), ("safemargin", "/lab", true)] {
            assert_eq!(section_matches(key, ns, "safemargin"), hit, "{key} in {ns}");
        }
        let typo = write("typo.yaml", "/safemargin:\n  ros__parameters:\n    risk_tolerence: 0.1\n");
        let e = load_params_for(std::slice::from_ref(&typo), &[], "/", "safemargin").unwrap_err().to_string();
        assert!(e.contains("typo.yaml") && e.contains("unknown parameter 'risk_tolerence'"), "{e}");
        let badqos = write("badqos.yaml", "/**:\n  ros__parameters:\n    qos_overrides:\n      /tf:\n        subscription:\n          reliability: sometimes\n");
        assert!(load_params_for(std::slice::from_ref(&badqos), &[], "/", "safemargin").unwrap_err().to_string().contains("reliable, best_effort"));
    }

    /// dVRK release defaults: 2.2/2.3 gate on the free pedal /footpedals/bicoag (coag is the
    /// operator-present switch), 2.4 on services only; the frame watch follows the kinematics
    /// topic; releases before ROS 2 are refused.
    #[test]
    fn dvrk_release_defaults() {
        let p = |kv: &[(&str, &str)]| load_params(&[], &kv.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<Vec<_>>(), "safemargin");
        let d = p(&[]).unwrap();
        assert_eq!((d.measured_cp_topic.as_str(), d.gate_topic_resolved().as_str(), d.frame_watch_topic_resolved().as_str()), ("/PSM1/local/measured_cp", "", "/SUJ/PSM1/local/measured_cp"));
        for r in ["2.2", "2.3"] {
            assert_eq!(p(&[("dvrk_release", r)]).unwrap().gate_topic_resolved(), "/footpedals/bicoag", "{r}");
        }
        assert_eq!(p(&[("dvrk_release", "2.5")]).unwrap().gate_topic_resolved(), "");
        assert_eq!(p(&[("gate_topic", "/console/camera")]).unwrap().gate_topic_resolved(), "/console/camera");
        let ecm = p(&[("measured_cp_topic", "/PSM2/measured_cp")]).unwrap();
        assert_eq!((ecm.frame_watch_topic_resolved().as_str(), ecm.base_tf_topic_resolved().as_str()), ("/ECM/measured_cp", ""));
        assert_eq!(d.base_tf_topic_resolved(), "/PSM1/measured_cp");
        assert!(p(&[("measured_cp_topic", "/PSM2/measured_cp"), ("publish_base_tf", "true")]).unwrap_err().to_string().contains("base_tf_topic"));
        assert!(p(&[("dvrk_release", "2.1")]).unwrap_err().to_string().contains("no ROS 2"));
        assert!(p(&[("frame_watch.on_motion", "ignore")]).unwrap_err().to_string().contains("split | refuse"));
    }

    #[test]
    fn log_level_arguments() {
        let a = parse_ros_args(&s(&["--ros-args", "--log-level", "DEBUG", "--log-level", "lab.safemargin:=warn", "--disable-stdout-logs", "--disable-external-lib-logs"])).unwrap();
        assert_eq!(a.log_level_for(&["safemargin", "lab.safemargin"]), Some(tracing::Level::WARN));
        assert_eq!(a.log_level_for(&["other"]), Some(tracing::Level::DEBUG));
        assert!(!a.stdout_logs && a.rosout_logs);
        assert!(parse_ros_args(&s(&["--ros-args", "--log-level", "loud"])).unwrap_err().to_string().contains("debug, info"));
        assert!(parse_ros_args(&s(&["--ros-args", "--log-level"])).is_err());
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
