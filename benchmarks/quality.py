"""Quality benchmark: do the learned models beat a hole fill, which parts earn their cost, and how
sure are we? Three models x several training seeds, scored on held-out worlds with intervals.

Scales (``--scale``):

* ``science`` (default): the preset ``science`` (the paper's 30 m x 30 m at 8 cm; see
  ``dbff/configs/science.yaml`` for why), 4 training worlds, 3 held-out worlds, 3 training seeds
  per model (the two Bayes candidates one each); measured on 2 cores in fp32: about 140 minutes on an
  AMD EPYC (Zen 3; data 9, training 75, evaluation about 45, most of it FID's Inception, ablation
  9), training about 3x slower on a 2.0 GHz Xeon (Skylake); the gated candidate added later took
  45 min more (training 19, evaluation of its checkpoint alone 25, both beside other work);
* ``paper``: the paper's 2 cm grid, 1 training seed per model and fewer steps (a shorter run;
  UNet/e2 and Bayes-UNet/e2 took 95 min on the same CPU, 26 of them the Bayes ablation on full
  maps);
* ``--smoke``: a tiny pipeline check (CI).

Stages (each resumable; outputs under ``--work``, default ``bench_out/quality_<scale>``):

1. ``data``: simulate every world and build one future-fusion store per world (two processes);
   the held-out worlds' seeds (901-903) appear nowhere else in dbff (not in tests, not in the demo);
2. ``train``: every model x seed on the training worlds, validated on a world of its own (no map
   of it shares ground with a training map);
3. ``evaluate``: Table I of every checkpoint on each held-out world, with per-sample records;
4. ``ablate``: every Bayes-UNet/e2 checkpoint with each part removed, on the held-out worlds;
5. ``verdicts``: the bars, each a difference or ratio with a 95 % interval from a paired bootstrap
   over the held-out samples (pooled over the worlds) and over the training seeds; written as
   ``<work>/quality.md``, ``<work>/verdicts.jsonl`` and printed as JSON lines.

    python benchmarks/quality.py                          # the science scale, everything
    python benchmarks/quality.py --stage data             # only simulate and generate
    python benchmarks/quality.py --scale paper            # the 2 cm comparison, shorter
    python benchmarks/quality.py --smoke                  # tiny pipeline check (CI)
    python benchmarks/quality.py --results benchmarks/results/quality.jsonl   # also write the verdicts there
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, git_commit, load_average, machine_fields, parser  # noqa: E402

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
PAPER_MODEL, BASELINE_MODEL = "Bayes-UNet/e2", "UNet/e2"

log = logging.getLogger("quality")


@dataclass(frozen=True)
class Scale:
    """What the benchmark builds and trains at one scale."""

    preset: str | None
    """Preset with the grid, fusion, model, loss, train and evaluate sections (None: tiny, inline)."""
    train_worlds: tuple[int, ...] = (11, 12, 13, 14)
    val_worlds: tuple[int, ...] = (15,)
    """Validation during training (``train.val_runs``): whole worlds, so nothing overlaps."""
    test_worlds: tuple[int, ...] = (901, 902, 903)
    train_length_m: float = 120.0
    test_length_m: float = 80.0
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds per model (weights, sample order, crops)."""
    overrides: tuple[str, ...] = ()
    """``--set`` overrides on top of the preset."""
    max_eval_samples: int | None = 12
    """Held-out samples scored per world (evenly spread)."""
    variants: tuple[Variant, ...] = VARIANTS
    sim_overrides: tuple[str, ...] = ()


