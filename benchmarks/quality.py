"""Quality benchmark: do the learned models beat the classical fills, which parts earn their cost,
and how sure are we? Three models x several training seeds, scored on held-out worlds, every
interval over independent units.

Scales (``--scale``):

* ``science`` (default): the preset ``science`` (the paper's 30 m x 30 m at 8 cm; see
  ``dbff/configs/science.yaml`` for why), 4 training worlds and a validation world, 3 training
  seeds per model, 8 sealed test worlds (short drives);
* ``paper``: the paper's 2 cm grid, 2 seeds per model and fewer steps, 3 sealed test worlds;
* ``--smoke``: a tiny pipeline check (CI).

Splits (``--split``): ``dev`` (default) scores the development worlds (901-903: the held-out worlds
of earlier rounds, on which designs were chosen, so retired to development); ``test`` scores the
scale's sealed test worlds, whose seeds were drawn once (:data:`SEALED`) and are meant to be scored
once, for the final numbers after the designs are frozen. ``--results`` writes only test-split
verdicts, only from a clean tree, and records the scoring in ``benchmarks/results/sealed.json``;
a second scoring of the same sealed worlds at another commit is refused (draw new worlds and say
so).

Stages (each resumable; outputs under ``--work``, default ``bench_out/quality_<scale>``; each stage
output records the commit that computed it in a ``provenance.json`` next to it):

1. ``data``: simulate every world and build one future-fusion store per world (two processes);
2. ``train``: every model x seed on the training worlds, validated on a world of its own;
3. ``evaluate``: Table I of every checkpoint and every classical fill on each scored world;
4. ``ablate``: every checkpoint with each part removed, on the scored worlds (3 and 4, and the
   near/far doses, score a world or a checkpoint per process on ``--workers`` processes of one
   torch thread each: the biharmonic fill's sparse solve runs on one core, so one process would
   leave the other core idle while it runs);
5. ``verdicts``: the bars, each a difference or ratio with a 95 % cluster-bootstrap interval whose
   unit is a whole world, crossed with the training seeds
   (:mod:`dbff.evaluation.evidence`); against the label and, on these simulated worlds, the
   true terrain; each model against the best classical fill of each column; written as
   ``<work>/quality.md``, ``<work>/verdicts.jsonl`` and printed as JSON lines.

    python benchmarks/quality.py                          # the science scale on the dev worlds
    python benchmarks/quality.py --split test --results benchmarks/results/quality.jsonl   # the final numbers
    python benchmarks/quality.py --stage data             # only simulate and generate
    python benchmarks/quality.py --scale paper --split test --results benchmarks/results/quality_paper.jsonl
    python benchmarks/quality.py --smoke                  # tiny pipeline check (CI)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, git_commit, load_average, machine_fields, parser, provenance  # noqa: E402

BENCH = "quality"


@dataclass(frozen=True)
class Variant:
    """One trained configuration: a row of the tables, trained once per seed."""

    label: str
    """Row name in the tables (training seeds of one variant are pooled under it)."""
    model: str
    kwargs: tuple[tuple[str, Any], ...] = ()
    """Model arguments on top of the preset's ``model:`` section."""
    seeds: tuple[int, ...] | None = None
    """Train only these of the scale's seeds (None: all of them); a candidate kept for comparison."""
    train: tuple[tuple[str, Any], ...] = ()
    """``train:`` settings on top of the preset's (``"proximal"``: the grid's proximal split, m)."""

    @property
    def full_input(self) -> bool:
        """Trained on the full input (not the proximal region only): scored as a model of the full input."""
        return not any(k == "input_cut_m" for k, _ in self.train)

    @property
    def folder(self) -> str:
        return self.label.lower().replace("/", "").replace(" ", "-").replace(",", "")


BLEND = (("input_blend", True),)
VARIANTS = (
    Variant("UNet", "unet", BLEND),
    Variant("UNet/e2", "unet-e2", BLEND),
    Variant("Bayes-UNet/e2", "bayes-unet-e2", BLEND),
    Variant("Bayes-UNet/e2 residual", "bayes-unet-e2", (*BLEND, ("update", "residual"), ("distal_skip_dropout", 0.5)),
            seeds=(0,)),
    Variant("Bayes-UNet/e2 gated", "bayes-unet-e2",
            (*BLEND, ("update", "residual"), ("distal_skip_dropout", 0.5), ("distal_skip_gate", True)), seeds=(0,)),
)
"""The three models of the paper, each with the confidence blend with the input (``input_blend``:
without it every model degraded the cells the input saw, 0.048 m against the input's own 0.011 m
on the demo's height), and Bayes-UNet/e2 three times: as the paper builds it (the update's output
concatenated with the prediction) and with the residual, Kalman-like update plus distal-skip
dropout in training, the two changes meant to make the prediction step carry information (one
seed: a candidate whose seed-0 ablation showed no effect of psi, kept so the comparison can be
rerun; the 2-core budget goes to the three models' seeds), and the same with the distal skips
gated by the fused latent (``distal_skip_gate``, one seed), so the skips' detail must pass
through the filter's output. The ``no-blend`` ablation scores every checkpoint without its
blend."""
MODELS = VARIANTS[:3]
"""What every scale trains by default (the two candidates: ``--variants``)."""
DROPOUT = (("measurement_dropout", 0.5),)
NEAR_FAR_VARIANTS = (
    Variant("UNet/e2 dropout", "unet-e2", BLEND, train=DROPOUT),
    Variant("Bayes-UNet/e2 dropout", "bayes-unet-e2", BLEND, train=DROPOUT),
    Variant("UNet/e2 proximal only", "unet-e2", BLEND, train=(("input_cut_m", "proximal"),)),
)
"""What ``--near-far`` trains beside the three models (:mod:`near_far`): UNet/e2 and
Bayes-UNet/e2 with measurement dropout (half the training samples keep a uniformly drawn fraction
of their distal input cells, so a filter must learn to predict), and UNet/e2 trained on the
proximal region only (every input cell beyond the proximal split withheld): the predictability
bound."""
VARIANTS = (*VARIANTS, *NEAR_FAR_VARIANTS)
PAPER_MODEL, BASELINE_MODEL = "Bayes-UNet/e2", "UNet/e2"

