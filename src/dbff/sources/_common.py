"""Helpers shared by the log readers: timestamp files, checked ``.npy`` loading, repeated-frame
detection, packed RGB, extrinsics. Every error is an :class:`~dbff.errors.InputError` naming the
file (and the row or frame index where one is at fault)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbff.errors import InputError
from dbff.geometry import T_from_xyz_quat, Trajectory, invert_T


@dataclass(frozen=True)
class Extrinsic:
    """A rigid sensor mounting: by default the sensor's pose in the vehicle frame
    (``T_vehicle_sensor``: position in m, quaternion ``qx qy qz qw``). ``inverse: true`` says the
    numbers are the other direction (``T_sensor_vehicle``, "vehicle-to-sensor"), as calibration
    files often give them."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    inverse: bool = False

    def T_vehicle_sensor(self) -> np.ndarray:
        """``(4, 4)`` sensor-to-vehicle transform."""
        q = np.asarray(self.quat_xyzw, dtype=np.float64)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise InputError(f"extrinsic quat_xyzw {list(self.quat_xyzw)} has norm {norm:.4f}, expected 1")
        T = T_from_xyz_quat(np.asarray(self.xyz_m, dtype=np.float64), q / norm)
        return invert_T(T) if self.inverse else T


def read_timestamps(path: Path) -> np.ndarray:
    """``(N,)`` float64 seconds from a text file with one number per row (blank lines and ``#``
    comments ignored); a missing file or an unreadable row is an error naming the file and row."""
    if not path.is_file():
        raise InputError(f"{path}: missing timestamps file")
    values = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            v = float(text.split()[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: not a timestamp: {line.strip()!r}") from None
        if not np.isfinite(v):
            raise InputError(f"{path}:{lineno}: timestamp is {text!r}")
        values.append(v)
    return np.asarray(values, dtype=np.float64)


def check_increasing(t: np.ndarray, where: str | Path, *, allow_equal: bool = False) -> None:
    """Refuse timestamps that go backwards (or repeat, unless ``allow_equal``), naming the index."""
    dt = np.diff(t)
    bad = np.flatnonzero(dt < 0 if allow_equal else dt <= 0)
    if bad.size:
        i = int(bad[0])
        what = "goes backwards" if t[i + 1] < t[i] else "repeats"
        raise InputError(
            f"{where}: timestamp {i + 1} ({float(t[i + 1])!r} s) {what} after timestamp {i} ({float(t[i])!r} s); "
            "timestamps must be strictly increasing"
        )


def load_npy(path: Path, shape_tail: tuple[int, ...] | None = None, *, what: str = "", dtype=None) -> np.ndarray:
    """Load a ``.npy`` array (no pickles) and check its trailing shape, e.g. ``(4,)`` for
    ``(P, 4)``; the error names the file and both shapes."""
    if not path.is_file():
        raise InputError(f"{path}: missing file{f' ({what})' if what else ''}")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc})") from exc
    if shape_tail is not None:
        ok = arr.ndim == 1 + len(shape_tail) and arr.shape[1:] == shape_tail
        if not ok and arr.size == 0:
            arr = np.zeros((0,) + shape_tail, dtype=arr.dtype)  # an empty cloud saved as shape (0,)
        elif not ok:
            tail = ", ".join(map(str, shape_tail))
            raise InputError(f"{path}: expected an array of shape (N, {tail}), got {arr.shape}")
    if dtype is not None:
        arr = np.asarray(arr, dtype=dtype)
    return arr


class NpyRows:
    """The rows of a C-ordered ``.npy`` file, read on demand: ``rows[a:b]`` is a fresh array read
    with one file read, and ``shape`` / ``dtype`` come from the header (checked like
    :func:`load_npy`: trailing shape, and a file long enough for it).

    A memory map would do the same with less code, but every page a map touches stays in the
    process's resident memory while the machine has memory to spare: replaying a 10-minute run
    frame by frame grew resident memory by the run's size (~4.4 GB). Reads leave the pages in the
    page cache only, where the kernel can drop them."""

    def __init__(self, path: Path, shape_tail: tuple[int, ...] = (), *, what: str = "") -> None:
        if not path.is_file():
            raise InputError(f"{path}: missing file{f' ({what})' if what else ''}")
        try:
            with open(path, "rb") as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f".npy format version {version} (expected 1.0 or 2.0)")
                self.offset = f.tell()
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{path}: not a readable .npy array ({exc})") from exc
        if dtype.hasobject or (fortran and len(shape) > 1):
            raise InputError(f"{path}: expected a C-ordered array of numbers, got dtype {dtype}"
                             f"{' in Fortran order' if fortran else ''}")
        if len(shape) == 1 and shape[0] == 0 and shape_tail:
            shape = (0, *shape_tail)  # an empty cloud saved as shape (0,)
        if shape_tail and (len(shape) != 1 + len(shape_tail) or tuple(shape[1:]) != shape_tail):
            tail = ", ".join(map(str, shape_tail))
            raise InputError(f"{path}: expected an array of shape (N, {tail}), got {shape}")
        self.path, self.shape, self.dtype = path, tuple(shape), dtype
        self.row_items = int(np.prod(shape[1:], dtype=np.int64))
        need = self.offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if path.stat().st_size < need:
            raise InputError(f"{path}: truncated: {path.stat().st_size} bytes, its header says {need}")

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: slice) -> np.ndarray:
        a, b, step = rows.indices(self.shape[0])
        if step != 1:
            raise IndexError("NpyRows: only contiguous row ranges")
        n = max(b - a, 0)
        with open(self.path, "rb") as f:
            f.seek(self.offset + a * self.row_items * self.dtype.itemsize)
            out = np.fromfile(f, dtype=self.dtype, count=n * self.row_items)
        if out.size != n * self.row_items:
            raise InputError(f"{self.path}: rows {a}-{b} lie past the end of the file (it changed while read)")
        return out.reshape((n, *self.shape[1:]))


def repeats_previous(files: list[Path]) -> np.ndarray:
    """``(F,)`` bool: file ``i`` is byte-identical to file ``i - 1`` (a frame a converter filled by
    repeating the last one). Only equal-sized neighbours are read, so this is cheap on real logs."""
    out = np.zeros(len(files), dtype=bool)
    sizes = [f.stat().st_size for f in files]
    prev_bytes: bytes | None = None
    for i in range(1, len(files)):
        if sizes[i] != sizes[i - 1]:
            prev_bytes = None
            continue
        if prev_bytes is None:
            prev_bytes = files[i - 1].read_bytes()
        cur = files[i].read_bytes()
        out[i] = cur == prev_bytes
        prev_bytes = cur
    return out


def decode_packed_rgb(packed: np.ndarray) -> np.ndarray:
    """``(P, 3)`` uint8 from PCL-style packed colours: a float32 (or uint32) whose bits are
    ``0x00RRGGBB``."""
    arr = np.ascontiguousarray(packed)
    bits = arr.astype(np.float32, copy=False).view(np.uint32) if arr.dtype.kind == "f" else arr.astype(np.uint32)
    bits = bits.reshape(-1)
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=1).astype(np.uint8)


def uncovered_frames(poses: Trajectory, times: np.ndarray) -> int:
    """How many frame stamps the trajectory cannot place (outside it or inside a pose gap longer
    than its ``max_gap_s``); fusion skips those frames, readers report the count in ``run.meta``."""
    if len(times) == 0:
        return 0
    return int((~poses.covers(times)).sum())
