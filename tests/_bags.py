"""Write a Run as a ROS log with rosbags' own writers (ROS1 .bag, ROS2 sqlite3 or mcap), the way
TartanDrive 2.0 records it: real topic names and message types, clouds as PointCloud2 in each
sensor's own frame, placed through ``/tf_static``, and TartanDrive's custom racepak shock message
registered from its definition. Independent of the reader (no reader code is used)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from _formats import packed_rgb
from dbff.geometry import invert_T, make_T
from dbff.sources.base import Run

SHOCK_MSGDEF = "float32 front_left\nfloat32 front_right\nfloat32 rear_left\nfloat32 rear_right\n"
SHOCK_TYPE = "racepak/msg/rp_shock_sensors"
WHEEL_TYPE = "racepak/msg/rp_wheel_encoders"

VEHICLE = "base_link"
T_VEH_HEAD = make_T(Rotation.from_euler("zyx", [0.1, -0.05, 0.02]), np.array([0.2, 0.0, 1.0]))
"""An intermediate sensor-head frame the stereo camera and the IMU hang off in ``/tf_static``."""
T_VEH_IMU = make_T(Rotation.from_euler("zyx", [1.2, 0.0, 0.3]), np.array([0.0, 0.1, 0.9]))
CLOUD_TOPICS = {"stereo": ("/deep_cloud", "multisense/left_camera_optical_frame"),
                "lidar": ("/velodyne_1/velodyne_points", "velodyne_1")}


def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(SHOCK_MSGDEF, SHOCK_TYPE))
    ts.register(get_types_from_msg(SHOCK_MSGDEF, WHEEL_TYPE))  # same four corners, in rpm
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # not in rosbags' Noetic store
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", "tf2_msgs/msg/TFMessage"))
    return ts


class _Msgs:
    def __init__(self, ts, ros2: bool) -> None:
        self.ts, self.ros2 = ts, ros2
        self.T = ts.types

    def time(self, t: float):
        sec = int(np.floor(t))
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))

    def header(self, t: float, frame: str):
        H = self.T["std_msgs/msg/Header"]
        return H(stamp=self.time(t), frame_id=frame) if self.ros2 else H(seq=0, stamp=self.time(t), frame_id=frame)

    def vec(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q):
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    def cloud(self, t: float, frame: str, xyz: np.ndarray, rgb: np.ndarray | None, dt: np.ndarray | None):
        """PointCloud2 like the drivers write it: x y z float32, a 4-byte pad, then rgb or
        intensity + ring + time (velodyne_pointcloud's layout)."""
        PF = self.T["sensor_msgs/msg/PointField"]
        cols = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "<u4")]
        if rgb is not None:
            cols.append(("rgb", "<f4"))
        else:
            cols += [("intensity", "<f4"), ("ring", "<u2"), ("pad2", "<u2"), ("time", "<f4")]
        rec = np.zeros(len(xyz), dtype=cols)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if rgb is not None:
            rec["rgb"] = packed_rgb(rgb)
        else:
            rec["time"] = dt if dt is not None else 0.0
            rec["ring"] = np.arange(len(xyz)) % 32
        codes = {"<f4": 7, "<u2": 4, "<u4": 6}
        fields = [PF(name=n, offset=rec.dtype.fields[n][1], datatype=codes[c], count=1)
                  for n, c in cols if not n.startswith("pad")]
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t, frame), height=1, width=len(xyz), fields=fields, is_bigendian=False,
            point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * len(xyz),
            data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=False)

    def transform(self, parent: str, child: str, T: np.ndarray):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        tr = self.T["geometry_msgs/msg/Transform"](translation=self.vec(T[:3, 3]), rotation=self.quat(q))
        return self.T["geometry_msgs/msg/TransformStamped"](header=self.header(0.0, parent), child_frame_id=child,
                                                             transform=tr)

    def serialize(self, msg, msgtype: str) -> bytes:
        return self.ts.serialize_cdr(msg, msgtype) if self.ros2 else self.ts.serialize_ros1(msg, msgtype)


