"""Plain folder: a poses file plus one point cloud per frame, for logs from any pipeline.

Layout::

    <run>/poses.txt  or  poses.csv     rows "t x y z qx qy qz qw" (s, m, quaternion), T_world_vehicle;
                                       separated by white space, commas or semicolons; '#' comments;
                                       one header row allowed, which may name the columns in another
                                       order (e.g. "t,x,y,z,qw,qx,qy,qz")
    <run>/clouds/<frame>.npy|.ply|.pcd one stream named "clouds", or
    <run>/clouds/<stream>/<frame>.*    one stream per subfolder (e.g. stereo/, lidar/)
    <cloud folder>/timestamps.txt      optional: one stamp (s) per file, files in name order; without
                                       it each file name is its stamp: seconds with a decimal point
                                       (1623456789.100000.pcd) or integer nanoseconds
                                       (1623456789100000000.pcd)
    <run>/folder.yaml                  optional: fields of FolderConfig (extrinsics, kinds, max_gap_s,
                                       point_time_field, point_time_scale_s)

Cloud files: ``.npy`` with 3 columns (x y z), 4 (x y z + packed-float rgb, PCL 0x00RRGGBB bits) or
6 (x y z r g b, 0-255); ``.ply`` (ascii, binary little/big endian) with vertex properties x y z and
optional red green blue (or r g b) uchar; ``.pcd`` (ascii or binary; not binary_compressed) with
fields x y z and optional rgb / rgba (packed) or r g b, and optionally a per-point time field named
in ``point_time_field``. Points are in the stream's sensor frame:
the vehicle frame unless ``extrinsics`` says otherwise. A stream is of kind "stereo" (feeds RGB
layers) when ``kinds`` says so, or when its folder name starts with "stereo", or for the flat
"clouds" stream when its first cloud has colours; otherwise "lidar". Without a per-point time field
each cloud is registered at its frame stamp.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbff.errors import InputError
from dbff.geometry import Trajectory
from dbff.sources._common import Extrinsic, check_increasing, decode_packed_rgb, load_npy, read_timestamps, uncovered_frames
from dbff.sources.base import PointFrame, Run, SensorStream

CLOUD_SUFFIXES = (".npy", ".ply", ".pcd")
CONFIG_FILE = "folder.yaml"


@dataclass(frozen=True)
class FolderConfig:
    """How a plain folder run is read (also from ``<run>/folder.yaml``; options override it)."""

    extrinsics: dict[str, Extrinsic] = field(default_factory=dict)
    """Stream name -> sensor mounting (T_vehicle_sensor); streams not listed are in the vehicle frame."""
    kinds: dict[str, str] = field(default_factory=dict)
    """Stream name -> "stereo" or "lidar", overriding the folder-name rule."""
    max_gap_s: float = 0.5
    """Longest pose gap (s) interpolated across; frames inside longer gaps are skipped and counted."""
    point_time_field: dict[str, str] = field(default_factory=dict)
    """Stream name -> PLY/PCD field holding each point's time offset from the frame stamp (e.g.
    ``time`` from Velodyne drivers, ``t`` from Ouster's): the sweep is then registered per point."""
    point_time_scale_s: float = 1.0
    """Seconds per unit of the per-point time field (1e-9 for nanoseconds)."""


def guess(path: str | Path) -> bool:
    """True for a folder with ``poses.txt`` or ``poses.csv`` and a ``clouds/`` folder."""
    path = Path(path)
    return path.is_dir() and (path / "clouds").is_dir() and \
        ((path / "poses.txt").is_file() or (path / "poses.csv").is_file())


# --- cloud files ------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


Cloud = tuple[np.ndarray, "np.ndarray | None", "np.ndarray | None"]
"""``(xyz (P, 3) float32, rgb (P, 3) uint8 or None, dt_s (P,) float32 or None)``."""


def _fields_to_cloud(get, names: set[str], path: Path, time_field: str | None, time_scale_s: float) -> Cloud:
    """The cloud from named columns, ``get(name) -> (P,) array``."""
    if not {"x", "y", "z"} <= names:
        raise InputError(f"{path}: needs x, y and z fields, found {sorted(names)}")
    xyz = np.stack([np.asarray(get(a), dtype=np.float32) for a in "xyz"], axis=1)
    dt = None
    if time_field is not None:
        if time_field not in names:
            raise InputError(f"{path}: no per-point time field {time_field!r} (fields: {sorted(names)})")
        dt = (np.asarray(get(time_field), dtype=np.float64) * time_scale_s).astype(np.float32)
    rgb = None
    for r, g, b in (("red", "green", "blue"), ("r", "g", "b")):
        if {r, g, b} <= names:
            rgb = np.clip(np.stack([np.asarray(get(c)) for c in (r, g, b)], axis=1), 0, 255).astype(np.uint8)
            break
    else:
        for packed in ("rgb", "rgba"):
            if packed in names:
                rgb = decode_packed_rgb(np.asarray(get(packed)))
                break
    return xyz, rgb, dt


