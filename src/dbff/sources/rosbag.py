"""ROS logs: TartanDrive 2.0 raw ROS1 bags, ROS2 bag folders and ``.mcap`` files, read with the
``rosbags`` package (``pip install 'dbff[ros]'``; no ROS install).

Accepted paths: one ``.bag``; a folder of ``.bag`` files (TartanDrive splits a run into
``<name>_<i>.bag``; they are read as one log, messages merged by time); a ROS2 bag folder (holding
``metadata.yaml``); one ROS2 storage file (``.mcap`` or ``.db3``).

Topics (defaults: TartanDrive 2.0's bag topics; every one overridable in
:class:`RosbagConfig`, an empty string switches one off):

    /deep_cloud                    sensor_msgs/PointCloud2 x y z rgb   -> stream "stereo"
    /velodyne_1/velodyne_points    sensor_msgs/PointCloud2             -> stream "velodyne_0"
    /velodyne_2/velodyne_points    sensor_msgs/PointCloud2             -> stream "velodyne_1"
    /livox/lidar                   sensor_msgs/PointCloud2             -> stream "livox"
    /integrated_to_init            nav_msgs/Odometry (required)        -> Run.poses
    /multisense/imu/imu_data       sensor_msgs/Imu (optional)          -> Run.imu
    /shock_pos                     racepak/rp_shock_sensors (optional) -> Run.shock
    /wheel_rpm                     racepak/rp_wheel_encoders (optional) -> Run.wheel_speed, given a
                                   wheel radius
    /tf_static                     tf2_msgs/TFMessage (optional)       -> sensor extrinsics

Message types come from the definitions stored in the log (ROS1 connection records, ROS2/mcap
schemas), so TartanDrive's own racepak messages (no header: stamped with the bag's receive time;
fields ``front_left front_right rear_left rear_right``, or else the first four numeric fields in
that order) need no ROS package. A log without stored definitions falls back to
the standard ROS1 Noetic / ROS2 Humble types.

PointCloud2 is decoded from its field table (name, offset, datatype, count), ``point_step``,
``row_step``, ``height x width`` and ``is_bigendian``: x y z float32 or float64, ``rgb`` (or
``rgba``) packed PCL-style (``0x00RRGGBB`` bits of a float32), padding and other fields skipped,
NaN points kept (the mapper counts them). Per-point time, where a cloud has one of the fields
``time``, ``t``, ``offset_time``, ``timestamp`` (first found), becomes ``PointFrame.dt_s`` (s from
the header stamp): float fields are seconds and integer fields nanoseconds, relative to the header
stamp (velodyne_pointcloud ``time`` float32 s; Ouster ``t`` uint32 ns; Livox ``offset_time`` uint32
ns), except ``timestamp``, which holds absolute stamps (float s or integer ns, as Hesai's driver).
Offsets beyond ``MAX_POINT_DT_S`` mean the unit was misread: an error (``point_time: false`` reads
such clouds without per-point time).

Each cloud topic is placed by its ``header.frame_id``: identity when it is the odometry's
``child_frame_id`` (the vehicle frame); else the chain of ``/tf_static`` transforms linking it to
that frame; else :attr:`RosbagConfig.extrinsics`; else an error naming the frame and the topic.
The IMU's frame is placed the same way (rotation only); an IMU that cannot be placed is left out
with a warning.

Stamps are header stamps. A stamp equal to its predecessor on the same topic is a repeated message:
dropped (the first kept) and counted in ``run.meta["dropped_repeated_frames"]`` /
``["duplicate_poses"]``, as the TartanDrive processed reader does; one that goes backwards is an
error naming the topic and the message index.

Laziness and memory: opening a run reads every message of the cloud topics once (one sequential pass
over the log: header stamps and frame ids only, clouds are not kept) and all odometry, IMU, shock and
tf messages (small). A frame is decoded on demand by reading the message again at its receive time:
ROS1 bags, sqlite3 and indexed mcap files seek to it through their time index (one chunk is
decompressed, about 4 ms for a 60k-point cloud); an mcap written without a summary section is
scanned from its start on each load (re-index it, e.g. ``mcap recover``). Memory: one decompressed
chunk plus the decoded cloud. Loaders keep one reader open per process (loads are serialised by a
lock; a forked or unpickled copy opens its own), so a Run can be shipped to workers.
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbff.errors import InputError, require
from dbff.geometry import T_from_xyz_quat, Trajectory, invert_T
from dbff.sources._common import Extrinsic, check_increasing, uncovered_frames
from dbff.sources.base import PointFrame, Run, SensorKind, SensorStream, TimeSeries
from dbff.sources.pointcloud2 import decode_pointcloud2, frame_name, header_stamp

log = logging.getLogger(__name__)

CLOUD_STREAMS: dict[str, SensorKind] = {"stereo": "stereo", "velodyne_0": "lidar", "velodyne_1": "lidar", "livox": "lidar"}
"""Stream name (a :class:`RosbagConfig` field holding its topic) -> kind."""


@dataclass(frozen=True)
class FrameExtrinsic:
    """A frame's pose in the vehicle frame (``T_vehicle_frame``), for frames ``/tf_static`` does
    not link to the vehicle; ``inverse: true`` says the numbers are ``T_frame_vehicle``."""

    frame: str
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    inverse: bool = False

    def T_vehicle_frame(self) -> np.ndarray:
        """``(4, 4)`` frame-to-vehicle transform."""
        try:
            return Extrinsic(self.xyz_m, self.quat_xyzw, self.inverse).T_vehicle_sensor()
        except InputError as exc:
            raise InputError(f"extrinsic of frame {self.frame!r}: {exc}") from None


@dataclass(frozen=True)
class RosbagConfig:
    """How a ROS log is read (section ``rosbag`` of a config; options of ``open_run``)."""

    stereo: str = "/deep_cloud"
    """Coloured stereo cloud topic (PointCloud2 with packed ``rgb``)."""
    velodyne_0: str = "/velodyne_1/velodyne_points"
    velodyne_1: str = "/velodyne_2/velodyne_points"
    livox: str = "/livox/lidar"
    odometry: str = "/integrated_to_init"
    """nav_msgs/Odometry topic used as the run's (estimated) poses (required)."""
    imu: str = "/multisense/imu/imu_data"
    shock: str = "/shock_pos"
    wheel_rpm: str = "/wheel_rpm"
    tf_static: str = "/tf_static"
    extrinsics: tuple[FrameExtrinsic, ...] = ()
    """Mountings of frames ``/tf_static`` does not link to the odometry's child frame."""
    point_time: bool = True
    """Use per-point time fields where a cloud has one (false: register each cloud at its stamp)."""
    max_gap_s: float = 0.5
    """Longest pose gap (s) interpolated across; frames inside longer gaps are skipped and counted."""
    shock_scale_m: float = 1.0
    """Multiplies shock values to give metres (TartanDrive does not state the unit)."""
    wheel_radius_m: float | None = None
    """Wheel radius (m) turning ``wheel_rpm`` into m/s; None leaves ``Run.wheel_speed`` empty."""


