"""A dVRK-side ROS 2 graph in real rclpy (rmw_fastrtps_cpp, the ROS 2 default middleware)
against the safemargin node: publishes the bag's kinematics and pedal as the dVRK does,
calls the Trigger services and ComputeMargin, and receives every output as an early
subscriber and as a console that joins late. Prints one JSON object.

Usage: rclpy_console.py BAG_DIR NODE_NAMESPACE   (e.g. /safemargin)

Needs the project's interface package on the paths (scripts/setup-ros.sh prints them).
"""
import json
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import Joy, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray
from safemargin.msg import MarginRisk, Status, ToolClearance
from safemargin.srv import ComputeMargin
from tf2_msgs.msg import TFMessage
from rosgraph_msgs.msg import Clock
from rclpy.parameter import Parameter

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)


T0 = time.monotonic()


def say(what):
    """Progress on stderr (a failed run's log then shows how far it got)."""
    print(f"rclpy_console {time.monotonic() - T0:7.2f} s: {what}", file=sys.stderr, flush=True)


def bag_messages(bag):
    """(log_time_ns, topic, raw CDR) of every message, in log-time order (mcap reader)."""
    from mcap.reader import make_reader

    out = []
    for f in sorted(Path(bag).glob("*.mcap")):
        with open(f, "rb") as fh:
            for _schema, channel, message in make_reader(fh).iter_messages():
                out.append((message.log_time, channel.topic, bytes(message.data)))
    out.sort(key=lambda m: m[0])
    return out


TOPICS = [("margin_mesh", Marker), ("tumor_mesh", Marker), ("overlay", MarkerArray), ("swab_guidance", Marker), ("margin_risk", MarginRisk), ("status", Status), ("registration", TransformStamped), ("swab", PointCloud2), ("/tf_static", TFMessage)]
# The simulated time the dVRK side publishes on /clock (the node runs with use_sim_time).
SIM_SEC = 1000