def read_ply(path: Path, time_field: str | None = None, time_scale_s: float = 1.0) -> Cloud:
    """The cloud of a PLY file's vertices (ascii or binary)."""
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    body = end + len(b"end_header")
    body += 2 if data[body:body + 2] == b"\r\n" else 1
    fmt, elements = None, []  # [(name, count, [(prop, dtype)])]
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{path}: property before any element in the header")
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            elif words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(f"{path}: unknown PLY property type {words[1]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{path}: no 'vertex' element")
    vi = names.index("vertex")
    if any(dt is None for e in elements[:vi + 1] for _, dt in e[2]):
        raise InputError(f"{path}: list properties in or before the vertex element are not supported")
    _, count, props = elements[vi]
    if fmt == "ascii":
        skip = sum(e[1] for e in elements[:vi])
        lines = data[body:].decode("ascii", "replace").splitlines()[skip:skip + count]
        if len(lines) < count:
            raise InputError(f"{path}: header says {count} vertices, file has {len(lines)} rows")
        try:
            table = np.array([[float(v) for v in ln.split()[:len(props)]] for ln in lines], dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{path}: unreadable vertex row ({exc})") from exc
        table = table.reshape(count, len(props))
        cols = {p: table[:, j] for j, (p, _) in enumerate(props)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        offset = body
        for _, n, ps in elements[:vi]:
            offset += n * np.dtype([(p, order + dt) for p, dt in ps]).itemsize
        dtype = np.dtype([(p, order + dt) for p, dt in props])
        if len(data) < offset + count * dtype.itemsize:
            raise InputError(f"{path}: truncated: {count} vertices need {count * dtype.itemsize} bytes")
        rec = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        cols = {p: rec[p] for p, _ in props}
    return _fields_to_cloud(cols.__getitem__, set(cols), path, time_field, time_scale_s)


def read_pcd(path: Path, time_field: str | None = None, time_scale_s: float = 1.0) -> Cloud:
    """The cloud of a PCD file (ascii or binary)."""
    data = path.read_bytes()
    header, pos = {}, 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise InputError(f"{path}: not a PCD file (no DATA line in the header)")
        line = data[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, ValueError, IndexError) as exc:
        raise InputError(f"{path}: bad PCD header ({exc})") from exc
    fields = [f if f != "_" else f"_pad{j}" for j, f in enumerate(fields)]  # PCL names padding "_"
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise InputError(f"{path}: FIELDS, SIZE, TYPE and COUNT have different lengths")
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        table = np.zeros((0, sum(counts)))
        if n > 0:
            try:
                table = np.loadtxt(data[pos:].decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
            except ValueError as exc:
                raise InputError(f"{path}: unreadable ascii point row ({exc})") from exc
        if table.shape != (n, sum(counts)):
            raise InputError(f"{path}: expected {n} rows of {sum(counts)} values, got {table.shape}")
        starts = np.concatenate([[0], np.cumsum(counts)])
        cols = {f: table[:, starts[j]] for j, f in enumerate(fields)}
        for j, f in enumerate(fields):
            if f in ("rgb", "rgba"):
                # ascii packed colours are the float (or uint) whose bits hold the bytes
                cols[f] = cols[f].astype(np.float32) if types[j] == "F" else cols[f].astype(np.uint32)
    elif kind == "binary":
        try:
            dtype = np.dtype([(f, f"<{t.lower()}{s}", (c,) if c > 1 else ())
                              for f, s, t, c in zip(fields, sizes, types, counts)])
        except TypeError as exc:
            raise InputError(f"{path}: unsupported field type/size ({exc})") from exc
        if len(data) < pos + n * dtype.itemsize:
            raise InputError(f"{path}: truncated: {n} points need {n * dtype.itemsize} bytes after the header")
        rec = np.frombuffer(data, dtype=dtype, count=n, offset=pos)
        cols = {f: (rec[f] if rec[f].ndim == 1 else rec[f][:, 0]) for f in fields}
    else:
        raise InputError(f"{path}: PCD DATA {kind!r} is not supported (use ascii or binary)")
    return _fields_to_cloud(cols.__getitem__, set(cols), path, time_field, time_scale_s)


def read_cloud(path: Path, time_field: str | None = None, time_scale_s: float = 1.0) -> Cloud:
    """One cloud file; ``time_field`` names a per-point time column (.ply/.pcd only), offsets from
    the frame stamp in units of ``time_scale_s`` seconds."""
    if not path.is_file():
        raise InputError(f"{path}: missing cloud file")
    if path.suffix == ".ply":
        return read_ply(path, time_field, time_scale_s)
    if path.suffix == ".pcd":
        return read_pcd(path, time_field, time_scale_s)
    if time_field is not None:
        raise InputError(f"{path}: .npy clouds have no named fields, so no per-point time {time_field!r}")
    arr = load_npy(path)
    if arr.size == 0:
        return np.zeros((0, 3), np.float32), None, None
    if arr.ndim != 2 or arr.shape[1] not in (3, 4, 6):
        raise InputError(f"{path}: expected a (P, 3), (P, 4) or (P, 6) array, got shape {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    if arr.shape[1] == 4:
        return xyz, decode_packed_rgb(np.asarray(arr[:, 3], dtype=np.float32)), None
    if arr.shape[1] == 6:
        return xyz, np.clip(np.nan_to_num(arr[:, 3:]), 0, 255).astype(np.uint8), None
    return xyz, None, None


# --- folder -----------------------------------------------------------------------------------

_SECONDS = re.compile(r"^\d+\.\d+$")
_NANOS = re.compile(r"^\d{16,}$")


def _stamp_from_name(path: Path) -> float:
    stem = path.stem
    if _SECONDS.match(stem):
        return float(stem)
    if _NANOS.match(stem):
        return int(stem) * 1e-9
    raise InputError(
        f"{path}: cannot read a timestamp from the file name (expected seconds with a decimal point or "
        f"integer nanoseconds); add {path.parent / 'timestamps.txt'} with one stamp per file"
    )


_POSE_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
_COLUMN_ALIASES = {"time": "t", "timestamp": "t", "stamp": "t", "time_s": "t", "t_s": "t"}


def read_poses_file(path: Path, max_gap_s: float) -> Trajectory:
    """A trajectory from a ``t x y z qx qy qz qw`` table, separated by commas, semicolons or white
    space. A header row naming the columns (``t,x,y,z,qw,qx,qy,qz``, any order) sets their order;
    without one it is ``t x y z qx qy qz qw``. Quaternions must be unit length, and a vehicle
    upside down (its z axis pointing down: typically quaternions in w x y z order read as x y z w)
    is refused."""
    rows: list[list[float]] = []
    linenos: list[int] = []
    order = list(range(8))
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            if not rows and line.strip().startswith("#"):
                order = _header_order(line.strip().lstrip("#"), order)
            continue
        parts = [p for p in re.split(r"[,;\s]+", text) if p]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            if not rows:
                order = _header_order(text, order)  # a header row
                continue
            raise InputError(f"{path}:{lineno}: not a row of numbers: {line.strip()!r}") from None
        if len(vals) != 8:
            raise InputError(f"{path}:{lineno}: expected 8 values (t x y z qx qy qz qw), got {len(vals)}")
        rows.append([vals[i] for i in order])
        linenos.append(lineno)
    if not rows:
        raise InputError(f"{path}: no poses (expected rows of 8 numbers: t x y z qx qy qz qw)")
    arr = np.array(rows)
    norm = np.linalg.norm(arr[:, 4:8], axis=1)
    bad = np.flatnonzero(~(np.abs(norm - 1.0) < 1e-2))
    if bad.size:
        raise InputError(f"{path}:{linenos[bad[0]]}: quaternion has norm {norm[bad[0]]:.4g}, expected 1 "
                         f"({bad.size} such rows)")
    qx, qy, qz, qw = (arr[:, 4 + i] / norm for i in range(4))
    up_z = 1.0 - 2.0 * (qx * qx + qy * qy)  # world z of the vehicle's z axis
    if np.median(up_z) < 0:
        raise InputError(f"{path}: the vehicle is upside down in most poses (its z axis points down); the "
                         "quaternion columns are probably in w x y z order: this reader expects "
                         "t x y z qx qy qz qw, or a header row naming the columns (e.g. t,x,y,z,qw,qx,qy,qz)")
    return Trajectory.from_array(arr, max_gap_s=max_gap_s, name=str(path))


def _header_order(text: str, default: list[int]) -> list[int]:
    """Column order from a header naming all eight pose columns; ``default`` otherwise."""
    names = [_COLUMN_ALIASES.get(n.lower(), n.lower()) for n in re.split(r"[,;\s]+", text.strip()) if n]
    if sorted(names) != sorted(_POSE_COLUMNS):
        return default
    return [names.index(c) for c in _POSE_COLUMNS]


class _Loader:
    def __init__(self, files: list[Path], times: np.ndarray, time_field: str | None, time_scale_s: float) -> None:
        self.files, self.times, self.time_field, self.time_scale_s = files, times, time_field, time_scale_s

    def __call__(self, i: int) -> PointFrame:
        xyz, rgb, dt = read_cloud(self.files[i], self.time_field, self.time_scale_s)
        return PointFrame(float(self.times[i]), xyz, rgb, dt)


def _stream(folder: Path, name: str, cfg: FolderConfig) -> SensorStream:
    files = [p for p in folder.iterdir() if p.suffix in CLOUD_SUFFIXES and p.is_file()]
    if (folder / "timestamps.txt").is_file():
        files.sort(key=lambda p: p.name)
        times = read_timestamps(folder / "timestamps.txt")
        if len(times) != len(files):
            raise InputError(
                f"{folder / 'timestamps.txt'}: {len(times)} stamps for {len(files)} cloud files in {folder}"
            )
        check_increasing(times, folder / "timestamps.txt")
    else:
        stamped = sorted((_stamp_from_name(p), p.name, p) for p in sorted(files))
        files = [p for _, _, p in stamped]
        times = np.array([t for t, _, _ in stamped], dtype=np.float64)
        for i in np.flatnonzero(np.diff(times) <= 0):
            raise InputError(f"{folder}: files {files[i].name} and {files[i + 1].name} have the same timestamp")
    kind = cfg.kinds.get(name)
    if kind is None:
        if name == "clouds":
            kind = "stereo" if files and read_cloud(files[0])[1] is not None else "lidar"
        else:
            kind = "stereo" if name.startswith("stereo") else "lidar"
    if kind not in ("stereo", "lidar"):
        raise InputError(f"folder.kinds.{name}: {kind!r} is not 'stereo' or 'lidar'")
    extrinsic = cfg.extrinsics.get(name, Extrinsic())
    loader = _Loader(files, times, cfg.point_time_field.get(name), cfg.point_time_scale_s)
    return SensorStream(name, kind, extrinsic.T_vehicle_sensor(), times, loader)


def _config(root: Path, options: dict) -> FolderConfig:
    import yaml

    from dbff.config import from_dict

    data = {}
    if (root / CONFIG_FILE).is_file():
        try:
            data = yaml.safe_load((root / CONFIG_FILE).read_text()) or {}
        except yaml.YAMLError as exc:
            raise InputError(f"{root / CONFIG_FILE}: not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise InputError(f"{root / CONFIG_FILE}: expected a mapping")
    data.update(options)
    extr = data.pop("extrinsics", None) or {}
    if not isinstance(extr, dict):
        raise InputError("config folder.extrinsics: expected a mapping of stream name -> extrinsic")
    cfg = from_dict(FolderConfig, data, "folder")
    parsed = {k: v if isinstance(v, Extrinsic) else from_dict(Extrinsic, v, f"folder.extrinsics.{k}")
              for k, v in extr.items()}
    return dataclasses.replace(cfg, extrinsics=parsed)


def open_run(path: str | Path, config: FolderConfig | None = None, **options) -> Run:
    """Open a plain folder run as a :class:`Run` (options: fields of :class:`FolderConfig`)."""
    root = Path(path)
    cfg = config if config is not None else _config(root, options)
    poses_path = root / "poses.txt" if (root / "poses.txt").is_file() else root / "poses.csv"
    if not poses_path.is_file():
        raise InputError(f"{root}: missing poses.txt (or poses.csv)")
    poses = read_poses_file(poses_path, cfg.max_gap_s)
    clouds = root / "clouds"
    if not clouds.is_dir():
        raise InputError(f"{clouds}: missing cloud folder")
    subdirs = sorted(p for p in clouds.iterdir() if p.is_dir())
    streams = [_stream(d, d.name, cfg) for d in subdirs] if subdirs else [_stream(clouds, "clouds", cfg)]
    unknown = sorted((set(cfg.extrinsics) | set(cfg.kinds) | set(cfg.point_time_field)) - {s.name for s in streams})
    if unknown:
        raise InputError(f"{root}: config names stream {unknown[0]!r}, which has no folder (streams: "
                         f"{', '.join(s.name for s in streams)})")
    meta = {"format": "folder", "frames_outside_poses": {s.name: uncovered_frames(poses, s.times) for s in streams}}
    return Run(name=root.name, poses=poses, streams=streams, meta=meta)
