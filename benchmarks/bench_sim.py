"""The built-in world end to end: wall time of ``simulate()`` for a run, plus its output sizes.

Timed region: one ``simulate()`` call into a fresh folder: terrain build, the drive (suspension at
1 kHz, IMU, shocks, wheel speeds, odometry drift), every sensor frame (stereo, two VLP-32C sweeps,
Livox) and all writes, including the truth raster. Also reported: the world and drive build alone,
seconds per sensor frame, points per frame per stream, disk size, process CPU time (on shared
cores, CPU time well below 2 x wall means the process was waiting for a core) and peak RSS.

    python benchmarks/bench_sim.py                # 150 m run (the issue's bar: under 5 min on 2 cores)
    python benchmarks/bench_sim.py --length 40
    python benchmarks/bench_sim.py --smoke        # 3 m with low-resolution sensors, seconds
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, parser  # noqa: E402
from dbff.sources.sim import SimConfig, simulate  # noqa: E402
from dbff.sources.sim.config import LivoxConfig, StereoConfig, VelodyneConfig, WorldConfig  # noqa: E402
from dbff.sources.sim.simulator import World  # noqa: E402


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _smoke_cfg() -> SimConfig:
    return SimConfig(
        length_m=3.0,
        world=WorldConfig(half_width_m=10.0, ahead_m=15.0, behind_m=3.0),
        stereo=StereoConfig(decimation=8, max_range_m=15.0, sample_rings_m=(3.0, 6.0, 10.0)),
        velodyne=VelodyneConfig(n_azimuth=360, max_range_m=15.0, sample_rings_m=(5.0, 10.0)),
        livox=LivoxConfig(points_per_frame=1000, max_range_m=15.0, bin_deg=1.0, sample_rings_m=(5.0, 10.0)),
    )


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--length", type=float, default=150.0, help="metres to drive (default 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="frame-rendering processes (default 2)")
    args = p.parse_args()
    cfg = _smoke_cfg() if args.smoke else SimConfig(seed=args.seed, length_m=args.length)
    impl = "dbff.sim"
    region_world = "World(cfg): trail, terrain raster, drive, drift (no sensors, no writes)"
    t0 = time.perf_counter()
    World(cfg)
    emit("sim", impl, "world_build_s", round(time.perf_counter() - t0, 2), "s", region_world, 1,
         length_m=cfg.length_m)
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        out = Path(tmp) / "run"
        t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
        simulate(cfg, out, progress=False, workers=args.workers)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0 + _children_cpu() - k0  # frame workers are child processes
        meta = json.loads((out / "run.json").read_text())
        n_frames = meta["streams"][0]["n_frames"] if meta["streams"] else 0
        region = "simulate(cfg, out): world, drive, all sensor frames, all writes"
        emit("sim", impl, "simulate_s", round(wall, 2), "s", region, 1, length_m=cfg.length_m,
             cpu_s=round(cpu, 2), workers=args.workers)
        emit("sim", impl, "s_per_frame", round(wall / max(n_frames, 1), 3), "s", region, n_frames)
        for s in meta["streams"]:
            counts = np.diff(np.load(out / "streams" / s["name"] / "offsets.npy"))
            emit("sim", impl, f"points_per_frame.{s['name']}", int(np.median(counts)), "points",
                 "median over frames", len(counts))
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        truth = sum(f.stat().st_size for f in (out / "truth").rglob("*") if f.is_file())
        emit("sim", impl, "disk_bytes", size, "B", "run folder", 1, truth_bytes=truth)
        emit("sim", impl, "peak_rss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "B",
             "process peak RSS", 1)


if __name__ == "__main__":
    main()
