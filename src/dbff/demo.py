"""``dbff demo``: the whole pipeline on the built-in world, from nothing, in minutes on 2 CPU cores.

simulate (a training drive and a held-out drive of another seed, in parallel) -> generate (one
future-fusion store each) -> train every model briefly -> evaluate (Table I on the held-out
store) -> predict (input / prediction / label panels per model) -> show (density versus range,
attribution) -> the downstream stages: cost labels (IMU bandpower), the cost MLP and Table II,
stage-wise clustering -> one report. The output folder holds:

* ``runs/``, ``data/``: the simulated runs and their stores (the stores gain ``costs/`` labels);
* ``train/<model>/``: checkpoints, TensorBoard logs, ``config.yaml``;
* ``eval/table1.md`` (+ ``.json``): Table I on the held-out drive;
* ``pred/<model>/panels_<i>.png``: the paper's Fig. 1 for one held-out sample;
* ``show/``: the held-out store's panels, range profile and attribution comparison;
* ``costmap/mlp/costmap.pt``: the cost MLP on the frozen encoder; ``costmap/table2.md``: Table II;
* ``cluster/clusters.png`` (+ ``.md``, ``.json``): k-means per encoder stage;
* ``report/index.html`` (+ ``report.md``): all of it on one page, viewable offline;
* ``timings.json`` / ``timings.md``: seconds per stage; ``config.yaml``: the effective preset.

The preset (``demo`` by default, ``dbff/configs/demo.yaml``) keeps the paper's 2 cm cells and
30 m forward range on a narrower lateral band, so the pictures show the real problem; a few
minutes of training show the pipeline, not the models' quality (``benchmarks/quality.py`` does).
Every stage resumes: run the same command again after an interruption. A finished stage (its
outputs newer than its inputs) is skipped even when the preset changed: delete its folder to redo it.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from dbff.config import atomic_write_text, from_dict, write_config
from dbff.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    """The ``demo:`` section: which drives to simulate and which models to train."""

    train_seed: int = 0
    test_seed: int = 1
    train_length_m: float = 60.0
    test_length_m: float = 45.0
    models: list[str] = field(default_factory=lambda: ["unet", "unet-e2", "bayes-unet-e2"])
    panels: int = 1
    """Held-out samples drawn as input / prediction / label panels, per model."""
    show_samples: int = 8
    """Held-out samples in the density-versus-range profile (``dbff show``)."""
    downstream: bool = True
    """Run the downstream stages (cost labels, costmap and Table II, clustering)."""
    encoder: str = "bayes-unet-e2"
    """The trained model whose frozen encoder the costmap and the clustering use (the paper's)."""
    costmap_eval_samples: int | None = 4
    """Held-out samples in Table II (evenly spread); null: all."""

    def __post_init__(self) -> None:
        from dbff.models import model_names

        if self.train_seed == self.test_seed:
            raise InputError("config demo: train_seed and test_seed must differ (the held-out drive is another world)")
        unknown = [m for m in self.models if m not in model_names()]
        if unknown:
            raise InputError(f"config demo.models: unknown model(s) {unknown}; known: {', '.join(model_names())}")
        if self.downstream and self.encoder not in self.models:
            raise InputError(f"config demo.encoder: {self.encoder!r} is not among demo.models {self.models}")


@dataclass
class Stages:
    """Wall time of each stage, in order."""

    seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        log.info("[bold]demo: %s[/bold]", name, extra={"markup": True})
        t0 = time.perf_counter()
        yield
        self.seconds[name] = time.perf_counter() - t0

    @property
    def total(self) -> float:
        return sum(self.seconds.values())


def _simulate(args: tuple[dict, str]) -> str:
    """One simulated run in its own process (the simulator is single-threaded)."""
    sim, out = args
    import torch

    torch.set_num_threads(1)
    from dbff.sources.sim import SimConfig, simulate

    simulate(from_dict(SimConfig, sim, "sim"), Path(out), progress=False, overwrite=True)
    return out


def _fresh(outputs: list[Path], inputs: list[Path]) -> bool:
    """Every output exists and is newer than every input (the stage ran to its end before)."""
    if not all(p.is_file() for p in outputs):
        return False
    oldest = min(p.stat().st_mtime for p in outputs)
    return all(p.stat().st_mtime <= oldest for p in inputs if p.exists())


def run_demo(sections: dict[str, Any], out: Path, progress: bool = True) -> Stages:
    """Run every stage into ``out``; ``sections`` is the loaded preset (with overrides applied)."""
    from dbff.evaluate import EvalConfig, evaluate
    from dbff.fusion import FusionConfig, generate
    from dbff.grid import BevGrid
    from dbff.mapping import MapperConfig
    from dbff.predict import predict_store
    from dbff.sources import open_run
    from dbff.store import StoreConfig
    from dbff.training import TrainConfig, train

    demo = from_dict(DemoConfig, sections.get("demo") or {}, "demo")
    grid = from_dict(BevGrid, sections.get("grid") or {}, "grid")
    mapper_cfg = from_dict(MapperConfig, sections.get("mapper") or {}, "mapper")
    fusion_cfg = from_dict(FusionConfig, sections.get("fusion") or {}, "fusion")
    store_cfg = from_dict(StoreConfig, sections.get("store") or {}, "store")
    eval_cfg = from_dict(EvalConfig, sections.get("evaluate") or {}, "evaluate")
    sim = dict(sections.get("sim") or {})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_config(sections, out / "config.yaml", extra={"command": "dbff demo"})
    stages = Stages()

    drives = {"train": (demo.train_seed, demo.train_length_m), "test": (demo.test_seed, demo.test_length_m)}
    run_dirs = {k: out / "runs" / f"sim{seed}" for k, (seed, _) in drives.items()}
    with stages("simulate"):
        todo = [({**sim, "seed": seed, "length_m": length, "name": f"sim{seed}"}, str(run_dirs[k]))
                for k, (seed, length) in drives.items() if not (run_dirs[k] / "config.yaml").exists()]
        if todo:
            with ProcessPoolExecutor(len(todo), mp_context=mp.get_context("spawn")) as ex:
                list(ex.map(_simulate, todo))

    stores = {k: out / "data" / f"{k}.zarr" for k in drives}
    with stages("generate"):
        for k in drives:
            generate(open_run(run_dirs[k]), stores[k], grid=grid, mapper_cfg=mapper_cfg, fusion_cfg=fusion_cfg,
                     store_cfg=store_cfg, progress=progress)

    ckpts = []
    for name in demo.models:
        cfg = TrainConfig.from_sections({**(sections.get("model") or {}), "name": name}, sections.get("loss"),
                                        sections.get("train"))
        run = out / "train" / name
        with stages(f"train {name}"):
            ckpts.append(train(cfg, [stores["train"]], run, devices=1, accelerator="cpu", resume=True))

    with stages("evaluate"):
        if not _fresh([out / "eval" / "table1.json"], ckpts):
            evaluate(ckpts, [stores["test"]], out / "eval", cfg=eval_cfg, progress=progress)

    with stages("predict"):
        for name, ck in zip(demo.models, ckpts):
            if not _fresh([out / "pred" / name / "index.json"], [ck]):
                predict_store(ck, stores["test"], out / "pred" / name, max_samples=demo.panels, panels=demo.panels,
                              progress=progress)

    with stages("show"):
        if not (out / "show" / "range_profile.json").is_file():
            from dbff.show import show_store

            show_store(stores["test"], out / "show", max_samples=demo.show_samples, run_path=run_dirs["test"])

    if demo.downstream:
        _downstream(sections, demo, stages, out, stores, run_dirs, dict(zip(demo.models, ckpts)), progress)

    write_timings(stages, out)
    with stages("report"):
        from dbff.report import write_report

        write_report(out)
    write_timings(stages, out)
    return stages


def _downstream(sections: dict[str, Any], demo: DemoConfig, stages: Stages, out: Path, stores: dict[str, Path],
                run_dirs: dict[str, Path], ckpts: dict[str, Path], progress: bool) -> None:
    """Cost labels on both drives -> the cost MLP on the training drive -> Table II and the
    clustering on the held-out drive, with ``demo.encoder``'s frozen encoder."""
    from dbff.clustering import ClusterConfig, cluster_store
    from dbff.costmap import COSTMAP_FILE, CostmapConfig, evaluate_costmap, train_costmap
    from dbff.costs import CostConfig, label_store

    cost_cfg = from_dict(CostConfig, sections.get("costs") or {}, "costs")
    costmap_cfg = from_dict(CostmapConfig, sections.get("costmap") or {}, "costmap")
    cluster_cfg = from_dict(ClusterConfig, sections.get("cluster") or {}, "cluster")
    encoder = ckpts[demo.encoder]
    with stages("cost labels"):
        # The normalisation comes from the training drive; the held-out drive reuses it.
        label_store(stores["train"], cost_cfg, runs=[run_dirs["train"]], progress=progress)
        label_store(stores["test"], cost_cfg, stats=stores["train"], runs=[run_dirs["test"]], progress=progress)
    mlp = out / "costmap" / "mlp" / COSTMAP_FILE
    with stages("costmap"):
        if not _fresh([mlp], [encoder]):
            train_costmap(encoder, [stores["train"]], mlp.parent, costmap_cfg, progress=progress)
        if not _fresh([out / "costmap" / "table2.json"], [mlp, *ckpts.values()]):
            evaluate_costmap(mlp, list(ckpts.values()), [stores["test"]], out / "costmap",
                             max_samples=demo.costmap_eval_samples, progress=progress)
    with stages("cluster"):
        if not _fresh([out / "cluster" / "clusters.json"], [encoder]):
            cluster_store(encoder, stores["test"], out / "cluster", cfg=cluster_cfg, progress=progress)


def write_timings(stages: Stages, out: Path) -> None:
    """``timings.json`` and ``timings.md`` (a table of seconds per stage)."""
    data = {"stages_s": {k: round(v, 1) for k, v in stages.seconds.items()}, "total_s": round(stages.total, 1)}
    atomic_write_text(out / "timings.json", json.dumps(data, indent=1))
    lines = ["| stage | seconds |", "|---|---:|", *(f"| {k} | {v:.1f} |" for k, v in stages.seconds.items()),
             f"| **total** | **{stages.total:.1f}** |"]
    atomic_write_text(out / "timings.md", "\n".join(lines) + "\n")


def print_timings(stages: Stages) -> None:
    """The per-stage table on the console."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="dbff demo: time per stage")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    for k, v in stages.seconds.items():
        table.add_row(k, f"{v:.1f}")
    table.add_row("[bold]total[/bold]", f"[bold]{stages.total:.1f}[/bold]")
    Console(stderr=True).print(table)

