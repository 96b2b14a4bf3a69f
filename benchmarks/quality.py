"""Quality benchmark (issue 4): train UNet, UNet/e2 and Bayes-UNet/e2 with equal optimiser steps on
simulated runs and score them on held-out simulated runs (other seeds), per run.

Stages (each resumable; outputs under ``--work``, default ``bench_out/quality``):

1. data: simulate the training seeds and the held-out seeds (two processes) and build one
   future-fusion store per run on the paper's grid (30 m x 30 m at 2 cm);
2. train: the three models, the same seed, data, batch, strips and number of optimiser steps;
3. evaluate: Table I on each held-out run (``dbff.evaluate``), against the label and against the
   true terrain, printed per run and as the mean over runs, with the bars of issue 4.

Every measurement is a JSON line on stdout; ``<work>/quality.md`` collects the tables.

    python benchmarks/quality.py                     # the full benchmark (<= 60 min on 2 cores)
    python benchmarks/quality.py --steps 100         # fewer optimiser steps per model
    python benchmarks/quality.py --smoke             # tiny pipeline check (CI)
"""

from __future__ import annotations

import json
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, parser  # noqa: E402

BENCH = "quality"
MODELS = ("unet", "unet-e2", "bayes-unet-e2")
PAPER_GAIN = {"rgb": 0.24, "height": 0.55}
"""Bayes-UNet/e2's relative MAE gain over the input in the paper's Table I (REFERENCE.md section 1)."""

log = logging.getLogger("quality")


@dataclass(frozen=True)
class Setup:
    """What the benchmark builds; ``--smoke`` shrinks every size."""

    train_seeds: tuple[int, ...] = (1, 2, 3, 4)
    test_seeds: tuple[int, ...] = (101, 102, 103)
    train_length_m: float = 120.0
    test_length_m: float = 80.0
    grid: dict | None = None
    """``None``: the paper's grid (30 m x 30 m at 2 cm)."""
    sample_every_frames: int = 2
    steps: int = 300
    batch_size: int = 2
    strip_rows: int = 128
    precision: str = "auto"
    base_channels: int = 16
    max_eval_samples: int | None = 6
    """Held-out samples scored per run (evenly spread; full 1500 x 1500 maps, fp32)."""


SMOKE = Setup(
    train_seeds=(1,), test_seeds=(101,), train_length_m=45.0, test_length_m=45.0,
    grid={"length_m": 12.0, "width_m": 4.0, "res_m": 0.04, "proximal_m": 2.4}, sample_every_frames=4,
    steps=4, batch_size=2, strip_rows=32, precision="32", base_channels=8, max_eval_samples=2,
)


def _grid(setup: Setup):
    from dbff.grid import BevGrid

    return BevGrid(**setup.grid) if setup.grid else BevGrid()


def _make_run(args: tuple[int, float, str, str, dict | None, int]) -> dict:
    """Simulate one seed and build its store (in a worker process, one torch thread)."""
    seed, length_m, run_dir, store_path, grid_kw, every = args
    import torch

    torch.set_num_threads(1)
    from dbff.fusion import FusionConfig, generate
    from dbff.grid import BevGrid
    from dbff.mapping import MapperConfig
    from dbff.sources import open_run
    from dbff.sources.sim import SimConfig, simulate

    t0 = time.perf_counter()
    if not (Path(run_dir) / "config.yaml").exists():
        simulate(SimConfig(seed=seed, name=f"sim{seed}", length_m=length_m), Path(run_dir), progress=False, overwrite=True)
    t_sim = time.perf_counter() - t0
    grid = BevGrid(**grid_kw) if grid_kw else BevGrid()
    summary = generate(
        open_run(run_dir), store_path, grid=grid, mapper_cfg=MapperConfig(),
        fusion_cfg=FusionConfig(sample_every_frames=every), progress=False,
    )
    return {"seed": seed, "sim_s": t_sim, "gen_s": time.perf_counter() - t0 - t_sim, "pairs": summary.written + summary.skipped_existing}


def stage_data(setup: Setup, work: Path, workers: int) -> tuple[list[Path], list[Path]]:
    """Simulated runs and their stores; returns (train stores, held-out stores)."""
    jobs, train, test = [], [], []
    for seeds, length, out in ((setup.train_seeds, setup.train_length_m, train), (setup.test_seeds, setup.test_length_m, test)):
        for s in seeds:
            store = work / "data" / f"sim{s}.zarr"
            out.append(store)
            jobs.append((s, length, str(work / "runs" / f"sim{s}"), str(store), setup.grid, setup.sample_every_frames))
    t0 = time.perf_counter()
    if workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(_make_run, jobs))
    else:
        results = [_make_run(j) for j in jobs]
    for r in results:
        emit(BENCH, "data", "pairs", r["pairs"], "pairs", "simulate + generate one run", 1, seed=r["seed"],
             sim_s=round(r["sim_s"], 1), gen_s=round(r["gen_s"], 1))
    emit(BENCH, "data", "wall", round(time.perf_counter() - t0, 1), "s", "all runs", len(jobs), workers=workers)
    return train, test


