"""How a store lies on disk: every array of a new store (map layers one chunk per sample and row
block, the metadata, the flags), extra groups laid out the same way, the codecs, how each format
version stores each layer, and what an unfinished store looks like; see :mod:`dbff.dataset.store`
for why chunks are cut this way.

Three format versions (root attribute ``format_version``; new stores get ``store.format``, default 3):

* **1**: every layer as the mapper returns it (:data:`dbff.layers.MAP_LAYERS`: height float32,
  the masks as bool arrays beside the counts that imply them), one codec for all.
* **2**: what the mapper computed, in fewer bytes: height as ``height_mm``, int16 millimetres
  (fixed point: at most 0.5 mm from the mapper's float32, 30x below the LiDAR's range noise;
  +/-32.767 m, beyond which a value saturates and a warning counts the cells; -32768 means NaN,
  the truth's "outside the corridor"); no mask arrays (a mask is exactly ``count > 0``, which
  :meth:`~dbff.dataset.store.DatasetStore.write_sample` checks); counts bit-shuffled ahead of the
  compressor (their high bits are almost all zero, so uint16 then costs no more than uint8 and never
  saturates at 255). Colour stays uint8 as it was (lossless).
* **3**: format 2's values (so the same fields, bit for bit), with the colour and height of the
  input and label maps *packed*: within each chunk (``rows_per_chunk`` rows x the full width) the
  values of the cells the layer's source observed (its count > 0: :data:`PACKED_BY`, by the
  mapper's ``rgb_source`` / ``height_source``) come first, in row-major order, and the chunk's
  remaining cells are zero. The compressor then never sees the unobserved cells interleaved with
  the observed ones (at 2 cm most cells of an input are unobserved, and the values are close to
  their order-0 entropy, so that interleaving is what zstd paid for); packed heights are
  byte-shuffled as well. The truth layers lie as in format 2. A layer that is not zero where its
  source saw nothing is refused (the mapper never writes one). Readers read whole chunks, count
  the observed cells of the rows before the wanted ones (from the counts, which they read anyway)
  and unpack only the wanted rows.

Readers decode every version to the same fields, so nothing above the store knows which it reads.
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

FORMAT_VERSIONS = (1, 2, 3)
"""Format versions this layout reads and writes (root attribute ``format_version``)."""
FORMAT_VERSION = 3
"""The format of new stores unless ``store.format`` says otherwise."""
HEIGHT_STEP_M = 0.001
"""Format 2: one step of the stored height (``height_mm``, int16)."""
HEIGHT_NAN = int(np.iinfo(np.int16).min)
"""Format 2: the stored height that means NaN (values saturate at +/-32767 steps, so it is never a height)."""
DERIVED = {"mask_stereo": "count_stereo", "mask_lidar": "count_lidar"}
"""Formats 2 and 3: fields that are not stored, and the count each is ``> 0`` of."""
SOURCE_COUNTS = {"stereo": ("count_stereo",), "lidar": ("count_lidar",), "all": ("count_stereo", "count_lidar")}
"""The counts whose cells a map layer of each source (``mapper.rgb_source`` ...) can be non-zero in."""
PACKED_BY = {"rgb_u8": "rgb_source", "height_m": "height_source"}
"""Format 3: the map layers stored packed, and the mapper setting that names their source."""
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
    """Format version of a new store (module docstring): 3 (format 2 with each chunk's observed
    colour and height packed ahead of its unobserved cells), 2 (height in int16 millimetres, masks
    derived from the counts, counts bit-shuffled) or 1 (every layer as the mapper returns it), the
    older ones for readers of older dbff versions. A store of format 2 or 3 resumes in its own
    (they hold the same values); format 1 (heights as float32) against 2 or 3 is refused by name."""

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
    shuffle: Literal["", "bit", "byte"] = ""
    """Bit- or byte-shuffled ahead of the compressor, whatever ``store.compressor`` says."""
    packed_by: tuple[str, ...] = ()
    """Format 3: stored packed (:func:`pack`) over the cells where any of these counts is > 0."""

    def encode(self, a: np.ndarray, where: str) -> np.ndarray:
        """The field's values (already its own dtype) as stored (before packing)."""
        if self.dtype is np.int16 and self.layer.name == "height_m":
            return encode_height(a, where)
        return a

    def decode(self, a: np.ndarray) -> np.ndarray:
        """Stored values (unpacked) as the field's values."""
        if self.dtype is np.int16 and self.layer.name == "height_m":
            return decode_height(a)
        return a

    def cells(self, fields: dict[str, np.ndarray]) -> np.ndarray:
        """The cells a packed layer stores, from the counts in ``fields`` (field name -> array)."""
        mask = fields[self.packed_by[0]] > 0
        for name in self.packed_by[1:]:
            mask = mask | (fields[name] > 0)
        return mask