log = logging.getLogger("quality")


SEALED = {
    "science": (123981, 219187, 503344, 535472, 589516, 724759, 811397, 860332),
    "paper": (229163, 930934, 986389),
    "science near-far": (172673, 277062, 414257, 489511, 526298, 708259, 851187, 983845),
    "paper near-far": (204470, 716423, 984465),
    "science near-far, first draw": (177559, 316463, 356178, 413062, 468829, 963754, 985519, 999312),
}
"""Sealed test worlds per scale: seeds drawn once (``secrets.randbelow``, away from every seed used
before: the first two sets 2026-12-19, the near/far sets 2026-12-22, after the first two had been
scored), scored only for final numbers (see the module doc). The science near/far set was drawn
again 2026-12-25 for a run with all three training seeds: its first draw had been scored at
5741b1a with one seed, and the ledger refuses a second scoring at another commit, so that draw is
kept here (retired, never scored again) and the new one scored instead. ``--near-far --split test`` scores the
near/far sets: the near/far designs (measurement dropout among them) were chosen on the development
worlds after the plain sets were scored, so they need worlds of their own."""
DEV_WORLDS = (901, 902, 903)
"""The held-out worlds of earlier rounds: designs were chosen on them, so they are development worlds."""


@dataclass(frozen=True)
class Scale:
    """What the benchmark builds and trains at one scale."""

    preset: str | None
    """Preset with the grid, fusion, model, loss, train and evaluate sections (None: tiny, inline)."""
    train_worlds: tuple[int, ...] = (11, 12, 13, 14)
    val_worlds: tuple[int, ...] = (15,)
    """Validation during training (``train.val_runs``): whole worlds, so nothing overlaps."""
    dev_worlds: tuple[int, ...] = DEV_WORLDS
    test_worlds: tuple[int, ...] = SEALED["science"]
    train_length_m: float = 120.0
    test_length_m: float = 60.0
    """Length of every dev and test drive (short: many independent worlds beat long drives)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds per model (weights, sample order, crops)."""
    overrides: tuple[str, ...] = ()
    """``--set`` overrides on top of the preset."""
    max_eval_samples: int | None = 6
    """Samples scored per world (evenly spread)."""
    variants: tuple[Variant, ...] = MODELS
    sim_overrides: tuple[str, ...] = ()

    def worlds(self, split: str) -> tuple[int, ...]:
        """The scored worlds of ``split`` (``dev`` or ``test``)."""
        return {"dev": self.dev_worlds, "test": self.test_worlds}[split]


_FAST_FID = ("evaluate.fid_max_tiles_per_map=3", "evaluate.fills=[mean, nn, pull-push, normconv, biharmonic]")
"""Three FID tiles per map (FID's Inception is most of the evaluation's cost, and no bar reads FID),
and every classical fill."""

SCALES = {
    "science": Scale("science", overrides=_FAST_FID),
    "paper": Scale("paper", seeds=(0, 1), test_worlds=SEALED["paper"], dev_worlds=DEV_WORLDS[:2], max_eval_samples=4,
                   overrides=("train.max_steps=300", "loss.warmup_steps=200", "train.batch_size=2",
                              "train.crop=[strip, 128]", "train.lr_g=1e-3", "train.val_every_steps=0",
                              "train.num_workers=0", *_FAST_FID)),
    "smoke": Scale(None, train_worlds=(11,), val_worlds=(), dev_worlds=(901,), test_worlds=(902, 903),
                   train_length_m=45.0, test_length_m=45.0, seeds=(0, 1), max_eval_samples=2,
                   overrides=("train.val_fraction=0", "grid.length_m=12", "grid.width_m=4", "grid.res_m=0.04", "grid.proximal_m=2.4",
                              "fusion.sample_every_frames=4", "model.base_channels=4", "loss.warmup_steps=2",
                              "loss.perceptual=feature-matching", "loss.d_base_channels=4", "train.max_steps=3",
                              "train.batch_size=2", "train.crop=[strip, 32]", "train.num_workers=0",
                              "train.val_every_steps=0", "train.val_max_batches=1", "train.precision=32",
                              "evaluate.fid=false", "evaluate.fills=[mean, nn, pull-push, normconv, biharmonic]"),
                   sim_overrides=("sim.stereo.decimation=4", "sim.velodyne.n_azimuth=600", "sim.velodyne.max_range_m=20",
                                  "sim.livox.max_range_m=20", "sim.world.half_width_m=10")),
}


def settings(scale: Scale):
    from dbff.settings import load_settings

    return load_settings(scale.preset, [*scale.overrides, *scale.sim_overrides])


# -------------------------------------------------------------------------------------- data


def _make_world(args: tuple[str, int, float, str, str, list[str]]) -> dict:
    """Simulate one world and build its store (in a worker process, one torch thread)."""
    preset, seed, length_m, run_dir, store_path, overrides = args
    import torch

    torch.set_num_threads(1)
    from dbff.fusion.generate import generate
    from dbff.settings import load_settings
    from dbff.sources import open_run
    from dbff.sources.sim import simulate

    cfg = load_settings(preset or None, [*overrides, f"sim.seed={seed}", f"sim.name=sim{seed}", f"sim.length_m={length_m}"])
    t0 = time.perf_counter()
    if not (Path(run_dir) / "config.yaml").exists():  # one process: the worlds already run in parallel
        simulate(cfg.sim, Path(run_dir), progress=False, overwrite=True, workers=1)
    t_sim = time.perf_counter() - t0
    summary = generate(open_run(run_dir), store_path, grid=cfg.grid, mapper_cfg=cfg.mapper, fusion_cfg=cfg.fusion,
                       store_cfg=cfg.store, progress=False)
    return {"seed": seed, "sim_s": t_sim, "gen_s": time.perf_counter() - t0 - t_sim,
            "pairs": summary.written + summary.skipped_existing}