class Console(Node):
    """Subscribes to the node's outputs, raw (the serialised bytes: the arrival time is the
    transport's, not rclpy's deserialisation of a large sample), and keeps the newest of each
    with its first and latest arrival time; `decoded()` deserialises them afterwards."""

    def __init__(self, name, ns):
        super().__init__(name)
        self.got = {}
        self.lock = threading.Lock()
        for topic, typ in TOPICS:
            self.create_subscription(typ, topic if topic.startswith("/") else f"{ns}/{topic}", self._keep(topic), LATCHED, raw=True)

    def _keep(self, topic):
        def cb(raw):
            with self.lock:
                self.got.setdefault(topic + "_first", time.monotonic())
                self.got[topic] = (time.monotonic(), raw)
        return cb

    def decoded(self):
        from rclpy.serialization import deserialize_message

        types = dict(TOPICS)
        with self.lock:
            got = dict(self.got)
        return {k: (v if k.endswith("_first") else (v[0], deserialize_message(v[1], types[k]))) for k, v in got.items()}

    def wait_for(self, topics, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if all(t in self.got for t in topics):
                    return True
            time.sleep(0.01)
        return False


def summary(got, since):
    """What the console received: contents and first arrival after `since` (s) (the time the
    callback ran: rclpy's own deserialisation of a large sample is part of it)."""
    out = {}
    got = {k: ((got.get(k + "_first", v[0]), v[1]) if not k.endswith("_first") else v) for k, v in got.items()}
    if "margin_mesh" in got:
        t, m = got["margin_mesh"]
        out["margin_mesh"] = {"after_s": t - since, "type": m.type, "frame": m.header.frame_id, "points": len(m.points), "colors": len(m.colors), "alpha": m.color.a, "stamp_sec": m.header.stamp.sec}
    if "/tf_static" in got:
        t, tf = got["/tf_static"]
        out["tf_static"] = {"after_s": t - since, "transforms": [[x.header.frame_id, x.child_frame_id, x.header.stamp.sec, [x.transform.translation.x, x.transform.translation.y, x.transform.translation.z]] for x in tf.transforms]}
    if "tumor_mesh" in got:
        t, m = got["tumor_mesh"]
        out["tumor_mesh"] = {"after_s": t - since, "points": len(m.points), "frame": m.header.frame_id}
    if "swab_guidance" in got:
        t, m = got["swab_guidance"]
        out["swab_guidance"] = {"after_s": t - since, "type": m.type, "frame": m.header.frame_id, "points": len(m.points), "colors": len(m.colors), "frame_locked": m.frame_locked}
    if "overlay" in got:
        t, a = got["overlay"]
        out["overlay"] = {"after_s": t - since, "markers": [(m.ns, m.type, m.action, len(m.points)) for m in a.markers]}
    if "margin_risk" in got:
        t, r = got["margin_risk"]
        out["margin_risk"] = {"after_s": t - since, "tolerance": r.tolerance, "overall_risk": r.overall_risk, "overall_risk_upper": r.overall_risk_upper, "n_registrations": r.n_registrations, "method": r.method, "thickness_values": len(r.vertex_thickness_mm), "frame": r.header.frame_id, "model_consistent": r.model_consistent, "model_check_p": r.model_check_p, "model_check": r.model_check, "structure_names": list(r.structure_names), "structure_risk_uppers": list(r.structure_risk_uppers), "structure_conflicts": [bool(c) for c in r.structure_conflicts]}
    if "status" in got:
        t, s = got["status"]
        out["status"] = {"after_s": t - since, "state": s.state, "points": s.points, "received": s.received, "dropped": s.dropped}
    if "registration" in got:
        t, tf = got["registration"]
        tr = tf.transform.translation
        out["registration"] = {"after_s": t - since, "parent": tf.header.frame_id, "child": tf.child_frame_id, "translation": [tr.x, tr.y, tr.z]}
    if "swab" in got:
        t, pc = got["swab"]
        out["swab"] = {"after_s": t - since, "width": pc.width, "height": pc.height, "point_step": pc.point_step, "fields": [f.name for f in pc.fields], "frame": pc.header.frame_id}
    return out


def action_checks(node, ns, wait):
    """The computation as a ROS 2 action, from rclpy's ActionClient: a goal with feedback
    run to its result; a long goal cancelled once its ensemble runs (how long from the
    cancel request to the cancelled result); a goal the service would refuse."""
    from rclpy.action import ActionClient
    from safemargin.action import ComputeMargin as Action

    ac = ActionClient(node, Action, f"{ns}/compute_margin")
    if not ac.wait_for_server(timeout_sec=30.0):
        raise SystemExit("action server not found")
    out = {}

    def send(goal, feedback):
        # current_risk is NaN before the growth: null in JSON.
        keep = lambda m: feedback.append([time.monotonic(), m.feedback.stage, m.feedback.progress, m.feedback.members_done, m.feedback.members_total, m.feedback.iterations, None if m.feedback.current_risk != m.feedback.current_risk else m.feedback.current_risk])
        return wait(ac.send_goal_async(goal, feedback_callback=keep))

    def result(r):
        return {"success": r.success, "message": r.message, "overall_risk": r.overall_risk, "overall_risk_upper": r.overall_risk_upper, "elapsed_s": r.elapsed_s, "model_consistent": r.model_consistent, "model_check_p": r.model_check_p}

    # Every field 0 / "": the node's parameters as set (α 0.05, Nr 2000, variable).
    fb = []
    gh = send(Action.Goal(), fb)
    res = wait(gh.get_result_async(), 300.0)
    time.sleep(0.3)  # the last feedback is sent just before the result, on another writer
    out["action"] = {"accepted": gh.accepted, "status": res.status, "result": result(res.result), "feedback": [f[1:] for f in fb]}
    # A goal that would take a minute (Nr 200 000), cancelled once the ensemble runs.
    fb = []
    gh = send(Action.Goal(risk_tolerance=0.01, n_registrations=200000, method="both"), fb)
    end = time.monotonic() + 60.0
    while not any(f[3] > 0 for f in fb) and time.monotonic() < end:
        time.sleep(0.01)
    asked = time.monotonic()
    at_cancel = fb[-1][1:] if fb else None
    cancel = wait(gh.cancel_goal_async())
    res = wait(gh.get_result_async(), 120.0)
    cancelled_after = time.monotonic() - asked
    time.sleep(0.3)
    out["cancel"] = {
        "accepted": gh.accepted,
        "return_code": cancel.return_code,
        "canceling": [bytes(g.goal_id.uuid).hex() for g in cancel.goals_canceling],
        "goal": bytes(gh.goal_id.uuid).hex(),
        "status": res.status,
        "result": result(res.result),
        "cancel_to_result_s": cancelled_after,
        "feedback_at_cancel": at_cancel,
        "feedback_last": fb[-1][1:] if fb else None,
    }
    # A goal the service would refuse (α·Nr < 20): accepted, aborted with the reason.
    gh = send(Action.Goal(risk_tolerance=0.01, n_registrations=100), [])
    res = wait(gh.get_result_async())
    out["refused"] = {"accepted": gh.accepted, "status": res.status, "result": result(res.result)}
    return out


def main():
    bag, ns = sys.argv[1], sys.argv[2].rstrip("/")
    rclpy.init()
    from rclpy.executors import MultiThreadedExecutor

    ex = MultiThreadedExecutor()
    dvrk = Node("dvrk")
    early = Console("console_early", ns)
    ex.add_node(dvrk)
    ex.add_node(early)
    threading.Thread(target=ex.spin, daemon=True).start()
    out = {}
    # The dVRK's QoS: measured_cp reliable + volatile, the pedal latched.
    cp = dvrk.create_publisher(PoseStamped, "/PSM1/measured_cp", QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    pedal = dvrk.create_publisher(Joy, "/console/coag", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    clients = {n: dvrk.create_client(Trigger, f"{ns}/{n}") for n in ["start_swab", "stop_swab"]}
    compute = dvrk.create_client(ComputeMargin, f"{ns}/compute_margin")
    for c in [compute, *clients.values()]:
        if not c.wait_for_service(timeout_sec=30.0):
            raise SystemExit(f"service {c.srv_name} not found")
    say("the services are discovered")
    # Simulated time on /clock, as a simulator or a bag replay with --clock would.
    clock = dvrk.create_publisher(Clock, "/clock", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))

    def tick():
        while True:
            m = Clock()
            m.clock.sec = SIM_SEC
            clock.publish(m)
            time.sleep(0.05)

    threading.Thread(target=tick, daemon=True).start()
    # ROS 2 parameters, as `ros2 param list/get/set` use them (rclpy's parameter client).
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(dvrk, ns)
    if not pc.wait_for_services(timeout_sec=30.0):
        raise SystemExit("parameter services not found")

    def wait(fut, timeout=30.0):
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        if not fut.done():
            raise SystemExit(f"no reply within {timeout} s")
        return fut.result()

    say("the parameter services are discovered")
    names = list(wait(pc.list_parameters()).result.names)
    got = wait(pc.get_parameters(["risk_tolerance", "n_registrations", "method", "use_sim_time"]))
    sets = {}
    for name, value in [("risk_tolerance", 0.05), ("n_registrations", 2000), ("method", "variable"), ("n_registrations", 100), ("plan.segmentation", "/tmp/other.seg.nrrd"), ("risk_tolerance", 1.5)]:
        r = wait(pc.set_parameters([Parameter(name, value=value)])).results[0]
        sets[f"{name}={value}"] = [r.successful, r.reason]
    after = wait(pc.get_parameters(["risk_tolerance", "n_registrations", "method"]))
    out["parameters"] = {
        "names": names,
        "initial": [v.double_value if v.type == 3 else v.integer_value if v.type == 2 else v.string_value if v.type == 4 else v.bool_value for v in got.values],
        "set": sets,
        "after": [after.values[0].double_value, after.values[1].integer_value, after.values[2].string_value],
    }
    say("parameters listed and set")
    # Wait until the node's subscription matched, then play the bag at 4x, raw CDR.
    end = time.monotonic() + 30
    while cp.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    msgs = bag_messages(bag)
    t0, start = msgs[0][0], time.monotonic()
    sent = {"/PSM1/measured_cp": 0, "/console/coag": 0}
    for log_ns, topic, raw in msgs:
        due = (log_ns - t0) / 1e9 / 4.0
        delay = due - (time.monotonic() - start)
        if delay > 0:
            time.sleep(delay)
        (cp if topic == "/PSM1/measured_cp" else pedal).publish(raw)
        sent[topic] += 1
    say("the bag is played")
    out["sent"] = sent
    time.sleep(1.0)
    for n in ["stop_swab", "start_swab", "stop_swab"]:
        r = clients[n].call_async(Trigger.Request())
        while not r.done():
            time.sleep(0.01)
        out.setdefault("triggers", []).append([n, r.result().success, r.result().message])
    # Every field left at 0 / "": the node's parameters as set above (α 0.05, Nr 2000, variable).
    say("triggers answered; calling ComputeMargin")
    req = ComputeMargin.Request()
    asked = time.monotonic()
    fut = compute.call_async(req)
    while not fut.done() and time.monotonic() - asked < 300:
        time.sleep(0.01)
    resp = fut.result()
    done = time.monotonic()
    out["compute"] = {"success": resp.success, "message": resp.message, "overall_risk": resp.overall_risk, "overall_risk_upper": resp.overall_risk_upper, "elapsed_s": resp.elapsed_s, "call_s": done - asked, "model_consistent": resp.model_consistent, "model_check_p": resp.model_check_p}
    # The early console: everything, measured from the reply.
    early.wait_for(["margin_mesh", "overlay", "margin_risk", "registration", "/tf_static"], 30.0)
    time.sleep(0.5)
    out["early"] = summary(early.decoded(), done)
    # A console that joins now (transient-local, depth 1): what it gets, and how fast.
    # Live clearance: tool tips at the tumor mesh's centroid (inside the tumor) and 10 mm
    # beyond its farthest point along +x (outside), in the kinematics frame.
    import math

    m = early.decoded()["margin_mesh"][1]
    tm = early.decoded()["tumor_mesh"][1]
    pts = [(p.x, p.y, p.z) for p in tm.points]
    cen = tuple(sum(c) / len(pts) for c in zip(*pts))
    far = max(pts, key=lambda p: p[0])
    outside = (far[0] + 0.010, far[1], far[2])
    got_clear = []
    dvrk.create_subscription(ToolClearance, f"{ns}/tool_clearance", lambda c: got_clear.append((c.header.stamp.sec, c.to_cut_surface_mm, c.to_tumor_mm)), QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    end = time.monotonic() + 10
    while cp.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)  # the node notices the reader within 0.5 s
    for k, tip in enumerate([cen, outside] * 5):
        msg = PoseStamped()
        msg.header.frame_id = m.header.frame_id
        msg.header.stamp.sec = 2000 + k
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = tip
        msg.pose.orientation.w = 1.0
        cp.publish(msg)
        time.sleep(0.05)
    time.sleep(1.0)
    nearest_vertex_mm = min(math.dist(outside, p) for p in pts) * 1000.0
    out["clearance"] = {"samples": got_clear, "outside_nearest_tumor_vertex_mm": nearest_vertex_mm}
    say("the early console and the clearance are done")
    late = Console("console_late", ns)
    joined = time.monotonic()
    ex.add_node(late)
    late.wait_for(["margin_mesh", "tumor_mesh", "overlay", "swab_guidance", "margin_risk", "registration", "swab", "status", "/tf_static"], 60.0)
    out["late"] = summary(late.decoded(), joined)
    say("the late console is done; the action follows")
    out.update(action_checks(dvrk, ns, wait))
    print(json.dumps(out), flush=True)
    # Skip rclpy's teardown (it can abort while the executor's threads still spin).
    import os

    os._exit(0)


if __name__ == "__main__":
    main()
