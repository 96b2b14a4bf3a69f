"""Opening a simulated run folder (written by :func:`dbff.sources.sim.simulate`) as a :class:`Run`.

Frames are read on demand, each its rows of the stream's ``.npy`` files (not memory-mapped, so
a long replay does not keep the run resident); the truth raster is read by window from its
zarr group when :meth:`SimTruth.sample_bev` is called. Every missing or malformed file is an
:class:`~dbff.errors.InputError` naming it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from dbff.errors import InputError
from dbff.geometry import EgoFrame, Trajectory
from dbff.grid import BevGrid
from dbff.sources._common import NpyRows, load_npy
from dbff.sources.base import PointFrame, Run, SensorStream, TimeSeries
from dbff.sources.sim.writer import FORMAT, VERSION

OUTSIDE_CLS = 255
"""Class id of BEV cells outside the simulated corridor (their height is NaN, colour black)."""


def guess(path: str | Path) -> bool:
    """True for a folder holding a ``run.json`` whose format is ``dbff-sim``."""
    meta = Path(path) / "run.json"
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def _load(path: Path, shape_tail: tuple[int, ...] | None = None, what: str = "") -> np.ndarray:
    """A run array read whole; errors name the file."""
    return load_npy(path, shape_tail, what=what or "of the simulated run")


def _series(root: Path, meta: dict, key: str) -> TimeSeries:
    info = meta["series"][key]
    cols = tuple(info["columns"])
    arr = _load(root / info["file"], shape_tail=(1 + len(cols),), what=key)
    return TimeSeries(t=arr[:, 0].copy(), values=arr[:, 1:].copy(), columns=cols, unit=info["unit"])


class _FrameLoader:
    """Loads frame ``i`` of a stream: its rows of the stream's arrays, read on demand
    (:class:`~dbff.sources._common.NpyRows`: a long replay does not keep the run resident)."""

    def __init__(self, folder: Path, times: np.ndarray, has_rgb: bool, has_dt: bool) -> None:
        self.times = times
        self.points = NpyRows(folder / "points.npy", (3,), what="of the simulated run")
        self.offsets = np.asarray(_load(folder / "offsets.npy"))
        if self.offsets.shape != (times.shape[0] + 1,) or self.offsets[-1] != self.points.shape[0] \
                or (np.diff(self.offsets) < 0).any():
            raise InputError(
                f"{folder / 'offsets.npy'}: expected {times.shape[0] + 1} non-decreasing offsets ending at "
                f"{self.points.shape[0]} (the rows of points.npy)"
            )
        self.rgb = NpyRows(folder / "rgb.npy", (3,), what="of the simulated run") if has_rgb else None
        self.dt = NpyRows(folder / "dt.npy", what="of the simulated run") if has_dt else None
        for name, arr in (("rgb.npy", self.rgb), ("dt.npy", self.dt)):
            if arr is not None and arr.shape[0] != self.points.shape[0]:
                raise InputError(f"{folder / name}: {arr.shape[0]} rows, points.npy has {self.points.shape[0]}")

    def __call__(self, i: int) -> PointFrame:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return PointFrame(
            t=float(self.times[i]),
            xyz=self.points[a:b].astype(np.float32, copy=False),
            rgb_u8=None if self.rgb is None else self.rgb[a:b].astype(np.uint8, copy=False),
            dt_s=None if self.dt is None else self.dt[a:b].astype(np.float32, copy=False),
        )


WINDOW_MARGIN = 0.25
"""How far past a truth request the block read for it reaches, in parts of the request's size."""


