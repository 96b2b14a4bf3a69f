"""Decoding ``sensor_msgs/PointCloud2`` messages into point frames: xyz, packed or separate colour, a
per-point time field in any of the common names and units (checked against the frame stamp)."""

from __future__ import annotations

import numpy as np

from dbff.errors import InputError
from dbff.sources._common import decode_packed_rgb
from dbff.sources.base import PointFrame

PC2_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatype -> numpy type (INT8 ... FLOAT64)."""
TIME_FIELDS = ("time", "t", "offset_time", "timestamp")
"""Per-point time fields looked for, in this order (their units: :mod:`dbff.sources.rosbag`)."""
MAX_POINT_DT_S = 10.0
"""Largest plausible per-point offset (s) from the header stamp (sweeps last ~0.1 s)."""


def header_stamp(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def frame_name(frame_id: str) -> str:
    """Frame ids compared without ROS1's optional leading slash."""
    return frame_id.lstrip("/")


def decode_pointcloud2(msg, point_time: bool = True, where: str = "") -> PointFrame:
    """A PointCloud2 message as a :class:`PointFrame` (sensor frame): see the module docstring."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise InputError(f"{where}: PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(fields)})")
    order = ">" if msg.is_bigendian else "<"
    rgb_name = next((n for n in ("rgb", "rgba") if n in fields), None)
    time_name = next((n for n in TIME_FIELDS if n in fields), None) if point_time else None
    wanted = [*"xyz", *([rgb_name] if rgb_name else []), *([time_name] if time_name else [])]
    rec = _records(msg, _point_dtype(fields, wanted, order, int(msg.point_step), where), where)
    xyz = np.stack([rec[c] for c in "xyz"], axis=1).astype(np.float32)
    rgb = None
    if rgb_name:
        col = np.ascontiguousarray(rec[rgb_name])
        # The colour's bits as a native uint32 (a float conversion could alter them).
        bits = col.view(order + "u4") if col.dtype.itemsize == 4 else col
        rgb = decode_packed_rgb(bits.astype(np.uint32))
    dt = _point_times(rec[time_name], time_name, header_stamp(msg.header), where) if time_name else None
    return PointFrame(header_stamp(msg.header), xyz, rgb, dt)


def _point_dtype(fields: dict, names: list[str], order: str, step: int, where: str) -> np.dtype:
    """A structured dtype reading ``names`` out of each ``step``-byte point."""
    formats, offsets = [], []
    for name in names:
        f = fields[name]
        if f.datatype not in PC2_DTYPES:
            raise InputError(f"{where}: PointCloud2 field {name!r} has unknown datatype {f.datatype}")
        formats.append((order + PC2_DTYPES[f.datatype], (f.count,)) if f.count > 1 else order + PC2_DTYPES[f.datatype])
        offsets.append(f.offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    except ValueError as exc:  # a field that overlaps the next point
        table = ", ".join(f"{n}@{o}" for n, o in zip(names, offsets))
        raise InputError(f"{where}: PointCloud2 fields ({table}) do not fit point_step {step} ({exc})") from exc


def _records(msg, dtype: np.dtype, where: str) -> np.ndarray:
    """The message's points as records of ``dtype`` (rows padded at their ends are unpadded)."""
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    data = np.asarray(msg.data, dtype=np.uint8)
    n = width * height
    row_step = int(msg.row_step) if height > 1 else width * step
    if n and (row_step < width * step or data.size < (height - 1) * row_step + width * step):
        raise InputError(f"{where}: PointCloud2 data has {data.size} bytes, too few for {height} x {width} "
                         f"points of {step} bytes (row_step {msg.row_step})")
    if n == 0:
        return np.zeros(0, dtype=dtype)
    if height == 1 or row_step == width * step:
        return data[: n * step].view(dtype)
    rows = np.lib.stride_tricks.as_strided(data, (height, width * step), (row_step, 1))
    return np.ascontiguousarray(rows).reshape(-1).view(dtype)


def _point_times(values: np.ndarray, name: str, stamp: float, where: str) -> np.ndarray:
    """Per-point offsets from the header stamp (s): float fields in s, integer fields in ns;
    ``timestamp`` is absolute. Offsets beyond :data:`MAX_POINT_DT_S` mean an unknown unit."""
    raw = np.asarray(values, dtype=np.float64)
    scale = 1.0 if values.dtype.kind == "f" else 1e-9
    dt = (raw * scale - stamp).astype(np.float32) if name == "timestamp" else (raw * scale).astype(np.float32)
    worst = float(np.nanmax(np.abs(dt))) if dt.size else 0.0
    if worst > MAX_POINT_DT_S:
        raise InputError(f"{where}: per-point time field {name!r} is up to {worst:.3g} s from the header "
                         "stamp; its unit is not understood (set rosbag.point_time: false to ignore it)")
    return dt