# ------------------------------------------------------------------------------------ the log


def bag_paths(path: Path) -> list[Path]:
    """The files/folders ``rosbags`` opens for ``path`` (see the module docstring)."""
    if path.is_file() and path.suffix in (".bag", ".mcap", ".db3"):
        return [path]
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return [path]
        bags = sorted(path.glob("*.bag"))
        if bags:
            return bags
    raise InputError(f"{path}: not a ROS log (a .bag, a folder of .bag files, a ROS2 bag folder, a .mcap or a .db3)")


def guess(path: str | Path) -> bool:
    """True for a ``.bag``, ``.mcap`` or ``.db3`` file, a ROS2 bag folder or a folder holding ``.bag`` files."""
    try:
        bag_paths(Path(path))
    except InputError:
        return False
    return True


class _Log:
    """The opened log, shared by a run's loaders: one reader per process, reopened after pickling."""

    def __init__(self, paths: list[Path]) -> None:
        self.paths = paths
        self._reader = None
        self._pid = 0
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"paths": self.paths}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["paths"])

    @property
    def where(self) -> str:
        return str(self.paths[0]) if len(self.paths) == 1 else f"{self.paths[0].parent} ({len(self.paths)} bags)"

    def reader(self):
        # A forked worker must not share the parent's file offsets: it opens its own reader.
        if self._reader is None or self._pid != os.getpid():
            self._reader, self._pid = _open_reader(self.paths), os.getpid()
        return self._reader

    def connections(self, topic: str) -> list:
        return [c for c in self.reader().connections if c.topic == topic]

    def messages(self, topic: str):
        """``(receive time ns, message)`` of one topic in receive order; read errors name the file."""
        conns = self.connections(topic)
        reader = self.reader()
        stream = reader.messages(connections=conns)
        for k in itertools.count():
            try:
                conn, t_ns, raw = next(stream)
            except StopIteration:
                return
            except Exception as exc:  # rosbags raises its own error types (and struct/zlib ones) on bad data
                raise InputError(f"{self.where}: cannot read topic {topic} after {k} messages "
                                 f"({type(exc).__name__}: {exc}); the log is truncated or corrupt") from exc
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise InputError(f"{self._file(conn)}: topic {topic} message {k} ({conn.msgtype}) does not decode "
                                 f"({type(exc).__name__}: {exc}); the log is corrupt") from exc
            yield t_ns, msg

    def _file(self, conn) -> str:
        """The file a connection belongs to (split ROS1 runs), else the log."""
        path = getattr(getattr(conn, "owner", None), "path", None)
        return str(path) if path is not None else self.where

    def message_at(self, topic: str, t_ns: int, nth: int):
        """The ``nth`` message of ``topic`` received at ``t_ns``."""
        with self._lock:
            reader = self.reader()
            try:
                got = [(c, raw) for c, _, raw in reader.messages(connections=self.connections(topic), start=t_ns, stop=t_ns + 1)]
                conn, raw = got[nth]
            except Exception as exc:
                raise InputError(f"{self.where}: cannot read the message of topic {topic} received at {t_ns} ns "
                                 f"({type(exc).__name__}: {exc}); the log is truncated or corrupt") from exc
            try:
                return reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise InputError(f"{self._file(conn)}: topic {topic} message received at {t_ns} ns does not decode "
                                 f"({type(exc).__name__}: {exc}); the log is corrupt") from exc