def stored_layers(fmt: int, layers: Sequence[Layer], sources: dict[str, Any] | None = None) -> tuple[StoredLayer, ...]:
    """How ``layers`` (map, truth or extra layers) lie in a store of format ``fmt``; ``sources``:
    the store's mapper settings (format 3 packs the map layers of :data:`PACKED_BY` by the counts of
    their source; None, e.g. for the truth: nothing is packed)."""
    if fmt not in FORMAT_VERSIONS:
        raise InputError(f"store format_version {fmt!r} is not one this dbff reads ({', '.join(map(str, FORMAT_VERSIONS))})")
    if fmt == 1:
        return tuple(StoredLayer(la, la.stored_as, la.dtype) for la in layers)
    out = []
    for la in layers:
        packed = SOURCE_COUNTS[sources.get(PACKED_BY[la.name], "all")] \
            if fmt >= 3 and sources is not None and la.name in PACKED_BY else ()
        if la.name in DERIVED:
            out.append(StoredLayer(la, None, la.dtype))
        elif la.name == "height_m":
            out.append(StoredLayer(la, "height_mm", np.int16, "byte" if packed else "", packed))
        else:
            out.append(StoredLayer(la, la.stored_as, la.dtype, "bit" if la.name in DERIVED.values() else "", packed))
    return tuple(out)


def pack(a: np.ndarray, cells: np.ndarray, rows: int, where: str) -> np.ndarray:
    """``a`` (..., H, W) as format 3 stores it: in each block of ``rows`` rows, the values of the
    block's ``cells`` (H, W) in row-major order first, then zeros. Values outside ``cells`` must be
    zero (they could not be given back): a one-line error naming ``where`` otherwise."""
    lead, (H, W) = a.shape[:-2], a.shape[-2:]
    flat = a.reshape(*lead, H * W)
    cf = np.ascontiguousarray(cells).reshape(H * W)
    values = np.compress(cf, flat, axis=-1)  # the cells' values, row-major: each block's are one run
    if np.count_nonzero(a) != np.count_nonzero(values):
        outside = np.count_nonzero(np.any(a != 0, axis=tuple(range(a.ndim - 2))) & ~cells)
        raise ValueError(f"{where}: {outside} cell(s) are non-zero where the layer's source observed nothing; "
                         "format 3 stores only the observed cells (store.format: 2 stores every cell)")
    out = np.zeros_like(flat)
    off = 0
    for r0 in range(0, H, rows):
        n = int(np.count_nonzero(cf[r0 * W:(r0 + rows) * W]))
        out[..., r0 * W:r0 * W + n] = values[..., off:off + n]
        off += n
    return out.reshape(a.shape)


