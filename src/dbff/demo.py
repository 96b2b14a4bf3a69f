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

import dataclasses
import json
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from dbff.config import atomic_write_text, from_dict, to_dict, write_config
from dbff.sections import check_model_args
from dbff.settings import DbffConfig

log = logging.getLogger(__name__)


@dataclass
class Stage:
    """One stage of a demo run: its name and whether it found its work already done."""

    name: str
    skipped: bool = False


@dataclass
class Stages:
    """Wall time of each stage, in order, and which stages found their outputs already made."""

    seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)

    @contextmanager
    def __call__(self, name: str) -> Iterator[Stage]:
        log.info("[bold]demo: %s[/bold]", name, extra={"markup": True})
        stage = Stage(name)
        t0 = time.perf_counter()
        yield stage
        self.seconds[name] = time.perf_counter() - t0
        if stage.skipped:
            self.skipped.append(name)
            log.info("demo: %s was done before", name)

    @property
    def total(self) -> float:
        return sum(self.seconds.values())

    @property
    def did_work(self) -> bool:
        return any(name not in self.skipped for name in self.seconds)


def _simulate(args: tuple[dict, str]) -> str:
    """One simulated run in its own process (the simulator is single-threaded)."""
    sim, out = args
    import torch

    torch.set_num_threads(1)
    from dbff.sources.sim import SimConfig, simulate

    simulate(from_dict(SimConfig, sim, "sim"), Path(out), progress=False, overwrite=True, workers=1)
    return out


def _fresh(outputs: list[Path], inputs: list[Path]) -> bool:
    """Every output exists and is newer than every input (the stage ran to its end before)."""
    if not all(p.is_file() for p in outputs):
        return False
    oldest = min(p.stat().st_mtime for p in outputs)
    return all(p.stat().st_mtime <= oldest for p in inputs if p.exists())


def run_demo(cfg: DbffConfig, out: Path, progress: bool = True, overwrite: bool = False) -> Stages:
    """Run every stage into ``out``; ``cfg`` is the loaded preset (with overrides applied), checked
    whole before anything runs. A rerun resumes (finished stages are kept); ``out`` made with other
    settings is refused, unless ``overwrite``, which starts it again from nothing."""
    run = _DemoRun(cfg, Path(out), progress)
    run.check_settings(overwrite)
    run.start()
    run.simulate()
    run.generate()
    ckpts = run.train()
    run.evaluate(ckpts)
    run.predict(ckpts)
    run.show()
    if cfg.demo.downstream:
        _downstream(cfg, run.stages, run.out, run.stores, run.run_dirs, dict(zip(cfg.demo.models, ckpts)), progress)
    run.report()
    return run.stages