def stage_data(scale: Scale, work: Path, workers: int, split: str = "dev") -> tuple[list[Path], list[Path]]:
    """Simulated worlds and their stores; returns (training + validation stores, the stores of the
    scored ``split``: ``dev`` or ``test``)."""
    jobs, train, test = [], [], []
    worlds = (*scale.train_worlds, *scale.val_worlds)
    for seeds, length, out in ((worlds, scale.train_length_m, train), (scale.worlds(split), scale.test_length_m, test)):
        for s in seeds:
            store = work / "data" / f"sim{s}.zarr"
            out.append(store)
            jobs.append((scale.preset or "", s, length, str(work / "runs" / f"sim{s}"), str(store),
                         [*scale.overrides, *scale.sim_overrides]))
    t0 = time.perf_counter()
    if workers > 1:
        from dbff.workers import map_ordered

        results = list(map_ordered(_make_world, jobs, workers=workers, what="quality: simulate + generate"))
    else:
        results = [_make_world(j) for j in jobs]
    for r in results:
        emit(BENCH, "data", "pairs", r["pairs"], "pairs", "simulate + generate one world", 1, world=r["seed"],
             sim_s=round(r["sim_s"], 1), gen_s=round(r["gen_s"], 1))
    emit(BENCH, "data", "wall", round(time.perf_counter() - t0, 1), "s", "all worlds", len(jobs), workers=workers)
    return train, test


# -------------------------------------------------------------------------------- provenance

PROVENANCE = "provenance.json"


@contextmanager
def computed(folder: Path, output: Path):
    """Record in ``folder/provenance.json`` the commit (and dirty flag) of the code that computes
    ``output`` inside the block, with its wall time; an output the block leaves unchanged (a
    finished stage resumed) keeps the record it had."""
    from dbff.config import atomic_write_text

    before = output.stat().st_mtime_ns if output.exists() else None
    prov, t0 = provenance(), time.perf_counter()
    yield
    after = output.stat().st_mtime_ns if output.exists() else None
    if after is not None and (after != before or not (folder / PROVENANCE).is_file()):
        if after == before:  # made before provenance was recorded: nothing is known of its code
            prov = {"commit": "unknown", "dirty": True, "at": None}
        atomic_write_text(folder / PROVENANCE, json.dumps({**prov, "wall_s": round(time.perf_counter() - t0, 1)}))


def read_provenance(folder: Path) -> dict:
    """The record :func:`computed` left in ``folder`` (unknown code when there is none)."""
    path = folder / PROVENANCE
    return json.loads(path.read_text()) if path.is_file() else {"commit": "unknown", "dirty": True, "at": None}


# ------------------------------------------------------------------------------------- train


def stage_train(scale: Scale, work: Path, stores: list[Path]) -> dict[tuple[str, int], Path]:
    """Every variant x seed (seed by seed, so a partial run has every variant once): the same
    data, batch, strips and optimiser steps; returns (variant label, seed) -> checkpoint."""
    from dbff.training.loop import train

    base = settings(scale).train
    if scale.val_worlds:
        base = dataclasses.replace(base, val_runs=[f"sim{w}" for w in scale.val_worlds])
    ckpts = {}
    for seed in scale.seeds:
        for v in scale.variants:
            if v.seeds is not None and seed not in v.seeds:
                continue
            cfg = dataclasses.replace(base, model=v.model, model_kwargs={**base.model_kwargs, **dict(v.kwargs)}, seed=seed,
                                      **{k: settings(scale).grid.proximal_m if x == "proximal" else x for k, x in v.train})
            t0 = time.perf_counter()
            folder = work / "train" / f"{v.folder}-s{seed}"
            with computed(folder, folder / "last.ckpt"):
                ckpts[(v.label, seed)] = train(cfg, stores, folder, devices=1, accelerator="cpu", resume=True)
            emit(BENCH, v.label, "train_wall", round(time.perf_counter() - t0, 1), "s", "dbff.training.loop.train (resumed part)",
                 cfg.max_steps, seed=seed, batch=cfg.batch_size, crop=list(cfg.crop or []), precision=cfg.precision)
    return ckpts


def val_curves(work: Path) -> dict[str, list[tuple[int, float]]]:
    """Validation masked L1 (``val/l1_all``) by step of every training run, from its TensorBoard log."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for tb in sorted((work / "train").glob("*/tb")):
        acc = EventAccumulator(str(tb))
        acc.Reload()
        if "val/l1_all" in acc.Tags().get("scalars", []):
            out[tb.parent.name] = [(e.step, e.value) for e in acc.Scalars("val/l1_all")]
    return out


# ---------------------------------------------------------------------------------- evaluate


SETTINGS = "settings:"


def settings_key(cfg, *extra: Any) -> str:
    """A fingerprint of the evaluation settings, kept beside each cached output so a run with other
    settings (fills, a withheld measurement, samples) computes it again instead of reusing it."""
    import hashlib

    from dbff.config import to_dict

    text = json.dumps([to_dict(cfg), *extra], sort_keys=True, default=str)
    return SETTINGS + hashlib.sha256(text.encode()).hexdigest()[:16]


def _fresh(out: Path, inputs: list[Path], name: str, key: str) -> bool:
    """``out/name`` exists, is newer than every input and was made from exactly these inputs and
    settings ``key`` (a run with other ``--seeds``, ``--variants`` or settings redoes it)."""
    made_from = out / f"{Path(name).stem}.inputs.json"
    return ((out / name).is_file() and made_from.is_file()
            and json.loads(made_from.read_text()) == sorted([*map(str, inputs), key])
            and all(p.stat().st_mtime < (out / name).stat().st_mtime for p in inputs))


def _made_from(out: Path, inputs: list[Path], name: str, key: str) -> None:
    from dbff.config import atomic_write_text

    atomic_write_text(out / f"{Path(name).stem}.inputs.json", json.dumps(sorted([*map(str, inputs), key])))


def _usable_inputs(out: Path, name: str, key: str) -> set[str]:
    """The checkpoints behind ``out/name`` when it was made with settings ``key`` and is newer than
    each of them (empty: none usable)."""
    made_from, table = out / f"{Path(name).stem}.inputs.json", out / name
    if not (table.is_file() and made_from.is_file()):
        return set()
    inputs = json.loads(made_from.read_text())
    files = [p for p in inputs if not p.startswith(SETTINGS)]
    if key not in inputs or not all(Path(p).is_file() and Path(p).stat().st_mtime < table.stat().st_mtime for p in files):
        return set()
    return set(files)


def portable_command(argv: list[str]) -> str:
    """The command line with this machine's work folder as the placeholder ``WORK``."""
    out, it = [], iter(argv)
    for a in it:
        if a == "--work":
            out += [a, "WORK"]
            next(it, None)
        else:
            out.append("--work=WORK" if a.startswith("--work=") else a)
    return " ".join(["python benchmarks/quality.py", *out])


