"""Table I: MAE, FID and SSIM of RGB and height, for two baselines and every trained model.

Rows: the input map itself (:func:`input_baseline`: holes are 0 in normalised units, i.e. mid-grey
RGB and height 0 m = ego ground level), the classical fills of ``evaluate.fills``
(:mod:`dbff.evaluation.fills`: nearest neighbour, pull-push, normalised convolution, biharmonic
inpainting) and each checkpoint. Metrics and their
mask handling are those of :mod:`dbff.evaluation.metrics`; the target is the future-fusion label and, for
stores with truth (simulated runs), also the true terrain (scored where the true height is
finite: truth is NaN outside the simulated corridor).

The core, :func:`score_methods`, takes any predictors ``x (B, 6, H, W) -> y (B, 4, H, W)`` in model
units (:mod:`dbff.dataset.tensors`); :func:`dbff.evaluation.table1.evaluate` loads checkpoints, scores them and writes
``table1.md``, ``table1.json`` and ``config.yaml``. Maps go through one at a time (batch 1,
no gradients), full maps by default; ``strip_rows`` scores lateral strips (all columns) and
``max_samples`` an evenly spread subset of each store, for speed.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from dbff.dataset.store import DatasetStore
from dbff.dataset.tensors import HEIGHT_SCALE_M, model_input, model_target
from dbff.dataset.torch_dataset import BevPair, BevPairDataset, collate_pairs, spread_evenly
from dbff.errors import InputError
from dbff.evaluation.fills import DEFAULT_FILLS, FILL_ROWS, FILLS, check_fills, nearest_fill  # noqa: F401 (nearest_fill: re-exported)
from dbff.evaluation.metrics import (
    MODALITIES,
    FidSet,
    MeanAccumulator,
    Scored,
    TileSpec,
    cut_tiles,
    image01,
    update_mae,
    update_ssim,
)
from dbff.models import DISPLAY_NAMES
from dbff.sections import EvalConfig

if TYPE_CHECKING:
    from dbff.models.inception import FidExtractor

log = logging.getLogger(__name__)

Predictor = Callable[[torch.Tensor], torch.Tensor]
"""``x (B, 6, H, W) -> y (B, 4, H, W)``, model units (:mod:`dbff.dataset.tensors`)."""

INPUT_ROW = "Baseline (input)"
FILL_ROW = FILLS["nn"].row
BASELINE_ROWS = frozenset({INPUT_ROW, *FILL_ROWS})
"""Rows that are not trained models."""


@dataclass
class Method:
    """One row of the table: a predictor and what it is."""

    name: str
    predict: Predictor
    parameters: int | None = None
    """Parameter count (None for the non-learned baselines)."""
    source: str = ""
    """Checkpoint path, or what the baseline does."""


def input_baseline(x: torch.Tensor) -> torch.Tensor:
    """The input map as the prediction: ``x[:, :4]`` (holes stay 0 in normalised units)."""
    return x[:, :4].clone()


def nn_fill(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour fill of the input's holes, per layer: RGB from the cells the stereo mask
    (channel 4) observed, height from the cells the LiDAR mask (channel 5) observed."""
    return FILLS["nn"](x)


def baselines(fills: Sequence[str] = DEFAULT_FILLS) -> list[Method]:
    """The non-learned rows: the input itself, then each classical fill of ``fills``
    (:data:`dbff.evaluation.fills.FILLS` names)."""
    check_fills(list(fills))
    return [Method(INPUT_ROW, input_baseline, None, "the input map; holes 0 in normalised units (mid-grey, 0 m)"),
            *(Method(FILLS[f].row, FILLS[f], None, FILLS[f].describe) for f in fills)]


