"""KITTI odometry layout: one sequence folder (``dataset/sequences/NN/``).

Layout read::

    sequences/NN/velodyne/000000.bin   float32 (P, 4) x y z reflectance, velodyne frame
    sequences/NN/image_2/000000.png    left colour camera (optional: without it no RGB stream)
    sequences/NN/calib.txt             "KEY: 12 numbers" rows; P0..P3 (3x4 projections of the
                                       rectified cam0 frame) and Tr (velodyne -> cam0), read by name
    sequences/NN/times.txt             one stamp (s) per frame
    poses/NN.txt                       12 numbers per frame: 3x4 row-major T_w0_cam0 (w0 = cam0 of
                                       frame 0 in KITTI's data); or poses.txt in the sequence folder

Frames (files sorted by name), ``times.txt`` rows and pose rows correspond one to one.

Frames dbff uses: the **vehicle** frame is the velodyne frame (x forward, y left, z up), so
``Run.poses`` are ``T_world_velo = R @ T_w0_cam0 @ Tr``, where ``R`` rotates KITTI's camera-axis
world (x right, y down, z forward) to z-up axes (x = cam z, y = -cam x, z = -cam y): the world is
then gravity-aligned as far as cam0 of frame 0 was level, which the yaw-only ego frame assumes.

Streams: ``velodyne`` (kind lidar, all points) and ``velodyne_rgb`` (kind stereo: the LiDAR points
coloured from ``image_2``, so camera + LiDAR logs still give RGB maps). A point ``p`` is projected
with ``[u v w] = P2 @ Tr @ p``; its pixel is ``(row, col) = (floor(v/w + 0.5), floor(u/w + 0.5))``
(integer pixel coordinates at pixel centres), the image size comes from the PNG. A per-pixel depth
test keeps only the points within ``depth_tolerance_m`` of the nearest point in their pixel, so a
point hidden behind a nearer one does not take its colour; points behind the camera, outside the
image or occluded stay out of the RGB stream. The coloured points are a subset of the LiDAR
stream's, so keep ``mapper.height_source`` at ``lidar`` (not ``all``, which would count them twice).
KITTI scans carry no per-point time: each is registered at its frame stamp.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbff.errors import InputError
from dbff.geometry import Trajectory, make_T
from dbff.sources._common import check_increasing, read_timestamps, uncovered_frames
from dbff.sources.base import PointFrame, Run, SensorStream

R_Z_UP_FROM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Rotation from camera axes (x right, y down, z forward) to vehicle axes (x fwd, y left, z up)."""


@dataclass(frozen=True)
class KittiConfig:
    """How a KITTI odometry sequence is read."""

    poses: str | None = None
    """Poses file; default ``<sequence>/../../poses/<NN>.txt``, else ``<sequence>/poses.txt``."""
    camera: str = "image_2"
    """Colour image folder ``image_N``, projected with calib key ``PN``; "" for no RGB stream."""
    depth_tolerance_m: float = 0.1
    """A point takes its pixel's colour when it lies within this depth (m) of the pixel's nearest point."""
    min_depth_m: float = 0.1
    """Points nearer the camera than this (m), or behind it, are not coloured."""
    max_gap_s: float = 0.5
    """Longest pose gap (s) interpolated across; frames inside longer gaps are skipped and counted."""


def guess(path: str | Path) -> bool:
    """True for a sequence folder with ``calib.txt``, ``times.txt`` and ``velodyne/``."""
    path = Path(path)
    return path.is_dir() and (path / "calib.txt").is_file() and (path / "times.txt").is_file() \
        and (path / "velodyne").is_dir()


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """``calib.txt`` as ``{key: (3, 4) float64}`` (rows ``KEY: 12 numbers``; others ignored)."""
    if not path.is_file():
        raise InputError(f"{path}: missing calibration file")
    out = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}:{lineno}: {key.strip()} is not a list of numbers") from None
        if vals.size == 12:
            out[key.strip()] = vals.reshape(3, 4)
    return out


def _calib_key(calib: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in calib:
        raise InputError(f"{path}: no {key!r} entry with 12 numbers (found: {', '.join(sorted(calib)) or 'none'})")
    return calib[key]


def read_poses(path: Path) -> np.ndarray:
    """``(N, 4, 4)`` from a KITTI poses file (12 numbers per row, 3x4 row-major)."""
    if not path.is_file():
        raise InputError(f"{path}: missing poses file")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a table of numbers ({exc})") from exc
    if rows.shape[1] != 12:
        raise InputError(f"{path}: expected 12 numbers per row (3x4 pose), got {rows.shape[1]}")
    T = np.zeros((rows.shape[0], 4, 4))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(~(err < 1e-3) | ~(np.linalg.det(R) > 0))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"{path}:{i + 1}: the 3x3 part of the pose is not a rotation (|R^T R - I| = {err[i]:.2g}, "
                         f"det {np.linalg.det(R[i]):.3g}); {bad.size} such rows")
    return T


def read_bin(path: Path) -> np.ndarray:
    """``(P, 3)`` float32 x y z from a KITTI ``.bin`` scan (float32 x y z reflectance)."""
    if not path.is_file():
        raise InputError(f"{path}: missing scan file")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise InputError(f"{path}: {raw.size * 4} bytes is not a whole number of 16-byte points (x y z reflectance)")
    return np.ascontiguousarray(raw.reshape(-1, 4)[:, :3])


