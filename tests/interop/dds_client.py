"""An independent DDS peer for the node: Eclipse Cyclone DDS (Python), speaking to the node
the way rmw_cyclonedds_cpp does. It calls ~/start_swab, ~/stop_swab (std_srvs/Trigger) and
~/compute_margin (request header {uint64 guid; int64 seq} then the fields), then joins late
as a transient-local reader of ~/margin_mesh (Marker) and ~/margin_risk (MarginRisk).
Prints one JSON object. Run inside the network namespace, next to a running node."""
import json
import sys
import time
from dataclasses import dataclass, field

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
import cyclonedds.idl.annotations as annotate
from cyclonedds.idl.types import float32, float64, int32, int64, sequence, uint8, uint32, uint64
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
@annotate.final
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class ColorRGBA(IdlStruct, typename="std_msgs::msg::dds_::ColorRGBA_"):
    r: float32 = 0.0
    g: float32 = 0.0
    b: float32 = 0.0
    a: float32 = 0.0


@dataclass
@annotate.final
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: sequence[uint8] = field(default_factory=list)


@dataclass
@annotate.final
class UVCoordinate(IdlStruct, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
    u: float32 = 0.0
    v: float32 = 0.0


@dataclass
@annotate.final
class MeshFile(IdlStruct, typename="visualization_msgs::msg::dds_::MeshFile_"):
    filename: str = ""
    data: sequence[uint8] = field(default_factory=list)


@dataclass
@annotate.final
class Marker(IdlStruct, typename="visualization_msgs::msg::dds_::Marker_"):
    header: Header = field(default_factory=Header)
    ns: str = ""
    id: int32 = 0
    type: int32 = 0
    action: int32 = 0
    pose: Pose = field(default_factory=Pose)
    scale: Vector3 = field(default_factory=Vector3)
    color: ColorRGBA = field(default_factory=ColorRGBA)
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    points: sequence[Point] = field(default_factory=list)
    colors: sequence[ColorRGBA] = field(default_factory=list)
    texture_resource: str = ""
    texture: CompressedImage = field(default_factory=CompressedImage)
    uv_coordinates: sequence[UVCoordinate] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_file: MeshFile = field(default_factory=MeshFile)
    mesh_use_embedded_materials: bool = False


@dataclass
@annotate.final
class MarginRisk(IdlStruct, typename="safemargin::msg::dds_::MarginRisk_"):
    header: Header = field(default_factory=Header)
    tolerance: float64 = 0.0
    overall_risk: float64 = 0.0
    overall_risk_upper: float64 = 0.0
    n_registrations: uint32 = 0
    method: str = ""
    margin_volume_cm3: float64 = 0.0
    kidney_in_margin_cm3: float64 = 0.0
    mahalanobis_mean: float64 = 0.0
    mahalanobis_std: float64 = 0.0
    registration_rmse_mm: float64 = 0.0
    compute_time_s: float64 = 0.0
    vertex_thickness_mm: sequence[float32] = field(default_factory=list)
    vertex_point_risk: sequence[float32] = field(default_factory=list)
    model_consistent: bool = False
    model_check_p: float64 = 0.0
    model_check: str = ""
    structure_names: sequence[str] = field(default_factory=list)
    structure_tolerances: sequence[float64] = field(default_factory=list)
    structure_risks: sequence[float64] = field(default_factory=list)
    structure_risk_uppers: sequence[float64] = field(default_factory=list)
    structure_conflicts: sequence[bool] = field(default_factory=list)
    swab_points: uint32 = 0
    error_rms_at_tumor_mm: float64 = 0.0


@dataclass
@annotate.final
class TriggerRequest(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Request_"):
    guid: uint64 = 0
    seq: int64 = 0
    structure_needs_at_least_one_member: uint8 = 0


@dataclass
@annotate.final
class TriggerResponse(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Response_"):
    guid: uint64 = 0
    seq: int64 = 0
    success: bool = False
    message: str = ""


@dataclass
@annotate.final
class ComputeRequest(IdlStruct, typename="safemargin::srv::dds_::ComputeMargin_Request_"):
    guid: uint64 = 0
    seq: int64 = 0
    risk_tolerance: float64 = 0.0
    n_registrations: uint32 = 0
    method: str = ""
    seed: uint64 = 0


@dataclass
@annotate.final
class ComputeResponse(IdlStruct, typename="safemargin::srv::dds_::ComputeMargin_Response_"):
    guid: uint64 = 0
    seq: int64 = 0
    success: bool = False
    message: str = ""
    overall_risk: float64 = 0.0
    overall_risk_upper: float64 = 0.0
    margin_volume_cm3: float64 = 0.0
    registration_rmse_mm: float64 = 0.0
    elapsed_s: float64 = 0.0
    model_consistent: bool = False
    model_check_p: float64 = 0.0


CDR0 = Policy.DataRepresentation(use_cdrv0_representation=True)
SERVICE_QOS = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.Volatile, Policy.History.KeepLast(10), CDR0)
LATCHED_QOS = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.TransientLocal, Policy.History.KeepLast(1), CDR0)

dp = DomainParticipant(0)
GUID = 0x5AFE_0000_0000_0001
_seq = [0]


def call(name, req_type, resp_type, request, timeout):
    rq = Topic(dp, f"rq/safemargin/{name}Request", req_type)
    rr = Topic(dp, f"rr/safemargin/{name}Reply", resp_type)
    writer = DataWriter(dp, rq, qos=SERVICE_QOS)
    reader = DataReader(dp, rr, qos=SERVICE_QOS)
    start = time.time()
    # The reply is volatile: wait until both directions are matched before sending.
    while not (writer.get_matched_subscriptions() and reader.get_matched_publications()):
        if time.time() - start > timeout:
            raise TimeoutError(f"service {name} not matched")
        time.sleep(0.05)
    time.sleep(0.3)
    _seq[0] += 1
    request.guid, request.seq = GUID, _seq[0]
    writer.write(request)
    while time.time() - start < timeout:
        for s in reader.take(N=10):
            if s.guid == GUID and s.seq == _seq[0]:
                return s
        time.sleep(0.02)
    raise TimeoutError(f"no reply from {name}")


def latched(topic, typ, timeout):
    t = Topic(dp, f"rt/safemargin/{topic}", typ)
    r = DataReader(dp, t, qos=LATCHED_QOS)
    start = time.time()
    while time.time() - start < timeout:
        got = r.take(N=1)
        if got:
            return got[0]
        time.sleep(0.05)
    raise TimeoutError(f"nothing latched on {topic}")


def main():
    action = sys.argv[1]
    out = {}
    if action in ("start_swab", "stop_swab", "clear_swab"):
        r = call(action, TriggerRequest, TriggerResponse, TriggerRequest(), 60)
        out = {"success": r.success, "message": r.message}
    elif action == "compute":
        # compute ALPHA NR [METHOD]: sent as given, unchecked (the node must validate).
        alpha = float(sys.argv[2])
        nr = int(sys.argv[3])
        method = sys.argv[4] if len(sys.argv) > 4 else "variable"
        r = call("compute_margin", ComputeRequest, ComputeResponse, ComputeRequest(risk_tolerance=alpha, n_registrations=nr, method=method), 300)
        out = {"success": r.success, "message": r.message, "overall_risk": r.overall_risk}
    elif action == "late":
        m = latched("margin_mesh", Marker, 30)
        k = latched("margin_risk", MarginRisk, 30)
        out = {"marker_type": m.type, "marker_points": len(m.points), "frame_id": m.header.frame_id,
               "risk": k.overall_risk, "tolerance": k.tolerance, "vertex_values": len(k.vertex_thickness_mm)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