@dataclass
class TableRows:
    """Scores of every method against one target (``label`` or ``truth``)."""

    target: str
    samples: int = 0
    tiles: dict[str, int] = field(default_factory=dict)
    """FID tiles kept per modality."""
    feature_dim: int = 0
    """Dimensions of the FID features (a FID from fewer tiles than this is marked)."""
    rows: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Method name -> ``rgb_mae``, ``rgb_fid``, ``rgb_ssim``, ``height_mae_m``, ``height_fid``,
    ``height_ssim``, ``parameters``, ``mae_splits`` {modality: {split: value}}, ``cells``."""


@dataclass
class EvalResult:
    """What :func:`score_methods` measured."""

    tables: dict[str, TableRows]
    """``label`` and, when any store had truth, ``truth``."""
    fid_extractor: str
    stores: list[str]
    samples_per_store: dict[str, int]
    methods: dict[str, str]
    """Method name -> its source (checkpoint or baseline description)."""
    window: str
    """``full maps`` or the strip size."""
    seconds: float = 0.0
    withheld: str = ""
    """How the input's measurement was withheld (empty: the whole input)."""


class _Target:
    """Running sums of one target (label or truth) for every method."""

    def __init__(self, name: str, methods: Sequence[Method], extractor: torch.nn.Module | None, cfg: EvalConfig,
                 device: torch.device) -> None:
        self.name = name
        self.cfg = cfg
        self.mae: dict[str, dict[str, MeanAccumulator]] = {m.name: {} for m in methods}
        self.ssim: dict[str, MeanAccumulator] = {m.name: MeanAccumulator() for m in methods}
        self.fid = ({mod: FidSet(extractor, [m.name for m in methods]).to(device) for mod in MODALITIES}
                    if extractor is not None else None)
        self.spec = TileSpec(cfg.fid_tile, cfg.fid_min_observed)
        self.tiles: dict[str, list] = {}
        self.samples = 0

    def begin(self, target: torch.Tensor, scored: Scored) -> None:
        """A new map: pick its FID tiles and feed the real ones."""
        self.target, self.scored = target, scored
        self.samples += 1
        if self.fid is None:
            return
        for mod in MODALITIES:
            tiles = self.spec.select(scored.target(mod))
            self.tiles[mod] = spread_evenly(tiles, self.cfg.fid_max_tiles_per_map)
            self.fid[mod].update_real(cut_tiles(image01(target, mod), scored.target(mod), self.tiles[mod]))

    def add(self, name: str, pred: torch.Tensor) -> None:
        update_mae(self.mae[name], pred, self.target, self.scored, self.cfg.bins)
        if self.cfg.ssim:
            update_ssim(self.ssim[name], pred, self.target, self.scored)
        if self.fid is not None:
            for mod in MODALITIES:
                self.fid[mod].update_fake(name, cut_tiles(image01(pred, mod), self.scored.target(mod), self.tiles[mod]))

    def result(self, methods: Sequence[Method]) -> TableRows:
        fids = {mod: self.fid[mod].compute() for mod in MODALITIES} if self.fid is not None else None
        kids = {mod: self.fid[mod].compute_kid() for mod in MODALITIES} if self.fid is not None else None
        table = TableRows(self.name, self.samples, {mod: self.fid[mod].n_real for mod in MODALITIES} if self.fid else {},
                          max(f.feature_dim for f in self.fid.values()) if self.fid else 0)
        for m in methods:
            mae = {mod: self.mae[m.name][mod].means() if mod in self.mae[m.name] else {} for mod in MODALITIES}
            ssim = self.ssim[m.name].means()
            table.rows[m.name] = {
                "parameters": m.parameters,
                "rgb_mae": mae["rgb"].get("all", math.nan),
                "rgb_fid": fids["rgb"][m.name] if fids else math.nan,
                "rgb_kid": kids["rgb"][m.name] if kids else math.nan,
                "rgb_ssim": ssim.get("rgb", math.nan),
                "height_mae_m": mae["height"].get("all", math.nan),
                "height_fid": fids["height"][m.name] if fids else math.nan,
                "height_kid": kids["height"][m.name] if kids else math.nan,
                "height_ssim": ssim.get("height", math.nan),
                "mae_splits": {mod: {k: v for k, v in mae[mod].items() if k != "all"} for mod in MODALITIES},
                "cells": {mod: self.mae[m.name][mod].counts.get("all", 0) if mod in self.mae[m.name] else 0
                          for mod in MODALITIES},
                # (sum, cells) of every sample, in order: paired intervals over samples.
                "per_sample": {**{f"{mod}_mae": {k: [list(v) for v in per] for k, per in self.mae[m.name][mod].per_add.items()}
                                  for mod in MODALITIES if mod in self.mae[m.name]},
                               "ssim": {k: [list(v) for v in per] for k, per in self.ssim[m.name].per_add.items()}},
            }
        return table


