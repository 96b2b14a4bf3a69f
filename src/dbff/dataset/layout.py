"""How a store lies on disk: every array of a new store (map layers one chunk per sample and row
block, the metadata, the flags), extra groups laid out the same way, the codecs, and what an
unfinished store looks like; see :mod:`dbff.dataset.store` for why chunks are cut this way."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbff.dataset.location import where_of
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.layers import MAP_LAYERS, TRUTH_LAYERS, Layer

FORMAT_VERSION = 1
"""Root attribute ``format_version`` of the stores this layout writes."""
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

    def __post_init__(self) -> None:
        if self.rows_per_chunk < 1:
            raise InputError(f"store.rows_per_chunk must be >= 1, got {self.rows_per_chunk}")
        if not 0 <= self.level <= 9:
            raise InputError(f"store.level must be in [0, 9], got {self.level}")


def _codecs(cfg: StoreConfig, dtype: type) -> Any:
    from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec, ZstdCodec

    crc = [Crc32cCodec()] if cfg.checksum else []
    if cfg.compressor == "none":
        return crc or None
    if cfg.compressor == "zstd":
        return [ZstdCodec(level=cfg.level, checksum=cfg.checksum)]
    shuffle = BloscShuffle.bitshuffle if np.dtype(dtype).itemsize == 1 else BloscShuffle.shuffle
    cname = "zstd" if cfg.compressor == "blosc-zstd" else "lz4"
    return [BloscCodec(cname=cname, clevel=cfg.level, shuffle=shuffle, typesize=np.dtype(dtype).itemsize), *crc]


def _plain(cfg: StoreConfig) -> Any:
    """The codecs of the small uncompressed arrays (metadata, flags): a checksum, or nothing."""
    from zarr.codecs import Crc32cCodec

    return [Crc32cCodec()] if cfg.checksum else None


def layer_arrays(g: Any, layers: Sequence[Layer], n: int, grid: BevGrid, store_cfg: StoreConfig, fill_value: float,
                  write_empty_chunks: bool, flags: bool = False) -> None:
    """``n`` samples of ``layers`` in group ``g``: one chunk per sample and ``rows_per_chunk`` rows;
    ``flags``: plus the group's own ``complete`` flags."""
    H, W = grid.shape
    rows = min(store_cfg.rows_per_chunk, H)
    for la in layers:
        g.create_array(la.stored_as, shape=(n, *la.shape(H, W)), dtype=la.dtype, chunks=(1, *la.shape(rows, W)),
                       chunk_key_encoding=CHUNK_KEYS, compressors=_codecs(store_cfg, la.dtype), fill_value=fill_value,
                       config={"write_empty_chunks": write_empty_chunks})
    if flags:
        g.create_array("complete", shape=(n,), dtype=np.bool_, chunks=(1,), chunk_key_encoding=CHUNK_KEYS,
                       compressors=_plain(store_cfg), fill_value=False, config={"write_empty_chunks": write_empty_chunks})


def create_arrays(root: Any, n: int, grid: BevGrid, store_cfg: StoreConfig, with_truth: bool) -> None:
    """Every array of a store of ``n`` samples: the map layers (one chunk per sample and row block),
    the metadata and the ``complete`` flags (one chunk per sample)."""
    # Chunks equal to the fill value are written too: a missing chunk file then always means a
    # damaged store (see the module docstring); they compress to a few bytes.
    cfg = {"write_empty_chunks": True}
    layer_arrays(root.require_group("input"), MAP_LAYERS, n, grid, store_cfg, 0, True)
    layer_arrays(root.require_group("label"), MAP_LAYERS, n, grid, store_cfg, 0, True)
    if with_truth:
        layer_arrays(root.require_group("truth"), TRUTH_LAYERS, n, grid, store_cfg, 0, True)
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
    return attrs.get("format_version") == FORMAT_VERSION and not attrs.get("initialized")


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


