"""Where ``dbff stream`` writes its ticks: a zarr sequence and (``ros`` extra) a ROS 2 bag.

Both are written under a temporary name beside their final one and renamed into place when the
stream ends, so a folder never holds a half-written sequence under the final name.

**zarr** (``stream.zarr``), one chunk per tick, in the map convention of :mod:`dbff.grid`
(rows lateral from the far left, columns forward):

* ``rgb_u8`` ``(T, 3, H, W)`` uint8 and ``height_m`` ``(T, H, W)`` float32: the completed map;
* ``input_mask_stereo`` / ``input_mask_lidar`` ``(T, H, W)`` bool: what the input map observed;
* ``uncertainty`` ``(T, 4, H, W)`` float32 (r, g, b in [0, 1] units, height in m) when the
  model predicts one;
* ``stamp_s`` ``(T,)`` float64 (source time) and ``pose`` ``(T, 7)`` float64 (x, y, z, qx, qy,
  qz, qw of the estimated ``T_world_vehicle``).

**ROS 2 bag** (``stream_bag/``, mcap), stamps from the source: ``/dbff/rgb``
(``sensor_msgs/msg/Image``, ``rgb8``), ``/dbff/height`` and ``/dbff/uncertainty/height``
(``32FC1``, metres), and ``/dbff/odom`` (``nav_msgs/msg/Odometry``). Images have the map's
rows and columns (row 0 = far left, column 0 = at the vehicle) in frame ``dbff_bev``; the odometry
is ``odom`` -> ``base_link``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from dbff.errors import InputError

ROS_HINT = "pip install 'dbff[ros]'"
BEV_FRAME = "dbff_bev"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
TOPICS = {"rgb": "/dbff/rgb", "height": "/dbff/height", "uncertainty": "/dbff/uncertainty/height", "odom": "/dbff/odom"}


def _replace_dir(tmp: Path, final: Path) -> None:
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def _fresh(path: Path) -> Path:
    """The temporary path for ``path`` (emptied)."""
    tmp = path.with_name(f".{path.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    return tmp


class ZarrSequence:
    """The zarr sequence of a stream of ``n`` ticks on an ``(H, W)`` grid (module docstring)."""

    def __init__(self, path: str | Path, n: int, shape: tuple[int, int], uncertainty: bool, attrs: dict[str, Any]) -> None:
        import zarr

        self.path = Path(path)
        self.tmp = _fresh(self.path)
        H, W = shape
        self.root = zarr.open_group(str(self.tmp), mode="w", zarr_format=3)
        self.root.attrs.update({"format": "dbff-stream", "version": 1, **attrs})
        spec = {"rgb_u8": ((3, H, W), np.uint8), "height_m": ((H, W), np.float32),
                "input_mask_stereo": ((H, W), np.bool_), "input_mask_lidar": ((H, W), np.bool_),
                "stamp_s": ((), np.float64), "pose": ((7,), np.float64)}
        if uncertainty:
            spec["uncertainty"] = ((4, H, W), np.float32)
        self.arrays = {k: self.root.create_array(k, shape=(n, *s), chunks=(1, *s), dtype=d) for k, (s, d) in spec.items()}
        self.written = 0

    def write(self, tick: int, stamp_s: float, pose: np.ndarray, out: dict[str, np.ndarray], inp: dict[str, np.ndarray]) -> None:
        a = self.arrays
        a["rgb_u8"][tick] = out["rgb_u8"]
        a["height_m"][tick] = out["height_m"]
        if "uncertainty" in a:
            a["uncertainty"][tick] = out["uncertainty"]
        a["input_mask_stereo"][tick] = inp["mask_stereo"]
        a["input_mask_lidar"][tick] = inp["mask_lidar"]
        a["stamp_s"][tick] = stamp_s
        a["pose"][tick] = pose
        self.written = max(self.written, tick + 1)

    def close(self) -> Path:
        self.root.attrs["ticks_written"] = self.written
        _replace_dir(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def require_rosbags() -> Any:
    try:
        import rosbags.rosbag2  # noqa: F401
        import rosbags.typesys
    except ImportError as exc:
        raise InputError(f"writing a ROS 2 bag needs rosbags: {ROS_HINT}") from exc
    return rosbags.typesys


class RosBagSequence:
    """The ROS 2 bag (mcap) of a stream (module docstring)."""

    def __init__(self, path: str | Path, uncertainty: bool) -> None:
        typesys = require_rosbags()
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.tmp = _fresh(self.path)
        self.ts = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
        self.writer = Writer(self.tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        image, odom = "sensor_msgs/msg/Image", "nav_msgs/msg/Odometry"
        kinds = {"rgb": image, "height": image, "odom": odom, **({"uncertainty": image} if uncertainty else {})}
        self.conns = {k: self.writer.add_connection(TOPICS[k], t, typestore=self.ts) for k, t in kinds.items()}

    def _header(self, stamp_ns: int, frame: str) -> Any:
        T = self.ts.types
        stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def _image(self, stamp_ns: int, data: np.ndarray, encoding: str) -> Any:
        H, W = data.shape[:2]
        flat = np.ascontiguousarray(data).view(np.uint8).reshape(-1)
        return self.ts.types["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns, BEV_FRAME), height=H, width=W, encoding=encoding, is_bigendian=0,
            step=flat.size // H, data=flat)

    def _odom(self, stamp_ns: int, pose: np.ndarray) -> Any:
        T = self.ts.types
        p = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=pose[2]),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=pose[3], y=pose[4], z=pose[5], w=pose[6]))
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                           covariance=np.zeros(36))
        return T["nav_msgs/msg/Odometry"](header=self._header(stamp_ns, ODOM_FRAME), child_frame_id=BASE_FRAME,
                                          pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
                                          twist=twist)

    def write(self, tick: int, stamp_s: float, pose: np.ndarray, out: dict[str, np.ndarray], inp: dict[str, np.ndarray]) -> None:
        ns = int(round(stamp_s * 1e9))
        msgs = {"rgb": (self._image(ns, np.moveaxis(out["rgb_u8"], 0, -1), "rgb8"), "sensor_msgs/msg/Image"),
                "height": (self._image(ns, out["height_m"].astype("<f4"), "32FC1"), "sensor_msgs/msg/Image"),
                "odom": (self._odom(ns, pose), "nav_msgs/msg/Odometry")}
        if "uncertainty" in self.conns:
            msgs["uncertainty"] = (self._image(ns, out["uncertainty"][3].astype("<f4"), "32FC1"), "sensor_msgs/msg/Image")
        for k, (msg, kind) in msgs.items():
            self.writer.write(self.conns[k], ns, self.ts.serialize_cdr(msg, kind))

    def close(self) -> Path:
        self.writer.close()
        _replace_dir(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self.writer.close()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
