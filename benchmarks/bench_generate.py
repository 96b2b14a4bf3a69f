"""Future-fusion dataset generation end to end: pairs/s, points/s and peak RSS of ``generate()``,
and the same runs generated with Ray on 1 and 2 workers (``generate_distributed``), in one process.

Source: ``--run PATH`` (an existing run folder, e.g. from ``dbff simulate``), else the built-in
simulator when it is importable (``dbff.sources.sim``: an 80 m run simulated into a temporary
folder first, untimed; minutes on 2 cores), else ``--runs`` synthetic runs of the test-suite
(``tests/_synthetic.py``: procedural ground, a coloured stereo stream and a LiDAR stream with
per-point times, different seeds), written untimed as plain-folder runs (``.npy`` clouds,
``tests/_formats.py``); the ``impl`` field says which. Every path (serial and Ray) opens the runs
from disk. Timed region: one ``generate()`` call into a fresh store: planning, frame loading and
registration, input and label mapping, truth sampling and the zarr writes (compressed), i.e. what
``dbff generate`` spends per pair.

Reported: ``pairs_per_s``, ``points_per_s`` (points handed to the mapper, input + label),
``s_per_pair``, ``peak_rss`` (the process's peak RSS, getrusage) and ``rss_growth`` (peak RSS
growth during the call, psutil thread every 1 ms), plus ``store_bytes_per_pair`` (compressed size
on disk). Ray (skipped with a ``skipped`` line when ray is not installed): one local session with
2 CPUs started untimed (``ray_start_s``) and its worker processes warmed up (torch, zarr and dbff
imported); then ``generate_distributed(workers=1)`` and ``(workers=2)`` into fresh stores, each
timed end to end (planning tasks, generation tasks, the driver's bookkeeping): ``pairs_per_s``,
``points_per_s``, ``s_per_pair`` and ``speedup_vs_serial`` (serial wall / Ray wall, same run).
Ray workers use 1 torch thread each; the serial path is timed at ``--threads`` and at 1 thread
(``impl ... threads=1``, ratio ``speedup_vs_serial_threads1``): on shared cores extra threads can
cost more than they give. Each Ray store is checked
byte-identical to the serial one (the benchmark fails otherwise). ``--repeats N`` times each path N
times, interleaved (serial, 1 worker, 2 workers, serial, ...), and reports the medians (every wall
time is in ``walls_s``); peak RSS and store size come from the first serial call. The serial
path at 1 thread is also reported as ``pairs_per_s_per_core``.

``--profile`` first builds every pair once more, serially, timing its stages (``profile_s[...]``:
the frames, the input map, the label map, the truth layers, the record and its writes; medians,
with each stage's share). ``--no-truth`` opens the runs without their truth layers, as a real
log is (the store then holds none). ``--keep-store DIR`` keeps a copy of the first serial store
(compare two commits' stores with ``compare_stores.py``).

    python benchmarks/bench_generate.py                      # default 30 m x 30 m grid at 2 cm
    python benchmarks/bench_generate.py --run runs/sim0      # an existing run
    python benchmarks/bench_generate.py --synthetic --runs 3 # synthetic runs at the default grid
    python benchmarks/bench_generate.py --smoke              # synthetic, 8 m x 8 m at 4 cm, seconds
    python benchmarks/bench_generate.py --run runs/sim0 --no-ray --threads 1 --no-truth --profile

``--smoke`` always uses the synthetic runs: simulating even a short run takes minutes.
"""

from __future__ import annotations

import logging
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RssPeak, emit, load_average, parser  # noqa: E402
from dbff.dataset.store import StoreConfig  # noqa: E402
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.sections import FusionConfig

BENCH = "generate"


def _sim_run(tmp: Path) -> Path | None:
    """A simulated run folder (None if the simulator is not available)."""
    try:
        from dbff.sources.sim import SimConfig, simulate
    except ImportError:
        return None
    out = tmp / "sim"
    simulate(SimConfig(seed=0, length_m=80.0), out, progress=False)
    return out