@contextmanager
def evaluation_pool(workers: int) -> Iterator:
    """The process pool the evaluate and ablate stages score on (``None`` for one worker: in this
    process, with torch's own threads)."""
    if workers < 2:
        yield None
        return
    from dbff.workers import WorkerPool

    with WorkerPool(workers, "quality: evaluate", initializer=_one_torch_thread) as pool:
        yield pool


def _one_torch_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _in_pool(pool, fn: Callable, jobs: list) -> Iterator:
    """``fn(job)`` for every job, in order: on ``pool`` (a :class:`dbff.workers.WorkerPool`, its
    workers one torch thread each) when there is one and more than one job, else here."""
    return map(fn, jobs) if pool is None or len(jobs) < 2 else pool.map_ordered(fn, jobs)


def _evaluate_job(job: tuple) -> float:
    """Score the checkpoints ``paths`` (rows ``names``) and every fill on ``store`` into ``out``
    (Table I, :func:`dbff.evaluation.table1.evaluate`); returns the seconds it took."""
    store, out, cfg, paths, names = job
    from dbff.evaluation.scoring import checkpoint_methods
    from dbff.evaluation.table1 import evaluate

    t0 = time.perf_counter()
    methods = [dataclasses.replace(m, name=n) for m, n in zip(checkpoint_methods(paths, cfg.device, precision=cfg.precision), names)]
    with computed(out, out / "table1.json"):
        evaluate([], [store], out, cfg, progress=False, print_table=False, methods=methods)
    return time.perf_counter() - t0


def _world_parts(world: Path, keys: list, ckpts: dict, folders: dict, key: str) -> tuple[list, list, Path]:
    """What of ``world``'s evaluations can be reused: ``(parts, missing, out)``, ``parts`` the
    folders with the checkpoints taken from each, ``missing`` the checkpoints still to score and
    ``out`` the folder they go to (see :func:`stage_evaluate`)."""
    parts: list[tuple[Path, list[tuple[str, int]]]] = []
    covered: set[tuple[str, int]] = set()
    for folder in [world, *sorted(p for p in world.glob("*") if p.is_dir())]:
        have = _usable_inputs(folder, "table1.json", key)
        take = [k for k in keys if k not in covered and str(ckpts[k]) in have]
        if take:
            parts.append((folder, take))
            covered.update(take)
    missing = [k for k in keys if k not in covered]
    out = world if not _usable_inputs(world, "table1.json", key) else \
        world / "+".join(dict.fromkeys(folders[k[0]] for k in missing))
    return parts, missing, out


def _merge_parts(parts: list[tuple[Path, list[tuple[str, int]]]]) -> dict:
    """One world's Table I data from the folders of ``parts``: the fills of the first, each
    checkpoint's rows from the folder that scored it."""
    from dbff.evaluation.scoring import BASELINE_ROWS

    merged: dict | None = None
    for folder, take in parts:
        data = json.loads((folder / "table1.json").read_text())
        names = set(BASELINE_ROWS) if merged is None else set()
        names |= {f"{label} #{seed}" for label, seed in take}
        if merged is None:
            merged = data
            for table in merged["tables"].values():
                table["rows"] = {n: r for n, r in table["rows"].items() if n in names}
        else:
            for target, table in data["tables"].items():
                merged["tables"][target]["rows"].update({n: r for n, r in table["rows"].items() if n in names})
    merged["parts"] = [str(folder) for folder, _ in parts]
    merged["provenance"] = {str(folder): read_provenance(folder) for folder, _ in parts}
    return merged


def stage_evaluate(scale: Scale, work: Path, ckpts: dict[tuple[str, int], Path], stores: list[Path],
                   sub: str = "eval", changes: dict[str, Any] | None = None, pool=None) -> dict[str, dict]:
    """Table I of every checkpoint on each held-out world; returns world -> the ``table1.json``
    data, rows ``<variant> #<seed>`` (``gather`` pools the seeds). ``changes``: evaluation
    settings on top of the preset's (e.g. the measurement withheld), under ``work/sub``. The
    worlds are scored on ``pool`` (a :class:`dbff.workers.WorkerPool`) when one is given.

    Resumes world by world and checkpoint by checkpoint: an evaluation already made (the world's
    folder, or a subfolder from a later run that added variants) is reused for the checkpoints it
    scored, if it is newer than each of them, and only the others are scored, together, into
    ``<world>/`` (when nothing there is usable) or ``<world>/<variant folders joined by +>/``. So
    adding a candidate variant does not rescore the others (FID's Inception is most of the cost)."""
    cfg = dataclasses.replace(settings(scale).evaluate, max_samples=scale.max_eval_samples, **(changes or {}))
    key = settings_key(cfg)
    order = [v.label for v in scale.variants]
    folders = {v.label: v.folder for v in scale.variants}
    keys = sorted(ckpts, key=lambda k: (order.index(k[0]), k[1]))
    plans = {store: _world_parts(work / sub / store.stem, keys, ckpts, folders, key) for store in stores}
    jobs = [(store, out, cfg, [ckpts[k] for k in missing], [f"{label} #{seed}" for label, seed in missing])
            for store, (_, missing, out) in plans.items() if missing]
    for (store, out, _, paths, _), seconds in zip(jobs, _in_pool(pool, _evaluate_job, jobs)):
        _made_from(out, paths, "table1.json", key)
        plans[store][0].append((out, plans[store][1]))
        emit(BENCH, "evaluate", "wall", round(seconds, 1), "s", "dbff.evaluation.table1.evaluate", 1,
             world=store.stem, checkpoints=len(keys), scored_now=len(plans[store][1]), folder=sub)
    return {store.stem: _merge_parts(parts) for store, (parts, _, _) in plans.items()}


