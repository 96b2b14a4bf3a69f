"""Does the built-in world make the paper's problem? Observed fraction and error against the truth
by forward distance, input vs future-fusion label, at the default grid (30 m x 30 m at 2 cm).

Issue 2's bar, on a simulated run at the default grid and fusion settings:

* input observed fraction in the first 6 m >= 3x its observed fraction at 24-30 m;
* label observed fraction at 24-30 m >= 2x the input's;
* label height and RGB error against the true terrain at 24-30 m below the input's.

"Observed" is by the layer's own source (stereo for RGB, LiDAR for height) and by either
(``any``); each is printed. Errors are MAE over the cells each map observed (height: m; RGB: [0, 1]).

    python benchmarks/bench_world.py                       # seed 0, 150 m run (minutes)
    python benchmarks/bench_world.py --seeds 1 2 --length 100
    python benchmarks/bench_world.py --run runs/sim0       # an existing run
    python benchmarks/bench_world.py --smoke               # a 45 m run on a coarse grid (pipeline check only)
"""

from __future__ import annotations

import logging
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, parser  # noqa: E402
from dbff.config import from_dict  # noqa: E402
from dbff.dataset.store import DatasetStore  # noqa: E402
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.sections import FusionConfig
from dbff.sources import open_run  # noqa: E402
from dbff.sources.sim import SimConfig, simulate  # noqa: E402
from dbff.viz.profile import paper_problem_summary, range_profile  # noqa: E402
from dbff.viz.show import read_sample  # noqa: E402

BENCH = "world"


def measure(run_path: Path, grid: BevGrid, fusion: FusionConfig, tmp: Path, label: str) -> dict[str, float]:
    run = open_run(run_path)
    store_path = tmp / f"{run.name}-{label}.zarr"
    t0 = time.perf_counter()
    summary = generate(run, store_path, grid=grid, mapper_cfg=MapperConfig(), fusion_cfg=fusion, progress=False)
    gen_s = time.perf_counter() - t0
    store = DatasetStore.open(store_path)
    prof = range_profile((read_sample(store, int(i)) for i in store.complete_indices()), grid)
    out = paper_problem_summary(prof, grid)
    out["samples"] = summary.written
    out["generate_s"] = gen_s
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--length", type=float, default=150.0, help="run length (m)")
    p.add_argument("--run", type=Path, default=None, help="an existing run folder instead of simulating")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)

    grid = BevGrid()
    fusion = FusionConfig()
    sim_overrides: dict = {}
    if args.smoke:
        # Pipeline check only: a short run and a 10 cm grid; the bar is judged at the default grid.
        grid = BevGrid(res_m=0.1)
        args.length = 45.0
        args.seeds = args.seeds[:1]
        fusion = FusionConfig(sample_every_frames=4, past_s=2.0)
        sim_overrides = {"stereo": {"decimation": 8}, "velodyne": {"n_azimuth": 450}}
    impl = f"grid {grid.res_m * 100:g} cm, length {args.length:g} m"
    with tempfile.TemporaryDirectory(prefix="dbff-bench-world-") as tmp:
        tmp = Path(tmp)
        jobs = [(args.run, "given")] if args.run else []
        for seed in ([] if args.run else args.seeds):
            cfg = from_dict(SimConfig, {"seed": seed, "length_m": args.length, **sim_overrides})
            out = tmp / f"sim{seed}"
            t0 = time.perf_counter()
            simulate(cfg, out, progress=False)
            emit(BENCH, impl, "simulate_s", round(time.perf_counter() - t0, 2), "s", "simulate()", 1, seed=seed)
            jobs.append((out, f"seed{seed}"))
        for path, label in jobs:
            res = measure(path, grid, fusion, tmp, label)
            n = int(res.pop("samples"))
            emit(BENCH, impl, "generate_s", round(res.pop("generate_s"), 2), "s", "generate()", n, run=label)
            for k, v in res.items():
                emit(BENCH, impl, k, round(v, 5), "fraction" if "_obs_" in k else ("m" if "height" in k else "[0,1]"),
                     "range profile over all samples", n, run=label)
            ratios = {
                "input_near_over_far_any": res["input_obs_any_0_6m"] / max(res["input_obs_any_far"], 1e-12),
                "label_far_over_input_far_any": res["label_obs_any_far"] / max(res["input_obs_any_far"], 1e-12),
                "label_far_over_input_far_stereo": res["label_obs_stereo_far"] / max(res["input_obs_stereo_far"], 1e-12),
                "label_far_over_input_far_lidar": res["label_obs_lidar_far"] / max(res["input_obs_lidar_far"], 1e-12),
            }
            for k, v in ratios.items():
                emit(BENCH, impl, k, round(v, 3), "ratio", "range profile over all samples", n, run=label)
            bar = (
                ratios["input_near_over_far_any"] >= 3.0
                and ratios["label_far_over_input_far_any"] >= 2.0
                and res["label_mae_height_far"] < res["input_mae_height_far"]
                and res["label_mae_rgb_far"] < res["input_mae_rgb_far"]
            )
            emit(BENCH, impl, "bar_holds", bool(bar), "bool", "issue 2 world bar", n, run=label)


if __name__ == "__main__":
    main()
