//! The DDS side of the node (ros2-client): topics, services, latched outputs, the main loop.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use ros2_client::{
    action::{ActionServerQosPolicies, CancelGoalResponse, GetResultResponse, GoalId, GoalStatusEnum, SendGoalResponse},
    action_msgs::CancelGoalResponseEnum,
    builtin_interfaces::Time as RosTime,
    qos::{Durability, History, WhenFull},
    ActionTypeName, Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile, ServiceMapping, ServiceTypeName,
};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use ros2_client::ParameterValue;

use super::action::{cancel_goal_info, Goals};
use super::{DdsHealth, JobEnd, NodeCore, RunOptions};
use crate::bag::{BagMessage, BagStream};
use crate::ros::msgs::*;
use crate::ros::params::{flat_parameters, with_runtime_parameter, NodeParams, QosOverride, QosOverrides};
use crate::ros::watch::Watched;

macro_rules! impl_message {
    ($($t:ty),*) => { $(impl ros2_client::Message for $t {})* };
}
impl_message!(JointState, DiagnosticArray, ToolClearance, SwabConvergence, PoseStamped, PointStamped, Joy, Marker, MarkerArray, MarginRisk, Status, TransformStamped, TFMessage, Clock, PointCloud2, ComputeMarginRequest, ComputeMarginResponse, ComputeMarginFeedback, TriggerRequest, TriggerResponse);

pub fn reliable(transient_local: bool, depth: usize) -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(if transient_local { Durability::TransientLocal } else { Durability::Volatile })
        .history(History::KeepLast { depth })
}

/// `qos` with a params file's `qos_overrides` for this topic's publisher or subscription
/// applied (reliability, durability, history, depth; `system_default` keeps ours).
pub fn with_override(qos: QosProfile, o: Option<&QosOverride>) -> QosProfile {
    let Some(o) = o else { return qos };
    let mut q = qos;
    match o.reliability.as_deref() {
        Some("reliable") => q = q.reliability_reliable(WhenFull::DEFAULT),
        Some("best_effort") => q = q.reliability_best_effort(),
        _ => {}
    }
    match o.durability.as_deref() {
        Some("volatile") => q = q.durability(Durability::Volatile),
        Some("transient_local") => q = q.durability(Durability::TransientLocal),
        _ => {}
    }
    let depth = match q.history {
        History::KeepLast { depth } => depth,
        History::KeepAll => 1000,
    };
    match (o.history.as_deref(), o.depth) {
        (Some("keep_all"), _) => q = q.history(History::KeepAll),
        (Some("keep_last"), d) => q = q.history(History::KeepLast { depth: d.unwrap_or(depth) }),
        (_, Some(d)) if !matches!(q.history, History::KeepAll) => q = q.history(History::KeepLast { depth: d }),
        _ => {}
    }
    q
}

/// The QoS overrides of `topic` for a publisher (`publisher`) or a subscription.
fn override_of<'a>(qos: &'a QosOverrides, topic: &str, publisher: bool) -> Option<&'a QosOverride> {
    qos.get(topic).map(|(p, s)| if publisher { p } else { s })
}

/// Resolve a ROS name (`~/x` private, `x` relative, `/x` absolute) and apply remaps.
pub fn resolve_name(name: &str, namespace: &str, node: &str, remaps: &BTreeMap<String, String>) -> String {
    if let Some(r) = remaps.get(name) {
        return resolve_name(r, namespace, node, &BTreeMap::new());
    }
    let ns = namespace.trim_end_matches('/');
    let full = if let Some(rest) = name.strip_prefix("~/") {
        format!("{ns}/{node}/{rest}")
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{ns}/{name}")
    };
    let full = if full.starts_with('/') { full } else { format!("/{full}") };
    remaps.get(&full).cloned().unwrap_or(full)
}

/// Service mapping from a parameter / `RMW_IMPLEMENTATION`.
pub fn service_mapping(param: &str) -> ServiceMapping {
    match param {
        "cyclone" => ServiceMapping::Cyclone,
        "enhanced" => ServiceMapping::Enhanced,
        _ => {
            if std::env::var("RMW_IMPLEMENTATION").is_ok_and(|v| v.contains("cyclonedds")) {
                ServiceMapping::Cyclone
            } else {
                ServiceMapping::Enhanced
            }
        }
    }
}

pub fn domain_id() -> u16 {
    std::env::var("ROS_DOMAIN_ID").ok().and_then(|v| v.trim().parse::<u16>().ok()).filter(|&d| d <= 232).unwrap_or(0)
}

fn name(full: &str) -> Result<Name, String> {
    Name::parse(full).map_err(|e| format!("bad ROS name '{full}': {e:?}"))
}

/// A parameter's YAML value as a ROS 2 parameter value.
fn to_parameter(v: &serde_yaml_ng::Value) -> ParameterValue {
    use serde_yaml_ng::Value as Y;
    match v {
        Y::Bool(b) => ParameterValue::Boolean(*b),
        Y::Number(n) if n.is_i64() || n.is_u64() => n.as_i64().map_or(ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)), ParameterValue::Integer),
        Y::Number(n) => ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)),
        Y::String(s) => ParameterValue::String(s.clone()),
        Y::Sequence(xs) if xs.iter().all(|x| x.is_number()) => ParameterValue::DoubleArray(xs.iter().filter_map(|x| x.as_f64()).collect()),
        Y::Sequence(xs) => ParameterValue::StringArray(xs.iter().map(|x| x.as_str().unwrap_or_default().to_string()).collect()),
        _ => ParameterValue::NotSet,
    }
}

