"""The live preview in a real rclpy graph (rmw_fastrtps_cpp): the dVRK side plays the bag's
kinematics and pedal at 0.2× speed; a console receives ~/preview/margin_risk,
~/preview/margin_mesh, ~/preview/convergence, ~/swab_guidance and ~/status as they come.
Once two previews have arrived, ComputeMargin is called while a preview runs (~/status
preview_running); a reply that says the preview yielded is the final computation (else the
call is repeated at the next preview). Prints one JSON object.

Usage: rclpy_preview.py BAG_DIR NODE_NAMESPACE
"""
import json
import sys
import threading
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Joy
from visualization_msgs.msg import Marker
from safemargin.msg import MarginRisk, Status, SwabConvergence
from safemargin.srv import ComputeMargin

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from rclpy_console import bag_messages  # noqa: E402

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
RATE = 0.2


def main():
    bag, ns = sys.argv[1], sys.argv[2].rstrip("/")
    rclpy.init()
    from rclpy.executors import MultiThreadedExecutor

    ex = MultiThreadedExecutor()
    node = Node("preview_console")
    ex.add_node(node)
    lock = threading.Lock()
    t0 = time.monotonic()
    got = {"preview_risk": [], "preview_mesh": [], "convergence": None, "guidance": [], "final_risk": [], "status": []}

    def keep(key, f):
        def cb(m):
            with lock:
                v = f(m)
                if isinstance(got[key], list):
                    got[key].append(v)
                else:
                    got[key] = v
        return cb

    now = lambda: time.monotonic() - t0
    node.create_subscription(MarginRisk, f"{ns}/preview/margin_risk", keep("preview_risk", lambda r: {"t": now(), "swab_points": r.swab_points, "n_registrations": r.n_registrations, "tolerance": r.tolerance, "overall_risk_upper": r.overall_risk_upper, "error_rms_at_tumor_mm": r.error_rms_at_tumor_mm, "thickness_values": len(r.vertex_thickness_mm), "compute_time_s": r.compute_time_s}), LATCHED)
    node.create_subscription(Marker, f"{ns}/preview/margin_mesh", keep("preview_mesh", lambda m: {"t": now(), "points": len(m.points), "colors": len(m.colors), "ns": m.ns, "frame": m.header.frame_id, "frame_locked": m.frame_locked}), LATCHED)
    node.create_subscription(SwabConvergence, f"{ns}/preview/convergence", keep("convergence", lambda c: {"t": now(), "swab_points": list(c.swab_points), "error_rms_at_tumor_mm": list(c.error_rms_at_tumor_mm), "predicted_error_rms_mm": list(c.predicted_error_rms_mm), "overall_risk_upper": list(c.overall_risk_upper), "compute_time_s": list(c.compute_time_s)}), LATCHED)
    node.create_subscription(Marker, f"{ns}/swab_guidance", keep("guidance", lambda m: {"t": now(), "points": len(m.points), "colors": len(m.colors)}), LATCHED)
    node.create_subscription(MarginRisk, f"{ns}/margin_risk", keep("final_risk", lambda r: {"t": now(), "swab_points": r.swab_points, "n_registrations": r.n_registrations}), LATCHED)
    node.create_subscription(Status, f"{ns}/status", keep("status", lambda s: {"t": now(), "state": s.state, "points": s.points, "preview_running": s.preview_running, "previews": s.previews}), LATCHED)
    threading.Thread(target=ex.spin, daemon=True).start()
    cp = node.create_publisher(PoseStamped, "/PSM1/measured_cp", QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    pedal = node.create_publisher(Joy, "/console/coag", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    compute = node.create_client(ComputeMargin, f"{ns}/compute_margin")
    if not compute.wait_for_service(timeout_sec=30.0):
        raise SystemExit("compute_margin not found")
    end = time.monotonic() + 30
    while cp.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(1.0)  # the node's readers of the preview topics match within 0.5 s
    out = {"attempts": []}
    calls = []

    def caller():
        """While the bag plays: once two previews have arrived, call ComputeMargin as soon as
        ~/status says a preview runs; repeat (at most 3 times) until a reply says it yielded."""
        while len(out["attempts"]) < 3:
            with lock:
                previews = len(got["preview_risk"])
                # A preview runs now: the newest status says so, and it counts the previews
                # this console has seen (a status from before the last one finished does not).
                s = got["status"][-1] if got["status"] else None
                seen = len(got["convergence"]["swab_points"]) if got["convergence"] else 0
                running = s is not None and s["preview_running"] and s["previews"] == seen
            if previews >= 2 and running:
                asked = now()
                fut = compute.call_async(ComputeMargin.Request(risk_tolerance=0.05, n_registrations=2000, method="variable"))
                while not fut.done() and now() - asked < 120:
                    time.sleep(0.01)
                r = fut.result()
                a = {"asked_t": asked, "replied_t": now(), "previews_before": previews, "success": r.success, "message": r.message, "elapsed_s": r.elapsed_s}
                out["attempts"].append(a)
                if "yielded to this computation" in r.message:
                    return
            time.sleep(0.005)

    th = threading.Thread(target=caller, daemon=True)
    th.start()
    msgs = bag_messages(bag)
    bt0, start = msgs[0][0], time.monotonic()
    for log_ns, topic, raw in msgs:
        delay = (log_ns - bt0) / 1e9 / RATE - (time.monotonic() - start)
        if delay > 0:
            time.sleep(delay)
        (cp if topic == "/PSM1/measured_cp" else pedal).publish(raw)
    out["bag_ended_t"] = now()
    th.join(timeout=180)
    time.sleep(2.0)
    with lock:
        out.update({k: v for k, v in got.items() if k != "status"})
        out["status_last"] = got["status"][-1] if got["status"] else None
        out["status_preview_running_seen"] = any(s["preview_running"] for s in got["status"])
    # NaN (no margin yet) as null: JSON has no NaN.
    clean = lambda v: None if isinstance(v, float) and v != v else [clean(x) for x in v] if isinstance(v, list) else {k: clean(x) for k, x in v.items()} if isinstance(v, dict) else v
    print(json.dumps(clean(out)), flush=True)
    import os

    os._exit(0)


if __name__ == "__main__":
    main()