SCALES = {
    "science": Scale("science"),
    "paper": Scale("paper", seeds=(0,), max_eval_samples=6,
                   overrides=("train.max_steps=300", "loss.warmup_steps=200", "train.batch_size=2",
                              "train.crop=[strip, 128]", "train.lr_g=1e-3", "train.val_every_steps=0",
                              "train.num_workers=0", "evaluate.fid_max_tiles_per_map=4")),
    "smoke": Scale(None, train_worlds=(11,), val_worlds=(), test_worlds=(901,), train_length_m=45.0, test_length_m=45.0,
                   seeds=(0, 1), max_eval_samples=2,
                   overrides=("train.val_fraction=0", "grid.length_m=12", "grid.width_m=4", "grid.res_m=0.04", "grid.proximal_m=2.4",
                              "fusion.sample_every_frames=4", "model.base_channels=4", "loss.warmup_steps=2",
                              "loss.perceptual=feature-matching", "loss.d_base_channels=4", "train.max_steps=3",
                              "train.batch_size=2", "train.crop=[strip, 32]", "train.num_workers=0",
                              "train.val_every_steps=0", "train.val_max_batches=1", "train.precision=32",
                              "evaluate.fid=false"),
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
    if not (Path(run_dir) / "config.yaml").exists():
        simulate(cfg.sim, Path(run_dir), progress=False, overwrite=True)
    t_sim = time.perf_counter() - t0
    summary = generate(open_run(run_dir), store_path, grid=cfg.grid, mapper_cfg=cfg.mapper, fusion_cfg=cfg.fusion,
                       store_cfg=cfg.store, progress=False)
    return {"seed": seed, "sim_s": t_sim, "gen_s": time.perf_counter() - t0 - t_sim,
            "pairs": summary.written + summary.skipped_existing}


def stage_data(scale: Scale, work: Path, workers: int) -> tuple[list[Path], list[Path]]:
    """Simulated worlds and their stores; returns (training + validation stores, held-out stores)."""
    jobs, train, test = [], [], []
    worlds = (*scale.train_worlds, *scale.val_worlds)
    for seeds, length, out in ((worlds, scale.train_length_m, train), (scale.test_worlds, scale.test_length_m, test)):
        for s in seeds:
            store = work / "data" / f"sim{s}.zarr"
            out.append(store)
            jobs.append((scale.preset or "", s, length, str(work / "runs" / f"sim{s}"), str(store),
                         [*scale.overrides, *scale.sim_overrides]))
    t0 = time.perf_counter()
    if workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(_make_world, jobs))
    else:
        results = [_make_world(j) for j in jobs]
    for r in results:
        emit(BENCH, "data", "pairs", r["pairs"], "pairs", "simulate + generate one world", 1, world=r["seed"],
             sim_s=round(r["sim_s"], 1), gen_s=round(r["gen_s"], 1))
    emit(BENCH, "data", "wall", round(time.perf_counter() - t0, 1), "s", "all worlds", len(jobs), workers=workers)
    return train, test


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
            cfg = dataclasses.replace(base, model=v.model, model_kwargs={**base.model_kwargs, **dict(v.kwargs)}, seed=seed)
            t0 = time.perf_counter()
            ckpts[(v.label, seed)] = train(cfg, stores, work / "train" / f"{v.folder}-s{seed}", devices=1,
                                           accelerator="cpu", resume=True)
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


def _fresh(out: Path, inputs: list[Path], name: str) -> bool:
    """``out/name`` exists, is newer than every input and was made from exactly these inputs (a run
    with other ``--seeds`` or ``--variants`` redoes it)."""
    made_from = out / f"{Path(name).stem}.inputs.json"
    return ((out / name).is_file() and made_from.is_file()
            and json.loads(made_from.read_text()) == sorted(map(str, inputs))
            and all(p.stat().st_mtime < (out / name).stat().st_mtime for p in inputs))


def _made_from(out: Path, inputs: list[Path], name: str) -> None:
    from dbff.config import atomic_write_text

    atomic_write_text(out / f"{Path(name).stem}.inputs.json", json.dumps(sorted(map(str, inputs))))


def _usable_inputs(out: Path, name: str) -> set[str]:
    """The checkpoints behind ``out/name`` when it is newer than each of them (empty: none usable)."""
    made_from, table = out / f"{Path(name).stem}.inputs.json", out / name
    if not (table.is_file() and made_from.is_file()):
        return set()
    inputs = json.loads(made_from.read_text())
    if not all(Path(p).is_file() and Path(p).stat().st_mtime < table.stat().st_mtime for p in inputs):
        return set()
    return set(inputs)


def stage_evaluate(scale: Scale, work: Path, ckpts: dict[tuple[str, int], Path], stores: list[Path]) -> dict[str, dict]:
    """Table I of every checkpoint on each held-out world; returns world -> the ``table1.json``
    data, rows ``<variant> #<seed>`` (``gather`` pools the seeds).

    Resumes world by world and checkpoint by checkpoint: an evaluation already made (the world's
    folder, or a subfolder from a later run that added variants) is reused for the checkpoints it
    scored, if it is newer than each of them, and only the others are scored, together, into
    ``<world>/`` (when nothing there is usable) or ``<world>/<variant folders joined by +>/``. So
    adding a candidate variant does not rescore the others (FID's Inception is most of the cost)."""
    from dbff.evaluation.scoring import FILL_ROW, INPUT_ROW, checkpoint_methods
    from dbff.evaluation.table1 import evaluate

    cfg = dataclasses.replace(settings(scale).evaluate, max_samples=scale.max_eval_samples)
    order = [v.label for v in scale.variants]
    folders = {v.label: v.folder for v in scale.variants}
    keys = sorted(ckpts, key=lambda k: (order.index(k[0]), k[1]))
    per_world = {}
    for store in stores:
        world = work / "eval" / store.stem
        t0 = time.perf_counter()
        parts: list[tuple[Path, list[tuple[str, int]]]] = []  # folder, the checkpoints taken from it
        covered: set[tuple[str, int]] = set()
        for folder in [world, *sorted(p for p in world.glob("*") if p.is_dir())]:
            have = _usable_inputs(folder, "table1.json")
            take = [k for k in keys if k not in covered and str(ckpts[k]) in have]
            if take:
                parts.append((folder, take))
                covered.update(take)
        missing = [k for k in keys if k not in covered]
        if missing:
            out = world if not _usable_inputs(world, "table1.json") else \
                world / "+".join(dict.fromkeys(folders[k[0]] for k in missing))
            paths = [ckpts[k] for k in missing]
            methods = [dataclasses.replace(m, name=f"{label} #{seed}")
                       for m, (label, seed) in zip(checkpoint_methods(paths, cfg.device, precision=cfg.precision), missing)]
            evaluate([], [store], out, cfg, progress=False, print_table=False, methods=methods)
            _made_from(out, paths, "table1.json")
            parts.append((out, missing))
        merged: dict | None = None
        for folder, take in parts:
            data = json.loads((folder / "table1.json").read_text())
            names = {INPUT_ROW, FILL_ROW} if merged is None else set()
            names |= {f"{label} #{seed}" for label, seed in take}
            if merged is None:
                merged = data
                for table in merged["tables"].values():
                    table["rows"] = {n: r for n, r in table["rows"].items() if n in names}
            else:
                for target, table in data["tables"].items():
                    merged["tables"][target]["rows"].update({n: r for n, r in table["rows"].items() if n in names})
        merged["parts"] = [str(folder) for folder, _ in parts]
        per_world[store.stem] = merged
        emit(BENCH, "evaluate", "wall", round(time.perf_counter() - t0, 1), "s", "dbff.evaluation.table1.evaluate", 1,
             world=store.stem, checkpoints=len(keys), scored_now=len(missing))
    return per_world


def stage_ablate(scale: Scale, work: Path, ckpts: dict[tuple[str, int], Path], stores: list[Path]) -> dict[int, dict]:
    """Every checkpoint with each part removed, on the held-out worlds (without FID: the ablations
    are read by their MAE); (variant label, seed) -> the ``ablation.json`` data."""
    from dbff.evaluation.ablation import ablate

    cfg = dataclasses.replace(settings(scale).evaluate, max_samples=scale.max_eval_samples, fid=False)
    out = {}
    for (label, seed), ck in sorted(ckpts.items()):
        folder = work / "ablate" / f"{ck.parent.name}"
        t0 = time.perf_counter()
        if not _fresh(folder, [ck], "ablation.json"):
            ablate(ck, stores, folder, cfg, progress=False)
            _made_from(folder, [ck], "ablation.json")
        out[(label, seed)] = json.loads((folder / "ablation.json").read_text())
        emit(BENCH, "ablate", "wall", round(time.perf_counter() - t0, 1), "s", "dbff.evaluation.ablation.ablate", 1,
             variant=label, seed=seed)
    return out


# ---------------------------------------------------------------------------------- verdicts


@dataclass
class Records:
    """Per-sample ``(sum, cells)`` of every row, pooled over the held-out worlds: row name ->
    record -> group -> ``(S, N)`` sums (S seeds) and ``(N,)`` counts."""

    sums: dict[str, dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    counts: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    samples: int = 0
    worlds: int = 0

    def pair(self, a: str, b: str, record: str, group: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.sums[a][record][group], self.sums[b][record][group], self.counts[record][group]


def gather(per_world: dict[str, dict], target: str = "label") -> Records:
    """Rows of every world's Table I, the seeds of one variant stacked (rows ``UNet #0``,
    ``UNet #1`` become ``UNet``), samples concatenated over the worlds."""
    rec = Records(worlds=len(per_world))
    seeds: dict[str, dict[str, dict[str, list[list[np.ndarray]]]]] = {}
    counts: dict[str, dict[str, list[np.ndarray]]] = {}
    for data in per_world.values():
        table = data["tables"][target]
        rec.samples += table["samples"]
        by_row: dict[str, list[dict]] = {}
        for row, r in table["rows"].items():
            base = row.rsplit(" #", 1)[0]
            by_row.setdefault(base, []).append(r["per_sample"])
        for base, per in by_row.items():
            for record, groups in per[0].items():
                for group in groups:
                    arrs = [np.asarray(p[record][group], float) for p in per]  # seeds of this world
                    seeds.setdefault(base, {}).setdefault(record, {}).setdefault(group, []).append([a[:, 0] for a in arrs])
                    counts.setdefault(record, {}).setdefault(group, {})[id(table)] = arrs[0][:, 1]
    for base, records in seeds.items():
        rec.sums[base] = {r: {g: np.concatenate([np.stack(w) for w in worlds], axis=1) for g, worlds in groups.items()}
                          for r, groups in records.items()}
    rec.counts = {r: {g: np.concatenate(list(per.values())) for g, per in groups.items()} for r, groups in counts.items()}
    return rec


def verdicts(per_world: dict[str, dict], ablations: dict[tuple[str, int], dict], scale: Scale, command: str) -> list[dict]:
    """The bars, each with its value, 95 % interval and what is behind it."""
    from dbff.evaluation.scoring import FILL_ROW, INPUT_ROW
    from dbff.evaluation.stats import paired_difference, paired_ratio

    rec = gather(per_world)
    bins = [g for g in rec.counts["rgb_mae"] if g.endswith("m") and "-" in g and rec.counts["rgb_mae"][g].sum() > 0]
    far = sorted(bins, key=lambda g: float(g.split("-")[0]))[-1]  # the farthest bin with scored cells
    common = {"n_samples": rec.samples, "n_worlds": rec.worlds, **_provenance(command, settings(scale).train.precision)}
    out = []

    def add(bar: str, iv, holds: bool, n_seeds: int, **extra) -> None:
        out.append({"bar": bar, "holds": bool(holds), "value": round(iv.value, 6), "ci": [round(iv.low, 6), round(iv.high, 6)],
                    "n_seeds": n_seeds, **common, **extra})

    models = [v.label for v in scale.variants]
    for m in models:
        n_seeds = rec.sums[m]["rgb_mae"]["all"].shape[0]
        for record, label in (("rgb_mae", "RGB MAE"), ("height_mae", "height MAE")):
            for group, where in (("all", "overall"), (far, far)):
                iv = paired_difference(*rec.pair(m, FILL_ROW, record, group))
                add(f"{m} - NN fill, {label}, {where}", iv, iv.high < 0, n_seeds, want="< 0")
            iv = paired_ratio(*rec.pair(m, INPUT_ROW, record, "input_observed"))
            add(f"{m} / input, {label} on input-observed cells", iv, iv.high <= 1.1, n_seeds, want="<= 1.1")
    bayes_like = [v.label for v in scale.variants if v.model == "bayes-unet-e2"]
    e2 = next((v.label for v in scale.variants if v.model == "unet-e2"), None)
    for bayes in bayes_like if e2 else []:
        n_seeds = rec.sums[bayes]["rgb_mae"]["all"].shape[0]
        for record, group, label, better in (("rgb_mae", far, f"RGB MAE {far}", -1), ("height_mae", far, f"height MAE {far}", -1),
                                             ("ssim", "rgb", "RGB SSIM", 1), ("ssim", "height", "height SSIM", 1)):
            iv = paired_difference(*rec.pair(bayes, e2, record, group))
            add(f"{bayes} - {e2}, {label}", iv, (iv.high < 0) if better < 0 else (iv.low > 0), n_seeds,
                want="< 0" if better < 0 else "> 0")
    for bayes in bayes_like:
        per_seed = {seed: data for (label, seed), data in ablations.items() if label == bayes}
        if per_seed:
            out += _psi_verdicts(bayes, per_seed, far, common)
    return out


def _psi_verdicts(label: str, ablations: dict[int, dict], far: str, common: dict) -> list[dict]:
    """Zeroing psi raises the far-bin MAE of the Bayes variant ``label`` by at least 5 % (ratio
    interval above 1.05 for RGB or height), pooled over seeds and worlds."""
    from dbff.evaluation.stats import paired_ratio

    out = []
    name = label
    for record, label in (("rgb_mae", "RGB"), ("height_mae", "height")):
        a, b, c = [], [], None
        for data in ablations.values():
            per = data["per_sample"]["label"]
            a.append(np.asarray(per["psi=0"][record][far], float)[:, 0])
            b.append(np.asarray(per["intact"][record][far], float)[:, 0])
            c = np.asarray(per["intact"][record][far], float)[:, 1]
        iv = paired_ratio(np.stack(a), np.stack(b), c, paired_seeds=True)
        out.append({"bar": f"{name} with psi=0 / intact, {label} MAE {far}", "holds": bool(iv.low >= 1.05),
                    "value": round(iv.value, 6), "ci": [round(iv.low, 6), round(iv.high, 6)], "n_seeds": len(a),
                    "want": ">= 1.05", **common})
    return out


def ablation_rows(ablations: dict[tuple[str, int], dict], far: str) -> list[str]:
    """Markdown rows: per variant and ablation, ablated / intact MAE against the label (overall,
    the far bin, input-observed cells) with 95 % intervals pooled over seeds and samples."""
    from dbff.evaluation.stats import paired_ratio

    rows = []
    for label in dict.fromkeys(k[0] for k in ablations):
        per_seed = [ablations[k]["per_sample"]["label"] for k in sorted(ablations) if k[0] == label]
        for name in per_seed[0]:
            if name == "intact":
                continue
            cells = []
            for record in ("rgb_mae", "height_mae"):
                for group in ("all", far, "input_observed"):
                    a = np.stack([np.asarray(p[name][record][group], float)[:, 0] for p in per_seed])
                    b = np.stack([np.asarray(p["intact"][record][group], float)[:, 0] for p in per_seed])
                    c = np.asarray(per_seed[0]["intact"][record][group], float)[:, 1]
                    if c.sum() == 0:
                        cells.append("-")
                        continue
                    iv = paired_ratio(a, b, c, paired_seeds=True)
                    cells.append(f"{iv.value:.3f} [{iv.low:.3f}, {iv.high:.3f}]")
            rows.append(f"| {label} | {name} | {len(per_seed)} | " + " | ".join(cells) + " |")
    return rows


def _provenance(command: str, precision: str) -> dict[str, Any]:
    m = machine_fields(precision=precision)
    return {"cpu": m["cpu"], "precision": m["precision"], "command": command, "commit": git_commit()}


def write_report(work: Path, scale: Scale, per_world: dict[str, dict], checks: list[dict], curves: dict, wall_s: float,
                 ablations: dict[tuple[str, int], dict] | None = None) -> Path:
    """``quality.md``: the setup, the verdicts with intervals, mean Table I over worlds, the validation curves."""
    from dbff.config import atomic_write_text

    lines = [f"# Quality benchmark, scale {scale.preset or 'smoke'} ({wall_s / 60:.1f} min in this invocation)", "",
             f"Setup: {json.dumps(dataclasses.asdict(scale))}", "",
             "## Verdicts (95 % paired bootstrap over held-out samples pooled over worlds, and over training seeds)", "",
             "| bar | holds | value | 95 % interval | want | seeds | samples | worlds |", "|---|---|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c['bar']} | {'yes' if c['holds'] else 'NO'} | {c['value']:+.4f} | [{c['ci'][0]:+.4f}, {c['ci'][1]:+.4f}] | "
                     f"{c['want']} | {c['n_seeds']} | {c['n_samples']} | {c['n_worlds']} |")
    if ablations:
        rec = gather(per_world)
        bins = [g for g in rec.counts["rgb_mae"] if g.endswith("m") and "-" in g and rec.counts["rgb_mae"][g].sum() > 0]
        far = sorted(bins, key=lambda g: float(g.split("-")[0]))[-1]
        lines += ["", "## Ablations: ablated / intact MAE against the label (95 % paired bootstrap over samples and seeds)", "",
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
    path = work / "quality.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("science", "paper"), default="science")
    p.add_argument("--work", type=Path, default=None, help="working folder (resumable; default bench_out/quality_<scale>)")
    p.add_argument("--workers", type=int, default=2, help="processes for simulation and generation")
    p.add_argument("--stage", choices=("data", "train", "evaluate", "all"), default="all", help="stop after this stage")
    p.add_argument("--results", type=Path, default=None, help="also write the verdicts (JSON lines) to this file")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="train and score only these training seeds (default: the scale's); a partial run, reported as such")
    p.add_argument("--variants", nargs="+", default=None, metavar="LABEL", choices=[v.label for v in VARIANTS],
                   help="train and score only these variants (default: all of them)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    name = "smoke" if args.smoke else args.scale
    scale = SCALES[name]
    if args.seeds is not None:
        scale = dataclasses.replace(scale, seeds=tuple(args.seeds))
    if args.variants is not None:
        scale = dataclasses.replace(scale, variants=tuple(v for v in scale.variants if v.label in args.variants))
    work = args.work or Path("bench_out") / f"quality_{name}"
    work.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/quality.py " + " ".join(sys.argv[1:])
    t0 = time.perf_counter()
    emit(BENCH, "setup", "load_average", round(load_average(), 2), "", "start", 1, scale=dataclasses.asdict(scale))
    train_stores, test_stores = stage_data(scale, work, args.workers)
    if args.stage == "data":
        return
    ckpts = stage_train(scale, work, train_stores)
    if args.stage == "train":
        return
    per_world = stage_evaluate(scale, work, ckpts, test_stores)
    ablations = stage_ablate(scale, work, ckpts, test_stores)
    if args.stage == "evaluate":
        return
    checks = verdicts(per_world, ablations, scale, command)
    from dbff.config import atomic_write_text

    atomic_write_text(work / "verdicts.jsonl", "".join(json.dumps(c) + "\n" for c in checks))
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.results, "".join(json.dumps(c) + "\n" for c in checks))
    for c in checks:
        emit(BENCH, "bar", c["bar"], c["holds"], "", "paired bootstrap over held-out samples and training seeds",
             c["n_samples"], estimate=c["value"], ci=c["ci"], want=c["want"], n_seeds=c["n_seeds"], n_worlds=c["n_worlds"])
    wall = time.perf_counter() - t0
    report = write_report(work, scale, per_world, checks, val_curves(work), wall, ablations)
    emit(BENCH, "total", "wall", round(wall, 1), "s", "this invocation (stages already done are skipped)", 1,
         load_average=round(load_average(), 2), report=str(report))


if __name__ == "__main__":
    main()
