"""Store size per pair, formats 1, 2 and 3 on the same maps: bytes per pair (with and without the
truth layers), bytes per layer, the height's quantisation error, and what writing and reading a
pair costs in each format.

Source: ``--run PATH`` (a run folder, e.g. from ``dbff simulate``; simulated runs carry truth), else
(``--smoke``) a synthetic run of the test-suite at 8 m x 8 m. The pairs are generated once, untimed,
into a format-1 store (``dbff generate``'s code path, the default 30 m x 30 m grid at 2 cm unless
``--grid``); each sample is then read back and written into a fresh store of each format
(:meth:`DatasetStore.write_sample`: encoding, compression, the writes). The format-1 copy is
checked to read back exactly the generated store's arrays, the format-2 copy the same fields
(height within half a millimetre) and the format-3 copy exactly the format-2 copy's fields, so
every size describes what the mapper computed.

Reported per format (``impl`` = ``format 1`` / ``2`` / ``3``): ``store_bytes_per_pair`` (chunk bytes
of the input and label layers and the metadata: no truth, what a real log gives),
``store_bytes_per_pair_with_truth``, ``layer_bytes_per_pair`` (one line per array),
``write_s_per_pair`` and ``read_s_per_pair`` (medians over the pairs: a whole input + label pair
read back and decoded); for format 2 (and so 3), ``height_quantisation_max_m`` and ``..._rms_m``
(against the mapper's float32, over every observed cell of input, label and truth).

    python benchmarks/bench_store.py --run runs/sim11               # 30 m x 30 m at 2 cm
    python benchmarks/bench_store.py --run runs/sim11 --max-pairs 8
    python benchmarks/bench_store.py --smoke
"""

from __future__ import annotations

import logging
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import chunk_bytes, emit, load_average, parser  # noqa: E402
from dbff.dataset.store import DatasetStore, SampleMeta, SampleRecord, StoreConfig  # noqa: E402
from dbff.fusion.generate import generate  # noqa: E402
from dbff.fusion.mapping import MapperConfig  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.sections import FusionConfig  # noqa: E402

BENCH = "store"


def _record(src: DatasetStore, slot: int) -> SampleRecord:
    m = src.read_meta(slot)
    meta = SampleMeta(run_index=int(m["run_index"]), frame_index=int(m["frame_index"]), time=float(m["time"]),
                      pose=m["pose"], yaw=float(m["yaw"]), speed=float(m["speed"]), pose_true=m["pose_true"])
    truth = src.read_layers("truth", slot) if src.with_truth else None
    return SampleRecord(slot, src.read_layers("input", slot), src.read_layers("label", slot), truth, meta)


class _Slot:
    """A plan entry with only a slot (the copies are never resumed, so their plan needs no identity)."""

    def __init__(self, slot: int) -> None:
        self.slot, self.run_name, self.index, self.t, self.t_start, self.t_end = slot, "", slot, 0.0, 0.0, 0.0


def _copy(src: DatasetStore, path: Path, fmt: int, level: int, mapper: MapperConfig,
          fusion: FusionConfig) -> tuple[DatasetStore, list[float], list[float]]:
    """Every complete sample of ``src`` written into a new store of format ``fmt``: the store, the
    write and read-back times per pair (s)."""
    dst = DatasetStore.create(path, plan=[_Slot(i) for i in range(src.n)], run_names=src.run_names, grid=src.grid,
                              mapper_cfg=mapper, fusion_cfg=fusion, store_cfg=StoreConfig(format=fmt, level=level),
                              with_truth=src.with_truth)
    writes, reads = [], []
    for slot in src.complete_indices().tolist():
        rec = _record(src, slot)
        t0 = time.perf_counter()
        dst.write_sample(rec)
        writes.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        dst.read_layers("input", slot)
        dst.read_layers("label", slot)
        reads.append(time.perf_counter() - t0)
    return dst, writes, reads


