"""What other encodings of a format-3 store's input and label layers would take, on the same pairs:
bytes per pair of each variant and what encoding a pair costs in it. A measurement for choosing a
next format, not a format: nothing here is read back by dbff.

Source: ``--store PATH`` (a format-3 store, e.g. from ``bench_generate.py --keep-store``), else
(``--smoke``) a synthetic run of the test-suite generated into a temporary store at 8 m x 8 m.
``--max-pairs`` complete pairs, evenly spread, are read as stored (each row block's packed colour
and height, the counts) and encoded again, block by block, with numcodecs (the codecs zarr's own
wrap), in each variant:

``format 3``
    the store's own codecs (colour zstd; height byte-shuffled, counts bit-shuffled, blosc-zstd),
    at the store's level: checked against the chunk files' bytes on disk for the same pairs
    (``harness_ratio``; the benchmark fails beyond 1 %), so every other variant is measured the
    same way.
``zstd level L``
    the same filters at a higher compression level.
``colour interleaved``
    the packed colour of a block as ``(cell, channel)`` rather than ``(channel, cell)``.
``label as residual``
    the label's colour and height, where the input observed a cell (the label's cells include
    the input's), stored as the difference from the input's value (modulo 2**8 / 2**16; the
    reader has the input's decoded values and both counts, so this is lossless); elsewhere as is.
``best lossless``
    interleaved and residual colour, residual height, at level 3 (level 9 costs ~20x the
    encode time of level 1 on 2 cm pairs, too much for a generator).
``lossy colour B bits``
    the best lossless variant on colour cut to its top ``B`` bits (the reader would restore the
    middle of each step): a reference for what a stated colour quantisation would buy, with its
    maximum and RMS error in 8-bit levels over the observed cells (``colour_error_*``).

Reported per variant (``impl``): ``store_bytes_per_pair`` (the variant's input and label layers
plus the store's metadata chunks per pair, as on disk) and ``encode_s_per_pair`` (median over the
pairs, one thread: numcodecs' blosc is told to use one). The truth layers (simulated runs only)
are not counted: a real log has none.

    python benchmarks/bench_codecs.py --store /tmp/roam31.zarr --max-pairs 40
    python benchmarks/bench_codecs.py --smoke
"""

from __future__ import annotations

import logging
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import chunk_bytes, emit, load_average, parser  # noqa: E402
from dbff.dataset.layout import pack, unpack  # noqa: E402
from dbff.dataset.store import DatasetStore  # noqa: E402

BENCH = "codecs"
SECTIONS = ("input", "label")


@dataclass(frozen=True)
class Variant:
    name: str
    level: int | None = None
    """Compression level (None: the store's)."""
    interleave: bool = False
    residual: bool = False
    colour_bits: int = 8


def variants() -> list[Variant]:
    return [Variant("format 3"), Variant("zstd level 3", level=3), Variant("zstd level 9", level=9),
            Variant("colour interleaved", interleave=True), Variant("label as residual", residual=True),
            Variant("best lossless", level=3, interleave=True, residual=True),
            Variant("lossy colour 7 bits", level=3, interleave=True, residual=True, colour_bits=7),
            Variant("lossy colour 6 bits", level=3, interleave=True, residual=True, colour_bits=6)]


def _codec(kind: str, level: int, typesize: int) -> Callable[[np.ndarray], int]:
    """Compressed bytes of an array with one of format 3's codec chains (plus its 4-byte checksum)."""
    from numcodecs import Blosc, Zstd

    if kind == "zstd":
        c = Zstd(level=level)
    else:
        c = Blosc(cname="zstd", clevel=level, shuffle=Blosc.SHUFFLE if kind == "byte" else Blosc.BITSHUFFLE,
                  blocksize=0)
    return lambda a: len(c.encode(np.ascontiguousarray(a).view(np.uint8).reshape(-1) if kind == "zstd"
                                  else np.ascontiguousarray(a))) + 4


def _blocks(store: DatasetStore, slot: int) -> dict[str, dict[str, np.ndarray]]:
    """The stored (packed) arrays of one pair, and the cells each packed layer holds."""
    out = {}
    for s in SECTIONS:
        d = {name.split("/")[-1]: np.asarray(store.array(name)[slot]) for name in store.array_names()
             if name.startswith(s + "/") and name.split("/")[-1] != "complete"}
        d["rgb_cells"] = d["count_stereo"] > 0  # the mapper's defaults: colour from stereo, height from LiDAR
        d["height_cells"] = d["count_lidar"] > 0
        out[s] = d
    return out


def _rows(store: DatasetStore) -> int:
    return int(store.array("input/rgb").attrs["packed_rows"])