def _open_reader(paths: list[Path]):
    require("rosbags", "ros")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ros2 = paths[0].suffix != ".bag"
    default = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    reader = AnyReader(paths, default_typestore=default)
    try:
        reader.open()
    except Exception as exc:  # AnyReaderError, or struct/zstd/lz4 errors from a cut file
        where = paths[0] if len(paths) == 1 else ", ".join(p.name for p in paths)
        raise InputError(f"{where}: not a readable ROS bag ({type(exc).__name__}: {exc}); truncated or corrupt?") from exc
    return reader


# -------------------------------------------------------------------------------- transforms


def _static_tree(log_: _Log, topic: str) -> dict[str, list[tuple[str, np.ndarray]]]:
    """Undirected graph of ``/tf_static``: frame -> [(neighbour, T_frame_neighbour)]."""
    graph: dict[str, list[tuple[str, np.ndarray]]] = {}
    if not topic or not log_.connections(topic):
        return graph
    for _, msg in log_.messages(topic):
        for tr in msg.transforms:
            parent, child = frame_name(tr.header.frame_id), frame_name(tr.child_frame_id)
            r, q = tr.transform.translation, tr.transform.rotation
            quat = np.array([q.x, q.y, q.z, q.w])
            T = T_from_xyz_quat(np.array([r.x, r.y, r.z]), quat / np.linalg.norm(quat))
            graph.setdefault(parent, []).append((child, T))
            graph.setdefault(child, []).append((parent, invert_T(T)))
    return graph


def _T_vehicle(frame: str, vehicle: str, graph: dict, cfg: RosbagConfig, topic: str, where: str) -> np.ndarray:
    """``T_vehicle_frame``: identity, else ``/tf_static``, else the config, else an error."""
    if frame == vehicle:
        return np.eye(4)
    # Breadth-first from the vehicle frame: T_vehicle_node accumulated along the path.
    seen, queue = {vehicle: np.eye(4)}, deque([vehicle])
    while queue:
        node = queue.popleft()
        for nb, T in graph.get(node, ()):
            if nb not in seen:
                seen[nb] = seen[node] @ T
                if nb == frame:
                    return seen[nb]
                queue.append(nb)
    for e in cfg.extrinsics:
        if frame_name(e.frame) == frame:
            return e.T_vehicle_frame()
    raise InputError(
        f"{where}: topic {topic} is in frame {frame!r}, which {cfg.tf_static or '/tf_static'} does not link to the "
        f"vehicle frame {vehicle!r} (the odometry's child_frame_id); give its mounting in rosbag.extrinsics "
        f"(frame: {frame}, xyz_m, quat_xyzw)"
    )