def stage_train(setup: Setup, work: Path, stores: list[Path]) -> dict[str, Path]:
    """The three models with the same seed, data, batch, strips and optimiser steps."""
    from dbff.training import TrainConfig, train

    ckpts = {}
    for name in MODELS:
        cfg = TrainConfig.from_sections(
            {"name": name, "base_channels": setup.base_channels},
            {"warmup_steps": 2 * setup.steps // 3},  # L1 first: MAE is the headline; GAN terms for the last third
            {"max_steps": setup.steps, "batch_size": setup.batch_size, "crop": ["strip", setup.strip_rows],
             "precision": setup.precision, "val_every_steps": 0, "val_max_batches": 4, "num_workers": 1,
             "ckpt_every_steps": max(setup.steps // 4, 1), "log_every_steps": 25, "seed": 0},
        )
        t0 = time.perf_counter()
        ckpts[name] = train(cfg, stores, work / "train" / name, devices=1, accelerator="cpu", resume=True)
        emit(BENCH, name, "train_wall", round(time.perf_counter() - t0, 1), "s", "dbff.training.train (resumed part)",
             setup.steps, batch=setup.batch_size, strip_rows=setup.strip_rows, precision=setup.precision)
    return ckpts


def _finished_run(out: Path, store: Path, ckpts: list[Path], cfg) -> dict | None:
    """The per-run dict of an evaluation already written to ``out`` with the same checkpoints,
    store and settings (the stage resumes run by run); ``None`` otherwise."""
    import dataclasses

    import yaml

    try:
        done = json.loads((out / "table1.json").read_text())
        written = yaml.safe_load((out / "config.yaml").read_text())
    except (OSError, ValueError, yaml.YAMLError):
        return None
    same = (written.get("evaluate") == json.loads(json.dumps(dataclasses.asdict(cfg)))
            and [str(c) for c in written.get("checkpoints", [])] == [str(c) for c in ckpts]
            and [str(s) for s in written.get("stores", [])] == [str(store)]
            and all(Path(c).stat().st_mtime < (out / "table1.json").stat().st_mtime for c in ckpts))
    if not same:
        return None
    run = {"run": store.stem, "fid_extractor": done["fid_extractor"], "samples": done["tables"]["label"]["samples"]}
    run.update({target: t["rows"] for target, t in done["tables"].items()})
    return run


def stage_evaluate(setup: Setup, work: Path, ckpts: dict[str, Path], stores: list[Path]) -> list[dict]:
    """Table I per held-out run; returns one dict per run (target -> method -> scores)."""
    from dbff.evaluate import EvalConfig, evaluate

    per_run = []
    cfg = EvalConfig(max_samples=setup.max_eval_samples, fid_max_tiles_per_map=4)
    for store in stores:
        t0 = time.perf_counter()
        out = work / "eval" / store.stem
        run = _finished_run(out, store, [ckpts[m] for m in MODELS], cfg)
        if run is None:
            res = evaluate([ckpts[m] for m in MODELS], [store], out, print_table=False, progress=False, cfg=cfg)
            run = {"run": store.stem, "fid_extractor": res.fid_extractor, "samples": res.tables["label"].samples}
            run.update({target: table.rows for target, table in res.tables.items()})
        else:
            log.info("%s: evaluated before (%s), reused", store.stem, out / "table1.json")
        for target in ("label", "truth"):
            for method, r in run.get(target, {}).items():
                emit(BENCH, method, "scores", {k: r[k] for k in ("rgb_mae", "rgb_ssim", "rgb_fid", "height_mae_m",
                                                                 "height_ssim", "height_fid")},
                     "", f"evaluate vs {target}", run["samples"], run=store.stem, mae_splits=r["mae_splits"])
        emit(BENCH, "evaluate", "wall", round(time.perf_counter() - t0, 1), "s", "dbff.evaluate.evaluate", 1, run=store.stem)
        per_run.append(run)
    return per_run


def bars(per_run: list[dict], target: str = "label") -> list[tuple[str, bool, str]]:
    """Issue 4's quality bars on the held-out runs: (bar, holds, the numbers behind it)."""
    import numpy as np

    from dbff.evaluate import DISPLAY_NAMES, FILL_ROW, INPUT_ROW

    models = [DISPLAY_NAMES[m] for m in MODELS]
    out = []
    for m in models:
        for base in (INPUT_ROW, FILL_ROW):
            ok, why = True, []
            for run in per_run:
                r, b = run[target][m], run[target][base]
                for key, better in (("rgb_mae", "lower"), ("height_mae_m", "lower"), ("rgb_ssim", "higher"), ("height_ssim", "higher")):
                    holds = r[key] < b[key] if better == "lower" else r[key] > b[key]
                    ok &= bool(holds)
                    if not holds:
                        why.append(f"{run['run']} {key} {r[key]:.4f} vs {b[key]:.4f}")
            out.append((f"{m} beats {base} on RGB/height MAE and SSIM on every run", ok, "; ".join(why) or "all hold"))

    def mean(method: str, fn) -> float:
        return float(np.mean([fn(run[target][method]) for run in per_run]))

    bayes = DISPLAY_NAMES["bayes-unet-e2"]
    far = {
        "RGB MAE 20-30 m": lambda r: r["mae_splits"]["rgb"]["20-30m"],
        "height MAE 20-30 m": lambda r: r["mae_splits"]["height"]["20-30m"],
    }
    for what, fn in far.items():
        for other in (DISPLAY_NAMES["unet-e2"], DISPLAY_NAMES["unet"]):
            a, b = mean(bayes, fn), mean(other, fn)
            out.append((f"{bayes} beats {other} on {what} (mean over runs)", a < b, f"{a:.4f} vs {b:.4f}"))
    for key in ("rgb_ssim", "height_ssim"):
        for other in (DISPLAY_NAMES["unet-e2"], DISPLAY_NAMES["unet"]):
            a, b = mean(bayes, lambda r: r[key]), mean(other, lambda r: r[key])
            out.append((f"{bayes} beats {other} on {key} (mean over runs)", a > b, f"{a:.4f} vs {b:.4f}"))
    for mod, key in (("rgb", "rgb_mae"), ("height", "height_mae_m")):
        a, b = mean(bayes, lambda r: r[key]), mean(INPUT_ROW, lambda r: r[key])
        out.append((f"{bayes} MAE gain over the input, {mod}", a < b,
                    f"{1 - a / b:.1%} (paper: {PAPER_GAIN[mod]:.0%})"))
    return out


def write_report(work: Path, per_run: list[dict], checks: list[tuple[str, bool, str]], setup: Setup, wall_s: float) -> Path:
    """``quality.md``: per-run Table I rows (vs label and vs truth), the far-range split, the bars."""
    from dbff.evaluate import DISPLAY_NAMES, FILL_ROW, INPUT_ROW

    rows = [INPUT_ROW, FILL_ROW, *[DISPLAY_NAMES[m] for m in MODELS]]
    lines = [f"# Quality benchmark ({wall_s / 60:.1f} min on this machine)", "",
             f"Setup: {json.dumps(setup.__dict__)}", f"FID feature extractor: {per_run[0]['fid_extractor']}", ""]
    for target in ("label", "truth"):
        if target not in per_run[0]:
            continue
        lines += [f"## Against the {target}", "",
                  "| run | method | RGB MAE | RGB SSIM | RGB FID | height MAE (m) | height SSIM | height FID | RGB MAE 20-30 m | height MAE 20-30 m (m) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for run in per_run:
            for m in rows:
                r = run[target][m]
                lines.append(f"| {run['run']} | {m} | {r['rgb_mae']:.4f} | {r['rgb_ssim']:.4f} | {r['rgb_fid']:.3f} | "
                             f"{r['height_mae_m']:.4f} | {r['height_ssim']:.4f} | {r['height_fid']:.3f} | "
                             f"{r['mae_splits']['rgb']['20-30m']:.4f} | {r['mae_splits']['height']['20-30m']:.4f} |")
        lines.append("")
    lines += ["## Bars (against the label)", "", "| bar | holds | numbers |", "|---|---|---|"]
    lines += [f"| {b} | {'yes' if ok else 'NO'} | {why} |" for b, ok, why in checks]
    path = work / "quality.md"
    from dbff.config import atomic_write_text

    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("bench_out/quality"), help="working folder (resumable)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per model (default 300)")
    p.add_argument("--workers", type=int, default=2, help="processes for simulation and generation")
    p.add_argument("--stage", choices=("data", "train", "all"), default="all", help="stop after this stage")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    setup = SMOKE if args.smoke else Setup()
    if args.steps:
        setup = Setup(**{**setup.__dict__, "steps": args.steps})
    work = args.work if not args.smoke else args.work.with_name(args.work.name + "_smoke")
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    emit(BENCH, "setup", "load_average", round(load_average(), 2), "", "start", 1, setup=setup.__dict__)
    train, test = stage_data(setup, work, args.workers)
    if args.stage == "data":
        return
    ckpts = stage_train(setup, work, train)
    if args.stage == "train":
        return
    per_run = stage_evaluate(setup, work, ckpts, test)
    checks = bars(per_run)
    for b, ok, why in checks:
        emit(BENCH, "bar", b, ok, "", "mean over held-out runs" if "mean" in b else "every held-out run", len(per_run), numbers=why)
    wall = time.perf_counter() - t0
    report = write_report(work, per_run, checks, setup, wall)
    emit(BENCH, "total", "wall", round(wall, 1), "s", "this invocation (stages already done are skipped)", 1,
         load_average=round(load_average(), 2), report=str(report))


if __name__ == "__main__":
    main()