@dataclass
class _DemoRun:
    """The folders of one demo run and its stage clock; one method per stage."""

    cfg: DbffConfig
    out: Path
    progress: bool
    stages: Stages = field(default_factory=Stages)

    def __post_init__(self) -> None:
        demo = self.cfg.demo
        self.drives = {"train": (demo.train_seed, demo.train_length_m), "test": (demo.test_seed, demo.test_length_m)}
        self.run_dirs = {k: self.out / "runs" / f"sim{seed}" for k, (seed, _) in self.drives.items()}
        self.stores = {k: self.out / "data" / f"{k}.zarr" for k in self.drives}

    def check_settings(self, overwrite: bool) -> None:
        """Finished stages are reused only with the settings that made them: another config is an
        error naming what changed (or, with ``overwrite``, the folder is emptied first)."""
        import shutil

        import yaml

        from dbff.errors import InputError

        path = self.out / "config.yaml"
        if not self.out.exists() or (self.out.is_dir() and not any(self.out.iterdir())):
            return
        try:
            old = yaml.safe_load(path.read_text()) if path.is_file() else None
        except (OSError, yaml.YAMLError):
            old = None
        if not isinstance(old, dict) or old.get("command") != "dbff demo":
            raise InputError(f"{self.out}: exists and is not a `dbff demo` folder (no config.yaml of the demo); "
                             "choose another --out")
        want = yaml.safe_load(yaml.safe_dump(self.cfg.sections(), sort_keys=False))
        changed = _changed_keys({k: v for k, v in old.items() if k in want}, want)
        if not changed:
            return
        if not overwrite:
            shown = ", ".join(f"{k} ({a!r} -> {b!r})" for k, a, b in changed[:4]) + (" ..." if len(changed) > 4 else "")
            raise InputError(f"{self.out}: made with other settings ({shown}); rerun with those settings to resume, "
                             "pass --overwrite to start it again, or choose another --out")
        log.info("%s: other settings (%d changed): starting it again", self.out, len(changed))
        for p in self.out.iterdir():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()

    def start(self) -> None:
        from dbff.hardware import resolve_precision

        for name in self.cfg.demo.models:  # every model must take the model: section's arguments
            check_model_args(name, self.cfg.train.model_kwargs)
        precision = resolve_precision(self.cfg.train.precision, "cpu")
        log.info("precision: %s", precision.describe())
        self.out.mkdir(parents=True, exist_ok=True)
        _write_if_changed(self.out / "config.yaml", self.cfg.sections(),
                          {"command": "dbff demo", "precision": precision.describe()})

    def simulate(self) -> None:
        with self.stages("simulate") as st:
            sim = to_dict(self.cfg.sim)
            todo = [({**sim, "seed": seed, "length_m": length, "name": f"sim{seed}"}, str(self.run_dirs[k]))
                    for k, (seed, length) in self.drives.items() if not (self.run_dirs[k] / "config.yaml").exists()]
            if todo:
                from dbff.workers import map_ordered

                list(map_ordered(_simulate, todo, workers=len(todo), what="demo: simulate"))
            st.skipped = not todo

    def generate(self) -> None:
        from dbff.fusion.generate import generate
        from dbff.sources import open_run

        cfg = self.cfg
        with self.stages("generate") as st:
            written = [generate(open_run(self.run_dirs[k]), self.stores[k], grid=cfg.grid, mapper_cfg=cfg.mapper,
                                fusion_cfg=cfg.fusion, store_cfg=cfg.store, progress=self.progress).written
                       for k in self.drives]
            st.skipped = not any(written)

    def train(self) -> list[Path]:
        from dbff.training.loop import train

        ckpts = []
        for name in self.cfg.demo.models:
            last = self.out / "train" / name / "last.ckpt"
            with self.stages(f"train {name}") as st:
                before = last.stat().st_mtime_ns if last.exists() else None
                ckpts.append(train(dataclasses.replace(self.cfg.train, model=name), [self.stores["train"]], last.parent,
                                   devices=1, accelerator="cpu", resume=True))
                st.skipped = before is not None and last.stat().st_mtime_ns == before
        return ckpts

    def evaluate(self, ckpts: list[Path]) -> None:
        from dbff.evaluation.table1 import evaluate

        with self.stages("evaluate") as st:
            st.skipped = _fresh([self.out / "eval" / "table1.json"], ckpts)
            if not st.skipped:
                evaluate(ckpts, [self.stores["test"]], self.out / "eval", cfg=self.cfg.evaluate, progress=self.progress)

    def predict(self, ckpts: list[Path]) -> None:
        from dbff.inference.predict import predict_store

        demo, pred = self.cfg.demo, self.out / "pred"
        with self.stages("predict") as st:
            todo = [(name, ck) for name, ck in zip(demo.models, ckpts) if not _fresh([pred / name / "index.json"], [ck])]
            for name, ck in todo:
                predict_store(ck, self.stores["test"], pred / name, max_samples=demo.panels, panels=demo.panels,
                              precision=self.cfg.evaluate.precision, progress=self.progress)
            st.skipped = not todo

    def show(self) -> None:
        with self.stages("show") as st:
            st.skipped = (self.out / "show" / "range_profile.json").is_file()
            if not st.skipped:
                from dbff.viz.show import show_store

                show_store(self.stores["test"], self.out / "show", max_samples=self.cfg.demo.show_samples,
                           run_path=self.run_dirs["test"])

    def report(self) -> None:
        """The report, rewritten only when a stage did work (a finished demo rewrites nothing)."""
        if self.stages.did_work or not (self.out / "report" / "index.html").is_file():
            write_timings(self.stages, self.out)
            with self.stages("report"):
                from dbff.viz.report import write_report

                write_report(self.out)
            write_timings(self.stages, self.out)
        else:
            with self.stages("report") as st:
                st.skipped = True


