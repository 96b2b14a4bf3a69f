"""Writing a simulated run folder.

Layout (all arrays ``.npy``; per-stream frames concatenated, ``offsets`` delimit them)::

    run.json                     format "dbff-sim", version, name, seed, streams, series, truth
    config.yaml                  effective SimConfig
    poses.npy, true_poses.npy    (N, 8) t x y z qx qy qz qw (drifted odometry / truth)
    imu.npy                      (Ki, 7) t wx wy wz ax ay az (rad/s, m/s^2, vehicle frame)
    shock.npy                    (Ks, 5) t FL FR RL RR compression (m, from static ride height)
    wheel_speed.npy              (Kw, 5) t FL FR RL RR (m/s)
    streams/<name>/points.npy    (P, 3) float32 sensor frame (m)
                   rgb.npy       (P, 3) uint8 (stereo only)
                   dt.npy        (P,) float32 per-point time offsets (s) (spinning LiDARs only)
                   offsets.npy   (F + 1,) int64: frame i is rows offsets[i]:offsets[i + 1]
                   times.npy     (F,) float64 frame stamps (s)
    truth/terrain.zarr           height_m float32, rgb_u8 (ny, nx, 3) uint8, cls uint8, attrs
                                 x0, y0 (m, raster corner), res_m, class_names

Point arrays are streamed to raw files while simulating and given their ``.npy`` header at the end,
so memory stays flat however long the run is.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from dbff.sources.sim.world import Terrain

FORMAT = "dbff-sim"
VERSION = 1


class ArrayAppender:
    """Appends rows of a fixed dtype and row shape to ``path`` (an ``.npy`` file once finished)."""

    def __init__(self, path: Path, dtype: np.dtype, row_shape: tuple[int, ...]) -> None:
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        self.row_shape = tuple(row_shape)
        self.n = 0
        self._raw = self.path.with_suffix(".raw")
        self._fh = open(self._raw, "wb")

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        if rows.shape[1:] != self.row_shape:
            raise ValueError(f"{self.path.name}: rows of shape {rows.shape[1:]}, expected {self.row_shape}")
        self._fh.write(rows.tobytes())
        self.n += rows.shape[0]

    def finish(self) -> None:
        self._fh.close()
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                  "shape": (self.n, *self.row_shape)}
        with open(self.path, "wb") as out, open(self._raw, "rb") as raw:
            np.lib.format.write_array_header_1_0(out, header)
            shutil.copyfileobj(raw, out, 16 << 20)
        self._raw.unlink()


class StreamWriter:
    """Frames of one sensor stream."""

    def __init__(self, root: Path, name: str, rgb: bool, dt: bool) -> None:
        self.dir = Path(root) / "streams" / name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.points = ArrayAppender(self.dir / "points.npy", np.float32, (3,))
        self.rgb = ArrayAppender(self.dir / "rgb.npy", np.uint8, (3,)) if rgb else None
        self.dt = ArrayAppender(self.dir / "dt.npy", np.float32, ()) if dt else None
        self.offsets = [0]
        self.times: list[float] = []

    def add(self, t: float, xyz: np.ndarray, rgb: np.ndarray | None = None, dt: np.ndarray | None = None) -> None:
        self.points.append(xyz)
        if self.rgb is not None:
            self.rgb.append(rgb)
        if self.dt is not None:
            self.dt.append(dt)
        self.offsets.append(self.offsets[-1] + int(xyz.shape[0]))
        self.times.append(float(t))

    def finish(self) -> dict:
        for a in (self.points, self.rgb, self.dt):
            if a is not None:
                a.finish()
        np.save(self.dir / "offsets.npy", np.asarray(self.offsets, dtype=np.int64))
        np.save(self.dir / "times.npy", np.asarray(self.times, dtype=np.float64))
        return {"n_frames": len(self.times), "n_points": self.offsets[-1]}


def write_truth(root: Path, terrain: Terrain) -> None:
    """The true terrain as a chunked, compressed zarr group (read lazily by window)."""
    import zarr
    from zarr.codecs import BloscCodec

    group = zarr.open_group(str(Path(root) / "truth" / "terrain.zarr"), mode="w")
    comp = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
    group.attrs.update({"x0": terrain.x0, "y0": terrain.y0, "res_m": terrain.res_m,
                        "class_names": list(terrain.class_names)})
    for name, arr, chunks in (("height_m", terrain.height_m, (1024, 1024)),
                              ("rgb_u8", terrain.rgb_u8, (1024, 1024, 3)),
                              ("cls", terrain.cls, (1024, 1024))):
        z = group.create_array(name, shape=arr.shape, chunks=chunks, dtype=arr.dtype, compressors=comp)
        z[...] = arr


def write_json(path: Path, data: dict) -> None:
    """Write JSON atomically."""
    tmp = Path(path).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)
