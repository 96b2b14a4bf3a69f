"""Cost labels and the downstream costmap: the label bars on the built-in world, and timings.

Labels (``labels``): a world of the built-in simulator is built and driven (no sensors are
rendered: the labels need only the IMU, the poses and, for scoring, the true classes), the HDIF
cost series is computed, and the tyre footprint of the future path is labelled in the 30 m x 8 m
2 cm ego grid of a pose every second. Printed: the mean cost of the labelled cells by true terrain
class and driven-speed stratum (the bars: rocks / bushes above trail; > 8 m/s above 0-4 m/s on the
same class), and a controlled speed comparison: the same world driven again with the top speed
capped at ``--slow-mps`` (same ground, same normalisation statistics), mean cost per class.

Timings (``timing``), on random-weight generators at ``base_channels`` 16 and random maps of the
demo grid (400 x 1500) and the paper grid (1500 x 1500): stage-1 features
(:class:`dbff.downstream.costnet.FrozenEncoder`, Bayes-UNet/e2), a model forward, the MLP on every cell, MLP training steps
per second, and the labelling time per sample. One evaluation sample costs about
``(3 + n_models) x stage-1 features + n_models x forward`` plus the MLP; training costs one encode per
sample plus the steps. With ``--store`` (labelled) and ``--encoder`` (a checkpoint) the real
``train_costmap`` / ``evaluate_costmap`` are timed too.

    python benchmarks/bench_costmap.py                   # 150 m drive, seeds 0 and 1, timings
    python benchmarks/bench_costmap.py --smoke           # 40 m, small maps
    python benchmarks/bench_costmap.py --store data/train.zarr --encoder train/bayes/last.ckpt
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, median_time, parser  # noqa: E402
from dbff.downstream.bandpower import CostConfig, fit_stats, run_costs
from dbff.downstream.costs import sample_costs, speed_bin, speed_bin_names
from dbff.geometry import Trajectory  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.sources.base import Run, TimeSeries  # noqa: E402

BENCH = "costmap"


def _world_run(world, drive, name: str) -> Run:
    """A Run of a simulated drive with the true poses (so labels and true classes align exactly)."""
    from dbff.sources.sim.vehicle import pose_array

    times = np.arange(int(np.floor(drive.t[-1] * 10)) + 1) / 10.0
    poses = Trajectory.from_array(pose_array(drive, times))
    imu = TimeSeries(drive.imu[:, 0], drive.imu[:, 1:], ("wx", "wy", "wz", "ax", "ay", "az"), "rad/s, m/s^2")
    return Run(name, poses, [], imu=imu)


def _label_classes(run: Run, terrain, cfg: CostConfig, stats, grid: BevGrid, every_s: float, sums: dict) -> float:
    """Accumulate cost sums by (class, speed stratum) over poses every ``every_s``; returns s/sample."""
    series = run_costs(run, cfg)
    cost = series.cost(cfg, stats)
    x, y = grid.cell_centers()
    times = np.arange(run.poses.t[0] + 1.0, run.poses.t[-1] - 3.0, every_s)
    t0 = time.perf_counter()
    for t in times:
        layers = sample_costs(run, series, cost, grid, float(t), cfg)
        ego = run.poses.ego_frame(float(t))
        c, s = np.cos(ego.yaw), np.sin(ego.yaw)
        i, j, inside = terrain.cell_of(ego.xyz[0] + c * x - s * y, ego.xyz[1] + s * x + c * y)
        cls = np.where(inside, terrain.cls[i, j], 255)
        m = np.isfinite(layers.cost)
        k, v, b = cls[m], layers.cost[m].astype(np.float64), speed_bin(layers.speed_mps[m])
        for kk in np.unique(k):
            for bb in (-1, 0, 1, 2):
                sel = (k == kk) & ((b == bb) if bb >= 0 else True)
                acc = sums.setdefault((int(kk), bb), [0.0, 0])
                acc[0] += float(v[sel].sum())
                acc[1] += int(sel.sum())
    return (time.perf_counter() - t0) / max(len(times), 1)


def labels(seeds: list[int], length_m: float, slow_mps: float) -> None:
    from dbff.sources.sim import SimConfig
    from dbff.sources.sim.simulator import World
    from dbff.sources.sim.vehicle import simulate_drive
    from dbff.sources.sim.world import CLASS_NAMES

    cfg = CostConfig()
    grid = BevGrid(length_m=30.0, width_m=8.0, res_m=0.02, proximal_m=6.0)
    names = {**dict(enumerate(CLASS_NAMES)), 255: "outside"}
    bins = ["all", *speed_bin_names()]
    for seed in seeds:
        t0 = time.perf_counter()
        world = World(SimConfig(seed=seed, length_m=length_m))
        t_world = time.perf_counter() - t0
        run = _world_run(world, world.drive, f"seed{seed}")
        stats = fit_stats([run_costs(run, cfg)], cfg, [run.name])
        sums: dict = {}
        per_sample = _label_classes(run, world.terrain, cfg, stats, grid, 1.0, sums)
        emit(BENCH, "labels", "world_build_s", round(t_world, 2), "s", "World(cfg): terrain + drive", 1, seed=seed)
        emit(BENCH, "labels", "label_sample_s", round(per_sample, 4), "s", "sample_costs per pose, 400 x 1500 grid", 1, seed=seed)
        for (k, b), (s, n) in sorted(sums.items()):
            emit(BENCH, "labels", "mean_cost", round(s / n, 4) if n else None, "cost", "labelled cells by class x speed",
                 n, seed=seed, cls=names.get(k, str(k)), speed=bins[b + 1], stats_lo=stats.imu.lo, stats_hi=stats.imu.hi)
        # Same ground, slower: re-drive the world with the top speed capped, normalised alike.
        vcfg = world.cfg.vehicle
        slow_cfg = type(vcfg)(**{**vcfg.__dict__, "v_max_mps": slow_mps})
        slow = simulate_drive(slow_cfg, world.trail, world.terrain, length_m, np.random.default_rng([seed, 4]))
        for label, r in (("default", run), (f"vmax{slow_mps:g}", _world_run(world, slow, f"seed{seed}-slow"))):
            s2: dict = {}
            _label_classes(r, world.terrain, cfg, stats, grid, 1.0, s2)
            sp = r.poses.speed()
            for (k, b), (s, n) in sorted(s2.items()):
                if b == -1:
                    emit(BENCH, "labels", "mean_cost_by_drive", round(s / n, 4) if n else None, "cost",
                         "labelled cells by class, same world", n, seed=seed, drive=label, cls=names.get(k, str(k)),
                         mean_speed_mps=round(float(sp[sp > 0.5].mean()), 2))


def timing(smoke: bool) -> None:
    from dbff.downstream.costnet import CostMLP, FrozenEncoder, _fit
    from dbff.downstream.sections import CostmapConfig
    from dbff.models import create_model, proximal_px_for

    torch.set_num_threads(2)
    shapes = [(64, 400)] if smoke else [(400, 1500), (1500, 1500)]
    base = 4 if smoke else 16
    for H, W in shapes:
        model = create_model("bayes-unet-e2", base_channels=base, proximal_px=proximal_px_for(min(300, W // 4))).eval()
        enc = FrozenEncoder(model)
        x = torch.randn(1, 6, H, W)
        t_enc, _, _ = median_time(lambda: enc(x), repeats=1 if not smoke else 2, warmup=0)
        with torch.no_grad():
            t_fwd, _, _ = median_time(lambda: model(x), repeats=1 if not smoke else 2, warmup=0)
        f = enc(x)[0]
        mlp = CostMLP(f.shape[0]).eval()
        mask = torch.ones(H, W, dtype=torch.bool)
        t_mlp, _, _ = median_time(lambda: mlp.cells(f, mask, 6.0), repeats=2, warmup=0)
        emit(BENCH, "bayes-unet-e2", "encode_s", round(t_enc, 3), "s", "FrozenEncoder: encode with stage 1 only", 1,
             shape=[H, W], base_channels=base)
        emit(BENCH, "bayes-unet-e2", "forward_s", round(t_fwd, 3), "s", "BevModel forward (no grad)", 1, shape=[H, W], base_channels=base)
        emit(BENCH, "mlp", "dense_cells_s", round(t_mlp, 3), "s", "CostMLP on every cell of one map", 1, shape=[H, W])
    mlp = CostMLP(24)
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    n = 50_000
    X, V, Y = torch.randn(n, 24), torch.rand(n) * 12, torch.rand(n)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        steps = 20 if smoke else 200
        t0 = time.perf_counter()
        _fit(mlp, opt, X, V, Y, CostmapConfig(steps=steps), torch.Generator().manual_seed(0))
        emit(BENCH, "mlp", "train_steps_per_s", round(steps / (time.perf_counter() - t0), 1), "steps/s",
             "Adam steps, batch 4096 cells, 24 channels", steps, threads=threads)
    torch.set_num_threads(2)


def real(store: Path, encoder: Path, models: list[Path], max_samples: int | None) -> None:
    from dbff.downstream.costmap import train_costmap
    from dbff.downstream.sections import CostmapConfig
    from dbff.downstream.table2 import evaluate_costmap

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ck = train_costmap(encoder, [store], Path(tmp) / "cm", CostmapConfig(max_samples=max_samples), progress=False)
        emit(BENCH, "train_costmap", "wall_s", round(time.perf_counter() - t0, 2), "s", "features + MLP training", 1, store=str(store))
        t0 = time.perf_counter()
        res = evaluate_costmap(ck, models or [encoder], [store], Path(tmp) / "eval", max_samples=max_samples, progress=False)
        emit(BENCH, "evaluate_costmap", "wall_s", round(time.perf_counter() - t0, 2), "s", "Table II with its checks",
             res.info["samples"], per_sample_s=round(res.info["seconds_per_sample"], 2))


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--length", type=float, default=150.0, help="drive length (m) per seed")
    p.add_argument("--slow-mps", type=float, default=4.0, help="top speed (m/s) of the slow re-drive")
    p.add_argument("--skip-labels", action="store_true")
    p.add_argument("--skip-timing", action="store_true")
    p.add_argument("--store", type=Path, help="labelled store for the real train / evaluate timing")
    p.add_argument("--encoder", type=Path, help="encoder checkpoint for the real timing")
    p.add_argument("--model", type=Path, nargs="*", default=[], help="model checkpoints (default: the encoder's)")
    p.add_argument("--max-samples", type=int, default=None)
    a = p.parse_args()
    if not a.skip_labels:
        labels(a.seeds[:1] if a.smoke else a.seeds, 40.0 if a.smoke else a.length, a.slow_mps)
    if not a.skip_timing:
        timing(a.smoke)
    if a.store and a.encoder:
        real(a.store, a.encoder, a.model, a.max_samples)


if __name__ == "__main__":
    main()