def unpack(p: np.ndarray, cells: np.ndarray, rows: int, want: slice = slice(None)) -> np.ndarray:
    """The inverse of :func:`pack` for whole blocks of ``rows`` rows (``p`` and ``cells`` start at a
    block's first row), only the rows ``want`` of them: a block's values are in row-major order, so
    the wanted rows' values are one run of it, found by counting the cells of the rows before."""
    start, stop, step = want.indices(p.shape[-2])
    if step != 1:
        return unpack(p, cells, rows)[..., want, :]
    stop = max(stop, start)
    out = np.zeros((*p.shape[:-2], stop - start, p.shape[-1]), p.dtype)
    for r0 in range(start // rows * rows, stop, rows):
        a, b = max(start, r0), min(stop, r0 + rows)
        off = np.count_nonzero(cells[r0:a])
        m = cells[a:b]
        values = p[..., r0:r0 + rows, :].reshape(*p.shape[:-2], -1)[..., off:off + np.count_nonzero(m)]
        out[..., a - start:b - start, :][..., m] = values
    return out


def block_rows(rows: slice, H: int, block: int) -> tuple[slice, slice]:
    """The whole blocks of ``block`` rows that ``rows`` (a slice of ``range(H)``) lies in, and where
    ``rows`` lies inside them."""
    start, stop, step = rows.indices(H)
    stop = max(stop, start)
    r0 = start // block * block
    r1 = min(-(-stop // block) * block, H) if stop > start else r0
    return slice(r0, r1), slice(start - r0, stop - r0, step)


def encode_height(h: np.ndarray, where: str = "height") -> np.ndarray:
    """Metres -> int16 steps of :data:`HEIGHT_STEP_M` (nearest; NaN -> :data:`HEIGHT_NAN`; beyond
    +/-32767 steps saturated, with a warning naming ``where`` and how many cells)."""
    q = np.asarray(h, np.float64) / HEIGHT_STEP_M
    np.rint(q, out=q)
    nan = np.isnan(q)
    any_nan = bool(nan.any())
    if any_nan:
        q[nan] = 0.0
    lim = float(np.iinfo(np.int16).max)
    if q.size and (q.min() < -lim or q.max() > lim):
        over = int(np.count_nonzero(np.abs(q) > lim))
        log.warning("%s: %d cell(s) beyond +/-%.3f m saturated in the stored height (format 2)", where, over,
                    lim * HEIGHT_STEP_M)
        np.clip(q, -lim, lim, out=q)
    out = q.astype(np.int16)
    if any_nan:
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


def _codecs(cfg: StoreConfig, dtype: type, shuffle_as: str = "") -> Any:
    from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec, ZstdCodec

    crc = [Crc32cCodec()] if cfg.checksum else []
    if cfg.compressor == "none":
        return crc or None
    itemsize = np.dtype(dtype).itemsize
    if cfg.compressor == "zstd" and not shuffle_as:
        return [ZstdCodec(level=cfg.level, checksum=cfg.checksum)]
    byte = shuffle_as == "byte" or (not shuffle_as and itemsize > 1)
    shuffle = BloscShuffle.shuffle if byte else BloscShuffle.bitshuffle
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
        attrs = {"field": la.name, "unit": "mm", "nan": HEIGHT_NAN} if sl.array == "height_mm" else {}
        if sl.packed_by:
            attrs.update(packed_by=list(sl.packed_by), packed_rows=rows)
        g.create_array(sl.array, shape=(n, *la.shape(H, W)), dtype=sl.dtype, chunks=(1, *la.shape(rows, W)),
                       chunk_key_encoding=CHUNK_KEYS, compressors=_codecs(store_cfg, sl.dtype, sl.shuffle),
                       fill_value=fill_value, attributes=attrs or None, config={"write_empty_chunks": write_empty_chunks})
    if flags:
        g.create_array("complete", shape=(n,), dtype=np.bool_, chunks=(1,), chunk_key_encoding=CHUNK_KEYS,
                       compressors=_plain(store_cfg), fill_value=False, config={"write_empty_chunks": write_empty_chunks})


def create_arrays(root: Any, n: int, grid: BevGrid, store_cfg: StoreConfig, with_truth: bool,
                  sources: dict[str, Any] | None = None) -> None:
    """Every array of a store of ``n`` samples: the map layers (one chunk per sample and row block),
    the metadata and the ``complete`` flags (one chunk per sample); ``sources``: the mapper's
    settings (which counts a format-3 store packs each map layer by)."""
    # Chunks equal to the fill value are written too: a missing chunk file then always means a
    # damaged store (see the module docstring); they compress to a few bytes.
    cfg = {"write_empty_chunks": True}
    fmt = store_cfg.format
    layer_arrays(root.require_group("input"), stored_layers(fmt, MAP_LAYERS, sources or {}), n, grid, store_cfg, 0, True)
    layer_arrays(root.require_group("label"), stored_layers(fmt, MAP_LAYERS, sources or {}), n, grid, store_cfg, 0, True)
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


