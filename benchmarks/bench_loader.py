"""Feeding training: strips/s, MB/s and bytes read per strip of ``BevPairDataset`` + ``DataLoader``
at the paper's grid and crop (30 m x 30 m at 2 cm, strips of 128 lateral rows x all 1500 columns).

Store: ``--store PATH`` (an existing dataset store, e.g. from ``dbff generate``), else a store
generated untimed from the synthetic runs of ``bench_generate.py`` (``tests/_synthetic.py``) at
the paper's grid; the ``impl`` field says which. The store's page cache is warmed by one untimed
pass (a training epoch reads the same samples again; a first read from a cold disk is slower).

Timed regions, each over ``--items`` strips drawn as training draws them (random windows, the
samples in a seeded shuffled order):

* ``one process``: ``dataset[i]`` then ``collate_batch`` (model units, as training's DataLoader
  does) in the calling process, i.e. the work of one DataLoader worker with nothing else;
  ``strips_per_s_per_worker`` and ``batch_s_per_worker`` (``--batch`` strips) come from it, and
  ``cpu_s_per_strip`` (the process's CPU time, all threads, with ``cpu_per_wall``: above 1 would
  mean a worker used more than one core).
* ``DataLoader(num_workers=w)``: for each ``w`` of ``--workers``, the loader training builds
  (fork-server workers, ``collate_batch``), timed from the first batch (worker start-up, which
  training pays once, excluded) to the last: ``strips_per_s`` and ``strips_per_s_per_worker``.

Bytes per strip (``bytes_read_per_strip``: compressed chunk files a strip touches, input and
label; ``bytes_decoded_per_strip``: those chunks decompressed; ``bytes_used_per_strip``: the
strip's own rows of those layers, in the store's dtypes) show what the chunk layout (``store.rows_per_chunk`` rows x the full width)
costs: a 128-row strip touches one or two 250-row chunks of every layer. ``read_mb_per_s`` is
compressed bytes read per second in the one-process region.

A worker feeds a training step when ``batch_s_per_worker`` / workers <= the step's time: with a
GPU step of S seconds at the same batch, ``train.num_workers`` = ceil(batch_s_per_worker / S)
(plus one to spare); ``--gpu-step-s S`` prints that number as ``workers_for_step`` (S is the
user's measurement, not this benchmark's).

    python benchmarks/bench_loader.py                    # synthetic store, paper grid, 128-row strips
    python benchmarks/bench_loader.py --store runs.zarr  # your own store
    python benchmarks/bench_loader.py --rows-per-chunk 32  # chunks shaped for the crop
    python benchmarks/bench_loader.py --format 2         # the store format before format 3
    python benchmarks/bench_loader.py --smoke            # 8 m x 8 m at 4 cm, seconds
"""

from __future__ import annotations

import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, parser  # noqa: E402
from dbff.dataset.store import DatasetStore  # noqa: E402
from dbff.dataset.torch_dataset import BevPairDataset  # noqa: E402
from dbff.training.module import collate_batch  # noqa: E402
from dbff.workers import start_method  # noqa: E402

BENCH = "loader"


def _synthetic_store(tmp: Path, smoke: bool, rows_per_chunk: int, fmt: int) -> Path:
    """A store generated (untimed) from ``bench_generate.py``'s synthetic runs at the paper's grid
    (smoke: 8 m x 8 m at 4 cm), ``rows_per_chunk`` lateral rows per chunk, format ``fmt``."""
    from bench_generate import _synthetic_runs
    from dbff.dataset.store import StoreConfig
    from dbff.fusion.generate import generate
    from dbff.fusion.mapping import MapperConfig
    from dbff.grid import BevGrid
    from dbff.sections import FusionConfig
    from dbff.sources import open_run

    if smoke:
        grid, fusion = BevGrid(length_m=8.0, width_m=8.0, res_m=0.04, proximal_m=2.0), FusionConfig(
            sample_every_frames=5, future_m=8.0)
    else:
        grid, fusion = BevGrid(), FusionConfig(sample_every_frames=10)
    paths = _synthetic_runs(tmp, smoke, 1 if smoke else 2)
    store = tmp / "store.zarr"
    generate([open_run(p) for p in paths], store, grid, MapperConfig(), fusion, StoreConfig(rows_per_chunk=rows_per_chunk,
                                                                                        format=fmt), progress=False)
    return store