def _changed_keys(old: dict, new: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """``(dotted key, old value, new value)`` wherever two nested configs differ."""
    out = []
    for k in sorted(set(old) | set(new), key=str):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changed_keys(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append((f"{prefix}{k}", a, b))
    return out


def _write_if_changed(path: Path, data: dict, extra: dict) -> None:
    """``write_config`` unless ``path`` already holds exactly that (a rerun rewrites nothing)."""
    import yaml

    want = {**extra, **data}
    try:
        if yaml.safe_load(path.read_text()) == yaml.safe_load(yaml.safe_dump(want, sort_keys=False)):
            return
    except (OSError, yaml.YAMLError):
        pass
    write_config(data, path, extra=extra)


def _downstream(cfg: DbffConfig, stages: Stages, out: Path, stores: dict[str, Path], run_dirs: dict[str, Path],
                ckpts: dict[str, Path], progress: bool) -> None:
    """Cost labels on both drives -> the cost MLP on the training drive -> Table II and the
    clustering on the held-out drive, with ``demo.encoder``'s frozen encoder."""
    from dbff.downstream.cluster_store import cluster_store
    from dbff.downstream.costmap import COSTMAP_FILE, train_costmap
    from dbff.downstream.costs import label_store
    from dbff.downstream.table2 import evaluate_costmap

    demo = cfg.demo
    encoder = ckpts[demo.encoder]
    with stages("cost labels") as st:
        # The normalisation comes from the training drive; the held-out drive reuses it.
        written = [label_store(stores["train"], cfg.costs, runs=[run_dirs["train"]], progress=progress).written,
                   label_store(stores["test"], cfg.costs, stats=stores["train"], runs=[run_dirs["test"]],
                               progress=progress).written]
        st.skipped = not any(written)
    mlp = out / "costmap" / "mlp" / COSTMAP_FILE
    with stages("costmap") as st:
        train_mlp = not _fresh([mlp], [encoder])
        if train_mlp:
            train_costmap(encoder, [stores["train"]], mlp.parent, cfg.costmap, progress=progress)
        table = not _fresh([out / "costmap" / "table2.json"], [mlp, *ckpts.values()])
        if table:
            evaluate_costmap(mlp, list(ckpts.values()), [stores["test"]], out / "costmap",
                             max_samples=demo.costmap_eval_samples, precision=cfg.costmap.precision,
                             progress=progress)
        st.skipped = not (train_mlp or table)
    if demo.own_encoders:
        _own_encoders(cfg, stages, out, stores, ckpts, mlp, progress)
    with stages("cluster") as st:
        st.skipped = _fresh([out / "cluster" / "clusters.json"], [encoder])
        if not st.skipped:
            cluster_store(encoder, stores["test"], out / "cluster", cfg=cfg.cluster, progress=progress)


def _own_encoders(cfg: DbffConfig, stages: Stages, out: Path, stores: dict[str, Path], ckpts: dict[str, Path],
                  encoder_mlp: Path, progress: bool) -> None:
    """A cost MLP on each other model's frozen encoder, then Table II with every model through its own."""
    from dbff.downstream.costmap import COSTMAP_FILE, train_costmap
    from dbff.downstream.table2 import evaluate_own_encoders

    with stages("costmap, own encoders") as st:
        pairs, trained = [], False
        for name, ck in ckpts.items():
            mlp = encoder_mlp if name == cfg.demo.encoder else out / "costmap" / f"mlp_{name}" / COSTMAP_FILE
            if not _fresh([mlp], [ck]):
                train_costmap(ck, [stores["train"]], mlp.parent, cfg.costmap, progress=progress)
                trained = True
            pairs.append((mlp, ck))
        table = out / "costmap" / "own" / "table2_own.json"
        st.skipped = not trained and _fresh([table], [p for p, _ in pairs] + list(ckpts.values()))
        if not st.skipped:
            evaluate_own_encoders(pairs, [stores["test"]], table.parent, max_samples=cfg.demo.costmap_eval_samples,
                                  precision=cfg.costmap.precision, progress=progress)


def write_timings(stages: Stages, out: Path) -> None:
    """``timings.json`` and ``timings.md`` (a table of seconds per stage). A stage this run found
    done keeps the time it took when it ran (from the previous ``timings.json``)."""
    seconds = dict(stages.seconds)
    try:
        before = json.loads((out / "timings.json").read_text()).get("stages_s", {})
    except (OSError, ValueError):
        before = {}
    for name in stages.skipped:
        if name in before:
            seconds[name] = before[name]
    total = sum(seconds.values())
    data = {"stages_s": {k: round(v, 1) for k, v in seconds.items()}, "total_s": round(total, 1)}
    atomic_write_text(out / "timings.json", json.dumps(data, indent=1))
    lines = ["| stage | seconds |", "|---|---:|", *(f"| {k} | {v:.1f} |" for k, v in seconds.items()),
             f"| **total** | **{total:.1f}** |"]
    atomic_write_text(out / "timings.md", "\n".join(lines) + "\n")


def print_timings(stages: Stages) -> None:
    """This run's seconds per stage on the console (stages found done say so)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="dbff demo: time per stage")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    for k, v in stages.seconds.items():
        table.add_row(k + (" [dim](done before)[/dim]" if k in stages.skipped else ""), f"{v:.1f}")
    table.add_row("[bold]total[/bold]", f"[bold]{stages.total:.1f}[/bold]")
    Console(stderr=True).print(table)