def _ablate_job(job: tuple) -> float:
    """Ablate the checkpoint ``ck`` on ``stores`` into ``folder``; returns the seconds it took."""
    ck, stores, folder, cfg, only = job
    from dbff.evaluation.ablation import ablate

    t0 = time.perf_counter()
    with computed(folder, folder / "ablation.json"):
        ablate(ck, stores, folder, cfg, progress=False, only=only)
    return time.perf_counter() - t0


def stage_ablate(scale: Scale, work: Path, ckpts: dict[tuple[str, int], Path], stores: list[Path],
                 split: str = "dev", sub: str = "ablate", changes: dict[str, Any] | None = None,
                 only: tuple[str, ...] | None = None, pool=None) -> dict[tuple[str, int], dict]:
    """Every checkpoint with each part removed (those of ``only``, when given), on the scored
    worlds of ``split`` (without FID and SSIM: the ablations are read by their MAE), with the evaluation
    settings ``changes`` under ``work/sub``; (variant label, seed) -> the ``ablation.json`` data.
    The checkpoints are ablated on ``pool`` when one is given."""
    cfg = dataclasses.replace(settings(scale).evaluate, max_samples=scale.max_eval_samples, fid=False, ssim=False,
                              **(changes or {}))
    key = settings_key(cfg, list(only) if only is not None else None)
    folder_of = {k: work / sub / split / ck.parent.name for k, ck in ckpts.items()}
    todo = [k for k in sorted(ckpts) if not _fresh(folder_of[k], [ckpts[k], *stores], "ablation.json", key)]
    jobs = [(ckpts[k], stores, folder_of[k], cfg, only) for k in todo]
    for (label, seed), seconds in zip(todo, _in_pool(pool, _ablate_job, jobs)):
        _made_from(folder_of[(label, seed)], [ckpts[(label, seed)], *stores], "ablation.json", key)
        emit(BENCH, "ablate", "wall", round(seconds, 1), "s", "dbff.evaluation.ablation.ablate", 1, variant=label, seed=seed)
    return {k: {**json.loads((folder_of[k] / "ablation.json").read_text()), "provenance": read_provenance(folder_of[k])}
            for k in sorted(ckpts)}


# ---------------------------------------------------------------------------------- verdicts


MAE_RECORDS = (("rgb_mae", "RGB MAE"), ("height_mae", "height MAE"))


def far_bin(ws) -> str:
    """The farthest distance bin with scored cells (``20-30m`` at the paper's 30 m)."""
    bins = [g for g in ws.counts["rgb_mae"] if g.endswith("m") and "-" in g and ws.has("rgb_mae", g)]
    return sorted(bins, key=lambda g: float(g.split("-")[0]))[-1]


def _short(row: str) -> str:
    return row.removeprefix("Baseline (").removesuffix(")")


def verdicts(per_world: dict[str, dict], ablations: dict[tuple[str, int], dict], scale: Scale, common: dict) -> list[dict]:
    """The bars, each with its value, 95 % interval over worlds x seeds and what is behind it.

    Per model and target (label; truth where the stores have it), RGB and height MAE against the
    best classical fill of that column (the fill with the lowest pooled MAE on the scored worlds:
    the strictest bar the fills set), overall, at the far bin and, against the truth, on the cells
    the input did not observe (completion); on the cells the input observed, the model / the raw
    input (denoising: below 1 against the truth). Bayes-UNet/e2 against UNet/e2; psi withheld."""
    from dbff.evaluation.evidence import best_of, compare, unit_fields, world_sums
    from dbff.evaluation.fills import FILL_ROWS
    from dbff.evaluation.scoring import INPUT_ROW

    out: list[dict] = []

    def add(bar: str, iv, holds: bool, want: str, ws, a: str, b: str, **extra) -> None:
        out.append({"bar": bar, "holds": bool(holds), "value": round(iv.value, 6), "ci": [round(iv.low, 6), round(iv.high, 6)],
                    "want": want, **unit_fields(ws, a, b), "worlds": ws.worlds, **common, **extra})

    models = [v.label for v in scale.variants if v.full_input]
    targets = [t for t in ("label", "truth") if all(t in d["tables"] for d in per_world.values())]
    for target in targets:
        ws = world_sums(per_world, target)
        far = far_bin(ws)
        fills = [f for f in FILL_ROWS if f in ws.sums]
        for m in models:
            for record, label in MAE_RECORDS:
                groups = [("all", "overall"), (far, far)]
                if target == "truth":
                    groups.append(("input_unobserved", "cells the input did not observe"))
                for group, where in groups:
                    best = best_of(ws, fills, record, group)
                    iv = compare(ws, m, best, record, group)
                    add(f"{m} - best classical fill ({_short(best)}), {label}, {where}, {target}", iv, iv.high < 0, "< 0",
                        ws, m, best, target=target, reference=best,
                        fills={_short(f): round(ws.pooled(f, record, group), 6) for f in fills})
                iv = compare(ws, m, INPUT_ROW, record, "input_observed", ratio=True)
                if target == "truth":
                    add(f"{m} / input, {label} on cells the input observed, truth", iv, iv.high < 1, "< 1", ws, m, INPUT_ROW,
                        target=target)
                else:
                    add(f"{m} / input, {label} on cells the input observed, label", iv, iv.high <= 1.1, "<= 1.1", ws, m,
                        INPUT_ROW, target=target)
        e2 = next((v.label for v in scale.variants if v.model == "unet-e2"), None)
        for bayes in [v.label for v in scale.variants if v.model == "bayes-unet-e2"] if e2 else []:
            for record, group, label, lower in (("rgb_mae", far, f"RGB MAE {far}", True), ("height_mae", far, f"height MAE {far}", True),
                                                ("ssim", "rgb", "RGB SSIM", False), ("ssim", "height", "height SSIM", False)):
                iv = compare(ws, bayes, e2, record, group)
                add(f"{bayes} - {e2}, {label}, {target}", iv, iv.high < 0 if lower else iv.low > 0, "< 0" if lower else "> 0",
                    ws, bayes, e2, target=target)
        for bayes in [v.label for v in scale.variants if v.model == "bayes-unet-e2"]:
            per_seed = {seed: data for (label, seed), data in sorted(ablations.items()) if label == bayes}
            if per_seed:
                out += psi_verdicts(bayes, per_seed, far, target, common)
    return out


