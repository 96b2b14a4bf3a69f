"""Writers that export a Run to each log format's native conventions, for the round-trip tests.

Written independently of the readers (no reader code is reused): points in each sensor's own frame,
TartanDrive's packed-float rgb and repeated filler frames, KITTI's cam0 poses with Tr and a PNG
rendered by a per-pixel painter's algorithm, PLY and PCD in ascii and binary.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from _synthetic import colour, ground_points, to_sensor, trajectory
from dbff.geometry import Trajectory, invert_T, make_T
from dbff.sources.base import PointFrame, Run, SensorStream


def without_point_times(run: Run) -> Run:
    """The run with per-point times dropped (what formats without per-point time keep)."""

    def strip(loader):
        def load(i: int) -> PointFrame:
            f = loader(i)
            return PointFrame(f.t, f.xyz, f.rgb_u8, None)
        return load

    streams = [SensorStream(s.name, s.kind, s.T_vehicle_sensor, s.times, strip(s.loader)) for s in run.streams]
    return Run(run.name, run.poses, streams, meta=dict(run.meta))


def packed_rgb(rgb_u8: np.ndarray) -> np.ndarray:
    """PCL packing: float32 whose bits are 0x00RRGGBB."""
    rgb = rgb_u8.astype(np.uint32)
    return ((rgb[:, 0] << 16) + (rgb[:, 1] << 8) + rgb[:, 2]).astype("<u4").view("<f4")


def _stamps(path: Path, t: np.ndarray) -> None:
    path.write_text("".join(f"{float(v)!r}\n" for v in t))


def _in_frame(frame: PointFrame, T_vs_old: np.ndarray, T_vs_new: np.ndarray | None) -> np.ndarray:
    if T_vs_new is None:
        return frame.xyz
    T = invert_T(T_vs_new) @ T_vs_old
    return (frame.xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


# --------------------------------------------------------------------------------- TartanDrive


def write_tartandrive(run: Run, out: Path, folders: dict[str, str], frames: dict[str, np.ndarray] | None = None,
                      repeat_after: tuple[int, ...] = (), odom_hz_factor: int = 10) -> None:
    """TartanDrive 2.0 processed layout. ``folders``: stream name -> folder (stereo_colored_point_cloud,
    velodyne_0...). ``frames``: stream name -> T_vehicle_sensor to express its points in (default:
    the stream's own). ``repeat_after``: frame indices after which the converter "filled" a frame by
    repeating the file (byte-identical copy with the next clock stamp, halfway to the next frame).
    Odometry is written ``odom_hz_factor`` times denser than the run's poses (knots kept)."""
    frames = frames or {}
    for s in run.streams:
        d = out / folders[s.name]
        d.mkdir(parents=True)
        stamps, k = [], 0
        for i in range(len(s)):
            f = s.frame(i)
            xyz = _in_frame(f, s.T_vehicle_sensor, frames.get(s.name))
            arr = np.concatenate([xyz, packed_rgb(f.rgb_u8)[:, None]], axis=1) if s.kind == "stereo" else xyz
            np.save(d / f"{k:06d}.npy", arr.astype(np.float32))
            stamps.append(f.t)
            k += 1
            if i in repeat_after:
                np.save(d / f"{k:06d}.npy", arr.astype(np.float32))
                stamps.append(0.5 * (f.t + s.times[i + 1]))
                k += 1
        _stamps(d / "timestamps.txt", np.array(stamps))
    t = run.poses.t
    steps = np.arange(odom_hz_factor) / odom_hz_factor
    fine = np.append((t[:-1, None] + (t[1:] - t[:-1])[:, None] * steps).reshape(-1), t[-1])  # knots kept
    rot, xyz = run.poses.interpolate(fine)
    vel = np.gradient(xyz, fine, axis=0)
    odom = np.concatenate([xyz, rot.as_quat(), vel, np.zeros_like(vel)], axis=1)
    (out / "super_odom").mkdir()
    np.save(out / "super_odom" / "odometry.npy", odom)
    _stamps(out / "super_odom" / "timestamps.txt", fine)
    ti = np.arange(t[0], t[-1], 1 / 400)
    (out / "multisense_imu").mkdir()
    np.save(out / "multisense_imu" / "imu.npy", np.tile([0.0, 0.0, 0.1, 0.0, 0.0, 9.81], (len(ti), 1)))
    _stamps(out / "multisense_imu" / "timestamps.txt", ti)
    ts = np.arange(t[0], t[-1], 1 / 50)
    (out / "shock_pos").mkdir()
    np.save(out / "shock_pos" / "shock.npy", np.tile([1.0, 2.0, 3.0, 4.0], (len(ts), 1)))
    _stamps(out / "shock_pos" / "timestamps.txt", ts)


# --------------------------------------------------------------------------------------- KITTI

# KITTI-like calibration: velodyne -> cam0 is the axis swap (x fwd, y left, z up -> x right, y down,
# z fwd) plus a small rotation and an offset; P2 has its baseline term. Image 200 x 80 px with a
# short focal length so pixels are coarse and the depth test has work to do.
_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
TR = make_T(Rotation.from_euler("xyz", [0.01, -0.02, 0.015]).as_matrix() @ _AXES, np.array([-0.004, -0.076, -0.27]))
IMAGE_W, IMAGE_H = 200, 80
P2 = np.array([[90.0, 0.0, 101.3, 90.0 * 0.06], [0.0, 90.0, 35.7, 0.0], [0.0, 0.0, 1.0, 0.0027]])
P0 = np.array([[90.0, 0.0, 101.3, 0.0], [0.0, 90.0, 35.7, 0.0], [0.0, 0.0, 1.0, 0.0]])


def lidar_camera_run(duration_s: float = 4.0, n: int = 1500, seed: int = 0) -> Run:
    """A run whose vehicle frame is the LiDAR's (KITTI's convention), LiDAR points coloured with
    their true ground colour (what a camera would see), no per-point time."""
    traj = trajectory(duration_s, 2.0)
    times = traj.t  # KITTI has one pose per scan

    def load(i: int) -> PointFrame:
        rng = np.random.default_rng([seed, i])
        t = float(times[i])
        world = ground_points(rng, traj.ego_frame(t), n, 9.0, 4.5)
        return PointFrame(t, to_sensor(traj, np.eye(4), np.array([t]), world), colour(world[:, 0], world[:, 1]))

    return Run("lidar_camera", traj, [SensorStream("velodyne", "lidar", np.eye(4), times, load)])


def _render(xyz: np.ndarray, rgb: np.ndarray, depth_tolerance_m: float):
    """Painter's algorithm, one point at a time: the image (nearest point's colour per pixel,
    grey elsewhere) and, per point, the pixel it colours or -1."""
    image = np.full((IMAGE_H, IMAGE_W, 3), 128, np.uint8)
    nearest: dict[tuple[int, int], float] = {}
    pixel_of = []
    for p in xyz.astype(np.float64):
        c = TR @ np.append(p, 1.0)
        u, v, w = P2 @ c
        px = None
        if w > 0.1:
            col, row = int(np.floor(u / w + 0.5)), int(np.floor(v / w + 0.5))
            if 0 <= col < IMAGE_W and 0 <= row < IMAGE_H:
                px = (row, col)
                nearest[px] = min(nearest.get(px, np.inf), w)
        pixel_of.append((px, w))
    order = sorted(range(len(xyz)), key=lambda j: -pixel_of[j][1])
    for j in order:  # far to near: the nearest point paints last
        if pixel_of[j][0] is not None:
            image[pixel_of[j][0]] = rgb[j]
    seen = [j for j, (px, w) in enumerate(pixel_of) if px is not None and w <= nearest[px] + depth_tolerance_m]
    return image, np.array(seen, dtype=np.int64), [pixel_of[j][0] for j in seen]


def write_kitti(run: Run, root: Path, seq: str = "00", depth_tolerance_m: float = 0.1) -> Run:
    """KITTI odometry layout under ``root/sequences/<seq>`` and ``root/poses/<seq>.txt``; returns
    the reference Run a correct reader must reproduce (coloured stream = points that win the
    per-pixel depth test, with their pixel's colour)."""
    from PIL import Image

    d = root / "sequences" / seq
    (d / "velodyne").mkdir(parents=True)
    (d / "image_2").mkdir()
    (root / "poses").mkdir()
    s = run.streams[0]
    coloured = []
    for i in range(len(s)):
        f = s.frame(i)
        scan = np.concatenate([f.xyz, np.full((len(f), 1), 0.5, np.float32)], axis=1).astype("<f4")
        scan.tofile(d / "velodyne" / f"{i:06d}.bin")
        image, seen, pixels = _render(f.xyz, f.rgb_u8, depth_tolerance_m)
        Image.fromarray(image).save(d / "image_2" / f"{i:06d}.png")
        rgb = np.array([image[px] for px in pixels], np.uint8).reshape(-1, 3)
        coloured.append(PointFrame(f.t, f.xyz[seen], rgb))
    _stamps(d / "times.txt", s.times)
    lines = [f"P{k}: " + " ".join(f"{float(v)!r}" for v in P.reshape(-1)) for k, P in enumerate([P0, P0, P2, P2])]
    lines.append("Tr: " + " ".join(f"{float(v)!r}" for v in TR[:3].reshape(-1)))
    (d / "calib.txt").write_text("\n".join(lines) + "\n")
    # KITTI's world is camera-axis (y down); here it is the run's world seen in camera axes.
    T_w0_world = make_T(_AXES, np.zeros(3))
    T = T_w0_world @ run.poses.T_world_vehicle(s.times) @ invert_T(TR)
    (root / "poses" / f"{seq}.txt").write_text(
        "".join(" ".join(f"{float(v)!r}" for v in Ti[:3].reshape(-1)) + "\n" for Ti in T)
    )
    def plain_frame(i: int) -> PointFrame:
        f = s.frame(i)
        return PointFrame(f.t, f.xyz)

    plain = SensorStream("velodyne", "lidar", np.eye(4), s.times, plain_frame)
    rgb_stream = SensorStream("velodyne_rgb", "stereo", np.eye(4), s.times.copy(), lambda i: coloured[i])
    return Run("reference", run.poses, [rgb_stream, plain])


# ------------------------------------------------------------------------------- plain folder

_PLY_TYPE = {np.dtype("float32"): "float", np.dtype("uint8"): "uchar"}


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None, fmt: str, time: np.ndarray | None = None) -> None:
    """PLY with vertex x y z (+ red green blue, + float time); fmt ascii | binary_little_endian |
    binary_big_endian."""
    cols = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if time is not None:
        cols.append(("time", time.astype(np.float32)))
    if rgb is not None:
        cols += [("red", rgb[:, 0]), ("green", rgb[:, 1]), ("blue", rgb[:, 2])]
    head = ["ply", f"format {fmt} 1.0", "comment written by dbff tests", f"element vertex {len(xyz)}"]
    head += [f"property {_PLY_TYPE[c.dtype]} {n}" for n, c in cols]
    head += ["element face 0", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        if fmt == "ascii":
            for j in range(len(xyz)):
                fh.write((" ".join(repr(c[j].item()) if c.dtype.kind == "f" else str(c[j]) for _, c in cols) + "\n").encode())
        else:
            e = "<" if fmt == "binary_little_endian" else ">"
            rec = np.zeros(len(xyz), dtype=[(n, e + c.dtype.str[1:]) for n, c in cols])
            for n, c in cols:
                rec[n] = c
            fh.write(rec.tobytes())


def write_pcd(path: Path, xyz: np.ndarray, rgb: np.ndarray | None, data: str, time: np.ndarray | None = None) -> None:
    """PCD v0.7 with x y z (+ packed float rgb, + float time); data ascii | binary."""
    fields = ["x", "y", "z"] + (["rgb"] if rgb is not None else []) + (["time"] if time is not None else [])
    n = len(xyz)
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(fields),
            "SIZE " + " ".join("4" for _ in fields), "TYPE " + " ".join("F" for _ in fields),
            "COUNT " + " ".join("1" for _ in fields), f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
            f"POINTS {n}", f"DATA {data}"]
    table = xyz.astype("<f4")
    if rgb is not None:
        table = np.concatenate([table, packed_rgb(rgb)[:, None]], axis=1)
    if time is not None:
        table = np.concatenate([table, time.astype("<f4")[:, None]], axis=1)
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        if data == "ascii":
            for row in table:
                fh.write((" ".join(repr(float(v)) for v in row) + "\n").encode())
        else:
            fh.write(np.ascontiguousarray(table).tobytes())