# ---------------------------------------------------------------------------------- reading


def _keep_increasing(t: np.ndarray, where: str) -> np.ndarray:
    """Rows to keep: a repeated stamp is a repeated message (dropped); backwards is an error."""
    check_increasing(t, where, allow_equal=True)
    return np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)


class _CloudLoader:
    def __init__(self, log_: _Log, topic: str, keys: list[tuple[int, int]], point_time: bool) -> None:
        self.log, self.topic, self.keys, self.point_time = log_, topic, keys, point_time

    def __call__(self, i: int) -> PointFrame:
        t_ns, nth = self.keys[i]
        msg = self.log.message_at(self.topic, t_ns, nth)
        return decode_pointcloud2(msg, self.point_time, f"{self.log.where}: topic {self.topic} message {i}")


def _cloud_stream(log_: _Log, name: str, topic: str, vehicle: str, graph: dict, cfg: RosbagConfig):
    """``(stream, n_dropped)``; frame stamps and ids from one pass over the topic."""
    stamps, keys, frames = [], [], set()
    last_ns, nth = None, 0
    for t_ns, msg in log_.messages(topic):
        nth = nth + 1 if t_ns == last_ns else 0
        last_ns = t_ns
        stamps.append(header_stamp(msg.header))
        keys.append((t_ns, nth))
        frames.add(frame_name(msg.header.frame_id))
    if len(frames) > 1:
        raise InputError(f"{log_.where}: topic {topic} changes frame ({', '.join(sorted(frames))}); one frame per topic")
    t = np.asarray(stamps, dtype=np.float64)
    keep = _keep_increasing(t, f"{log_.where}: topic {topic} header stamps")
    T = _T_vehicle(frames.pop(), vehicle, graph, cfg, topic, log_.where) if frames else np.eye(4)
    kept = [k for k, ok in zip(keys, keep) if ok]
    stream = SensorStream(name, CLOUD_STREAMS[name], T, t[keep], _CloudLoader(log_, topic, kept, cfg.point_time))
    return stream, int((~keep).sum())


def _poses(log_: _Log, cfg: RosbagConfig) -> tuple[Trajectory, str, int]:
    t, xyz, quat, child = [], [], [], set()
    for _, m in log_.messages(cfg.odometry):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        t.append(header_stamp(m.header))
        xyz.append((p.x, p.y, p.z))
        quat.append((q.x, q.y, q.z, q.w))
        child.add(frame_name(m.child_frame_id))
    if len(child) > 1:
        raise InputError(f"{log_.where}: topic {cfg.odometry} changes child_frame_id ({', '.join(sorted(child))})")
    t_arr = np.asarray(t, dtype=np.float64)
    keep = _keep_increasing(t_arr, f"{log_.where}: topic {cfg.odometry} header stamps")
    traj = Trajectory(t_arr[keep], np.asarray(xyz)[keep].reshape(-1, 3), np.asarray(quat)[keep].reshape(-1, 4),
                      max_gap_s=cfg.max_gap_s, name=f"{log_.where}: topic {cfg.odometry}")
    return traj, (child.pop() if child else ""), int((~keep).sum())


def _imu(log_: _Log, cfg: RosbagConfig, vehicle: str, graph: dict) -> TimeSeries | None:
    t, v, frames = [], [], set()
    for _, m in log_.messages(cfg.imu):
        w, a = m.angular_velocity, m.linear_acceleration
        t.append(header_stamp(m.header))
        v.append((w.x, w.y, w.z, a.x, a.y, a.z))
        frames.add(frame_name(m.header.frame_id))
    if not t:
        return None
    t_arr = np.asarray(t, dtype=np.float64)
    keep = _keep_increasing(t_arr, f"{log_.where}: topic {cfg.imu} header stamps")
    try:
        if len(frames) > 1:
            raise InputError(f"{log_.where}: topic {cfg.imu} changes frame ({', '.join(sorted(frames))})")
        R = _T_vehicle(frames.pop(), vehicle, graph, cfg, cfg.imu, log_.where)[:3, :3]
    except InputError as exc:
        log.warning("%s; the run is read without IMU", exc)
        return None
    vals = np.asarray(v, dtype=np.float64)[keep]
    vals = np.concatenate([vals[:, :3] @ R.T, vals[:, 3:] @ R.T], axis=1)
    return TimeSeries(t_arr[keep], vals, ("wx", "wy", "wz", "ax", "ay", "az"), "rad/s, m/s^2")