def ablation_world_sums(per_seed: dict[int, dict], target: str, row: str, record: str, group: str):
    """``(S, W)`` sums and ``(W,)`` cells of one ablation row, per seed and world, from each seed's
    ``ablation.json`` (its samples are laid out store after store)."""
    from dbff.evaluation.evidence import world_sums_of_samples

    sums, counts = [], None
    for data in per_seed.values():
        s, c = world_sums_of_samples(data["per_sample"][target][row][record][group], list(data["samples"].values()))
        sums.append(s)
        counts = c
    return np.stack(sums), counts


def psi_verdicts(label: str, per_seed: dict[int, dict], far: str, target: str, common: dict) -> list[dict]:
    """Zeroing psi raises the far-bin MAE of the Bayes variant ``label`` by at least 5 % (ratio
    interval above 1.05 for RGB or height): the same networks scored two ways (seeds paired),
    worlds resampled."""
    from dbff.evaluation.stats import paired_ratio

    out = []
    worlds = [Path(s).stem for s in next(iter(per_seed.values()))["samples"]]
    for record, name in (("rgb_mae", "RGB"), ("height_mae", "height")):
        a, c = ablation_world_sums(per_seed, target, "psi=0", record, far)
        b, _ = ablation_world_sums(per_seed, target, "intact", record, far)
        iv = paired_ratio(a, b, c, paired_seeds=True, n_boot=4000)
        out.append({"bar": f"{label} with psi=0 / intact, {name} MAE {far}, {target}", "holds": bool(iv.low >= 1.05),
                    "value": round(iv.value, 6), "ci": [round(iv.low, 6), round(iv.high, 6)], "want": ">= 1.05",
                    "unit": "world x seed" if len(per_seed) > 1 else "world", "n_independent": len(worlds),
                    "n_worlds": len(worlds), "n_seeds": len(per_seed),
                    "n_samples": sum(next(iter(per_seed.values()))["samples"].values()), "worlds": worlds,
                    "target": target, **common})
    return out


def ablation_rows(ablations: dict[tuple[str, int], dict], far: str, target: str = "label") -> list[str]:
    """Markdown rows: per variant and ablation, ablated / intact MAE (overall, the far bin,
    input-observed cells) with 95 % intervals over worlds (seeds paired: the same networks)."""
    from dbff.evaluation.stats import paired_ratio

    rows = []
    for label in dict.fromkeys(k[0] for k in ablations):
        per_seed = {k[1]: ablations[k] for k in sorted(ablations) if k[0] == label}
        first = next(iter(per_seed.values()))["per_sample"][target]
        for name in first:
            if name == "intact":
                continue
            cells = []
            for record in ("rgb_mae", "height_mae"):
                for group in ("all", far, "input_observed"):
                    a, c = ablation_world_sums(per_seed, target, name, record, group)
                    b, _ = ablation_world_sums(per_seed, target, "intact", record, group)
                    if c.sum() == 0:
                        cells.append("-")
                        continue
                    iv = paired_ratio(a, b, c, paired_seeds=True)
                    cells.append(f"{iv.value:.3f} [{iv.low:.3f}, {iv.high:.3f}]")
            rows.append(f"| {label} | {name} | {len(per_seed)} | " + " | ".join(cells) + " |")
    return rows


def results_provenance(per_world: dict[str, dict], ablations: dict[tuple[str, int], dict], work: Path,
                       ckpts: dict[tuple[str, int], Path], by_dose: dict[str, tuple[dict, dict]] | None = None) -> dict[str, Any]:
    """What every results line says about the code behind it: ``commit``, the commit whose code
    computed the evaluations the bars are read from (the latest, if cached parts came from several,
    the doses' among them; all of them in ``stage_commits``), ``dirty`` (any stage, or this
    invocation, ran from a tree that differs from its commit), and ``wall_s``, the compute time the
    stages recorded. ``by_dose``: the near/far doses' evaluations and psi ablations (a dose scored
    once under two names counted once)."""
    doses = list({id(v): v for v in (by_dose or {}).values()}.values())
    stages: dict[str, list[dict]] = {"train": [read_provenance(ck.parent) for ck in ckpts.values()],
                                     "evaluate": [p for d in per_world.values() for p in d.get("provenance", {}).values()],
                                     "ablate": [d["provenance"] for d in ablations.values() if "provenance" in d]}
    if by_dose is not None:
        stages["dose"] = [p for worlds, _ in doses for d in worlds.values() for p in d.get("provenance", {}).values()]
        stages["dose-ablate"] = [d["provenance"] for _, psi in doses for d in psi.values() if "provenance" in d]
    now = provenance()
    evals = sorted(stages["evaluate"] + stages.get("dose", []), key=lambda p: p.get("at") or "")
    commits = {k: sorted({p["commit"] for p in v}) for k, v in stages.items()}
    dirty = now["dirty"] or any(p.get("dirty", True) for v in stages.values() for p in v)
    wall = sum(p.get("wall_s", 0.0) for v in stages.values() for p in v)
    return {"commit": evals[-1]["commit"] if evals else now["commit"], "dirty": bool(dirty), "stage_commits": commits,
            "verdict_commit": now["commit"], "wall_s": round(wall, 1)}