def write_folder(run: Run, out: Path, fmt: str, naming: str = "timestamps", poses: str = "poses.txt",
                 point_time: bool = False) -> None:
    """Plain folder layout: ``poses.txt``/``poses.csv``, ``clouds/<stream>/`` with one file per frame
    in ``fmt`` (npy | ply_ascii | ply_binary | ply_binary_big | pcd_ascii | pcd_binary), frame stamps
    in ``timestamps.txt`` (naming="timestamps"), in the file names as seconds ("seconds") or as
    integer nanoseconds ("nanos"); ``folder.yaml`` with each stream's extrinsic. ``point_time``:
    .ply/.pcd frames with per-point times get a "time" field (named in ``folder.yaml``)."""
    out.mkdir(parents=True)
    sep = "," if poses.endswith(".csv") else " "
    rows = run.poses.to_array()
    text = ("t,x,y,z,qx,qy,qz,qw\n" if sep == "," else "# t x y z qx qy qz qw\n")
    text += "".join(sep.join(f"{float(v)!r}" for v in r) + "\n" for r in rows)
    (out / poses).write_text(text)
    yaml_lines = ["extrinsics:"]
    for s in run.streams:
        d = out / "clouds" / s.name
        d.mkdir(parents=True)
        q = Rotation.from_matrix(s.T_vehicle_sensor[:3, :3]).as_quat()
        yaml_lines += [f"  {s.name}:", f"    xyz_m: [{', '.join(repr(float(v)) for v in s.T_vehicle_sensor[:3, 3])}]",
                       f"    quat_xyzw: [{', '.join(repr(float(v)) for v in q)}]"]
        for i in range(len(s)):
            f = s.frame(i)
            if naming == "timestamps":
                stem = f"{i:06d}"
            elif naming == "seconds":
                stem = repr(float(f.t))
            else:
                stem = str(int(round(f.t * 1e9)))
            if fmt == "npy":
                arr = f.xyz if f.rgb_u8 is None else np.concatenate([f.xyz, f.rgb_u8.astype(np.float32)], axis=1)
                np.save(d / f"{stem}.npy", arr)
            elif fmt.startswith("ply"):
                kind = {"ply_ascii": "ascii", "ply_binary": "binary_little_endian", "ply_binary_big": "binary_big_endian"}[fmt]
                write_ply(d / f"{stem}.ply", f.xyz, f.rgb_u8, kind, f.dt_s if point_time else None)
            else:
                write_pcd(d / f"{stem}.pcd", f.xyz, f.rgb_u8, fmt.split("_")[1], f.dt_s if point_time else None)
        if naming == "timestamps":
            _stamps(d / "timestamps.txt", s.times)
    if point_time:
        yaml_lines += ["point_time_field:"] + [f"  {s.name}: time" for s in run.streams if s.frame(0).dt_s is not None]
    (out / "folder.yaml").write_text("\n".join(yaml_lines) + "\n")


def shifted_run(run: Run, dt_s: float) -> Run:
    """The run with every time shifted by ``dt_s`` (poses and frames), e.g. to epoch-like stamps."""
    def shift(loader):
        def load(i: int) -> PointFrame:
            f = loader(i)
            return PointFrame(f.t + dt_s, f.xyz, f.rgb_u8, f.dt_s)
        return load

    poses = Trajectory(run.poses.t + dt_s, run.poses.xyz, run.poses.quat_xyzw, max_gap_s=run.poses.max_gap_s)
    streams = [SensorStream(s.name, s.kind, s.T_vehicle_sensor, s.times + dt_s, shift(s.loader)) for s in run.streams]
    return Run(run.name, poses, streams)