/// A ROS 2 parameter value as YAML (for validation against [`NodeParams`]).
fn from_parameter(v: &ParameterValue) -> serde_yaml_ng::Value {
    use serde_yaml_ng::Value as Y;
    match v {
        ParameterValue::NotSet => Y::Null,
        ParameterValue::Boolean(b) => Y::Bool(*b),
        ParameterValue::Integer(i) => Y::from(*i),
        ParameterValue::Double(x) => Y::from(*x),
        ParameterValue::String(s) => Y::String(s.clone()),
        ParameterValue::ByteArray(b) => Y::Sequence(b.iter().map(|&x| Y::from(x)).collect()),
        ParameterValue::BooleanArray(b) => Y::Sequence(b.iter().map(|&x| Y::Bool(x)).collect()),
        ParameterValue::IntegerArray(b) => Y::Sequence(b.iter().map(|&x| Y::from(x)).collect()),
        ParameterValue::DoubleArray(b) => Y::Sequence(b.iter().map(|&x| Y::from(x)).collect()),
        ParameterValue::StringArray(b) => Y::Sequence(b.iter().map(|x| Y::String(x.clone())).collect()),
    }
}

/// The node's options: every parameter declared (so `ros2 param list/get` see them), and a
/// validator and set action that let the runtime ones ([`crate::ros::params::RUNTIME_PARAMETERS`])
/// change, validated, into `shared` (raising `changed`), and refuse the rest with a reason.
/// Until `started` is set the declared start-up values are accepted as they are (they were
/// validated when loaded).
fn node_options(p: &NodeParams, shared: &Arc<Mutex<NodeParams>>, started: &Arc<AtomicBool>, changed: &Arc<AtomicBool>) -> NodeOptions {
    // The node's own /rosout writer has rcl's QoS (see run); ros2-client's is off.
    let mut options = NodeOptions::new().enable_rosout(false);
    for (k, v) in flat_parameters(p) {
        options = options.declare_parameter(&k, to_parameter(&v));
    }
    options = options.declare_parameter("use_sim_time", ParameterValue::Boolean(p.use_sim_time));
    let (sh, st) = (shared.clone(), started.clone());
    options = options.parameter_validator(Box::new(move |name, value| {
        if !st.load(Ordering::SeqCst) {
            return Ok(());
        }
        let cur = sh.lock().map_err(|_| "parameters unavailable".to_string())?.clone();
        with_runtime_parameter(&cur, name, from_parameter(value)).map(|_| ())
    }));
    let (sh, st, ch) = (shared.clone(), started.clone(), changed.clone());
    options.parameter_set_action(Box::new(move |name, value| {
        if !st.load(Ordering::SeqCst) {
            return Ok(());
        }
        let mut cur = sh.lock().map_err(|_| "parameters unavailable".to_string())?;
        *cur = with_runtime_parameter(&cur, name, from_parameter(value))?;
        tracing::info!("parameter {name} set to {}", serde_yaml_ng::to_string(&from_parameter(value)).unwrap_or_default().trim());
        ch.store(true, Ordering::SeqCst);
        Ok(())
    }))
}

/// Hand everything waiting on `next` (a reader's samples, a server's requests) to `each`;
/// returns how many were malformed (each logged as a malformed `what`).
fn drain<T, E: std::fmt::Debug>(what: &str, mut next: impl FnMut() -> Result<Option<T>, E>, mut each: impl FnMut(T)) -> u64 {
    let mut malformed = 0;
    loop {
        match next() {
            Ok(Some(x)) => each(x),
            Ok(None) => return malformed,
            Err(e) => {
                malformed += 1;
                tracing::warn!("malformed {what}: {e:?}");
            }
        }
    }
}