def write_report(work: Path, scale: Scale, per_world: dict[str, dict], checks: list[dict], curves: dict, wall_s: float,
                 ablations: dict[tuple[str, int], dict] | None = None, split: str = "dev", answers: list[str] = ()) -> Path:
    """``quality.md``: the setup, the plain answers (``answers``: the near/far run's), the verdicts
    with intervals, Table I per world, the validation curves."""
    from dbff.config import atomic_write_text
    from dbff.evaluation.evidence import world_sums

    lines = [f"# Quality benchmark, scale {scale.preset or 'smoke'}, {split} worlds ({wall_s / 60:.1f} min in this invocation)",
             "", f"Setup: {json.dumps(dataclasses.asdict(scale))}", *answers, "",
             "## Verdicts (95 % cluster bootstrap: whole worlds resampled, crossed with training seeds)", "",
             "| bar | holds | value | 95 % interval | want | unit | independent units | seeds |", "|---|---|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c['bar']} | {'yes' if c['holds'] else 'NO'} | {c['value']:+.4f} | [{c['ci'][0]:+.4f}, {c['ci'][1]:+.4f}] | "
                     f"{c['want']} | {c['unit']} | {c['n_independent']} | {c['n_seeds']} |")
    picture = plot_worlds(per_world, scale, checks, work / f"quality_{split}_worlds.png")
    lines += ["", f"![each model minus the best fill, per world and seed]({picture.name})"]
    if ablations:
        far = far_bin(world_sums(per_world, "label"))
        lines += ["", "## Ablations: ablated / intact MAE against the label (95 % interval over worlds, seeds paired)", "",
                  "A part carries information where removing it raises the error: ratio above 1, interval excluding 1.", "",
                  f"| variant | removed | seeds | RGB all | RGB {far} | RGB input-observed | height all | height {far} | "
                  "height input-observed |", "|---|---|---|---|---|---|---|---|---|", *ablation_rows(ablations, far)]
    lines += ["", "## Validation masked L1 by step (each training run)", ""]
    for name, pts in curves.items():
        lines.append(f"- {name}: " + ", ".join(f"{s}: {v:.4f}" for s, v in pts))
    for world, data in per_world.items():
        lines += ["", f"## {world}"]
        for part in data.get("parts", [str(work / "eval" / world)]):
            lines += ["", (Path(part) / "table1.md").read_text().split("\n", 1)[1]]
    path = work / f"quality_{split}.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def plot_worlds(per_world: dict[str, dict], scale: Scale, checks: list[dict], path: Path) -> Path:
    """``path`` (PNG): each model minus the best classical fill of each column, one dot per world
    and training seed (the units the intervals resample), beside the bar's value and 95 % interval;
    against the truth where the worlds have it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dbff.evaluation.evidence import best_of, world_sums
    from dbff.evaluation.fills import FILL_ROWS

    target = "truth" if all("truth" in d["tables"] for d in per_world.values()) else "label"
    ws = world_sums(per_world, target)
    far = far_bin(ws)
    fills = [f for f in FILL_ROWS if f in ws.sums]
    models = [v.label for v in scale.variants if v.full_input]
    cols = [(rec, grp, f"{name}, {'overall' if grp == 'all' else grp}") for rec, name in MAE_RECORDS for grp in ("all", far)]
    fig, axes = plt.subplots(1, len(cols), figsize=(3.6 * len(cols), 3.6), squeeze=False)
    for ax, (rec, grp, title) in zip(axes[0], cols):
        best = best_of(ws, fills, rec, grp)
        c = ws.counts[rec][grp]
        ref = ws.sums[best][rec][grp][0] / c
        for i, m in enumerate(models):
            d = ws.sums[m][rec][grp] / c - ref  # (seeds, worlds)
            for s in range(d.shape[0]):
                ax.scatter(i - 0.15 + 0.3 * (s + 0.5) / d.shape[0] + np.zeros(d.shape[1]), d[s], s=10, alpha=0.6, color=f"C{i}")
            bar = next((b for b in checks if b["bar"].startswith(f"{m} - best classical fill") and b["target"] == target
                        and f", {title.split(', ')[0]}, {title.split(', ')[1]}, " in b["bar"]), None)
            if bar:
                ax.errorbar(i + 0.3, bar["value"], yerr=[[bar["value"] - bar["ci"][0]], [bar["ci"][1] - bar["value"]]],
                            fmt="o", color="k", capsize=3)
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_xticks(range(len(models)), models, rotation=20, fontsize=8)
        ax.set_title(f"{title} - {_short(best)}", fontsize=9)
    axes[0][0].set_ylabel(f"MAE difference against the {target}\n(dots: world x seed; black: value, 95 % interval)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


SEALED_LEDGER = Path(__file__).resolve().parent / "results" / "sealed.json"
"""Which sealed test worlds were scored, at which commit (committed with the results)."""


def check_sealed(scale_name: str, worlds: tuple[int, ...], commit: str, ledger: Path = SEALED_LEDGER) -> dict:
    """Refuse a second scoring of sealed worlds at another commit; returns the ledger entry to record."""
    from dbff.errors import InputError

    book = json.loads(ledger.read_text()) if ledger.is_file() else {}
    entry = book.get(scale_name)
    if entry and entry["worlds"] == list(worlds) and entry["commit"] != commit:
        raise InputError(f"{ledger}: the sealed {scale_name} test worlds {list(worlds)} were scored at commit "
                         f"{entry['commit'][:12]}; designs may not change after that. Draw new test worlds (SEALED in "
                         "benchmarks/quality.py), say so, and score those")
    return {"worlds": list(worlds), "commit": commit, "at": (entry or {}).get("at") or time.strftime("%Y-%m-%d")}


def record_sealed(scale_name: str, entry: dict, ledger: Path = SEALED_LEDGER) -> None:
    from dbff.config import atomic_write_text

    book = json.loads(ledger.read_text()) if ledger.is_file() else {}
    book[scale_name] = entry
    atomic_write_text(ledger, json.dumps(book, indent=1) + "\n")


def results_text(path: Path, checks: list[dict], near_far: bool) -> str:
    """What ``--results`` leaves in ``path``: a plain run's bars replace the file; a ``--near-far``
    run's near/far bars (the lines with a ``dose``; its plain bars stay in the work folder) replace
    only the near/far lines already there, so the two sets of sealed worlds share one file."""
    if not near_far:
        return "".join(json.dumps(c) + "\n" for c in checks)
    kept = [line for line in (path.read_text().splitlines() if path.is_file() else [])
            if line.strip() and "dose" not in json.loads(line)]
    return "".join(line + "\n" for line in kept) + "".join(json.dumps(c) + "\n" for c in checks if "dose" in c)


def work_of(args, name: str) -> Path:
    return args.work or Path("bench_out") / f"quality_{name}"


def main() -> None:
    from dbff.config import atomic_write_text
    from dbff.errors import InputError

    p = parser(__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("science", "paper"), default="science")
    p.add_argument("--split", choices=("dev", "test"), default="dev",
                   help="score the development worlds (default) or the sealed test worlds (final numbers, once)")
    p.add_argument("--work", type=Path, default=None, help="working folder (resumable; default bench_out/quality_<scale>)")
    p.add_argument("--workers", type=int, default=2,
                   help="processes for simulation, generation and evaluation (one torch thread each when more than 1)")
    p.add_argument("--stage", choices=("data", "train", "evaluate", "all"), default="all", help="stop after this stage")
    p.add_argument("--results", type=Path, default=None,
                   help="also write the verdicts (JSON lines) here: test split only, from a clean tree")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="train and score only these training seeds (default: the scale's); a partial run, reported as such")
    p.add_argument("--variants", nargs="+", default=None, metavar="LABEL", choices=[v.label for v in VARIANTS],
                   help="train and score only these variants (default: the three models)")
    p.add_argument("--near-far", action="store_true",
                   help="also train the near/far variants (measurement dropout, proximal only) and score every model "
                        "with the distal measurement thinned and cut (see benchmarks/near_far.py)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    name = "smoke" if args.smoke else args.scale
    scale = SCALES[name]
    if args.seeds is not None:
        scale = dataclasses.replace(scale, seeds=tuple(args.seeds))
    if args.variants is not None:
        scale = dataclasses.replace(scale, variants=tuple(v for v in VARIANTS if v.label in args.variants))
    elif args.near_far:
        scale = dataclasses.replace(scale, variants=(*scale.variants, *NEAR_FAR_VARIANTS))
    sealed_set = f"{name} near-far" if args.near_far else name
    if args.near_far and sealed_set in SEALED:
        scale = dataclasses.replace(scale, test_worlds=SEALED[sealed_set])
    if args.results is not None:
        if args.split != "test" or args.smoke:
            raise SystemExit("--results takes the sealed test worlds' numbers: add --split test (not with --smoke)")
        if provenance()["dirty"]:
            raise SystemExit("--results: the tree differs from its commit; commit (or stash) first, so every line "
                             "names the code that computed it")
        try:  # scored before at another commit: refuse before any work (the check is made again at the end)
            check_sealed(sealed_set, scale.test_worlds, git_commit())
        except InputError as e:
            if not (work_of(args, name) / "eval").is_dir():
                raise SystemExit(str(e)) from None
    work = work_of(args, name)
    work.mkdir(parents=True, exist_ok=True)
    command = portable_command(sys.argv[1:])
    t0 = time.perf_counter()
    emit(BENCH, "setup", "load_average", round(load_average(), 2), "", "start", 1, scale=dataclasses.asdict(scale),
         split=args.split, precision=settings(scale).train.precision)
    train_stores, scored = stage_data(scale, work, args.workers, args.split)
    if args.stage == "data":
        return
    ckpts = stage_train(scale, work, train_stores)
    if args.stage == "train":
        return
    with evaluation_pool(args.workers) as pool:
        per_world = stage_evaluate(scale, work, ckpts, scored, pool=pool)
        ablations = stage_ablate(scale, work, ckpts, scored, args.split, pool=pool)
        if args.stage == "evaluate":
            return
        if args.near_far:
            import near_far

            grid = settings(scale).grid
            by_dose = near_far.stage_dose(scale, work, ckpts, scored, args.split, partial(stage_evaluate, pool=pool),
                                          partial(stage_ablate, pool=pool), grid)
    m = machine_fields(precision=settings(scale).train.precision)
    prov = results_provenance(per_world, ablations, work, ckpts, by_dose if args.near_far else None)
    sealed = None
    if args.results is not None:  # the commit that scored the sealed worlds is the evaluations'
        try:
            sealed = check_sealed(sealed_set, scale.test_worlds, prov["commit"])
        except InputError as e:
            raise SystemExit(str(e)) from None
    common = {"split": args.split, "sealed": args.split == "test" and not args.smoke,
              **({"sealed_set": sealed_set} if args.split == "test" else {}),
              "scored_once": sealed is not None, "cpu": m["cpu"], "precision": m["precision"], "command": command,
              **prov}
    checks = verdicts(per_world, ablations, scale, common)
    answers: list[str] = []
    if args.near_far:
        observed = near_far.distal_observed(scored, scale.max_eval_samples)
        checks += near_far.verdicts(scale, by_dose, (per_world, ablations), common, observed, psi_verdicts)
        near_far.plot(by_dose, (per_world, ablations), scale, work / "dose_curve.png", ablation_world_sums)
        answers = near_far.summary(checks, "dose_curve.png")
    atomic_write_text(work / f"verdicts_{args.split}.jsonl", "".join(json.dumps(c) + "\n" for c in checks))
    if args.results:
        if common["dirty"]:
            raise SystemExit(f"--results: a stage behind these numbers ran from a dirty tree ({common['stage_commits']}); "
                             "rerun those stages from a clean checkout")
        args.results.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.results, results_text(args.results, checks, args.near_far))
        record_sealed(sealed_set, {**sealed, "commit": common["commit"]})
    for c in checks:
        emit(BENCH, "bar", c["bar"], c["holds"], "", "cluster bootstrap over worlds x training seeds", c["n_samples"],
             estimate=c["value"], ci=c["ci"], want=c["want"], n_seeds=c["n_seeds"], n_worlds=c["n_worlds"])
    wall = time.perf_counter() - t0
    report = write_report(work, scale, per_world, checks, val_curves(work), wall, ablations, args.split, answers)
    emit(BENCH, "total", "wall", round(wall, 1), "s", "this invocation (stages already done are skipped)", 1,
         load_average=round(load_average(), 2), report=str(report))


if __name__ == "__main__":
    main()