def read_rgb_image(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB image (grey images are repeated to 3 channels, alpha dropped)."""
    from PIL import Image, UnidentifiedImageError  # Pillow comes with matplotlib

    if not path.is_file():
        raise InputError(f"{path}: missing image file")
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(f"{path}: not a readable image ({exc})") from exc


def colour_points(xyz_velo: np.ndarray, image: np.ndarray, P: np.ndarray, Tr: np.ndarray,
                  depth_tolerance_m: float, min_depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the points that see the camera (depth-tested per pixel) and their ``(K, 3)``
    uint8 colours. ``P``: 3x4 projection of the rectified cam0 frame, ``Tr``: 4x4 velo -> cam0."""
    H, W = image.shape[:2]
    M = P @ Tr  # 3x4: velodyne point -> homogeneous pixel
    uvw = xyz_velo.astype(np.float64) @ M[:, :3].T + M[:, 3]
    w = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = np.floor(uvw[:, 0] / w + 0.5)
        row = np.floor(uvw[:, 1] / w + 0.5)
    ok = np.isfinite(col) & np.isfinite(row) & (w > min_depth_m) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    idx = np.flatnonzero(ok)
    pix = row[idx].astype(np.int64) * W + col[idx].astype(np.int64)
    nearest = np.full(H * W, np.inf)
    np.minimum.at(nearest, pix, w[idx])
    visible = w[idx] <= nearest[pix] + depth_tolerance_m
    idx, pix = idx[visible], pix[visible]
    return idx, image.reshape(-1, image.shape[-1])[pix, :3]


class _Frames:
    """Loads one frame's scan (and its coloured subset) from the sequence folder."""

    def __init__(self, scans: list[Path], images: list[Path] | None, times: np.ndarray, P: np.ndarray | None,
                 Tr: np.ndarray, cfg: KittiConfig) -> None:
        self.scans, self.images, self.times, self.P, self.Tr, self.cfg = scans, images, times, P, Tr, cfg

    def lidar(self, i: int) -> PointFrame:
        return PointFrame(float(self.times[i]), read_bin(self.scans[i]))

    def coloured(self, i: int) -> PointFrame:
        xyz = read_bin(self.scans[i])
        idx, rgb = colour_points(xyz, read_rgb_image(self.images[i]), self.P, self.Tr,
                                 self.cfg.depth_tolerance_m, self.cfg.min_depth_m)
        return PointFrame(float(self.times[i]), xyz[idx], np.ascontiguousarray(rgb))


def _poses_path(seq: Path, cfg: KittiConfig) -> Path:
    if cfg.poses:
        return Path(cfg.poses)
    candidates = [seq.parent.parent / "poses" / f"{seq.name}.txt", seq / "poses.txt"]
    for c in candidates:
        if c.is_file():
            return c
    raise InputError(f"{seq}: no poses file (looked for {' and '.join(map(str, candidates))}); set kitti.poses")


def open_run(path: str | Path, config: KittiConfig | None = None, **options) -> Run:
    """Open a KITTI odometry sequence folder as a :class:`Run` (options: fields of :class:`KittiConfig`)."""
    from dbff.config import from_dict

    seq = Path(path)
    cfg = config if config is not None else from_dict(KittiConfig, options, "kitti")
    if (seq / "sequences").is_dir():
        raise InputError(f"{seq}: a KITTI dataset root; open one sequence folder, e.g. {seq / 'sequences' / '00'}")
    calib_path = seq / "calib.txt"
    calib = read_calib(calib_path)
    Tr = np.eye(4)
    Tr[:3, :] = _calib_key(calib, "Tr", calib_path)
    times = read_timestamps(seq / "times.txt")
    check_increasing(times, seq / "times.txt")
    if not (seq / "velodyne").is_dir():
        raise InputError(f"{seq / 'velodyne'}: missing scan folder")
    scans = sorted((seq / "velodyne").glob("*.bin"))
    if len(scans) != len(times):
        raise InputError(f"{seq / 'times.txt'}: {len(times)} stamps for {len(scans)} scans in {seq / 'velodyne'}")
    poses_path = _poses_path(seq, cfg)
    T_w0_cam0 = read_poses(poses_path)
    if T_w0_cam0.shape[0] != len(times):
        raise InputError(f"{poses_path}: {T_w0_cam0.shape[0]} poses for the {len(times)} stamps of {seq / 'times.txt'}")
    T_world_velo = make_T(R_Z_UP_FROM_CAM, np.zeros(3)) @ T_w0_cam0 @ Tr
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(T_world_velo[:, :3, :3]).as_quat()
    poses = Trajectory(times, T_world_velo[:, :3, 3], quat, max_gap_s=cfg.max_gap_s, name=str(poses_path))

    images, P = None, None
    if cfg.camera:
        cam_dir = seq / cfg.camera
        if not cam_dir.is_dir():
            raise InputError(f"{cam_dir}: missing image folder (set kitti.camera to \"\" to read the LiDAR alone)")
        images = sorted(cam_dir.glob("*.png"))
        if [p.stem for p in images] != [p.stem for p in scans]:
            raise InputError(f"{cam_dir}: image names do not match the scans in {seq / 'velodyne'} one to one")
        if not cfg.camera.startswith("image_"):
            raise InputError(f"kitti.camera: expected a folder named image_N, got {cfg.camera!r}")
        P = _calib_key(calib, "P" + cfg.camera.removeprefix("image_"), calib_path)
    frames = _Frames(scans, images, times, P, Tr, cfg)
    streams = [SensorStream("velodyne", "lidar", np.eye(4), times, frames.lidar)]
    if images is not None:
        streams.insert(0, SensorStream("velodyne_rgb", "stereo", np.eye(4), times.copy(), frames.coloured))
    meta = {"format": "kitti", "frames_outside_poses": {s.name: uncovered_frames(poses, s.times) for s in streams}}
    return Run(name=f"kitti_{seq.name}", poses=poses, streams=streams, meta=meta)
