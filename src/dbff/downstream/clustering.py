"""Stage-wise feature clustering (the paper's Fig. of k-means clusters per encoder stage), in numbers.

``dbff cluster CKPT --data STORE --out DIR``: for a few samples of a store, three *rows* of maps go
through the trained generator's encoder (:meth:`dbff.models.BevModel.encode`, five stages, stage
``s`` at ``1 / 2**(s-1)`` of the map's resolution):

* ``input``: the sparse, noisy input map;
* ``label``: the future-fusion label map (with its own holes), through the same input convention;
* ``reconstruction``: the model's dense prediction from the input, fed back through the encoder
  (observation masks all 1).

Per stage one k-means (k = 10 by default) is fitted on the *union* of the three rows, so a cluster
id means the same thing in every row, and every cell of every row is assigned to its nearest
centre; cluster maps are upsampled to the grid (each feature cell covers ``2**(s-1)`` grid cells
a side, nearest-neighbour, cropped to the grid). Two of the paper's qualitative claims become
numbers:

* *noisy clusters*: per stage, the share of input-row cells (grid cells) that fall in clusters
  holding under 5 % of the label-row cells (clusters the input needs and the label hardly uses),
  next to the same share for the reconstruction row;
* *terrain agreement* (simulated stores, which carry the true class of every cell): the adjusted
  Rand index (ARI) between stage-1 clusters and the true terrain classes, next to the same for
  k-means on the raw input channels (the six model-input channels) and on randomly initialised
  encoders of the same architecture (``random_seeds`` of them, seeds ``seed, seed + 1, ...``; their
  mean is the ``random-init`` row, each seed's value is kept). Scored cells, the same for every
  method: per row, the cells of known class (inside the simulated corridor) that the row's map
  *observed* in both RGB and height (the input's observed cells for the input row, the label's for
  the label row, every known cell for the dense reconstruction). Where a map has no observation
  the raw channels are a constant hole value and say nothing about the class, while the encoders
  see a hole-filled input (``fill_prior``), so scoring the holes would compare the fill, not the
  features. The ARI over *every* known cell is reported beside it (``ari_stage1_known``).

How the k-means is fitted: scikit-learn's ``KMeans`` (Lloyd, ``n_init`` restarts, seeded) on a
random subsample of cells, the same number from each row (``fit_cells`` per row per stage, split
evenly over the samples), so the label and reconstruction rows weigh as much as the input. Every
channel is standardised (zero mean, unit variance over that subsample) first: encoder channels
differ in scale by orders of magnitude (Bayes-UNet/e2 concatenates two encoders; raw channels mix
colours, heights and 0/1 masks), and unscaled Euclidean k-means would cluster on the loudest few.
The assignment of all cells runs in torch, in chunks, on the features' device.

Maps can be cut to a central lateral band of ``rows`` rows (every forward column, as the
Bayes-UNet/e2's proximal split needs) to bound the cost on full 1500 x 1500 maps; features are
always computed on that same window (the encoders' GroupNorm makes them depend on the window).

Writes ``clusters.png`` (one row per kind, a map column and one column per stage),
``clusters.json``, ``clusters.md`` and ``config.yaml`` into the output folder.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbff.config import to_dict
from dbff.downstream.kmeans import (
    KMeansModel,
    adjusted_rand_index,
    cells_of,
    cluster_fractions,
    fit_kmeans,
    noisy_share,
    observed_cells,
    upsample_labels,
)
from dbff.downstream.sections import ClusterConfig
from dbff.errors import InputError

log = logging.getLogger(__name__)

ROWS: tuple[str, ...] = ("input", "label", "reconstruction")
"""The three kinds of map whose features are clustered, in the figure's order."""
RANDOM = "random-init"
"""Name of the randomly initialised encoders' row (each seed's method is ``random-init/<seed>``)."""


# ------------------------------------------------------------------------------------ pipeline


@dataclass
class Sample:
    """One store sample in model units: ``x`` per row (1, 6, H, W) and the truth classes (H, W)
    (None without truth); ``slot`` is its index in the store."""

    slot: int
    x: dict[str, torch.Tensor]
    cls: torch.Tensor | None = None