/// Run the node until SIGINT/SIGTERM (ctrlc's `termination` feature: `ros2 launch` and
/// systemd stop a node with SIGTERM); either way the journal is finished before exit.
pub fn run(mut core: NodeCore, opts: RunOptions) -> Result<(), String> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let s = stop.clone();
        if let Err(e) = ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::SeqCst)) {
            tracing::warn!("no SIGINT/SIGTERM handler ({e}): a stop signal ends the node without finishing the journal (its points are on disk all the same)");
        }
    }
    let ctx = Context::with_options(ContextOptions::new().domain_id(domain_id())).map_err(|e| format!("DDS context: {e:?}"))?;
    let shared = Arc::new(Mutex::new(core.params.clone()));
    let (started, changed) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
    let mut node = ctx
        .new_node(NodeName::new(&opts.namespace, &opts.node_name).map_err(|e| format!("node name: {e:?}"))?, node_options(&core.params, &shared, &started, &changed))
        .map_err(|e| format!("node: {e:?}"))?;
    started.store(true, Ordering::SeqCst);
    // /rosout with rcl's QoS (reliable, transient-local, depth 1000, 10 s lifespan), so a
    // console that starts after the node still gets its last lines; ros2-client's own writer
    // (depth 1) is off.
    let rosout_qos = reliable(true, 1000).lifespan(Some(Duration::from_secs(10)));
    let pub_rosout = match &opts.rosout {
        Some(_) => {
            let t = node.create_topic(&name("/rosout")?, MessageTypeName::new("rcl_interfaces", "Log"), &rosout_qos).map_err(|e| format!("{e:?}"))?;
            Some(node.create_publisher::<ros2_client::log::Log>(&t, None).map_err(|e| format!("{e:?}"))?)
        }
        None => None,
    };
    let logger_name = format!("{}/{}", opts.namespace.trim_matches('/'), opts.node_name).trim_start_matches('/').replace('/', ".");
    let publish_logs = |pub_rosout: &Option<ros2_client::Publisher<ros2_client::log::Log>>| {
        if let (Some(p), Some(q)) = (pub_rosout, &opts.rosout) {
            for r in q.drain() {
                let _ = p.publish(ros2_client::log::Log { stamp: RosTime::from_nanos(r.stamp_ns), level: r.level, name: logger_name.clone(), msg: r.msg, file: r.file, function: r.function, line: r.line });
            }
        }
    };
    // Stamps: the system clock, or with use_sim_time the newest /clock
    // (rosgraph_msgs/msg/Clock). Read here rather than from ros2-client's own simulated
    // time, whose /clock reader is typed builtin_interfaces/msg/Time and so never matches a
    // FastDDS or Cyclone /clock publisher. Best effort: matches reliable and best-effort
    // clock publishers alike.
    let clock_sub = if core.params.use_sim_time {
        let t = node.create_topic(&name("/clock")?, MessageTypeName::new("rosgraph_msgs", "Clock"), &QosProfile::publisher_default().reliability_best_effort().history(History::KeepLast { depth: 1 })).map_err(|e| format!("{e:?}"))?;
        Some(node.create_subscription::<Clock>(&t, None).map_err(|e| format!("{e:?}"))?)
    } else {
        None
    };
    let sim_ns = std::cell::Cell::new(0i64);
    macro_rules! clock {
        () => {
            if clock_sub.is_some() {
                sim_ns.get()
            } else {
                node.time_now().to_nanos()
            }
        };
    }
    let spinner = node.spinner().map_err(|e| format!("spinner: {e:?}"))?;
    std::thread::spawn(move || {
        let _ = smol::block_on(spinner.spin());
    });
    let r = |n: &str| resolve_name(n, &opts.namespace, &opts.node_name, &opts.remaps);
    let p = core.params.clone();
    let mapping = service_mapping(&p.service_mapping);
    let node_fqn = format!("{}/{}", opts.namespace.trim_end_matches('/'), opts.node_name);
    tracing::info!("node {node_fqn} on domain {}, service mapping {:?}, dVRK {}", domain_id(), mapping, p.dvrk_release);
    let qos_of = |topic: &str, publisher: bool, default: QosProfile| {
        let o = override_of(&opts.qos, topic, publisher);
        if o.is_some() {
            tracing::info!("qos_overrides applied to the {} of {topic}", if publisher { "publisher" } else { "subscription" });
        }
        with_override(default, o)
    };

    // Subscriptions.
    // A reader history of 1 s at 1 kHz: the loop may be starved for a moment while a
    // computation keeps every core busy, and KeepLast overwrites what was not yet taken.
    let cp_name = r(&p.measured_cp_topic);
    let cp_topic = node.create_topic(&name(&cp_name)?, MessageTypeName::new("geometry_msgs", "PoseStamped"), &qos_of(&cp_name, false, reliable(false, 1000))).map_err(|e| format!("{e:?}"))?;
    let mut cp_sub = node.create_subscription::<PoseStamped>(&cp_topic, None).map_err(|e| format!("{e:?}"))?;
    let gate_name = Some(p.gate_topic_resolved()).filter(|g| !g.is_empty()).map(|g| r(&g));
    let mut gate_sub = match &gate_name {
        None => None,
        Some(g) => {
            let t = node.create_topic(&name(g)?, MessageTypeName::new("sensor_msgs", "Joy"), &qos_of(g, false, reliable(true, 100))).map_err(|e| format!("{e:?}"))?;
            Some(node.create_subscription::<Joy>(&t, None).map_err(|e| format!("{e:?}"))?)
        }
    };
    match &gate_name {
        Some(g) => tracing::info!("recording while {g} (sensor_msgs/Joy) button {} is pressed, or between ~/start_swab and ~/stop_swab", p.gate_button),
        None => tracing::info!("recording between ~/start_swab and ~/stop_swab (no gate topic{})", if p.gate_topic == "auto" { format!(": dVRK {} publishes no free pedal; set gate_topic to use one", p.dvrk_release) } else { String::new() }),
    }
    // What moves the swab's frame (the camera arm, or the arm's setup joints): a pose, or
    // the joints of a measured_js.
    let watch_name = Some(core.watch_topic.clone()).filter(|w| !w.is_empty()).map(|w| r(&w));
    let joints = watch_name.as_deref().is_some_and(|w| w.ends_with("measured_js"));
    enum WatchSub {
        Pose(ros2_client::Subscription<PoseStamped>),
        Joints(ros2_client::Subscription<JointState>),
    }
    let mut watch_sub = match &watch_name {
        None => None,
        Some(w) => {
            let (pkg, ty) = if joints { ("sensor_msgs", "JointState") } else { ("geometry_msgs", "PoseStamped") };
            let t = node.create_topic(&name(w)?, MessageTypeName::new(pkg, ty), &qos_of(w, false, reliable(false, 100))).map_err(|e| format!("{e:?}"))?;
            tracing::info!("watching {w} ({pkg}/{ty}) for motion of the swab's frame during a swab (on motion: {})", p.frame_watch.on_motion);
            Some(if joints { WatchSub::Joints(node.create_subscription(&t, None).map_err(|e| format!("{e:?}"))?) } else { WatchSub::Pose(node.create_subscription(&t, None).map_err(|e| format!("{e:?}"))?) })
        }
    };
    // publish_base_tf: the arm's measured_cp beside its local/measured_cp gives the
    // transform from measured_cp's frame to the local one, for the console's tf.
    let base_name = (p.publish_base_tf).then(|| r(&p.base_tf_topic_resolved()));
    let mut base_sub = match &base_name {
        None => None,
        Some(b) => {
            let t = node.create_topic(&name(b)?, MessageTypeName::new("geometry_msgs", "PoseStamped"), &qos_of(b, false, reliable(false, 100))).map_err(|e| format!("{e:?}"))?;
            Some(node.create_subscription::<PoseStamped>(&t, None).map_err(|e| format!("{e:?}"))?)
        }
    };
    // Publishers: latched (reliable, transient-local, depth 1) or volatile (depth 10).
    macro_rules! publisher {
        ($ty:ty, $n:expr, $pkg:expr, $tn:expr, $qos:expr) => {{
            let full = r($n);
            let t = node.create_topic(&name(&full)?, MessageTypeName::new($pkg, $tn), &qos_of(&full, true, $qos)).map_err(|e| format!("{e:?}"))?;
            node.create_publisher::<$ty>(&t, None).map_err(|e| format!("{e:?}"))?
        }};
    }
    // RustDDS repairs what a reader lost in rounds of at most 8 kB, one round every 10 ms
    // (~0.8 MB/s), or every fifth of the writer's Deadline (≥ 1 ms): a megabyte-sized mesh
    // that overflowed a console's socket buffer took seconds to repair. The latched writers
    // offer a 5 ms Deadline for that reason alone (RustDDS does not check an offered
    // deadline; any reader's requested deadline, infinite by default, is compatible):
    // repair rounds every 1 ms, ~8 MB/s.
    let latched_qos = reliable(true, 1).deadline(Some(Duration::from_millis(5)));
    macro_rules! latched {
        ($ty:ty, $n:expr, $pkg:expr, $tn:expr) => {
            publisher!($ty, $n, $pkg, $tn, latched_qos.clone())
        };
    }
    let pub_margin = latched!(Marker, "~/margin_mesh", "visualization_msgs", "Marker");
    let pub_tumor = latched!(Marker, "~/tumor_mesh", "visualization_msgs", "Marker");
    let pub_overlay = latched!(MarkerArray, "~/overlay", "visualization_msgs", "MarkerArray");
    let pub_guidance = latched!(Marker, "~/swab_guidance", "visualization_msgs", "Marker");
    let pub_risk = latched!(MarginRisk, "~/margin_risk", "safemargin", "MarginRisk");
    let pub_reg = latched!(TransformStamped, "~/registration", "geometry_msgs", "TransformStamped");
    // The live preview while swabbing (preview.*): its margin, its risk, and how the error at
    // the tumor converges against the swab points.
    let pub_preview_margin = latched!(Marker, "~/preview/margin_mesh", "visualization_msgs", "Marker");
    let pub_preview_risk = latched!(MarginRisk, "~/preview/margin_risk", "safemargin", "MarginRisk");
    let pub_convergence = latched!(SwabConvergence, "~/preview/convergence", "safemargin", "SwabConvergence");
    // RustDDS 0.15 keeps a writer's samples until every matched reader has acknowledged
    // them, and with no reader matched it keeps up to 8192 of them whatever the KeepLast
    // depth (writer.rs, remove_all_acked_changes_but_keep_depth): ~15 MB per computation
    // and a growing swab cloud twice a second. So the results and the swab cloud are only
    // published once a reader is matched; later readers get it from the transient-local
    // history of one.
    let mut held: Option<crate::ros::node::ComputeOutputs> = None;
    // The newest preview and its convergence, and the newest guidance map (a preview's or
    // the final computation's, whichever came last).
    let mut held_preview: Option<(Marker, MarginRisk)> = None;
    let mut convergence: Option<SwabConvergence> = None;
    let mut guidance: Option<Marker> = None;
    const LATCHED: usize = 11;
    let mut matched = [0usize; LATCHED]; // margin, tumor, overlay, risk, registration, swab, tf_static, swab guidance, preview margin, preview risk, convergence
    let latched_topics = ["~/margin_mesh", "~/tumor_mesh", "~/overlay", "~/margin_risk", "~/registration", "~/swab", "/tf_static", "~/swab_guidance", "~/preview/margin_mesh", "~/preview/margin_risk", "~/preview/convergence"].map(r);
    // The registration on tf (robot frame → image frame), so that RViz places the meshes.
    let pub_tf = latched!(TFMessage, "/tf_static", "tf2_msgs", "TFMessage");
    let mut last_match_check = Instant::now();
    let pub_swab = latched!(PointCloud2, "~/swab", "sensor_msgs", "PointCloud2");
    let pub_status = latched!(Status, "~/status", "safemargin", "Status");
    // Live clearance of the tool tip, at the kinematics rate once a margin exists, only
    // while someone listens (RustDDS would keep thousands of unread samples).
    let pub_clearance = publisher!(ToolClearance, "~/tool_clearance", "safemargin", "ToolClearance", reliable(false, 10));
    let pub_tool = publisher!(Marker, "~/tool_marker", "visualization_msgs", "Marker", reliable(false, 10));
    let tool_topics = [r("~/tool_clearance"), r("~/tool_marker")];
    let mut tool_readers = [0usize; 2];
    // /diagnostics at 1 Hz (diagnostic_updater's rate) while a reader is matched.
    let diag_topic = r("/diagnostics");
    let pub_diag = publisher!(DiagnosticArray, "/diagnostics", "diagnostic_msgs", "DiagnosticArray", reliable(false, 10));
    let mut last_diag = Instant::now();
    let (mut diag_received, mut last_sample_at): (u64, Option<Instant>) = (0, None);
    // publish_base_tf: /tf (dynamic, at the kinematics rate paired, ≤ 50 Hz).
    let pub_base_tf = match &base_name {
        Some(_) => Some(publisher!(TFMessage, "/tf", "tf2_msgs", "TFMessage", reliable(false, 100))),
        None => None,
    };
    let mut last_local: Option<PoseStamped> = None;
    let mut last_base_tf = Instant::now() - Duration::from_secs(1);
    // Services.
    let sq = reliable(false, 10);
    macro_rules! server {
        ($req:ty, $resp:ty, $n:expr, $pkg:expr, $tn:expr) => {
            node.create_server::<$req, $resp>(mapping, &name(&r($n))?, &ServiceTypeName::new($pkg, $tn), sq.clone(), sq.clone()).map_err(|e| format!("{e:?}"))?
        };
    }
    let mut srv_start = server!(TriggerRequest, TriggerResponse, "~/start_swab", "std_srvs", "Trigger");
    let mut srv_stop = server!(TriggerRequest, TriggerResponse, "~/stop_swab", "std_srvs", "Trigger");
    let mut srv_clear = server!(TriggerRequest, TriggerResponse, "~/clear_swab", "std_srvs", "Trigger");
    let mut srv_compute = server!(ComputeMarginRequest, ComputeMarginResponse, "~/compute_margin", "safemargin", "ComputeMargin");
    // The same computation as an action (safemargin/action/ComputeMargin, beside the
    // service under the same name): progress as feedback, cancel. rclpy's QoS: services
    // reliable, feedback reliable and volatile, statuses latched.
    let action_qos = ActionServerQosPolicies { goal_service: sq.clone(), result_service: sq.clone(), cancel_service: sq.clone(), feedback_publisher: reliable(false, 10), status_publisher: reliable(true, 1) };
    let mut action = node
        .create_action_server::<ComputeMarginGoal, ComputeMarginResult, ComputeMarginFeedback>(mapping, &name(&r("~/compute_margin"))?, &ActionTypeName::new("safemargin", "ComputeMargin"), action_qos)
        .map_err(|e| format!("action server: {e:?}"))?;
    let mut goals = Goals::default();
    let mut last_feedback = Instant::now();
    // The loop sleeps in epoll until a reader or a service has data (RustDDS signals each new
    // sample; `take` and `receive_request` drain that signal before they read, so a sample
    // that arrives after the last empty read always wakes the loop), or until the next timed
    // duty: an idle node wakes 10 times a second instead of spinning every millisecond.
    let mut poll = mio::Poll::new().map_err(|e| format!("epoll: {e}"))?;
    {
        use mio::{Interest, Token};
        let reg = poll.registry();
        let err = |e: std::io::Error| format!("registering a reader with epoll: {e}");
        reg.register(&mut cp_sub, Token(0), Interest::READABLE).map_err(err)?;
        if let Some(g) = gate_sub.as_mut() {
            reg.register(g, Token(1), Interest::READABLE).map_err(err)?;
        }
        for (k, srv) in [&mut srv_start, &mut srv_stop, &mut srv_clear].into_iter().enumerate() {
            reg.register(srv, Token(2 + k), Interest::READABLE).map_err(err)?;
        }
        reg.register(&mut srv_compute, Token(5), Interest::READABLE).map_err(err)?;
        reg.register(action.goal_server(), Token(6), Interest::READABLE).map_err(err)?;
        reg.register(action.cancel_server(), Token(7), Interest::READABLE).map_err(err)?;
        reg.register(action.result_server(), Token(8), Interest::READABLE).map_err(err)?;
        match watch_sub.as_mut() {
            Some(WatchSub::Pose(w)) => reg.register(w, Token(9), Interest::READABLE).map_err(err)?,
            Some(WatchSub::Joints(w)) => reg.register(w, Token(9), Interest::READABLE).map_err(err)?,
            None => {}
        }
        if let Some(b) = base_sub.as_mut() {
            reg.register(b, Token(10), Interest::READABLE).map_err(err)?;
        }
    }
    let mut events = mio::Events::with_capacity(64);

    // Replay source: the bag streamed message by message (bounded memory whatever its size),
    // in file order, through the same handlers; the topics the node uses are checked for
    // their type, every other topic is skipped unread.
    let mut used: BTreeMap<String, &'static str> = BTreeMap::new();
    used.insert(cp_name.clone(), "geometry_msgs/msg/PoseStamped");
    if let Some(g) = &gate_name {
        used.insert(g.clone(), "sensor_msgs/msg/Joy");
    }
    if let Some(w) = &watch_name {
        used.insert(w.clone(), if joints { "sensor_msgs/msg/JointState" } else { "geometry_msgs/msg/PoseStamped" });
    }
    if let Some(b) = &base_name {
        used.insert(b.clone(), "geometry_msgs/msg/PoseStamped");
    }
    let mut replay: Option<BagStream> = match &opts.replay {
        Some(b) => {
            let checked = used.clone();
            let (stream, _, files) = BagStream::open(b, move |topic, ty| match checked.get(topic) {
                Some(want) if *want == ty => Ok(true),
                Some(want) => Err(format!("topic {topic} is {ty} in the bag; the node reads it as {want}")),
                None => Ok(false),
            })
            .map_err(|e| e.to_string())?;
            tracing::info!("replaying {} ({} file(s)): {}", b.display(), files.len(), used.iter().map(|(t, ty)| format!("{t} [{ty}]")).collect::<Vec<_>>().join(", "));
            Some(stream)
        }
        None => None,
    };
    let mut replay_next: Option<BagMessage> = None;
    let mut replay_t0: Option<u64> = None;
    let mut replay_used = 0u64;
    let rate = if opts.replay_rate > 0.0 { opts.replay_rate } else { 1.0 };
    let started = Instant::now();

    // Who waits for the running computation: a service request or an action goal.
    enum Pending {
        Service(ros2_client::RmwRequestId),
        Goal(GoalId),
    }
    let mut pending_compute: Option<Pending> = None;
    let mut last_status: Option<Status> = None;
    let mut last_swab_pub = Instant::now() - Duration::from_secs(10);
    let mut swab_published = usize::MAX;
    // State and message changes go out at once; counter and progress changes at ≤ 5 Hz
    // (kinematics arrive at up to 1 kHz), always including the latest values.
    let mut last_status_at = Instant::now() - Duration::from_secs(10);
    let mut publish_status = |core: &NodeCore, last: &mut Option<Status>| {
        let mut s = core.status(clock!());
        let event = last.as_ref().is_none_or(|l| l.state != s.state || l.message != s.message || l.preview_running != s.preview_running || l.previews != s.previews);
        let counters = last.as_ref().is_some_and(|l| l.points != s.points || l.dropped != s.dropped || l.received != s.received || (l.progress - s.progress).abs() > 0.01);
        if event || (counters && last_status_at.elapsed() >= Duration::from_millis(200)) {
            s.header.stamp = Time::from_ns(clock!());
            let _ = pub_status.publish(s.clone());
            *last = Some(s);
            last_status_at = Instant::now();
        }
    };
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        if let Some(c) = &clock_sub {
            while let Ok(Some((t, _))) = c.take() {
                sim_ns.set(t.clock.to_ns());
            }
        }
        // `ros2 param set` of a runtime parameter: the next request's defaults.
        if changed.swap(false, Ordering::SeqCst) {
            if let Ok(p) = shared.lock() {
                core.params.risk_tolerance = p.risk_tolerance;
                core.params.n_registrations = p.n_registrations;
                core.params.method = p.method.clone();
                core.params.seed = p.seed;
            }
        }
        let mut busy = false;
        publish_logs(&pub_rosout);
        // Kinematics.
        for _ in 0..10_000 {
            match cp_sub.take() {
                Ok(Some((msg, _))) => {
                    core.received += 1;
                    diag_received += 1;
                    last_sample_at = Some(Instant::now());
                    core.on_pose(&msg);
                    busy = true;
                    if tool_readers != [0, 0] {
                        if let Some(out) = &held {
                            let s = crate::ros::convert::tool_sample(&msg);
                            // Only in the frame the registration maps (the swab's).
                            if s.position_mm.iter().all(|c| c.is_finite()) && s.frame_id == out.registration.header.frame_id {
                                let c = out.clearance.at_robot(&s.position_mm);
                                if tool_readers[0] > 0 {
                                    let _ = pub_clearance.publish(ToolClearance { header: msg.header.clone(), to_cut_surface_mm: c.to_cut_surface_mm, to_tumor_mm: c.to_tumor_mm });
                                }
                                if tool_readers[1] > 0 {
                                    let _ = pub_tool.publish(crate::ros::convert::tool_marker(&s.position_mm, c.to_tumor_mm, &s.frame_id, s.stamp_ns));
                                }
                            }
                        }
                    }
                    if base_sub.is_some() {
                        last_local = Some(msg);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    core.received += 1;
                    core.malformed += 1;
                    tracing::warn!("malformed message on {cp_name}: {e:?}");
                }
            }
        }
        if let Some(g) = &gate_sub {
            let bad = drain("gate message", || g.take(), |(joy, _)| core.on_gate(&joy));
            core.malformed += bad;
        }
        // The frame watch (before the next kinematics: a motion splits the swab there).
        match &watch_sub {
            Some(WatchSub::Pose(w)) => {
                core.malformed += drain("frame watch message", || w.take(), |(m, _)| core.on_watch(Watched::Pose(crate::ros::convert::pose_iso_mm(&m.pose))));
            }
            Some(WatchSub::Joints(w)) => {
                core.malformed += drain("frame watch message", || w.take(), |(m, _)| core.on_watch(Watched::Joints(m.position)));
            }
            None => {}
        }
        // publish_base_tf: measured_cp paired with the local sample of the same stamp.
        if let (Some(b), Some(pub_base_tf)) = (&base_sub, &pub_base_tf) {
            core.malformed += drain("base frame message", || b.take(), |(m, _)| {
                if let Some(local) = &last_local {
                    if local.header.stamp == m.header.stamp && last_base_tf.elapsed() >= Duration::from_millis(20) {
                        if let Some(t) = crate::ros::convert::base_transform(&m, local) {
                            let _ = pub_base_tf.publish(TFMessage { transforms: vec![t] });
                            last_base_tf = Instant::now();
                        }
                    }
                }
            });
        }
        // Replay at the original timing.
        let mut replay_done = false;
        if let Some(stream) = replay.as_mut() {
            loop {
                if replay_next.is_none() {
                    match stream.next_message() {
                        Some(Ok(m)) => replay_next = Some(m),
                        Some(Err(e)) => return Err(format!("replay: {e}")),
                        None => {
                            tracing::info!("replay finished: {replay_used} messages of the node's topics used, {} of other topics skipped{}", stream.skipped, if stream.truncated { " (the bag was cut short)" } else { "" });
                            replay_done = true;
                            break;
                        }
                    }
                }
                let Some(log_ns) = replay_next.as_ref().map(|m| m.log_time_ns) else { break };
                let t0 = *replay_t0.get_or_insert(log_ns);
                if started.elapsed() < Duration::from_secs_f64(log_ns.saturating_sub(t0) as f64 / 1e9 / rate) {
                    break;
                }
                let Some(m) = replay_next.take() else { break };
                replay_used += 1;
                busy = true;
                if m.topic == cp_name {
                    diag_received += 1;
                    last_sample_at = Some(Instant::now());
                    match decode_cdr::<PoseStamped>(&m.data) {
                        Ok(ps) => {
                            core.on_pose(&ps);
                        }
                        Err(e) => {
                            core.malformed += 1;
                            tracing::warn!("malformed bag message on {}: {e}", m.topic);
                        }
                    }
                } else if gate_name.as_deref() == Some(m.topic.as_str()) {
                    match decode_cdr::<Joy>(&m.data) {
                        Ok(j) => core.on_gate(&j),
                        Err(e) => tracing::warn!("malformed bag message on {}: {e}", m.topic),
                    }
                } else if watch_name.as_deref() == Some(m.topic.as_str()) {
                    let w = if joints { decode_cdr::<JointState>(&m.data).map(|j| Watched::Joints(j.position)) } else { decode_cdr::<PoseStamped>(&m.data).map(|p| Watched::Pose(crate::ros::convert::pose_iso_mm(&p.pose))) };
                    match w {
                        Ok(w) => core.on_watch(w),
                        Err(e) => tracing::warn!("malformed bag message on {}: {e}", m.topic),
                    }
                }
            }
        }
        if replay_done {
            replay = None;
        }
        // Services.
        let mut malformed = 0;
        for (srv, which) in [(&srv_start, 0), (&srv_stop, 1), (&srv_clear, 2)] {
            malformed += drain("trigger request", || srv.receive_request(), |(id, _)| {
                let resp = match which {
                    0 => core.start_swab(),
                    1 => core.stop_swab(),
                    _ => core.clear_swab(),
                };
                if let Err(e) = srv.send_response(id, resp) {
                    tracing::warn!("trigger response failed: {e:?}");
                }
            });
        }
        malformed += drain("compute request", || srv_compute.receive_request(), |(id, req)| {
            busy = true;
            if pending_compute.is_some() {
                let _ = srv_compute.send_response(id, ComputeMarginResponse { success: false, message: "a computation is already running; wait for its result".into(), ..Default::default() });
                return;
            }
            match core.start_compute(&req, clock!()) {
                Ok(()) => pending_compute = Some(Pending::Service(id)),
                Err(resp) => {
                    tracing::warn!("compute refused: {}", resp.message);
                    let _ = srv_compute.send_response(id, resp);
                }
            }
        });
        // Action goals: each is accepted; one the service would refuse ends at once,
        // aborted with the reason as its result's message (a goal response carries none).
        let mut statuses_changed = false;
        malformed += drain("goal request", || action.receive_goal(), |(id, req)| {
            busy = true;
            let now = clock!();
            if let Err(e) = action.send_goal_response(id, SendGoalResponse { accepted: true, stamp: RosTime::from_nanos(now) }) {
                tracing::warn!("goal response failed: {e:?}");
                return;
            }
            let refused = if pending_compute.is_some() {
                Err(ComputeMarginResponse { success: false, message: "a computation is already running; wait for its result or cancel it".into(), ..Default::default() })
            } else {
                core.start_compute(&req.goal, now)
            };
            match refused {
                Ok(()) => {
                    tracing::info!("goal {:?} executing", req.goal_id);
                    pending_compute = Some(Pending::Goal(req.goal_id));
                    goals.add(req.goal_id, now, GoalStatusEnum::Executing, None);
                    last_feedback = Instant::now() - Duration::from_secs(1);
                }
                Err(resp) => {
                    tracing::warn!("goal {:?} aborted: {}", req.goal_id, resp.message);
                    goals.add(req.goal_id, now, GoalStatusEnum::Aborted, Some(resp));
                }
            }
            statuses_changed = true;
        });
        malformed += drain("cancel request", || action.receive_cancel_request(), |(id, req)| {
            busy = true;
            let resp = match cancel_goal_info(&req).map(|info| goals.cancel(&info)) {
                Ok(Ok(canceling)) => {
                    // Only one goal executes at a time: the computation's.
                    if matches!(&pending_compute, Some(Pending::Goal(g)) if canceling.iter().any(|i| i.goal_id == *g)) {
                        core.cancel_compute();
                    }
                    statuses_changed = true;
                    CancelGoalResponse { return_code: CancelGoalResponseEnum::None, goals_canceling: canceling }
                }
                Ok(Err(code)) => CancelGoalResponse { return_code: code, goals_canceling: Vec::new() },
                Err(e) => {
                    tracing::warn!("unreadable cancel request: {e}");
                    CancelGoalResponse { return_code: CancelGoalResponseEnum::Rejected, goals_canceling: Vec::new() }
                }
            };
            if let Err(e) = action.send_cancel_response(id, resp) {
                tracing::warn!("cancel response failed: {e:?}");
            }
        });
        malformed += drain("result request", || action.receive_result_request(), |(id, req)| {
            busy = true;
            match goals.get_mut(&req.goal_id) {
                Some(g) => match &g.result {
                    Some(result) => {
                        let _ = action.send_result(id, GetResultResponse { status: g.status, result: result.clone() });
                    }
                    None => g.waiting.push(id),
                },
                None => {
                    let _ = action.send_result(id, GetResultResponse { status: GoalStatusEnum::Unknown, result: ComputeMarginResult { success: false, message: "unknown goal".into(), ..Default::default() } });
                }
            }
        });
        core.malformed += malformed;
        if let Some(end) = core.poll_compute() {
            let (resp, status) = match end {
                JobEnd::Done(out) => {
                    tracing::info!("{}", out.response.message);
                    let response = out.response.clone();
                    guidance = Some(out.swab_guidance.clone());
                    held = Some(*out);
                    matched[..8].fill(usize::MAX); // publish the new result to every matched reader
                    last_match_check = Instant::now() - Duration::from_secs(10);
                    (response, GoalStatusEnum::Succeeded)
                }
                JobEnd::Cancelled => (ComputeMarginResponse { success: false, message: "cancelled".into(), ..Default::default() }, GoalStatusEnum::Canceled),
                JobEnd::Failed(e) => {
                    tracing::error!("computation failed: {e}");
                    (ComputeMarginResponse { success: false, message: e, ..Default::default() }, GoalStatusEnum::Aborted)
                }
            };
            match pending_compute.take() {
                Some(Pending::Service(id)) => {
                    if let Err(e) = srv_compute.send_response(id, resp) {
                        tracing::warn!("compute response failed: {e:?}");
                    }
                }
                Some(Pending::Goal(goal)) => {
                    // The last feedback, then the status, then the result.
                    let _ = action.send_feedback(goal, core.progress.feedback());
                    for id in goals.finish(&goal, status, resp.clone()) {
                        if let Err(e) = action.send_result(id, GetResultResponse { status, result: resp.clone() }) {
                            tracing::warn!("action result failed: {e:?}");
                        }
                    }
                    tracing::info!("goal {goal:?} ended: {status:?}");
                    statuses_changed = true;
                }
                None => {}
            }
        }
        if statuses_changed {
            let _ = action.send_goal_statuses(goals.status_array());
        }
        // The live preview: a finished one is published (with the guidance map of its swab),
        // the next one started when due.
        if let Some(p) = core.poll_preview(clock!()) {
            if let Some(g) = p.swab_guidance {
                guidance = Some(g);
                matched[7] = usize::MAX;
            }
            convergence = Some(core.convergence.clone());
            matched[10] = usize::MAX;
            if let Some(m) = p.margin {
                held_preview = Some(m);
                matched[8..10].fill(usize::MAX);
            }
            last_match_check = Instant::now() - Duration::from_secs(10);
        }
        if pending_compute.is_none() && core.maybe_start_preview(clock!()) {
            busy = true;
        }
        // Feedback of the executing goal at ≤ 5 Hz.
        if let Some(Pending::Goal(goal)) = &pending_compute {
            if last_feedback.elapsed() >= Duration::from_millis(200) {
                let _ = action.send_feedback(*goal, core.progress.feedback());
                last_feedback = Instant::now();
            }
        }
        // Latched results and swab cloud: at ≤ 2 Hz, look for newly matched readers.
        if last_match_check.elapsed() > Duration::from_millis(500) {
            last_match_check = Instant::now();
            // A writer's matched readers, asked only once discovery has seen a reader on its
            // topic: ros2-client logs an ERROR ("Publisher … not known to node") for a
            // writer that has never matched one, twice a second per silent topic.
            let count = |k: usize, matched: &dyn Fn() -> usize| if node.subscription_count(&latched_topics[k]) == 0 { 0 } else { matched() };
            tool_readers = [
                if node.subscription_count(&tool_topics[0]) == 0 { 0 } else { pub_clearance.get_subscription_count(&node) },
                if node.subscription_count(&tool_topics[1]) == 0 { 0 } else { pub_tool.get_subscription_count(&node) },
            ];
            let now: [usize; LATCHED] = [
                count(0, &|| pub_margin.get_subscription_count(&node)),
                count(1, &|| pub_tumor.get_subscription_count(&node)),
                count(2, &|| pub_overlay.get_subscription_count(&node)),
                count(3, &|| pub_risk.get_subscription_count(&node)),
                count(4, &|| pub_reg.get_subscription_count(&node)),
                count(5, &|| pub_swab.get_subscription_count(&node)),
                count(6, &|| pub_tf.get_subscription_count(&node)),
                count(7, &|| pub_guidance.get_subscription_count(&node)),
                count(8, &|| pub_preview_margin.get_subscription_count(&node)),
                count(9, &|| pub_preview_risk.get_subscription_count(&node)),
                count(10, &|| pub_convergence.get_subscription_count(&node)),
            ];
            // A result is published once, when its topic first has a reader; readers that
            // match later get it from the writer's transient-local history (depth 1), which
            // is faster for a slow reader than a second copy racing the first. The swab
            // cloud is re-sent to each newly matched reader.
            let fresh = |k: usize| now[k] > 0 && (matched[k] == usize::MAX || (k == 5 && now[k] > matched[k]));
            if let Some(out) = &held {
                // Small samples first: a reliable writer's large samples take their time to
                // reach a slow reader, and must not hold up the registration and the risk.
                if fresh(4) {
                    let _ = pub_reg.publish(out.registration.clone());
                }
                if fresh(6) {
                    let _ = pub_tf.publish(TFMessage { transforms: vec![out.registration.clone()] });
                }
                // The risk of the published (first) margin: its per-vertex arrays align with
                // ~/margin_mesh.
                if fresh(3) {
                    if let Some(risk) = out.risks.first() {
                        let _ = pub_risk.publish(risk.clone());
                    }
                }
                if fresh(0) {
                    let _ = pub_margin.publish(out.margin_mesh.clone());
                }
                if fresh(1) {
                    let _ = pub_tumor.publish(out.tumor_mesh.clone());
                }
                if fresh(2) {
                    let _ = pub_overlay.publish(out.overlay.clone());
                }
            }
            if fresh(7) {
                if let Some(g) = &guidance {
                    let _ = pub_guidance.publish(g.clone());
                }
            }
            // The small ones first, as above.
            if let (true, Some(c)) = (fresh(10), &convergence) {
                let _ = pub_convergence.publish(c.clone());
            }
            if let Some((mesh, risk)) = &held_preview {
                if fresh(9) {
                    let _ = pub_preview_risk.publish(risk.clone());
                }
                if fresh(8) {
                    let _ = pub_preview_margin.publish(mesh.clone());
                }
            }
            if fresh(5) {
                swab_published = usize::MAX;
            }
            // A result not yet sent (its topic has no reader) stays due.
            let unsent: [bool; LATCHED] = std::array::from_fn(|k| k != 5 && matched[k] == usize::MAX && now[k] == 0);
            matched = now;
            for (k, _) in unsent.iter().enumerate().filter(|(_, &u)| u) {
                matched[k] = usize::MAX;
            }
        }
        // Swab cloud at ≤ 2 Hz while a reader is matched, status on change.
        let n = core.recorder.points().len();
        if matched[5] > 0 && n != swab_published && last_swab_pub.elapsed() > Duration::from_millis(500) {
            let frame = core.recorder.frame().unwrap_or("").to_string();
            let _ = pub_swab.publish(crate::ros::convert::point_cloud(core.recorder.points(), &frame, clock!()));
            swab_published = n;
            last_swab_pub = Instant::now();
        }
        publish_status(&core, &mut last_status);
        // /diagnostics at 1 Hz, while a reader is matched.
        if last_diag.elapsed() >= Duration::from_secs(1) {
            let period = last_diag.elapsed().as_secs_f64();
            last_diag = Instant::now();
            if node.subscription_count(&diag_topic) > 0 && pub_diag.get_subscription_count(&node) > 0 {
                let health = DdsHealth {
                    domain_id: domain_id(),
                    service_mapping: format!("{mapping:?}"),
                    kinematics_topic: cp_name.clone(),
                    kinematics_publishers: node.publisher_count(&cp_name),
                    kinematics_hz: diag_received as f64 / period,
                    kinematics_age_s: last_sample_at.map(|t| t.elapsed().as_secs_f64()),
                    gate_topic: gate_name.clone().unwrap_or_default(),
                    gate_publishers: gate_name.as_deref().map_or(0, |g| node.publisher_count(g)),
                    watch_topic: watch_name.clone().unwrap_or_default(),
                    watch_publishers: watch_name.as_deref().map_or(0, |w| node.publisher_count(w)),
                    output_readers: matched.iter().filter(|&&m| m != usize::MAX).sum(),
                };
                let _ = pub_diag.publish(core.diagnostics(clock!(), &node_fqn, &health));
            }
            diag_received = 0;
        }
        if !busy {
            // Timed duties: the latched topics' reader check and the swab cloud (2 Hz) and
            // throttled status (5 Hz) ride on a 100 ms tick; a running computation (its
            // result and progress) on 20 ms; a replay wakes when its next message is due.
            let mut wait = Duration::from_millis(if pending_compute.is_some() || core.preview_job.is_some() { 20 } else { 100 });
            if let (Some(m), Some(t0)) = (&replay_next, replay_t0) {
                wait = wait.min(Duration::from_secs_f64(m.log_time_ns.saturating_sub(t0) as f64 / 1e9 / rate).saturating_sub(started.elapsed()));
            }
            if let Err(e) = poll.poll(&mut events, Some(wait)) {
                if e.kind() != std::io::ErrorKind::Interrupted {
                    return Err(format!("epoll: {e}"));
                }
            }
        }
    }
    tracing::info!("shutting down");
    // Finish the journal: footer and metadata (its points were on disk already).
    if let Some(j) = core.journal.take() {
        let n = core.recorder.points().len();
        match j.finish() {
            Ok(dir) => tracing::info!("journal {} finished with {n} points", dir.display()),
            Err(e) => tracing::error!("could not finish the journal: {e} (its points are on disk)"),
        }
    }
    publish_logs(&pub_rosout);
    // Let reliable delivery of the last lines finish.
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}
