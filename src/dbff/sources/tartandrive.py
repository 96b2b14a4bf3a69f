"""TartanDrive 2.0, processed "kitti" layout: one run folder (``kitti/all_topics/<run>/``).

Layout read (one folder per modality, per-frame files ``{idx:06d}.npy``, each folder with a
``timestamps.txt`` holding one stamp in seconds per row, in file order)::

    <run>/stereo_colored_point_cloud/  (P, 4) float32 x y z rgb, rgb packed (PCL 0x00RRGGBB bits)
    <run>/velodyne_0/ velodyne_1/ livox/  (P, 3) x y z
    <run>/super_odom/odometry.npy      (N, 13) x y z qx qy qz qw vx vy vz wx wy wz  (T_world_vehicle)
    <run>/multisense_imu/imu.npy       (N, 6) wx wy wz ax ay az        (optional -> Run.imu)
    <run>/shock_pos/shock.npy          (N, 4) FL FR RL RR               (optional -> Run.shock)
    <run>/wheel_rpm/encoder.npy        (N, 4) wheel rpm                 (optional -> Run.wheel_speed)

Required: the odometry folder and at least one cloud folder; a missing one is an error naming it.
Time series (odometry 100 Hz, IMU 400 Hz, shock 50 Hz) have their own ``timestamps.txt``.

The converter filled missing frames by repeating the last message, so a cloud file byte-identical
to the previous one, or a stamp equal to the previous one, is dropped (the first copy is kept) and
counted in ``run.meta["dropped_repeated_frames"]``; a stamp that goes backwards is an error naming
the file and row. Clouds carry no per-point time, so each is registered at its frame stamp.

Extrinsics come from :class:`TartanDriveConfig` (preset ``configs/tartandrive.yaml``). The stereo
cloud is in the left camera's *optical* frame (z forward, x right, y down). TartanDrive 2.0's published
"vehicle-to-camera" numbers p, q are taken as ``T_camera_vehicle`` (vehicle coordinates -> optical
coordinates): only in that direction does the rotation map vehicle +x (forward) to the optical +z
axis (pitched 13 deg down), vehicle +y to optical -x and vehicle +z to optical -y. The translation
is read in the same direction (an assumption: it puts the camera at about (-0.09, 0.17, -0.14) m in
the vehicle frame, i.e. near the odometry frame's origin on the sensor head). The LiDAR
defaults (identity: clouds already in the odometry's vehicle frame) and the IMU's (axes = vehicle
axes) are assumptions, not published values: override them for your platform.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbff.errors import InputError
from dbff.geometry import Trajectory
from dbff.sources._common import (
    Extrinsic,
    check_increasing,
    decode_packed_rgb,
    load_npy,
    read_timestamps,
    repeats_previous,
    uncovered_frames,
)
from dbff.sources.base import PointFrame, Run, SensorStream, TimeSeries

log = logging.getLogger(__name__)

CLOUD_FOLDERS: dict[str, tuple[str, str, int]] = {
    "stereo": ("stereo_colored_point_cloud", "stereo", 4),
    "velodyne_0": ("velodyne_0", "lidar", 3),
    "velodyne_1": ("velodyne_1", "lidar", 3),
    "livox": ("livox", "lidar", 3),
}
"""Stream name -> (folder, kind, columns per point)."""

CAMERA_T_CAMERA_VEHICLE = Extrinsic(
    xyz_m=(0.17265, -0.15227, 0.05708), quat_xyzw=(0.55940, -0.54718, 0.44603, 0.43442), inverse=True
)
"""MultiSense S21 left optical frame on the ATV (TartanDrive 2.0's calibration), given as T_camera_vehicle."""


@dataclass(frozen=True)
class TartanDriveConfig:
    """How a TartanDrive 2.0 processed run is read."""

    odometry: str = "super_odom"
    """Folder holding ``odometry.npy`` used as the run's (estimated) poses; ``gps_odom`` for NovAtel."""
    max_gap_s: float = 0.5
    """Longest pose gap (s) interpolated across; frames inside longer gaps are skipped and counted."""
    stereo: Extrinsic = CAMERA_T_CAMERA_VEHICLE
    """Mounting of the stereo cloud's frame (the left camera's optical frame)."""
    velodyne_0: Extrinsic = field(default_factory=Extrinsic)
    """Mountings of the LiDAR clouds' frames (identity: an assumption, see the module docstring)."""
    velodyne_1: Extrinsic = field(default_factory=Extrinsic)
    livox: Extrinsic = field(default_factory=Extrinsic)
    imu: Extrinsic = field(default_factory=Extrinsic)
    """Only its rotation is used: gyro and specific force are rotated into the vehicle frame."""
    shock_scale_m: float = 1.0
    """Multiplies ``shock.npy`` values to give metres (the dataset does not state the unit; the
    default keeps them as recorded)."""
    wheel_radius_m: float | None = None
    """Wheel radius (m) turning ``wheel_rpm`` into m/s; None leaves ``Run.wheel_speed`` empty."""


def guess(path: str | Path) -> bool:
    """True for a folder with an ``super_odom/`` (or ``gps_odom/``) folder and a cloud folder."""
    path = Path(path)
    if not path.is_dir() or (path / "run.json").exists():
        return False
    has_odom = (path / "super_odom").is_dir() or (path / "gps_odom").is_dir()
    return has_odom and any((path / folder).is_dir() for folder, _, _ in CLOUD_FOLDERS.values())


def _series_keep(t: np.ndarray, where: Path) -> np.ndarray:
    """Rows to keep: a stamp equal to its predecessor is a filled repeat; backwards is an error."""
    check_increasing(t, where, allow_equal=True)
    return np.concatenate([[True], np.diff(t) > 0])


def _rows(folder: Path, name: str, cols: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``(t, values, n_dropped)`` of a time-series folder (``name`` + ``timestamps.txt``), with
    repeated stamps dropped."""
    values = load_npy(folder / name, (cols,), dtype=np.float64)
    t = read_timestamps(folder / "timestamps.txt")
    if t.shape[0] != values.shape[0]:
        raise InputError(
            f"{folder / 'timestamps.txt'}: {t.shape[0]} timestamps for the {values.shape[0]} rows of {folder / name}"
        )
    keep = _series_keep(t, folder / "timestamps.txt")
    return t[keep], values[keep], int((~keep).sum())


class _CloudLoader:
    def __init__(self, files: list[Path], times: np.ndarray, cols: int) -> None:
        self.files, self.times, self.cols = files, times, cols

    def __call__(self, i: int) -> PointFrame:
        arr = load_npy(self.files[i], (self.cols,))
        xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
        rgb = decode_packed_rgb(np.asarray(arr[:, 3], dtype=np.float32)) if self.cols == 4 else None
        return PointFrame(float(self.times[i]), xyz, rgb)


def _stream(root: Path, name: str, cfg: TartanDriveConfig) -> tuple[SensorStream, int] | None:
    folder_name, kind, cols = CLOUD_FOLDERS[name]
    folder = root / folder_name
    if not folder.is_dir():
        return None
    files = sorted(folder.glob("*.npy"))
    t = read_timestamps(folder / "timestamps.txt")
    if t.shape[0] != len(files):
        raise InputError(
            f"{folder / 'timestamps.txt'}: {t.shape[0]} timestamps for {len(files)} .npy files in {folder}"
        )
    keep = _series_keep(t, folder / "timestamps.txt") & ~repeats_previous(files)
    kept_files = [f for f, k in zip(files, keep) if k]
    extrinsic: Extrinsic = getattr(cfg, name)
    stream = SensorStream(name, kind, extrinsic.T_vehicle_sensor(), t[keep], _CloudLoader(kept_files, t[keep], cols))
    return stream, int((~keep).sum())


def open_run(path: str | Path, config: TartanDriveConfig | None = None, **options) -> Run:
    """Open a TartanDrive 2.0 processed run folder as a :class:`Run` (options: fields of
    :class:`TartanDriveConfig`)."""
    from dbff.config import from_dict

    root = Path(path)
    cfg = config if config is not None else from_dict(TartanDriveConfig, options, "tartandrive")
    odom_dir = root / cfg.odometry
    if not odom_dir.is_dir():
        raise InputError(f"{odom_dir}: missing odometry folder of the TartanDrive run (required)")
    t, odom, dup_poses = _rows(odom_dir, "odometry.npy", 13)
    poses = Trajectory(t, odom[:, 0:3], odom[:, 3:7], max_gap_s=cfg.max_gap_s, name=str(odom_dir / "odometry.npy"))

    streams, dropped = [], {}
    for name in CLOUD_FOLDERS:
        got = _stream(root, name, cfg)
        if got is not None:
            streams.append(got[0])
            dropped[name] = got[1]
    if not streams:
        folders = ", ".join(f for f, _, _ in CLOUD_FOLDERS.values())
        raise InputError(f"{root}: no point-cloud folder (need at least one of {folders})")

    imu = shock = wheel = None
    if (root / "multisense_imu").is_dir():
        ti, v, _ = _rows(root / "multisense_imu", "imu.npy", 6)
        R = cfg.imu.T_vehicle_sensor()[:3, :3]
        v = np.concatenate([v[:, :3] @ R.T, v[:, 3:] @ R.T], axis=1)
        imu = TimeSeries(ti, v, ("wx", "wy", "wz", "ax", "ay", "az"), "rad/s, m/s^2")
    if (root / "shock_pos").is_dir():
        ts, v, _ = _rows(root / "shock_pos", "shock.npy", 4)
        shock = TimeSeries(ts, v * cfg.shock_scale_m, ("FL", "FR", "RL", "RR"), "m")
    if (root / "wheel_rpm").is_dir() and cfg.wheel_radius_m is not None:
        tw, v, _ = _rows(root / "wheel_rpm", "encoder.npy", 4)
        wheel = TimeSeries(tw, v * (2.0 * np.pi * cfg.wheel_radius_m / 60.0), ("FL", "FR", "RL", "RR"), "m/s")

    meta = {
        "format": "tartandrive",
        "dropped_repeated_frames": dropped,
        "frames_outside_poses": {s.name: uncovered_frames(poses, s.times) for s in streams},
        "duplicate_poses": dup_poses,
    }
    if any(dropped.values()):
        log.info("%s: dropped repeated frames %s", root, dropped)
    return Run(name=root.name, poses=poses, streams=streams, imu=imu, shock=shock, wheel_speed=wheel, meta=meta)