FeatureFn = Callable[[torch.Tensor], list[torch.Tensor]]
"""Model input (1, 6, H, W) -> per-stage feature maps (1, C, h, w)."""


@dataclass
class FeatureSource:
    """Something whose features are clustered: the trained encoder, a random one, raw channels."""

    name: str
    features: FeatureFn
    stages: int


@dataclass
class StageResult:
    """Numbers of one encoder stage of the trained model."""

    stage: int
    channels: int
    factor: int
    """Grid cells per feature cell, a side (``2**(stage-1)``)."""
    noisy_share_input: float
    noisy_share_reconstruction: float
    noisy_clusters: list[int]
    fractions: dict[str, list[float]]
    """Per row, the fraction of its grid cells in each cluster."""
    ari: dict[str, float] | None = None
    """Per row, ARI with the true classes on the row's observed cells of known class (simulated stores)."""
    fit_s: float = 0.0
    assign_s: float = 0.0


@dataclass
class ClusterResult:
    """What :func:`cluster_samples` measured; ``labels[method][row][i][s]`` is sample ``i``'s
    cluster map at stage ``s + 1`` (feature resolution, int64 on the CPU)."""

    model: str
    k: int
    slots: list[int]
    stages: list[StageResult]
    ari_stage1: dict[str, dict[str, float]] = field(default_factory=dict)
    """Method (``trained``, ``random-init`` (mean over seeds), ``raw-channels``) -> row -> stage-1
    ARI with the true classes on the row's observed cells of known class (see the module doc)."""
    ari_stage1_known: dict[str, dict[str, float]] = field(default_factory=dict)
    """The same on every cell of known class (holes included)."""
    ari_random_seeds: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    """``observed`` / ``known`` -> per random encoder (seeds ``seed, seed + 1, ...``) row -> ARI
    (mean over the k-means seeds)."""
    ari_kmeans_seeds: dict[str, dict[str, list[dict[str, float]]]] = field(default_factory=dict)
    """``observed`` / ``known`` -> method (each random encoder apart) -> per k-means seed row -> ARI."""
    ari_cells: dict[str, dict[str, int]] = field(default_factory=dict)
    """``observed`` / ``known`` / ``common`` -> row -> number of grid cells scored."""
    ari_stage1_common: dict[str, dict[str, float]] = field(default_factory=dict)
    """Method -> row -> stage-1 ARI on the common cells (known class, observed by input and label)."""
    ari_common_per_sample: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    """Method -> row -> stage-1 ARI of each sample on its common cells (the spread over samples)."""
    ari_common_vs: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    """Row -> baseline -> the trained encoder's mean per-sample ARI minus the baseline's, with a 95 %
    bootstrap interval over samples and both standard deviations."""
    labels: dict[str, dict[str, list[list[torch.Tensor]]]] = field(default_factory=dict, repr=False)
    grid_shape: tuple[int, int] = (0, 0)
    seconds: float = 0.0
    paths: list[Path] = field(default_factory=list)

    def upsampled(self, method: str, row: str, i: int, stage: int) -> torch.Tensor:
        """Sample ``i``'s cluster map of ``stage`` (1-based) at grid resolution (H, W)."""
        return upsample_labels(self.labels[method][row][i][stage - 1], 2 ** (stage - 1), self.grid_shape)

    def to_json(self) -> dict[str, Any]:
        """Plain data for ``clusters.json`` (the label maps are left out)."""
        return {
            "model": self.model, "k": self.k, "samples": self.slots, "grid_shape": list(self.grid_shape),
            "stages": [to_dict(s) for s in self.stages], "ari_stage1": self.ari_stage1,
            "ari_stage1_known": self.ari_stage1_known, "ari_random_seeds": self.ari_random_seeds,
            "ari_kmeans_seeds": self.ari_kmeans_seeds, "ari_cells": self.ari_cells,
            "ari_stage1_common": self.ari_stage1_common, "ari_common_per_sample": self.ari_common_per_sample,
            "ari_common_vs": self.ari_common_vs,
            "seconds": round(self.seconds, 2),
        }


