"""How a store lies on disk: every array of a new store (map layers one chunk per sample and row
block, the metadata, the flags), extra groups laid out the same way, the codecs, and what an
unfinished store looks like; see :mod:`dbff.dataset.store` for why chunks are cut this way."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dbff.dataset.location import where_of
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.layers import MAP_LAYERS, TRUTH_LAYERS, Layer

if TYPE_CHECKING:
    from dbff.dataset.store import StoreConfig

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


def _codecs(cfg: StoreConfig, dtype: type) -> Any:
    from zarr.codecs import BloscCodec, BloscShuffle, ZstdCodec

    if cfg.compressor == "none":
        return None
    if cfg.compressor == "zstd":
        return [ZstdCodec(level=cfg.level)]
    shuffle = BloscShuffle.bitshuffle if np.dtype(dtype).itemsize == 1 else BloscShuffle.shuffle
    cname = "zstd" if cfg.compressor == "blosc-zstd" else "lz4"
    return [BloscCodec(cname=cname, clevel=cfg.level, shuffle=shuffle, typesize=np.dtype(dtype).itemsize)]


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
                       compressors=None, fill_value=False, config={"write_empty_chunks": write_empty_chunks})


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
                          compressors=None, fill_value=fill, config=cfg)
    root.create_array("complete", shape=(n,), dtype=np.bool_, chunks=(1,), chunk_key_encoding=CHUNK_KEYS,
                      compressors=None, fill_value=False, config=cfg)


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
        if not (overwrite or is_unfinished(path)):
            raise InputError(f"{path}: already exists; pass overwrite=True (--overwrite) to replace it")
    where.remove()