def _chunk_bytes(store: DatasetStore, slot: int, row0: int, rows: int) -> tuple[int, int]:
    """(compressed bytes on disk, decoded bytes) of the input and label chunks that rows
    ``[row0, row0 + rows)`` of sample ``slot`` touch (one chunk per sample and row block)."""
    H = store.grid.shape[0]
    on_disk = decoded = 0
    for group in ("input", "label"):
        for name in store.array_names():
            if not name.startswith(group + "/"):
                continue
            a = store.group[name]
            axis = 1 + list(a.shape[1:]).index(H)  # the lateral-row axis (rows come before columns)
            per = a.chunks[axis]
            blocks = range(row0 // per, (row0 + rows - 1) // per + 1)
            chunk_items = math.prod(a.chunks[1:])
            for b in blocks:
                idx = [0] * a.ndim
                idx[0], idx[axis] = slot, b
                f = Path(store.path) / name / ("c." + ".".join(map(str, idx)))
                on_disk += f.stat().st_size
                decoded += chunk_items * a.dtype.itemsize
    return on_disk, decoded


def _used_bytes(store: DatasetStore, rows: int) -> int:
    """Bytes of the input and label layers of ``rows`` lateral rows in the store's own dtypes: what a
    strip needs decoded (``bytes_decoded_per_strip`` over this is the chunk layout's overhead)."""
    H = store.grid.shape[0]
    total = 0
    for name in store.array_names():
        if name.split("/")[0] in ("input", "label"):
            a = store.group[name]
            shape = list(a.shape[1:])
            shape[shape.index(H)] = rows  # the lateral-row axis (rows come before columns)
            total += math.prod(shape) * a.dtype.itemsize
    return total


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, default=None, help="an existing dataset store (default: a synthetic one)")
    p.add_argument("--strip-rows", type=int, default=128, help="lateral rows per strip (the paper's crop: 128)")
    p.add_argument("--batch", type=int, default=2, help="strips per batch (batch_s_per_worker)")
    p.add_argument("--items", type=int, default=96, help="strips per timed region")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="DataLoader worker counts to time")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the calling process")
    p.add_argument("--rows-per-chunk", type=int, default=None,
                   help="the synthetic store's store.rows_per_chunk (default: the store default, 250); not with --store")
    p.add_argument("--format", type=int, choices=(1, 2, 3), default=None,
                   help="the synthetic store's store.format (default: the store default, 3); not with --store")
    p.add_argument("--gpu-step-s", type=float, default=None,
                   help="your GPU's training step time at --batch (s): prints workers_for_step")
    args = p.parse_args()
    if args.format is not None and args.store is not None:
        p.error("--format applies to the synthetic store; an existing --store keeps its own format")
    if args.rows_per_chunk is not None and args.store is not None:
        p.error("--rows-per-chunk shapes the synthetic store; a --store keeps its own chunks")
    if args.rows_per_chunk is not None and args.rows_per_chunk < 1:
        p.error(f"--rows-per-chunk must be >= 1, got {args.rows_per_chunk}")
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    if args.smoke:
        args.strip_rows, args.items, args.workers = 32, 8, [1]

    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp_s:
        if args.store is not None:
            path, impl = args.store, f"BevPairDataset[{args.store.name}]"
        else:
            from dbff.dataset.store import StoreConfig

            rows_per_chunk = args.rows_per_chunk or StoreConfig().rows_per_chunk
            fmt = args.format or StoreConfig().format
            path = _synthetic_store(Path(tmp_s), args.smoke, rows_per_chunk, fmt)
            impl = (f"BevPairDataset[synthetic: bench_generate.py runs, {rows_per_chunk}-row chunks, format {fmt}"
                    + (", smoke]" if args.smoke else "]"))
        store = DatasetStore.open(path)
        H, W = store.grid.shape
        rows = min(args.strip_rows, H)
        data = BevPairDataset(path, crop=("strip", rows), seed=0)
        if len(data) == 0:
            raise SystemExit(f"{path}: no complete samples to read")
        order = np.random.default_rng(0).permutation(np.resize(np.arange(len(data)), args.items))
        shape = f"{rows} x {W} strips ({rows * store.grid.res_m:.2f} m x {W * store.grid.res_m:.0f} m at {store.grid.res_m * 100:g} cm)"
        for i in range(len(data)):  # untimed: page cache warm, as in a training epoch after the first
            data[i]

        read = decoded = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for start in range(0, len(order), args.batch):
            items = [data[int(i)] for i in order[start:start + args.batch]]
            collate_batch(items)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        for i in order:  # untimed bookkeeping: which chunks each strip touched
            row0, _ = data.window_of(int(i))
            r, d = _chunk_bytes(store, int(data.slots[int(i)]), row0, rows)
            read, decoded = read + r, decoded + d
        used = _used_bytes(store, rows) * len(order)
        n = len(order)
        region = (f"dataset[i] + collate_batch (model units), one process, {args.threads} torch thread(s), {shape}, "
                  f"{len(data)} samples, page cache warm")
        rate = n / wall
        emit(BENCH, impl, "strips_per_s_per_worker", rate, "strips/s", region, n, load_average=round(load_average(), 2))
        emit(BENCH, impl, "batch_s_per_worker", args.batch / rate, "s", f"{args.batch} strips; {region}", n)
        # zarr decodes a strip's chunks concurrently: the process's CPU time says whether one worker
        # used more than one core for it (cpu_per_wall > 1) or waited (< 1).
        emit(BENCH, impl, "cpu_s_per_strip", cpu / n, "s", f"process CPU time (all threads); {region}", n,
             cpu_per_wall=round(cpu / wall, 3))
        emit(BENCH, impl, "read_mb_per_s", read / wall / 1e6, "MB/s", f"compressed chunk bytes read; {region}", n)
        emit(BENCH, impl, "bytes_read_per_strip", read / n, "bytes", "compressed input + label chunk files a strip touches", n)
        emit(BENCH, impl, "bytes_decoded_per_strip", decoded / n, "bytes", "those chunks decompressed", n)
        emit(BENCH, impl, "bytes_used_per_strip", used / n, "bytes",
             "the strip's own rows of the input + label layers, in the store's dtypes", n)
        if args.gpu_step_s:
            emit(BENCH, impl, "workers_for_step", math.ceil(args.batch / rate / args.gpu_step_s), "workers",
                 f"ceil(batch_s_per_worker / {args.gpu_step_s} s, the step time given by --gpu-step-s)", n)

        for w in args.workers:
            loader = DataLoader(Subset(data, order.tolist()), batch_size=args.batch, num_workers=w,
                                collate_fn=collate_batch, multiprocessing_context=start_method())
            it = iter(loader)
            next(it)  # worker start-up (paid once per training run) is not timed
            t0 = time.perf_counter()
            got = sum(batch.x.shape[0] for batch in it)
            wall = time.perf_counter() - t0
            region = (f"DataLoader(num_workers={w}, batch {args.batch}, collate_batch, {start_method()} workers) "
                      f"from the first batch to the last, {shape}, page cache warm")
            emit(BENCH, f"{impl} workers={w}", "strips_per_s", got / wall, "strips/s", region, got,
                 load_average=round(load_average(), 2))
            emit(BENCH, f"{impl} workers={w}", "strips_per_s_per_worker", got / wall / w, "strips/s", region, got)


if __name__ == "__main__":
    main()