@torch.no_grad()
def reconstruction_input(model: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The model's prediction of ``x`` (B, 6, H, W) as a dense model input (masks all 1), so it
    goes back through the encoder exactly like a fully observed map would."""
    from dbff.dataset.tensors import model_input, to_height_m, to_rgb
    from dbff.layers import BevLayers

    y = model(x).float()
    ones = torch.ones(y.shape[0], *y.shape[-2:], dtype=torch.bool, device=y.device)
    return model_input(BevLayers(rgb=to_rgb(y), height_m=to_height_m(y), mask_stereo=ones, mask_lidar=ones))


def _fit_subsample(feat: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` random cells (without replacement; all when fewer) of ``feat`` (C, h, w) -> (n, C) CPU."""
    cells = cells_of(feat)
    if cells.shape[0] > n:
        idx = torch.randperm(cells.shape[0], generator=gen)[:n].to(cells.device)
        cells = cells[idx]
    return cells.float().cpu()


@torch.no_grad()
def cluster_samples(
    model: torch.nn.Module,
    samples: Sequence[Sample],
    cfg: ClusterConfig,
    baselines: Sequence[FeatureSource] = (),
    progress: bool = False,
) -> ClusterResult:
    """Fit and assign the per-stage k-means of ``model``'s encoder (and stage 1 of each baseline)
    over ``samples``; see the module doc. ``samples`` is iterated twice (fit, then assign), so a
    lazy sequence (``__len__`` and ``__iter__`` reading from disk) keeps one map in memory at a time."""
    t_start = time.perf_counter()
    if len(samples) == 0:
        raise InputError("cluster: no samples to cluster")
    # fp32 features even under bf16 autocast (k-means runs on them in fp32).
    methods = [FeatureSource("trained", lambda x: [f.float() for f in model.encode(x)], len(model.stage_channels)), *baselines]
    rows = _Rows(model)
    fitted = _fit_pass(samples, methods, rows, cfg, progress)
    k_models, stage1_more, fit_s = _fit_kmeans_models(fitted, methods, cfg)
    assigned = _assign_pass(samples, methods, rows, fitted, k_models, stage1_more, len(model.stage_channels), progress)
    result = ClusterResult(model=getattr(model, "name", "model"), k=cfg.k, slots=fitted.slots, stages=[],
                           labels=assigned.labels, grid_shape=fitted.grid_shape)
    scored, cls = _scored_cells(assigned, result)
    result.stages = _stage_results(result, model.stage_channels, len(samples), cfg, fit_s, assigned.assign_s, scored, cls)
    if scored is not None:
        _ari_tables(result, methods, assigned.more, stage1_more, len(samples), scored, cls)
    result.seconds = time.perf_counter() - t_start
    return result


class _Rows:
    """The rows of one sample (its input and label, and the model's reconstruction of its input),
    the reconstruction computed once per sample and kept on the CPU for the second pass."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model, self.recon = model, []

    def __call__(self, s: Sample, i: int) -> dict[str, torch.Tensor]:
        if i == len(self.recon):
            self.recon.append(reconstruction_input(self.model, s.x["input"]).cpu())
        return {**s.x, "reconstruction": self.recon[i].to(s.x["input"].device)}


@dataclass
class _Fitted:
    """Pass 1: a seeded subsample of every row's features per method and stage."""

    fit: dict[str, list[list[torch.Tensor]]]
    """Method -> stage -> the (n, C) subsamples of every sample and row."""
    slots: list[int]
    grid_shape: tuple[int, int]
    with_truth: bool
    cache: dict[tuple[int, str, str], list[torch.Tensor]]
    """(sample, row, method) -> features kept for pass 2 while they fit in ``cfg.cache_mb``."""


def _fit_pass(samples: Sequence[Sample], methods: list[FeatureSource], rows: _Rows, cfg: ClusterConfig,
              progress: bool) -> _Fitted:
    from rich.progress import track

    per_sample = max(cfg.fit_cells // len(samples), 1)
    out = _Fitted({m.name: [[] for _ in range(m.stages)] for m in methods}, [], (0, 0), True, {})
    gen = torch.Generator().manual_seed(cfg.seed)
    cached_bytes = 0
    for i, s in enumerate(track(samples, total=len(samples), description="cluster: features", disable=not progress)):
        out.slots.append(s.slot)
        out.with_truth = out.with_truth and s.cls is not None
        out.grid_shape = tuple(s.x["input"].shape[-2:])
        for row, x in rows(s, i).items():
            for m in methods:
                feats = m.features(x)[: m.stages]
                for st, f in enumerate(feats):
                    out.fit[m.name][st].append(_fit_subsample(f[0], per_sample, gen))
                size = sum(f.numel() * f.element_size() for f in feats)
                if cached_bytes + size <= cfg.cache_mb * 2**20:
                    out.cache[(i, row, m.name)] = feats
                    cached_bytes += size
    return out


def _fit_kmeans_models(fitted: _Fitted, methods: list[FeatureSource], cfg: ClusterConfig,
                       ) -> tuple[dict[str, list[KMeansModel]], dict[str, list[KMeansModel]], list[float]]:
    """Per method, one k-means per stage; more k-means seeds of stage 1 for the ARI (samples with
    truth only); the fitting time of each stage of the trained encoder."""
    def fit(name: str, stage: int, seed: int) -> KMeansModel:
        return fit_kmeans(torch.cat(fitted.fit[name][stage]), cfg.k, seed=seed, n_init=cfg.n_init, threads=cfg.fit_threads)

    k_models: dict[str, list[KMeansModel]] = {}
    fit_s: list[float] = []
    for m in methods:
        k_models[m.name] = []
        for st in range(m.stages):
            t0 = time.perf_counter()
            k_models[m.name].append(fit(m.name, st, cfg.seed))
            if m.name == "trained":
                fit_s.append(time.perf_counter() - t0)
    n_more = cfg.kmeans_seeds if fitted.with_truth else 1
    stage1_more = {m.name: [fit(m.name, 0, cfg.seed + j) for j in range(1, n_more)] for m in methods}
    return k_models, stage1_more, fit_s


@dataclass
class _Assigned:
    """Pass 2: every cell of every row to its nearest centre."""

    labels: dict[str, dict[str, list[list[torch.Tensor]]]]
    """Method -> row -> sample -> stage -> cluster map."""
    more: dict[str, dict[str, list[list[torch.Tensor]]]]
    """Method -> row -> sample -> the stage-1 cluster maps of the extra k-means seeds."""
    truth: list[torch.Tensor | None]
    seen: dict[str, list[torch.Tensor]]
    """Row -> sample -> its observed cells (flattened)."""
    assign_s: list[float]


def _assign_pass(samples: Sequence[Sample], methods: list[FeatureSource], rows: _Rows, fitted: _Fitted,
                 k_models: dict[str, list[KMeansModel]], stage1_more: dict[str, list[KMeansModel]], n_stages: int,
                 progress: bool) -> _Assigned:
    from rich.progress import track

    out = _Assigned({m.name: {r: [] for r in ROWS} for m in methods}, {m.name: {r: [] for r in ROWS} for m in methods},
                    [], {r: [] for r in ROWS}, [0.0] * n_stages)
    for i, s in enumerate(track(samples, total=len(samples), description="cluster: assign", disable=not progress)):
        out.truth.append(None if s.cls is None else s.cls.cpu())
        for row, x in rows(s, i).items():
            out.seen[row].append(observed_cells(x).reshape(-1).cpu())
            for m in methods:
                maps = []
                feats = fitted.cache.pop((i, row, m.name), None)
                for st, f in enumerate(feats if feats is not None else m.features(x)[: m.stages]):
                    t0 = time.perf_counter()
                    maps.append(k_models[m.name][st].assign_map(f[0]).cpu())
                    if m.name == "trained":
                        out.assign_s[st] += time.perf_counter() - t0
                    if st == 0:
                        out.more[m.name][row].append([km.assign_map(f[0]).cpu() for km in stage1_more[m.name]])
                out.labels[m.name][row].append(maps)
    return out


def _scored_cells(assigned: _Assigned, result: ClusterResult,
                  ) -> tuple[dict[str, dict[str, torch.Tensor]] | None, torch.Tensor | None]:
    """Where the ARI is scored (``observed``: cells of known class the row observed; ``known``: all
    cells of known class; ``common``: the cells of known class both the input and the label
    observed, one set for every row and method) and the true classes, flattened over samples;
    (None, None) without truth."""
    from dbff.sources.sim.reader import OUTSIDE_CLS

    if not all(t is not None for t in assigned.truth):
        return None, None
    cls = torch.cat([t.reshape(-1) for t in assigned.truth])
    known = cls != OUTSIDE_CLS
    common = known & torch.cat(assigned.seen["input"]) & torch.cat(assigned.seen["label"])
    scored = {"observed": {r: known & torch.cat(assigned.seen[r]) for r in ROWS}, "known": {r: known for r in ROWS},
              "common": {r: common for r in ROWS}}
    result.ari_cells = {kind: {r: int(m.sum()) for r, m in masks.items()} for kind, masks in scored.items()}
    return scored, cls


def _stage_results(result: ClusterResult, stage_channels: Sequence[int], n_samples: int, cfg: ClusterConfig,
                   fit_s: list[float], assign_s: list[float], scored: dict | None, cls: torch.Tensor | None,
                   ) -> list[StageResult]:
    """Per stage of the trained encoder: noisy shares, cluster fractions per row, ARI where there is truth."""
    stages = []
    for st, ch in enumerate(stage_channels):
        stage = st + 1
        up = {r: torch.cat([result.upsampled("trained", r, i, stage).reshape(-1) for i in range(n_samples)])
              for r in ROWS}
        share_in, noisy = noisy_share(up["input"], up["label"], cfg.k, cfg.noisy_threshold)
        share_rec, _ = noisy_share(up["reconstruction"], up["label"], cfg.k, cfg.noisy_threshold)
        stages.append(StageResult(
            stage=stage, channels=int(ch), factor=2 ** st, noisy_share_input=share_in,
            noisy_share_reconstruction=share_rec, noisy_clusters=noisy,
            fractions={r: [round(float(v), 5) for v in cluster_fractions(up[r], cfg.k)] for r in ROWS},
            ari=_ari_rows(up, cls, scored["observed"]) if scored is not None else None, fit_s=fit_s[st],
            assign_s=assign_s[st],
        ))
    return stages


def _ari_tables(result: ClusterResult, methods: list[FeatureSource], more: dict, stage1_more: dict[str, list[KMeansModel]],
                n_samples: int, scored: dict[str, dict[str, torch.Tensor]], cls: torch.Tensor) -> None:
    """Stage-1 ARI of every method per k-means seed, and its mean per method (random encoders
    pooled under ``RANDOM``), on observed and on all known cells."""
    def stage1(name: str, row: str, j: int) -> torch.Tensor:
        """k-means seed ``j``'s stage-1 clusters of every sample of ``row``, flattened."""
        maps = [result.labels[name][row][i][0] if j == 0 else more[name][row][i][j - 1] for i in range(n_samples)]
        return torch.cat([upsample_labels(lab, 1, result.grid_shape).reshape(-1) for lab in maps])

    result.ari_kmeans_seeds = {kind: {m.name: [_ari_rows({r: stage1(m.name, r, j) for r in ROWS}, cls, masks)
                                               for j in range(1 + len(stage1_more[m.name]))] for m in methods}
                               for kind, masks in scored.items()}
    tables = {}
    for kind, seeds in result.ari_kmeans_seeds.items():
        table = {name: _mean_rows(per_seed) for name, per_seed in seeds.items()}
        randoms = [v for name, v in table.items() if name.startswith(RANDOM + "/")]
        if randoms:
            result.ari_random_seeds[kind] = randoms
            table = {name: v for name, v in table.items() if not name.startswith(RANDOM + "/")}
            table[RANDOM] = _mean_rows(randoms)
        tables[kind] = table
    result.ari_stage1, result.ari_stage1_known = tables["observed"], tables["known"]
    result.ari_stage1_common = tables["common"]
    _common_spread(result, methods, n_samples, scored["common"]["input"], cls)


def _common_spread(result: ClusterResult, methods: list[FeatureSource], n_samples: int, common: torch.Tensor,
                   cls: torch.Tensor) -> None:
    """Stage-1 ARI per sample on the common cells (first k-means seed; random encoders averaged per
    sample), and the trained encoder minus each baseline with a 95 % bootstrap interval over samples."""
    from dbff.evaluation.stats import paired_difference

    n = common.numel() // n_samples  # cells per sample (every sample has the grid's shape)

    def per_sample(name: str, row: str) -> np.ndarray:
        out = []
        for i in range(n_samples):
            mask, truth = common[i * n:(i + 1) * n], cls[i * n:(i + 1) * n]
            lab = upsample_labels(result.labels[name][row][i][0], 1, result.grid_shape).reshape(-1)
            out.append(adjusted_rand_index(lab[mask], truth[mask]) if int(mask.sum()) > 1 else np.nan)
        return np.asarray(out, np.float64)

    groups: dict[str, list[str]] = {}
    for m in methods:
        groups.setdefault(RANDOM if m.name.startswith(RANDOM + "/") else m.name, []).append(m.name)
    per = {g: {r: np.mean([per_sample(name, r) for name in names], axis=0) for r in ROWS} for g, names in groups.items()}
    result.ari_common_per_sample = {g: {r: [round(float(v), 4) for v in vals] for r, vals in rows.items()}
                                    for g, rows in per.items()}
    result.ari_common_vs = {}
    for r in ROWS:
        t = per["trained"][r]
        for other in (g for g in per if g != "trained"):
            b = per[other][r]
            ok = np.isfinite(t) & np.isfinite(b)
            if ok.sum() < 2:
                continue
            iv = paired_difference(t[ok][None], b[ok][None], np.ones(int(ok.sum())))
            result.ari_common_vs.setdefault(r, {})[other] = {
                "value": round(iv.value, 4), "ci": [round(iv.low, 4), round(iv.high, 4)], "n_samples": iv.n_samples,
                "mean_trained": round(float(t[ok].mean()), 4), "sd_trained": round(float(t[ok].std(ddof=1)), 4),
                "mean_other": round(float(b[ok].mean()), 4), "sd_other": round(float(b[ok].std(ddof=1)), 4)}


def _mean_rows(values: Sequence[dict[str, float]]) -> dict[str, float]:
    """Per row, the mean of ``values`` (row -> ARI dicts), rounded like the ARIs."""
    return {r: round(sum(v[r] for v in values) / len(values), 4) + 0.0 for r in values[0]}


def _ari_rows(up: dict[str, torch.Tensor], cls: torch.Tensor, masks: dict[str, torch.Tensor]) -> dict[str, float]:
    """Per row, ARI of the (flattened, concatenated) grid-resolution clusters with the true
    classes ``cls`` over that row's scored cells ``masks[row]`` (bool, same shape)."""
    return {r: round(adjusted_rand_index(v[masks[r]], cls[masks[r]]), 4) + 0.0 for r, v in up.items()}  # no "-0.0"


def baseline_methods(model, seed: int, n_random: int = 1) -> list[FeatureSource]:
    """k-means inputs to compare with: stage 1 of ``n_random`` randomly initialised encoders of the
    same architecture (``random-init/<seed>``, weights seeded ``seed, seed + 1, ...``), and the raw
    six model-input channels (``raw-channels``)."""
    from dbff.downstream.costnet import FrozenEncoder  # stage 1 alone, without the cost of stages 2-5
    from dbff.models import create_model

    param = next(model.parameters(), None)
    methods = []
    for s in range(seed, seed + n_random):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(s)
            fresh = create_model(model.name, **model.config)
        encoder = FrozenEncoder(fresh.to(param.device if param is not None else "cpu"))
        methods.append(FeatureSource(f"{RANDOM}/{s}", lambda x, e=encoder: [e(x)], 1))
    return [*methods, FeatureSource("raw-channels", lambda x: [x], 1)]