def _corner_values(msg) -> tuple[float, float, float, float] | None:
    """FL FR RL RR of a racepak message, or None when it has no four numeric fields."""
    names = ("front_left", "front_right", "rear_left", "rear_right")
    if all(hasattr(msg, n) for n in names):
        return tuple(float(getattr(msg, n)) for n in names)
    numeric = [v for k, v in vars(msg).items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return tuple(float(v) for v in numeric[:4]) if len(numeric) >= 4 else None


def _corners(log_: _Log, topic: str, scale: float, unit: str) -> TimeSeries | None:
    """A racepak four-corner series (shock travel, wheel rpm) times ``scale``."""
    t, v = [], []
    for t_ns, m in log_.messages(topic):  # no header: receive time
        values = _corner_values(m)
        if values is None:
            log.warning("%s: topic %s: %s has no four numeric fields; left out", log_.where, topic, type(m).__name__)
            return None
        t.append(1e-9 * t_ns)
        v.append(values)
    if not t:
        return None
    t_arr = np.asarray(t, dtype=np.float64)
    keep = _keep_increasing(t_arr, f"{log_.where}: topic {topic} receive times")
    return TimeSeries(t_arr[keep], np.asarray(v)[keep] * scale, ("FL", "FR", "RL", "RR"), unit)


def open_run(path: str | Path, config: RosbagConfig | None = None, **options) -> Run:
    """Open a ROS log as a :class:`Run` (options: fields of :class:`RosbagConfig`)."""
    from dbff.config import from_dict

    path = Path(path)
    cfg = config if config is not None else from_dict(RosbagConfig, options, "rosbag")
    log_ = _Log(bag_paths(path))
    topics = sorted({c.topic for c in log_.reader().connections})
    present = ", ".join(topics) or "none"
    if not cfg.odometry or cfg.odometry not in topics:
        raise InputError(f"{log_.where}: missing odometry topic {cfg.odometry!r} (required); topics present: {present}")
    poses, vehicle, dup_poses = _poses(log_, cfg)
    graph = _static_tree(log_, cfg.tf_static)

    wanted = {name: getattr(cfg, name) for name in CLOUD_STREAMS if getattr(cfg, name)}
    missing = [topic for topic in wanted.values() if topic not in topics]
    if len(missing) == len(wanted):
        raise InputError(f"{log_.where}: none of the cloud topics {', '.join(wanted.values()) or '(none configured)'} "
                         f"is in the log; topics present: {present}")
    if missing:
        log.info("%s: no messages on %s", log_.where, ", ".join(missing))
    streams, dropped = [], {}
    for name, topic in wanted.items():
        if topic in topics:
            stream, n_drop = _cloud_stream(log_, name, topic, vehicle, graph, cfg)
            streams.append(stream)
            dropped[name] = n_drop

    imu = _imu(log_, cfg, vehicle, graph) if cfg.imu in topics else None
    series = {"shock": None, "wheel_speed": None}
    wanted_series = {"shock": (cfg.shock, cfg.shock_scale_m, "m")}
    if cfg.wheel_radius_m is not None:
        wanted_series["wheel_speed"] = (cfg.wheel_rpm, 2.0 * np.pi * cfg.wheel_radius_m / 60.0, "m/s")
    for field_name, (topic, scale, unit) in wanted_series.items():
        if topic in topics:
            series[field_name] = _corners(log_, topic, scale, unit)
    meta = {
        "format": "rosbag",
        "bags": [str(p) for p in log_.paths],
        "vehicle_frame": vehicle,
        "missing_topics": missing,
        "dropped_repeated_frames": dropped,
        "frames_outside_poses": {s.name: uncovered_frames(poses, s.times) for s in streams},
        "duplicate_poses": dup_poses,
    }
    name = path.stem if path.is_file() else path.name
    return Run(name=name, poses=poses, streams=streams, imu=imu, shock=series["shock"],
               wheel_speed=series["wheel_speed"], meta=meta)
