"""How a store lies on disk: every array of a new store (map layers one chunk per sample and row
block, the metadata, the flags), extra groups laid out the same way, the codecs, how each format
version stores each layer, and what an unfinished store looks like; see :mod:`dbff.dataset.store`
for why chunks are cut this way.

Two format versions (root attribute ``format_version``; new stores get ``store.format``, default 2):

* **1**: every layer as the mapper returns it (:data:`dbff.layers.MAP_LAYERS`: height float32,
  the masks as bool arrays beside the counts that imply them), one codec for all.
* **2**: what the mapper computed, in fewer bytes: height as ``height_mm``, int16 millimetres
  (fixed point: at most 0.5 mm from the mapper's float32, 30x below the LiDAR's range noise;
  +/-32.767 m, beyond which a value saturates and a warning counts the cells; -32768 means NaN,
  the truth's "outside the corridor"); no mask arrays (a mask is exactly ``count > 0``, which
  :meth:`~dbff.dataset.store.DatasetStore.write_sample` checks); counts bit-shuffled ahead of the
  compressor (their high bits are almost all zero, so uint16 then costs no more than uint8 and never
  saturates at 255). Colour stays uint8 as it was (lossless). Readers decode both versions to the
  same fields, so nothing above the store knows which it reads.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbff.dataset.location import where_of
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.layers import MAP_LAYERS, TRUTH_LAYERS, Layer

log = logging.getLogger(__name__)

FORMAT_VERSIONS = (1, 2)
"""Format versions this layout reads and writes (root attribute ``format_version``)."""
FORMAT_VERSION = 2
"""The format of new stores unless ``store.format`` says otherwise."""
HEIGHT_STEP_M = 0.001
"""Format 2: one step of the stored height (``height_mm``, int16)."""
HEIGHT_NAN = int(np.iinfo(np.int16).min)
"""Format 2: the stored height that means NaN (values saturate at +/-32767 steps, so it is never a height)."""
DERIVED = {"mask_stereo": "count_stereo", "mask_lidar": "count_lidar"}
"""Format 2: fields that are not stored, and the count each is ``> 0`` of."""
CHUNK_KEYS = {"name": "default", "separator": "."}
"""Flat chunk names (``c.12.0.0``) rather than nested folders: one folder per array instead of one
per sample and row block; creating and deleting them dominated small writes."""
META: dict[str, tuple[type, tuple[int, ...], Any]] = {
    "time": (np.float64, (), np.nan),
    "pose": (np.float64, (7,), np.nan),
    "pose_true": (np.float64, (7,), np.nan),
    "yaw": (np.float64, (), np.nan),
    "speed": (np.float32, (), np.nan),
    "frame_index": (np.int64, (), -1),
    "run_index": (np.int32, (), -1),
}


@dataclass(frozen=True)
class StoreConfig:
    """Chunking and compression of the dataset store."""

    compressor: Literal["zstd", "blosc-zstd", "blosc-lz4", "none"] = "zstd"
    """Codec for every array (blosc variants shuffle bytes, bits for 1-byte types, first). On
    simulated 1500 x 1500 label maps zstd level 1 was the best trade: 2.5x faster than blosc-zstd
    level 3 and 10 % smaller; blosc-lz4 is faster still but 40 % larger."""
    level: int = 1
    """Compression level (1 fast ... 9 small)."""
    rows_per_chunk: int = 250
    """Lateral rows per chunk (full forward width): 250 rows = 5 m at 2 cm."""
    checksum: bool = True
    """A checksum in every chunk (zstd's frame checksum; a CRC32C after the blosc and raw codecs),
    so a damaged chunk fails to read instead of decoding to wrong values."""
    format: int = FORMAT_VERSION
    """Format version of a new store (module docstring): 2 (height in int16 millimetres, masks
    derived from the counts, counts bit-shuffled) or 1 (every layer as the mapper returns it, for
    readers of older dbff versions). An existing store resumes in its own format."""

    def __post_init__(self) -> None:
        if self.format not in FORMAT_VERSIONS:
            raise InputError(f"store.format must be one of {', '.join(map(str, FORMAT_VERSIONS))}, got {self.format!r}")
        if self.rows_per_chunk < 1:
            raise InputError(f"store.rows_per_chunk must be >= 1, got {self.rows_per_chunk}")
        if not 0 <= self.level <= 9:
            raise InputError(f"store.level must be in [0, 9], got {self.level}")


@dataclass(frozen=True)
class StoredLayer:
    """How one layer lies in a store of one format version."""

    layer: Layer
    array: str | None
    """Array name inside its section (None: not stored, derived on reading, see :data:`DERIVED`)."""
    dtype: type
    """Stored dtype."""
    bitshuffle: bool = False
    """Bit-shuffled ahead of the compressor, whatever ``store.compressor`` says."""

    def encode(self, a: np.ndarray, where: str) -> np.ndarray:
        """The field's values (already its own dtype) as stored."""
        if self.dtype is np.int16 and self.layer.name == "height_m":
            return encode_height(a, where)
        return a

    def decode(self, a: np.ndarray) -> np.ndarray:
        """Stored values as the field's values."""
        if self.dtype is np.int16 and self.layer.name == "height_m":
            return decode_height(a)
        return a


def stored_layers(fmt: int, layers: Sequence[Layer]) -> tuple[StoredLayer, ...]:
    """How ``layers`` (map, truth or extra layers) lie in a store of format ``fmt``."""
    if fmt not in FORMAT_VERSIONS:
        raise InputError(f"store format_version {fmt!r} is not one this dbff reads ({', '.join(map(str, FORMAT_VERSIONS))})")
    if fmt == 1:
        return tuple(StoredLayer(la, la.stored_as, la.dtype) for la in layers)
    out = []
    for la in layers:
        if la.name in DERIVED:
            out.append(StoredLayer(la, None, la.dtype))
        elif la.name == "height_m":
            out.append(StoredLayer(la, "height_mm", np.int16))
        else:
            out.append(StoredLayer(la, la.stored_as, la.dtype, bitshuffle=la.name in DERIVED.values()))
    return tuple(out)


def encode_height(h: np.ndarray, where: str = "height") -> np.ndarray:
    """Metres -> int16 steps of :data:`HEIGHT_STEP_M` (nearest; NaN -> :data:`HEIGHT_NAN`; beyond
    +/-32767 steps saturated, with a warning naming ``where`` and how many cells)."""
    q = np.rint(np.asarray(h, np.float64) / HEIGHT_STEP_M)
    nan = np.isnan(q)
    lim = float(np.iinfo(np.int16).max)
    over = int(np.count_nonzero(np.abs(q) > lim))
    if over:
        log.warning("%s: %d cell(s) beyond +/-%.3f m saturated in the stored height (format 2)", where, over,
                    lim * HEIGHT_STEP_M)
    out = np.clip(np.nan_to_num(q, nan=0.0), -lim, lim).astype(np.int16)
    out[nan] = HEIGHT_NAN
    return out


def decode_height(q: np.ndarray) -> np.ndarray:
    """int16 steps -> float32 metres (:data:`HEIGHT_NAN` -> NaN)."""
    q = np.asarray(q)
    h = q.astype(np.float32) * np.float32(HEIGHT_STEP_M)
    nan = q == HEIGHT_NAN
    if nan.any():
        h[nan] = np.nan
    return h


def _codecs(cfg: StoreConfig, dtype: type, bitshuffle: bool = False) -> Any:
    from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec, ZstdCodec

    crc = [Crc32cCodec()] if cfg.checksum else []
    if cfg.compressor == "none":
        return crc or None
    itemsize = np.dtype(dtype).itemsize
    if cfg.compressor == "zstd" and not bitshuffle:
        return [ZstdCodec(level=cfg.level, checksum=cfg.checksum)]
    shuffle = BloscShuffle.bitshuffle if bitshuffle or itemsize == 1 else BloscShuffle.shuffle
    cname = "lz4" if cfg.compressor == "blosc-lz4" else "zstd"
    return [BloscCodec(cname=cname, clevel=cfg.level, shuffle=shuffle, typesize=itemsize), *crc]


def _plain(cfg: StoreConfig) -> Any:
    """The codecs of the small uncompressed arrays (metadata, flags): a checksum, or nothing."""
    from zarr.codecs import Crc32cCodec

    return [Crc32cCodec()] if cfg.checksum else None


def layer_arrays(g: Any, layers: Sequence[Layer] | Sequence[StoredLayer], n: int, grid: BevGrid, store_cfg: StoreConfig,
                  fill_value: float, write_empty_chunks: bool, flags: bool = False) -> None:
    """``n`` samples of ``layers`` in group ``g``: one chunk per sample and ``rows_per_chunk`` rows;
    ``flags``: plus the group's own ``complete`` flags. Plain :class:`Layer` s are stored as they
    are (the extra groups); :class:`StoredLayer` s as their format says (derived ones not at all)."""
    H, W = grid.shape
    rows = min(store_cfg.rows_per_chunk, H)
    for item in layers:
        sl = item if isinstance(item, StoredLayer) else StoredLayer(item, item.stored_as, item.dtype)
        if sl.array is None:
            continue
        la = sl.layer
        attrs = {"field": la.name, "unit": "mm", "nan": HEIGHT_NAN} if sl.array == "height_mm" else None
        g.create_array(sl.array, shape=(n, *la.shape(H, W)), dtype=sl.dtype, chunks=(1, *la.shape(rows, W)),
                       chunk_key_encoding=CHUNK_KEYS, compressors=_codecs(store_cfg, sl.dtype, sl.bitshuffle),
                       fill_value=fill_value, attributes=attrs, config={"write_empty_chunks": write_empty_chunks})
    if flags:
        g.create_array("complete", shape=(n,), dtype=np.bool_, chunks=(1,), chunk_key_encoding=CHUNK_KEYS,
                       compressors=_plain(store_cfg), fill_value=False, config={"write_empty_chunks": write_empty_chunks})


def create_arrays(root: Any, n: int, grid: BevGrid, store_cfg: StoreConfig, with_truth: bool) -> None:
    """Every array of a store of ``n`` samples: the map layers (one chunk per sample and row block),
    the metadata and the ``complete`` flags (one chunk per sample)."""
    # Chunks equal to the fill value are written too: a missing chunk file then always means a
    # damaged store (see the module docstring); they compress to a few bytes.
    cfg = {"write_empty_chunks": True}
    fmt = store_cfg.format
    layer_arrays(root.require_group("input"), stored_layers(fmt, MAP_LAYERS), n, grid, store_cfg, 0, True)
    layer_arrays(root.require_group("label"), stored_layers(fmt, MAP_LAYERS), n, grid, store_cfg, 0, True)
    if with_truth:
        layer_arrays(root.require_group("truth"), stored_layers(fmt, TRUTH_LAYERS), n, grid, store_cfg, 0, True)
    meta = root.require_group("meta")
    for name, (dtype, tail, fill) in META.items():
        meta.create_array(name, shape=(n,) + tail, dtype=dtype, chunks=(1,) + tail, chunk_key_encoding=CHUNK_KEYS,
                          compressors=_plain(store_cfg), fill_value=fill, config=cfg)
    root.create_array("complete", shape=(n,), dtype=np.bool_, chunks=(1,), chunk_key_encoding=CHUNK_KEYS,
                      compressors=_plain(store_cfg), fill_value=False, config=cfg)


def is_unfinished(path: Path | str) -> bool:
    """A store whose creation was interrupted (no ``initialized`` attribute) or an empty folder."""
    where = where_of(path)
    if where.is_empty():
        return True
    if not where.has("zarr.json"):
        return False
    try:
        attrs = json.loads(where.read_text("zarr.json")).get("attributes", {})
    except (OSError, ValueError):
        return False
    return attrs.get("format_version") in FORMAT_VERSIONS and not attrs.get("initialized")


def _is_dbff_store(where: Any) -> bool:
    """Whether the root ``zarr.json`` says a dbff dataset store (any format version)."""
    try:
        attrs = json.loads(where.read_text("zarr.json")).get("attributes", {})
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(attrs, dict) and "format_version" in attrs


def clear_for_create(path: str, where: Any, overwrite: bool) -> None:
    """Make room for a new store at ``path``: an empty or unfinished store goes, a finished one only
    with ``overwrite``; a file or a folder that is not a zarr store is refused."""
    if not where.exists():
        return
    if where.is_file():
        raise InputError(f"{path}: exists and is a file, not a dataset store")
    if not where.is_empty():
        if not where.has("zarr.json"):
            raise InputError(f"{path}: exists and is not a zarr store; refusing to replace it")
        if not _is_dbff_store(where):
            raise InputError(f"{path}: exists and is a zarr store that is not a dbff dataset store (no format_version); "
                             "refusing to replace it, even with --overwrite: remove it yourself or choose another --out")
        if not (overwrite or is_unfinished(path)):
            raise InputError(f"{path}: already exists; pass overwrite=True (--overwrite) to replace it")
    where.remove()


def plan_fingerprint(plan: Sequence[Any]) -> str:
    """sha256 of the plan's sample ids and windows: a rerun must plan exactly the same samples."""
    import hashlib

    rows = [[p.slot, p.run_name, p.index, repr(p.t), repr(p.t_start), repr(p.t_end)] for p in plan]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def refuse_difference(path: Any, stored: dict[str, Any], want: dict[str, Any]) -> None:
    """A one-line error naming what differs between a store's attributes and what a rerun wants
    (the first few keys, stored and wanted values); nothing when they agree."""
    diff = [k for k, v in want.items() if stored.get(k) != v]
    if not diff:
        return
    have, now = _flat({k: stored.get(k) for k in diff}), _flat({k: want[k] for k in diff})
    keys = [k for k in dict.fromkeys([*have, *now]) if have.get(k) != now.get(k)]
    named = [k for k in keys if k.split(".")[0] not in ("n_samples", "plan_sha256")] or keys
    detail = "; ".join(f"{k}: stored {have.get(k)!r}, now {now.get(k)!r}" for k in named[:4])
    raise InputError(f"{path}: existing store was made with a different {', '.join(_what(diff))} ({detail}); "
                     "pass overwrite=True (--overwrite) to replace it, or write to another path")


def _what(keys: list[str]) -> list[str]:
    """Attribute names as a user reads them (the plan's two attributes are one thing)."""
    names = {"n_samples": "sample plan", "plan_sha256": "sample plan", "runs": "run list", "with_truth": "truth setting"}
    return list(dict.fromkeys(names.get(k, k) for k in keys))


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"fusion.past_s": 4.0, ...}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