def _synthetic_runs(tmp: Path, smoke: bool, n: int) -> list[Path]:
    """``n`` synthetic runs (different seeds, straight and curved) written as plain-folder runs."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _formats import write_folder
    from _synthetic import make_run

    paths = []
    for k in range(n):
        curve = (None, 40.0, -60.0)[k % 3]
        if smoke:
            run = make_run(f"synth{k}", duration_s=10.0, speed=2.0, curve_radius=curve, n_stereo=2000,
                           n_lidar=2000, seed=k)
        else:
            # Per 10 Hz frame: a dense stereo cloud and one spinning LiDAR sweep with per-point times.
            run = make_run(f"synth{k}", duration_s=20.0, speed=4.0, curve_radius=curve, n_stereo=60_000,
                           n_lidar=30_000, reach_m=32.0, seed=k)
        # Frame folders named "stereo"/"lidar" keep their kinds; the folder reader's per-point
        # time field keeps the LiDAR sweeps' dt_s.
        write_folder(run, tmp / run.name, "pcd_binary", point_time=True)
        paths.append(tmp / run.name)
    return paths


def _serial(paths: list[Path], grid, fusion, store: Path, device: str):
    """One serial ``generate()`` into a fresh store: (wall s, summary)."""
    t0 = time.perf_counter()
    summary = generate([_open(p) for p in paths], store, grid, MapperConfig(), fusion, StoreConfig(),
                       progress=False, device=device)
    return time.perf_counter() - t0, summary


NO_TRUTH = False
"""``--no-truth``: open every run without its truth layers (what a real log gives)."""


def _open(path: Path):
    import dataclasses

    from dbff.sources import open_run

    run = open_run(path)
    return dataclasses.replace(run, truth=None, true_poses=None) if NO_TRUTH else run


def _profile(paths: list[Path], grid, fusion, tmp: Path, impl: str) -> None:
    """Where one pair's time goes, serial, at the current torch threads: per pair, the frames
    (loading, registration, selection and concatenation), the input map, the label map, the truth
    layers, and the record (compression and the zarr writes); medians over the pairs after the
    first of each run (which registers the frames later pairs share)."""
    from dbff.dataset.store import DatasetStore
    from dbff.fusion.generate import _plan
    from dbff.fusion.mapping import LocalMapper
    from dbff.fusion.pairs import PairBuilder, sample_record

    runs = [_open(p) for p in paths]
    _, names, planned = _plan(runs, grid, fusion)
    store = DatasetStore.open_or_create(tmp / "profile.zarr", plan=planned.samples, run_names=names, grid=grid,
                                        mapper_cfg=MapperConfig(), fusion_cfg=fusion, store_cfg=StoreConfig(),
                                        with_truth=all(r.truth is not None and r.true_poses is not None for r in runs))
    mapper, builder = LocalMapper(grid, MapperConfig()), None
    parts: dict[str, list[float]] = {k: [] for k in ("frames", "input map", "label map", "truth", "record and write")}
    for smp in planned.samples:
        run = runs[smp.run_index]
        first = builder is None or builder.run is not run
        builder = PairBuilder(run, mapper, fusion) if first else builder
        t = [time.perf_counter()]
        maps = builder.build(smp, stamps=t)
        store.write_sample(sample_record(smp, maps, run))
        t.append(time.perf_counter())
        if not first:
            for v, a, b in zip(parts.values(), t, t[1:]):
                v.append(b - a)
    region = f"one pair, serial, {torch.get_num_threads()} torch threads, grid {grid.n_rows}x{grid.n_cols}"
    total = sum(statistics.median(v) for v in parts.values() if v)
    for name, v in parts.items():
        if v:
            med = statistics.median(v)
            emit(BENCH, impl, f"profile_s[{name}]", med, "s", region, len(v), share=round(med / total, 3))


def _distributed(paths: list[Path], grid, fusion, store: Path, workers: int):
    """One ``generate_distributed()`` into a fresh store, in the running Ray session: (wall s, summary)."""
    from dbff.fusion.distributed import generate_distributed

    t0 = time.perf_counter()
    summary = generate_distributed([str(p) for p in paths], store, grid, MapperConfig(), fusion, StoreConfig(),
                                   progress=False, workers=workers)
    return time.perf_counter() - t0, summary


def _start_ray(impl: str):
    """A local Ray session with 2 CPUs and both worker processes started (untimed), or None."""
    try:
        import ray
    except ImportError:
        emit(BENCH, f"{impl} ray", "skipped", "ray not installed (pip install 'dbff[ray]')", "", "", 0)
        return None
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    warm = ray.remote(num_cpus=1)(_warm_up)
    ray.get([warm.remote() for _ in range(2)])
    emit(BENCH, f"{impl} ray", "ray_start_s", time.perf_counter() - t0, "s",
         "ray.init(num_cpus=2) + 2 worker processes importing torch, zarr and dbff (untimed elsewhere)", 2)
    return ray


def _warm_up() -> int:
    import torch
    import zarr  # noqa: F401  (dbff.dataset.store imports it lazily)

    import dbff.dataset.store  # noqa: F401
    import dbff.fusion.mapping  # noqa: F401
    import dbff.fusion.pairs  # noqa: F401
    import dbff.sources.folder  # noqa: F401

    return torch.get_num_threads()


def _arrays(path: Path) -> dict[str, str]:
    """A sha256 of every array of a store, read one sample at a time: equal digests mean equal
    bytes. (Holding the arrays themselves took about 40 MB per 2 cm pair: 12 GB of the 17 GB peak
    on a 290-pair drive, for a comparison the serial-only run never made.)"""
    import hashlib

    from dbff.dataset.store import DatasetStore

    store = DatasetStore.open(path)
    digests = {}
    for name in store.array_names():
        a, h = store.group[name], hashlib.sha256()
        for i in range(a.shape[0]):
            h.update(a[i].tobytes())
        digests[name] = h.hexdigest()
    return digests


def _emit_rates(impl: str, region: str, walls: list[float], loads: list[float], summary) -> float:
    """pairs/s, s/pair and points/s from the median wall time; returns that median. ``loads``: the
    1-minute load average right after each timed call."""
    wall, n = statistics.median(walls), summary.written
    emit(BENCH, impl, "pairs_per_s", n / wall, "pairs/s", region, n, walls_s=[round(w, 3) for w in walls],
         load_average=[round(x, 2) for x in loads])
    if region.endswith(" 1 torch threads"):  # one process on one thread: one core's rate
        emit(BENCH, impl, "pairs_per_s_per_core", n / wall, "pairs/s/core", region, n)
    emit(BENCH, impl, "s_per_pair", wall / max(n, 1), "s", region, n)
    emit(BENCH, impl, "points_per_s", summary.points_mapped / wall, "points/s", region, summary.points_mapped)
    return wall


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", action="store_true", help="use the synthetic runs even if the simulator exists")
    p.add_argument("--run", type=Path, default=None, help="an existing run folder to generate from")
    p.add_argument("--every", type=int, default=5, help="fusion.sample_every_frames (full mode)")
    p.add_argument("--runs", type=int, default=2, help="number of synthetic runs")
    p.add_argument("--repeats", type=int, default=1, help="timed calls per path, interleaved; medians reported")
    p.add_argument("--no-ray", action="store_true", help="serial path only")
    p.add_argument("--no-truth", action="store_true", help="open the runs without their truth layers (as real logs)")
    p.add_argument("--profile", action="store_true", help="also time each stage of a pair (serial)")
    p.add_argument("--keep-store", type=Path, default=None,
                   help="copy the first serial store here (to compare stores of two commits: compare_stores.py)")
    args = p.parse_args()
    global NO_TRUTH
    NO_TRUTH = args.no_truth
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)

    if args.smoke:
        grid = BevGrid(length_m=8.0, width_m=8.0, res_m=0.04, proximal_m=2.0)
        fusion = FusionConfig(sample_every_frames=5, future_m=8.0)
    else:
        grid = BevGrid()
        fusion = FusionConfig(sample_every_frames=args.every)
    with tempfile.TemporaryDirectory(prefix="bench_generate_") as tmp_s:
        tmp = Path(tmp_s)
        if args.run is not None:
            paths, impl = [args.run], f"dbff.generate[run {args.run.name}]"
        elif not (args.smoke or args.synthetic) and (sim := _sim_run(tmp)) is not None:
            paths, impl = [sim], "dbff.generate[sim, 80 m]"
        else:
            paths = _synthetic_runs(tmp, args.smoke, args.runs)
            why = "smoke" if args.smoke else ("--synthetic" if args.synthetic else "simulator not importable")
            impl = f"dbff.generate[synthetic x{len(paths)}: tests/_synthetic.py, {why}]"

        if args.no_truth:
            impl += " no truth"
        if args.profile:
            _profile(paths, grid, fusion, tmp, impl)
        ref = tmp / "serial.zarr"
        with RssPeak() as rss:
            wall, summary = _serial(paths, grid, fusion, ref, args.device)
        if args.keep_store is not None:
            shutil.copytree(ref, args.keep_store, dirs_exist_ok=False)
        # The serial path at --threads, and at 1 thread (what each Ray worker uses) for a like-for-like ratio.
        threads = list(dict.fromkeys([args.threads, 1]))
        serial_walls: dict[int, list[float]] = {t: [] for t in threads}
        serial_walls[args.threads].append(wall)
        loads: dict[str, list[float]] = {f"t{t}": [] for t in threads}
        loads[f"t{args.threads}"].append(load_average())
        ray = None if args.no_ray or args.device != "cpu" else _start_ray(impl)
        reference = _arrays(ref) if ray is not None else None
        ray_walls: dict[int, list[float]] = {1: [], 2: []} if ray is not None else {}
        ray_summary = {}
        try:
            for r in range(args.repeats):
                for t in threads:
                    if r == 0 and t == args.threads:
                        continue  # the first call above
                    torch.set_num_threads(t)
                    store = tmp / f"serial-t{t}.zarr"
                    serial_walls[t].append(_serial(paths, grid, fusion, store, args.device)[0])
                    loads[f"t{t}"].append(load_average())
                    shutil.rmtree(store)
                torch.set_num_threads(args.threads)
                for workers in ray_walls:
                    store = tmp / f"ray{workers}.zarr"
                    wall, ray_summary[workers] = _distributed(paths, grid, fusion, store, workers)
                    if ray_summary[workers].failures or _arrays(store) != reference:
                        raise SystemExit(f"ray workers={workers}: store differs from the serial one "
                                         f"({ray_summary[workers].failures})")
                    ray_walls[workers].append(wall)
                    loads.setdefault(f"w{workers}", []).append(load_average())
                    shutil.rmtree(store)
        finally:
            if ray is not None:
                ray.shutdown()

        n = summary.written
        serial_wall = {}
        for t in threads:
            name = impl if t == args.threads else f"{impl} threads={t}"
            region = (f"generate() end to end into a fresh store, {len(paths)} runs, grid {grid.n_rows}x{grid.n_cols}, "
                      f"device {args.device}, {t} torch threads")
            serial_wall[t] = _emit_rates(name, region, serial_walls[t], loads[f"t{t}"], summary)
        region = f"generate() end to end, {args.threads} torch threads"
        # ru_maxrss is the process's peak since start (KiB on Linux), simulation included.
        emit(BENCH, impl, "peak_rss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "bytes",
             "process peak RSS (getrusage), driver process, whole benchmark", n)
        emit(BENCH, impl, "rss_growth", rss.peak_delta, "bytes", f"first call; {region}", n)
        size = sum(f.stat().st_size for f in ref.rglob("*") if f.is_file())
        emit(BENCH, impl, "store_bytes_per_pair", size / max(n, 1), "bytes", "compressed store on disk / pairs", n)
        for workers, s in ray_summary.items():
            name = f"{impl} ray workers={workers}"
            region = (f"generate_distributed(workers={workers}) end to end into a fresh store, {len(paths)} runs, "
                      f"{s.tasks} tasks, 1 torch thread per worker; store identical to the serial one")
            wall = _emit_rates(name, region, ray_walls[workers], loads[f"w{workers}"], s)
            for t in threads:
                emit(BENCH, name, "speedup_vs_serial" if t == args.threads else f"speedup_vs_serial_threads{t}",
                     serial_wall[t] / wall, "x", f"median serial ({t} torch threads) wall / median wall; {region}",
                     s.written)

if __name__ == "__main__":
    main()