def bag_messages(run: Run, m: _Msgs, tf: bool = True, shock: bool = True):
    """``(topic, msgtype, receive time s, message)`` of the run, in receive order."""
    out = []
    if tf:
        head, cam, velo = "sensor_head", CLOUD_TOPICS["stereo"][1], CLOUD_TOPICS["lidar"][1]
        stereo = next(s for s in run.streams if s.name == "stereo")
        lidar = next(s for s in run.streams if s.name == "lidar")
        transforms = [
            m.transform(VEHICLE, head, T_VEH_HEAD),
            m.transform(head, cam, invert_T(T_VEH_HEAD) @ stereo.T_vehicle_sensor),
            m.transform(head, "imu_link", invert_T(T_VEH_HEAD) @ T_VEH_IMU),
            # The LiDAR is the parent of the vehicle frame here, so the chain must invert this one.
            m.transform(velo, VEHICLE, invert_T(lidar.T_vehicle_sensor)),
        ]
        out.append(("/tf_static", "tf2_msgs/msg/TFMessage", 0.0, m.T["tf2_msgs/msg/TFMessage"](transforms=transforms)))
    Odom = m.T["nav_msgs/msg/Odometry"]
    for t, p, q in zip(run.poses.t, run.poses.xyz, run.poses.quat_xyzw):
        P = m.T["geometry_msgs/msg/Pose"](position=m.T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]), orientation=m.quat(q))
        pose = m.T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=np.zeros(36))
        zero = m.T["geometry_msgs/msg/Twist"](linear=m.vec([0, 0, 0]), angular=m.vec([0, 0, 0]))
        twist = m.T["geometry_msgs/msg/TwistWithCovariance"](twist=zero, covariance=np.zeros(36))
        out.append(("/integrated_to_init", "nav_msgs/msg/Odometry", float(t),
                    Odom(header=m.header(float(t), "odom"), child_frame_id=VEHICLE, pose=pose, twist=twist)))
    for s in run.streams:
        topic, frame = CLOUD_TOPICS[s.name]
        for i in range(len(s)):
            f = s.frame(i)
            # Received a little after capture, as a driver publishes.
            out.append((topic, "sensor_msgs/msg/PointCloud2", f.t + 0.011, m.cloud(f.t, frame, f.xyz, f.rgb_u8, f.dt_s)))
    R_imu = T_VEH_IMU[:3, :3]
    Imu = m.T["sensor_msgs/msg/Imu"]
    for t in np.arange(run.poses.t[0], run.poses.t[-1], 0.05):
        w, a = R_imu.T @ [0.0, 0.0, 0.1], R_imu.T @ [0.0, 0.0, 9.81]  # vehicle-frame values in the IMU frame
        out.append(("/multisense/imu/imu_data", "sensor_msgs/msg/Imu", float(t) + 0.001, Imu(
            header=m.header(float(t), "imu_link"), orientation=m.quat([0, 0, 0, 1]), orientation_covariance=np.zeros(9),
            angular_velocity=m.vec(w), angular_velocity_covariance=np.zeros(9), linear_acceleration=m.vec(a),
            linear_acceleration_covariance=np.zeros(9))))
    if shock:
        S = m.T[SHOCK_TYPE]
        for k, t in enumerate(np.arange(run.poses.t[0], run.poses.t[-1], 0.02)):
            shock = S(front_left=1.0 + k, front_right=2.0, rear_left=3.0, rear_right=4.0)
            out.append(("/shock_pos", SHOCK_TYPE, float(t) + 0.002, shock))
            wheel = m.T[WHEEL_TYPE](front_left=60.0, front_right=60.0, rear_left=120.0, rear_right=0.0)
            out.append(("/wheel_rpm", WHEEL_TYPE, float(t) + 0.003, wheel))
    out.sort(key=lambda x: x[2])
    return out


def messages(kind: str = "ros1") -> _Msgs:
    """A message factory for a ROS1 ("ros1") or ROS2 log."""
    ros2 = kind != "ros1"
    return _Msgs(_typestore(ros2), ros2)


def write_bag(run: Run, out: Path, kind: str = "ros1", split: int = 1, compression: str | None = None, **opts) -> Path:
    """Write ``run`` as ``kind`` ("ros1": ``split`` files ``<name>_<i>.bag`` in the folder ``out``,
    chunks compressed with ``compression`` "lz4" or "bz2" if given; "sqlite3" / "mcap": a ROS2 bag
    folder ``out``). Returns the path to open."""
    m = messages(kind)
    return write_messages(m, bag_messages(run, m, **opts), out, kind, split, run.name, compression)


def write_messages(m: _Msgs, msgs: list, out: Path, kind: str = "ros1", split: int = 1, name: str = "run",
                   compression: str | None = None) -> Path:
    """Write ``(topic, msgtype, receive time s, message)`` tuples (see :func:`write_bag`)."""
    t0 = 0.0005  # receive a little after the stamp (and never at time 0)
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        out.mkdir(parents=True)
        bounds = np.linspace(msgs[0][2], msgs[-1][2] + 1e-6, split + 1)
        for i in range(split):
            part = [x for x in msgs if bounds[i] <= x[2] < bounds[i + 1]] if split > 1 else msgs
            w = Writer(out / f"{name}_{i}.bag")
            if compression:
                w.set_compression(Writer.CompressionFormat[compression.upper()])
            with w:
                conns = {}
                for topic, msgtype, t, msg in part:
                    if topic not in conns:
                        conns[topic] = w.add_connection(topic, msgtype, typestore=m.ts)
                    w.write(conns[topic], int(round((t + t0) * 1e9)), m.serialize(msg, msgtype))
        return out
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
    with Writer(out, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, msgtype, t, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=m.ts)
            w.write(conns[topic], int(round((t + t0) * 1e9)), m.serialize(msg, msgtype))
    return out