def main() -> None:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=None, help="a run folder to generate from (required unless --smoke)")
    p.add_argument("--grid", nargs=3, type=float, metavar=("LENGTH_M", "WIDTH_M", "RES_M"), default=None,
                   help="grid (default: the paper's 30 m x 30 m at 2 cm)")
    p.add_argument("--every", type=int, default=10, help="fusion.sample_every_frames")
    p.add_argument("--max-pairs", type=int, default=12, help="pairs to measure (evenly spread over the run)")
    p.add_argument("--level", type=int, default=1, help="store.level of both formats")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", type=Path, default=None, help="keep the stores here (default: a temporary folder)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_store_")) if args.work is None else args.work
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        if args.smoke:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from _synthetic import SMALL_GRID, make_run

            runs, grid, impl_src = [make_run(duration_s=8.0)], SMALL_GRID, "synthetic"
            fusion = FusionConfig(sample_every_frames=5, future_m=6.0)
        else:
            if args.run is None:
                p.error("--run is required (or --smoke)")
            from dbff.sources import open_run

            runs, impl_src = [open_run(args.run)], f"run {args.run.name}"
            grid = BevGrid(*args.grid) if args.grid else BevGrid()
            fusion = FusionConfig(sample_every_frames=args.every)
        load0 = load_average()
        ref_path = tmp / "generated_f1.zarr"
        t0 = time.perf_counter()
        generate(runs, ref_path, grid, MapperConfig(), fusion, StoreConfig(format=1, level=args.level), progress=False)
        gen_s = time.perf_counter() - t0
        ref = DatasetStore.open(ref_path)
        keep = np.unique(np.linspace(0, ref.n - 1, min(args.max_pairs, ref.n)).round().astype(int))
        flags = ref.complete_mask()
        if not args.smoke:  # measure only the spread pairs: mark the others incomplete in a copy
            sub = tmp / "measured_f1.zarr"
            if sub.exists():
                shutil.rmtree(sub)
            shutil.copytree(ref_path, sub)
            ref = DatasetStore.open(sub, mode="r+")
            drop = np.setdiff1d(np.flatnonzero(flags), keep)
            for slot in drop.tolist():
                ref.array("complete")[slot] = False
            ref = DatasetStore.open(sub)
        n = int(ref.complete_mask().sum())
        common = dict(timed_region="DatasetStore.write_sample / read_layers, per pair", n=n, source=impl_src,
                      grid=grid.to_dict(), level=args.level, with_truth=ref.with_truth, generate_s=round(gen_s, 1),
                      load_average=load0)
        stores = {}
        for fmt in (1, 2, 3):
            out = tmp / f"f{fmt}.zarr"
            if out.exists():
                shutil.rmtree(out)
            dst, writes, reads = _copy(ref, out, fmt, args.level, MapperConfig(), fusion)
            stores[fmt] = dst
            impl = f"format {fmt}"
            truth = chunk_bytes(out, "truth") if dst.with_truth else 0
            total = chunk_bytes(out)
            emit(BENCH, impl, "store_bytes_per_pair", round((total - truth) / n), "B", **common)
            emit(BENCH, impl, "store_bytes_per_pair_with_truth", round(total / n), "B", **common)
            for name in dst.array_names():
                if not name.startswith("meta") and name != "complete":
                    emit(BENCH, impl, "layer_bytes_per_pair", round(chunk_bytes(out, name) / n), "B", array=name, **common)
            emit(BENCH, impl, "write_s_per_pair", round(statistics.median(writes), 4), "s", walls_s=[round(w, 4) for w in writes],
                 **common)
            emit(BENCH, impl, "read_s_per_pair", round(statistics.median(reads), 4), "s", walls_s=[round(w, 4) for w in reads],
                 **common)
        # The format-1 copy is the generated store, byte for byte; format 2 reads the same fields, 3 as 2.
        f1, f2, f3 = stores[1], stores[2], stores[3]
        errs = []
        for slot in f1.complete_indices().tolist():
            for section in ("input", "label", *(("truth",) if f1.with_truth else ())):
                a, b, g = f1.read_layers(section, slot), f2.read_layers(section, slot), ref.read_layers(section, slot)
                c = f3.read_layers(section, slot)
                for name in a:
                    if not np.array_equal(b[name], c[name], equal_nan=b[name].dtype.kind == "f"):
                        raise SystemExit(f"format 3 differs from format 2: {section}/{name}, sample {slot}")
                    if not np.array_equal(a[name], g[name], equal_nan=a[name].dtype.kind == "f"):
                        raise SystemExit(f"format-1 copy differs from the generated store: {section}/{name}, sample {slot}")
                    if name == "height_m":
                        seen = np.isfinite(a[name]) & (a[name] != 0)
                        if not np.array_equal(np.isnan(a[name]), np.isnan(b[name])):
                            raise SystemExit(f"format 2 moved a NaN: {section}/height_m, sample {slot}")
                        errs.append(b[name][seen].astype(np.float64) - a[name][seen])
                    elif not np.array_equal(a[name], b[name]):
                        raise SystemExit(f"format 2 differs from format 1: {section}/{name}, sample {slot}")
        err = np.abs(np.concatenate(errs)) if errs else np.zeros(1)
        if err.max() > 0.0005 + 1e-6:
            raise SystemExit(f"format 2's height is {err.max():.6f} m from format 1's, above half a millimetre")
        emit(BENCH, "format 2", "height_quantisation_max_m", float(err.max()), "m", cells=int(err.size), **common)
        emit(BENCH, "format 2", "height_quantisation_rms_m", float(np.sqrt(np.mean(err**2))), "m", cells=int(err.size),
             **common)
    finally:
        if args.work is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
