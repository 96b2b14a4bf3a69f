"""Future-fusion dataset generation end to end: pairs/s, points/s and peak RSS of ``generate()``.

Source: ``--run PATH`` (an existing run folder, e.g. from ``dbff simulate``), else the built-in
simulator when it is importable (``dbff.sources.sim``: an 80 m run simulated into a temporary
folder first, untimed; minutes on 2 cores), else the synthetic run of the test-suite
(``tests/_synthetic.py``: procedural ground, a coloured stereo stream and a LiDAR stream with
per-point times, frames generated in memory before timing); the ``impl`` field says which. Timed region: one ``generate()`` call into a fresh
store: planning, frame loading and registration, input and label mapping, truth sampling and the
zarr writes (compressed), i.e. what ``dbff generate`` spends per pair.

Reported: ``pairs_per_s``, ``points_per_s`` (points handed to the mapper, input + label),
``s_per_pair``, ``peak_rss`` (the process's peak RSS, getrusage) and ``rss_growth`` (peak RSS
growth during the call, psutil thread every 1 ms), plus ``store_bytes_per_pair`` (compressed size on disk).

    python benchmarks/bench_generate.py                      # default 30 m x 30 m grid at 2 cm
    python benchmarks/bench_generate.py --run runs/sim0      # an existing run
    python benchmarks/bench_generate.py --smoke              # synthetic, 8 m x 8 m at 4 cm, seconds

``--smoke`` always uses the synthetic run: simulating even a short run takes minutes.
"""

from __future__ import annotations

import logging
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RssPeak, emit, parser  # noqa: E402

from dbff.fusion import FusionConfig, generate  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.mapping import MapperConfig  # noqa: E402
from dbff.store import StoreConfig  # noqa: E402

BENCH = "generate"


def _sim_run(tmp: Path):
    """A simulated run (None if the simulator is not available)."""
    try:
        from dbff.sources.sim import SimConfig, simulate
        from dbff.sources.sim.reader import open_run
    except ImportError:
        return None
    out = tmp / "sim"
    simulate(SimConfig(seed=0, length_m=80.0), out, progress=False)
    return open_run(out)


def _synthetic_run(smoke: bool):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _synthetic import make_run

    if smoke:
        run = make_run(duration_s=10.0, speed=2.0, n_stereo=2000, n_lidar=2000)
    else:
        # Per 10 Hz frame: a dense stereo cloud and one spinning LiDAR sweep with per-point times.
        run = make_run(duration_s=20.0, speed=4.0, n_stereo=60_000, n_lidar=30_000, reach_m=32.0)
    # Generate every frame now (untimed), as a reader would hand them over from disk: the
    # synthetic world's own exact per-point projection is not what is being measured.
    for stream in run.streams:
        frames = [stream.frame(i) for i in range(len(stream))]
        stream.loader = frames.__getitem__
    return run


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--synthetic", action="store_true", help="use the synthetic run even if the simulator exists")
    p.add_argument("--run", type=Path, default=None, help="an existing run folder to generate from")
    p.add_argument("--every", type=int, default=5, help="fusion.sample_every_frames (full mode)")
    args = p.parse_args()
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
            from dbff.sources import open_run

            run, impl = open_run(args.run), f"dbff.generate[run {args.run.name}]"
        elif args.smoke or args.synthetic:
            run, impl = None, ""
        else:
            run, impl = _sim_run(tmp), "dbff.generate[sim, 80 m]"
        if run is None:
            run = _synthetic_run(args.smoke)
            why = "smoke" if args.smoke else ("--synthetic" if args.synthetic else "simulator not importable")
            impl = f"dbff.generate[synthetic: tests/_synthetic.py, {why}]"
        store = tmp / "bench.zarr"
        with RssPeak() as rss:
            t0 = time.perf_counter()
            summary = generate(run, store, grid, MapperConfig(), fusion, StoreConfig(), progress=False,
                               device=args.device)
            wall = time.perf_counter() - t0
        n = summary.written
        region = f"generate() end to end into a fresh store, grid {grid.n_rows}x{grid.n_cols}, device {args.device}"
        emit(BENCH, impl, "pairs_per_s", n / wall, "pairs/s", region, n)
        emit(BENCH, impl, "s_per_pair", wall / max(n, 1), "s", region, n)
        emit(BENCH, impl, "points_per_s", summary.points_mapped / wall, "points/s", region, summary.points_mapped)
        # ru_maxrss is the process's peak since start (KiB on Linux), simulation included.
        emit(BENCH, impl, "peak_rss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "bytes",
             "process peak RSS (getrusage), up to the end of generate()", n)
        emit(BENCH, impl, "rss_growth", rss.peak_delta, "bytes", region, n)
        size = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
        emit(BENCH, impl, "store_bytes_per_pair", size / max(n, 1), "bytes", "compressed store on disk / pairs", n)


if __name__ == "__main__":
    main()
