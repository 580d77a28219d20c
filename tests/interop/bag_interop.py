"""Independent rosbag2 readers/writers for interop tests.
  read BAG   -> JSON: per-topic counts and the first PoseStamped, via rosbags and via mcap + mcap_ros2
  write OUT  -> writes a rosbag2 MCAP bag with rosbags (zstd chunks): 100 PoseStamped, 2 Joy"""
import json
import sys
from pathlib import Path


def read(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = {}
    ts = get_typestore(Stores.ROS2_JAZZY)
    counts, first = {}, None
    with AnyReader([Path(path)], default_typestore=ts) as r:
        for conn, t, raw in r.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            msg = r.deserialize(raw, conn.msgtype)
            if conn.msgtype == "geometry_msgs/msg/PoseStamped" and first is None:
                p = msg.pose.position
                first = [p.x, p.y, p.z, msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec]
    out["rosbags"] = {"counts": counts, "first_pose": first}

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts, first = {}, None
    for f in sorted(Path(path).glob("*.mcap")):
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if schema.name == "geometry_msgs/msg/PoseStamped" and first is None:
                    p = decoded.pose.position
                    first = [p.x, p.y, p.z, decoded.header.frame_id, decoded.header.stamp.sec, decoded.header.stamp.nanosec]
    out["mcap"] = {"counts": counts, "first_pose": first}
    print(json.dumps(out))


def write(path):
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Joy = ts.types["sensor_msgs/msg/Joy"]
    import numpy as np

    w = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        c1 = w.add_connection("/PSM1/measured_cp", "geometry_msgs/msg/PoseStamped", typestore=ts)
        c2 = w.add_connection("/console/coag", "sensor_msgs/msg/Joy", typestore=ts)
        t0 = 1_700_000_000_000_000_000
        w.write(c2, t0, ts.serialize_cdr(Joy(header=Header(stamp=Time(sec=1, nanosec=0), frame_id=""), axes=np.array([], dtype=np.float32), buttons=np.array([1], dtype=np.int32)), "sensor_msgs/msg/Joy"))
        for i in range(100):
            t = t0 + i * 10_000_000
            msg = PoseStamped(header=Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="PSM1_base"),
                              pose=Pose(position=Point(x=0.001 * i, y=0.002, z=-0.003), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
            w.write(c1, t, ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
        w.write(c2, t0 + 10**9, ts.serialize_cdr(Joy(header=Header(stamp=Time(sec=2, nanosec=0), frame_id=""), axes=np.array([], dtype=np.float32), buttons=np.array([0], dtype=np.int32)), "sensor_msgs/msg/Joy"))
    print(json.dumps({"written": 102}))


if __name__ == "__main__":
    {"read": read, "write": write}[sys.argv[1]](sys.argv[2])