class SimTruth:
    """The true terrain of a simulated run (implements :class:`dbff.sources.base.TerrainTruth`)."""

    def __init__(self, path: Path) -> None:
        import zarr

        if not path.exists():
            raise InputError(f"{path}: missing truth raster of the simulated run")
        try:
            group = zarr.open_group(str(path), mode="r")
            self.height = group["height_m"]
            self.rgb = group["rgb_u8"]
            self.cls = group["cls"]
            attrs = dict(group.attrs)
            self.x0, self.y0, self.res_m = float(attrs["x0"]), float(attrs["y0"]), float(attrs["res_m"])
            self.class_names = tuple(attrs["class_names"])
        except (KeyError, ValueError, OSError, FileNotFoundError) as exc:
            raise InputError(f"{path}: not a valid truth raster ({exc})") from exc
        self.path = path
        self._win: tuple | None = None
        """The block :meth:`_window` read last: row and column bounds and its arrays."""

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.height.shape)

    def sample_bev(self, grid: BevGrid, ego: EgoFrame) -> dict[str, np.ndarray]:
        """Nearest truth cell at each BEV cell centre: ``rgb_u8 (3, H, W)``, ``height_m (H, W)``
        relative to ``ego.xyz[2]`` (NaN outside the corridor), ``cls (H, W)`` (255 outside)."""
        x, y = grid.cell_centers()
        c, s = np.cos(ego.yaw), np.sin(ego.yaw)
        wx = ego.xyz[0] + c * x - s * y
        wy = ego.xyz[1] + s * x + c * y
        j = np.floor((wx - self.x0) / self.res_m).astype(np.int64).ravel()
        i = np.floor((wy - self.y0) / self.res_m).astype(np.int64).ravel()
        ny, nx = self.shape
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        H, W = grid.shape
        rgb = np.zeros((3, H * W), np.uint8)
        height = np.full(H * W, np.nan, np.float32)
        cls = np.full(H * W, OUTSIDE_CLS, np.uint8)
        every = bool(inside.all())
        if every or inside.any():
            if not every:
                i, j = i[inside], j[inside]
            (wi, wj), (h, k, col) = self._window(int(i.min()), int(i.max()) + 1, int(j.min()), int(j.max()) + 1)
            flat = (i - wi) * h.shape[1] + (j - wj)
            at = slice(None) if every else inside
            height[at] = h.ravel().take(flat) - np.float32(ego.xyz[2])
            cls[at] = k.ravel().take(flat)
            rgb[:, at] = col.reshape(-1, 3).take(flat, axis=0).T
        return {"rgb_u8": rgb.reshape(3, H, W), "height_m": height.reshape(H, W), "cls": cls.reshape(H, W)}

    def _window(self, i0: int, i1: int, j0: int, j1: int) -> tuple[tuple[int, int], tuple[np.ndarray, ...]]:
        """A decompressed block of the raster holding rows ``[i0, i1)`` and columns ``[j0, j1)``:
        its origin and its height, class and colour arrays. The block read last is reused while it
        holds the request, and a new one reaches ``WINDOW_MARGIN`` of the request's size past it on
        every side, so consecutive samples of a drive share their reads."""
        w = self._win
        if w is None or not (w[0] <= i0 and i1 <= w[1] and w[2] <= j0 and j1 <= w[3]):
            mi, mj = math.ceil((i1 - i0) * WINDOW_MARGIN), math.ceil((j1 - j0) * WINDOW_MARGIN)
            ny, nx = self.shape
            a0, a1, b0, b1 = max(0, i0 - mi), min(ny, i1 + mi), max(0, j0 - mj), min(nx, j1 + mj)
            arrays = tuple(np.asarray(arr[a0:a1, b0:b1]) for arr in (self.height, self.cls, self.rgb))
            w = self._win = (a0, a1, b0, b1, arrays)
        return (w[0], w[2]), w[4]


def open_run(path: str | Path, max_gap_s: float = 0.5) -> Run:
    """Open a simulated run folder."""
    root = Path(path)
    meta_path = root / "run.json"
    if not meta_path.is_file():
        raise InputError(f"{meta_path}: missing; {root} is not a simulated run (written by `dbff simulate`)")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as exc:
        raise InputError(f"{meta_path}: not valid JSON ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise InputError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if int(meta.get("version", -1)) > VERSION:
        raise InputError(f"{meta_path}: version {meta.get('version')} is newer than this reader ({VERSION})")
    try:
        poses = Trajectory.from_array(_load(root / "poses.npy", what="odometry"),
                                      max_gap_s=max_gap_s, name=str(root / "poses.npy"))
        true_poses = Trajectory.from_array(_load(root / "true_poses.npy", what="true poses"),
                                           max_gap_s=max_gap_s, name=str(root / "true_poses.npy"))
        streams = []
        for info in meta["streams"]:
            folder = root / "streams" / info["name"]
            times = np.asarray(_load(folder / "times.npy"), dtype=np.float64)
            if times.ndim != 1 or (np.diff(times) <= 0).any():
                raise InputError(f"{folder / 'times.npy'}: frame stamps must be a strictly increasing 1-D array")
            T = np.asarray(info["T_vehicle_sensor"], dtype=np.float64)
            if T.shape != (4, 4):
                raise InputError(f"{meta_path}: stream {info['name']!r} T_vehicle_sensor is not 4x4")
            loader = _FrameLoader(folder, times, has_rgb=info["kind"] == "stereo",
                                  has_dt=(folder / "dt.npy").is_file())
            streams.append(SensorStream(info["name"], info["kind"], T, times, loader))
        imu, shock, wheel = (_series(root, meta, k) for k in ("imu", "shock", "wheel_speed"))
    except KeyError as exc:
        raise InputError(f"{meta_path}: missing field {exc}") from exc
    truth = SimTruth(root / meta.get("truth", {}).get("file", "truth/terrain.zarr"))
    return Run(name=meta.get("name", root.name), poses=poses, streams=streams, imu=imu, shock=shock,
               wheel_speed=wheel, true_poses=true_poses, truth=truth,
               meta={"source": "sim", "path": str(root), "seed": meta.get("seed"),
                     "class_names": tuple(meta.get("class_names", ())), "duration_s": meta.get("duration_s")})