def sample_indices(n: int, max_samples: int | None) -> list[int]:
    """Dataset positions used: all, or ``max_samples`` evenly spread over ``n`` (first and last included)."""
    return spread_evenly(range(n), max_samples)


def truth_target(pair: BevPair) -> tuple[torch.Tensor, torch.Tensor]:
    """True terrain in model units ``(B, 4, H, W)`` and where it is known ``(B, H, W)`` (finite height)."""
    t = pair.truth
    rgb, h = t.rgb.float(), t.height_m.float()
    if rgb.dim() == 3:
        rgb, h = rgb.unsqueeze(0), h.unsqueeze(0)
    known = torch.isfinite(h)
    y = torch.cat([rgb * 2.0 - 1.0, (torch.nan_to_num(h, nan=0.0) / HEIGHT_SCALE_M).unsqueeze(1)], dim=1)
    return y * known.unsqueeze(1), known


def score_methods(methods: Sequence[Method], stores: Sequence[str | Path], cfg: EvalConfig | None = None,
                  progress: bool = True, extractor: FidExtractor | None = None) -> EvalResult:
    """Score every method on every store's samples (pooled); see the module doc.

    ``extractor`` replaces the FID network that ``cfg.fid_weights`` would select (any module with
    ``num_features`` mapping (N, 3, s, s) tiles in [0, 1] to features, and its name)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cfg = cfg or EvalConfig()
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"evaluate: two methods share a row name: {names}")
    if not stores:
        raise InputError("evaluate: no store given (--data)")
    device = torch.device(cfg.device)
    net, extractor_name = None, "none (FID not computed)"
    if cfg.fid:
        if extractor is None:
            from dbff.models.inception import fid_extractor

            extractor = fid_extractor(cfg.fid_weights, seed=cfg.seed, resize_to=cfg.fid_resize)
        net, extractor_name = extractor.net.to(device), extractor.name
    datasets = [_eval_dataset(s, cfg) for s in stores]
    targets = {"label": _Target("label", methods, net, cfg, device)}
    if any(ds.with_truth for ds in datasets):
        targets["truth"] = _Target("truth", methods, net, cfg, device)
    t0 = time.perf_counter()
    columns = (TextColumn("[bold]evaluate"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar, torch.inference_mode():
        task = bar.add_task("evaluate", total=sum(len(ds.indices) for ds in datasets))
        for d, ds in enumerate(datasets):
            for i in ds.indices:
                withheld = None
                if cfg.distal_keep < 1.0 or cfg.cut_m is not None:  # the same cells for every method
                    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + d * 100_003 + int(i))
                    withheld = (ds.proximal_m, cfg.distal_keep, cfg.cut_m, gen)
                _score_pair(collate_pairs([ds.dataset[i]]), ds.distance_m, methods, targets, device, withheld)
                bar.advance(task)
    window = f"lateral strips of {cfg.strip_rows} rows (all columns)" if cfg.strip_rows else "full maps"
    parts = ([f"each observed cell beyond the proximal split kept with probability {cfg.distal_keep:g}"]
             if cfg.distal_keep < 1.0 else []) + ([f"no cell beyond {cfg.cut_m:g} m"] if cfg.cut_m is not None else [])
    return EvalResult(
        withheld="; ".join(parts),
        tables={k: t.result(methods) for k, t in targets.items()},
        fid_extractor=extractor_name,
        stores=[ds.path for ds in datasets],
        samples_per_store={ds.path: len(ds.indices) for ds in datasets},
        methods={m.name: m.source for m in methods},
        window=window,
        seconds=time.perf_counter() - t0,
    )


@dataclass
class _EvalDataset:
    """One store as scored: its samples, which of them, and the forward distance of every column."""

    path: str
    dataset: BevPairDataset
    indices: list[int]
    distance_m: torch.Tensor
    with_truth: bool
    proximal_m: float = 0.0


def _eval_dataset(store_path: str | Path, cfg: EvalConfig) -> _EvalDataset:
    """Open ``store_path`` for scoring (strips if ``cfg.strip_rows``; truth where asked and stored),
    checked before any sample is scored."""
    store = DatasetStore.open(store_path)
    store.warn_if_unfinished("evaluation")
    with_truth = cfg.truth and store.with_truth
    crop = ("strip", cfg.strip_rows) if cfg.strip_rows else None
    if crop is not None and cfg.strip_rows > store.grid.n_rows:
        raise InputError(f"evaluate.strip_rows={cfg.strip_rows}: more than the {store.grid.n_rows} rows of {store_path}")
    ds = BevPairDataset(store_path, crop=crop, with_truth=with_truth, seed=cfg.seed)
    if len(ds) == 0:
        raise InputError(f"{store_path}: no complete samples to evaluate")
    return _EvalDataset(str(store_path), ds, sample_indices(len(ds), cfg.max_samples),
                        torch.from_numpy(store.grid.col_distance_m()), with_truth, store.grid.proximal_m)


def _score_pair(pair: Any, distance_m: torch.Tensor, methods: Sequence[Method], targets: dict[str, _Target],
                device: torch.device, withheld: tuple | None = None) -> None:
    """Every method's prediction of one (batched) pair against the label, and the truth where there
    is one; ``withheld``: ``(from_m, keep, cut_m, generator)`` of :func:`dbff.dataset.withhold.withhold`."""
    x = model_input(pair.input).to(device)
    y, mask = model_target(pair.label)
    col0 = int(pair.meta.col0[0])
    dist = distance_m[col0:col0 + x.shape[-1]].to(device)
    if withheld is not None:
        from dbff.dataset.withhold import withhold

        from_m, keep, cut_m, gen = withheld
        x = withhold(x, dist, from_m, keep, cut_m, gen)
    inp_rgb, inp_h = x[:, 4] > 0.5, x[:, 5] > 0.5
    targets["label"].begin(y.to(device), Scored(mask[:, 0].bool().to(device), mask[:, 3].bool().to(device),
                                                inp_rgb, inp_h, dist))
    with_truth = pair.truth is not None
    if with_truth:
        ty, known = truth_target(pair)
        known = known.to(device)
        targets["truth"].begin(ty.to(device), Scored(known, known, inp_rgb, inp_h, dist))
    for m in methods:
        pred = m.predict(x).float()
        if pred.shape != y.shape:
            raise InputError(f"evaluate: {m.name} returned {tuple(pred.shape)} for input {tuple(x.shape)}, "
                             f"expected {tuple(y.shape)}")
        targets["label"].add(m.name, pred)
        if with_truth:
            targets["truth"].add(m.name, pred)


def checkpoint_methods(ckpts: Sequence[str | Path], device: str = "cpu", grids: Sequence[dict] = (),
                       precision: str = "auto") -> list[Method]:
    """One row per checkpoint (``dbff train`` output), named as the paper names the model; a grid
    different from the stores' is worth a warning (the model still runs on any grid). The models
    run in ``precision`` (resolved for ``device``; outputs are fp32 either way)."""
    from dbff.hardware import resolve_precision
    from dbff.inference.checkpoints import grid_mismatch, load_checkpoint

    bf16 = resolve_precision(precision, device).bf16
    methods: list[Method] = []
    for ck in ckpts:
        loaded = load_checkpoint(ck, map_location=device)
        name = DISPLAY_NAMES.get(loaded.name, loaded.name)
        if any(m.name == name for m in methods):
            # Checkpoints are usually RUN/last.ckpt: the run folder tells them apart.
            name = f"{name} ({Path(ck).parent.name if Path(ck).stem == 'last' else Path(ck).stem})"
        for g in grids:
            mismatch = grid_mismatch(loaded.grid, g) if loaded.grid else None
            if mismatch:
                log.warning("%s: %s (evaluated on %s)", ck, mismatch, g)
        predict = _Autocast(loaded.model, device) if bf16 else loaded.model
        methods.append(Method(name, predict, loaded.parameter_count, f"{ck} (step {loaded.step})"))
    return methods


class _Autocast:
    """A model run under bf16 autocast, returning fp32."""

    def __init__(self, model: torch.nn.Module, device: str) -> None:
        self.model, self.device_type = model, torch.device(device).type

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=self.device_type, dtype=torch.bfloat16):
            return self.model(x).float()