def encode_pair(pair: dict[str, dict[str, np.ndarray]], v: Variant, level: int, rows: int) -> tuple[int, list[np.ndarray]]:
    """Bytes of one pair's input and label layers in variant ``v``, and the colour errors (levels)."""
    lv = level if v.level is None else v.level
    zstd, byte, bit = _codec("zstd", lv, 1), _codec("byte", lv, 2), _codec("bit", lv, 2)
    total, errs = 0, []
    full = {s: {k: unpack(pair[s][k], pair[s][c], rows) for k, c in (("rgb", "rgb_cells"), ("height_mm", "height_cells"))}
            for s in SECTIONS}
    H = pair["input"]["count_stereo"].shape[0]
    for s in SECTIONS:
        d = pair[s]
        for r0 in range(0, H, rows):
            blk = slice(r0, r0 + rows)
            rgb, hgt = full[s]["rgb"][:, blk], full[s]["height_mm"][blk]
            rc, hc = d["rgb_cells"][blk], d["height_cells"][blk]
            if v.colour_bits < 8:
                step = 1 << (8 - v.colour_bits)
                q = (rgb // step) * step + step // 2
                q = np.where(rc, q, 0).astype(np.uint8)
                errs.append((q.astype(np.int16) - rgb)[:, rc].reshape(-1))
                rgb = q
            if v.residual and s == "label":
                ic, ih = pair["input"]["rgb_cells"][blk], pair["input"]["height_cells"][blk]
                prev = full["input"]["rgb"][:, blk]
                if v.colour_bits < 8:
                    step = 1 << (8 - v.colour_bits)
                    prev = np.where(ic, (prev // step) * step + step // 2, 0).astype(np.uint8)
                prev_h = full["input"]["height_mm"][blk]
                res, res_h = np.where(ic, rgb - prev, rgb), np.where(ih, hgt - prev_h, hgt)  # uint8 / int16 wrap
                if not (np.array_equal(np.where(ic, res + prev, res), rgb)
                        and np.array_equal(np.where(ih, res_h + prev_h, res_h), hgt)):
                    raise SystemExit("the label's residual does not decode to the label")  # (it is modular arithmetic)
                rgb, hgt = res, res_h
            # (zero outside its cells: the input's cells lie inside the label's, quantised colour is cut to them)
            prgb = pack(rgb, rc, rows, f"{s}/rgb").reshape(3, -1)
            if v.interleave:
                n = int(np.count_nonzero(rc))
                prgb = np.concatenate([prgb[:, :n].T.reshape(-1), prgb[:, n:].reshape(-1)])
            total += zstd(prgb) + byte(pack(hgt, hc, rows, f"{s}/height_mm"))
            total += bit(d["count_stereo"][blk]) + bit(d["count_lidar"][blk])
    return total, errs


def _slot_bytes(path: Path, slot: int) -> int:
    """Bytes on disk of one pair's input and label chunks (chunk keys ``c.<slot>.*``)."""
    return sum(chunk_bytes(path, s, f"c.{slot}.*") for s in SECTIONS)


def _smoke_store(tmp: Path) -> Path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _synthetic import SMALL_GRID, make_run
    from dbff.dataset.store import StoreConfig
    from dbff.fusion.generate import generate
    from dbff.fusion.mapping import MapperConfig
    from dbff.sections import FusionConfig

    out = tmp / "smoke.zarr"
    generate([make_run(duration_s=8.0)], out, SMALL_GRID, MapperConfig(), FusionConfig(sample_every_frames=5, future_m=6.0),
             StoreConfig(format=3), progress=False)
    return out


def main() -> None:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--store", type=Path, default=None, help="a format-3 store (required unless --smoke)")
    p.add_argument("--max-pairs", type=int, default=40, help="pairs to measure (evenly spread over the store)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from numcodecs import blosc

    blosc.set_nthreads(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench_codecs_"))
    try:
        path = _smoke_store(tmp) if args.smoke else args.store
        if path is None:
            p.error("--store is required (or --smoke)")
        store = DatasetStore.open(path)
        if store.format != 3:
            raise SystemExit(f"{path}: format_version {store.format}, not 3")
        level = int(store.attrs["store"].get("level", 1))
        mapper = store.attrs.get("mapper", {})
        if mapper.get("rgb_source", "stereo") != "stereo" or mapper.get("height_source", "lidar") != "lidar":
            raise SystemExit(f"{path}: measured only for the mapper's default sources (stereo colour, LiDAR height)")
        done = store.complete_indices()
        slots = done[np.unique(np.linspace(0, len(done) - 1, min(args.max_pairs, len(done))).round().astype(int))]
        rows = _rows(store)
        meta = (chunk_bytes(path, "meta") + chunk_bytes(path, "complete")) / store.n
        disk = sum(_slot_bytes(path, int(s)) for s in slots) / len(slots)
        common = dict(timed_region="numcodecs encode of one pair's input and label layers", n=len(slots), level=level,
                      rows_per_chunk=rows, source="synthetic" if args.smoke else str(path.name), load_average=load_average())
        emit(BENCH, "on disk", "store_bytes_per_pair", round(disk + meta), "B", **common)
        pairs = [_blocks(store, int(s)) for s in slots]
        for v in variants():
            sizes, walls, errs = [], [], []
            for pair in pairs:
                t0 = time.perf_counter()
                b, e = encode_pair(pair, v, level, rows)
                walls.append(time.perf_counter() - t0)
                sizes.append(b)
                errs += e
            extra = {}
            if v.name == "format 3":  # the harness must measure what the store holds
                extra["harness_ratio"] = round(float(np.mean(sizes)) / disk, 4)
                if abs(extra["harness_ratio"] - 1) > 0.01:
                    raise SystemExit(f"format 3 re-encoded is {extra['harness_ratio']}x its bytes on disk: "
                                     "the harness does not reproduce the store's codecs")
            if errs:
                e = np.abs(np.concatenate(errs).astype(np.float64))
                extra.update(colour_error_max=float(e.max()), colour_error_rms=round(float(np.sqrt(np.mean(e**2))), 3))
            emit(BENCH, v.name, "store_bytes_per_pair", round(float(np.mean(sizes)) + meta), "B", lossless=v.colour_bits == 8,
                 **extra, **common)
            emit(BENCH, v.name, "encode_s_per_pair", round(statistics.median(walls), 4), "s", **common)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
