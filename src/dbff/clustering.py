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

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbff.config import atomic_write_text, to_dict, write_config
from dbff.errors import InputError
from dbff.settings import ClusterConfig  # noqa: F401  (the cluster config section)

log = logging.getLogger(__name__)

ROWS: tuple[str, ...] = ("input", "label", "reconstruction")
"""The three kinds of map whose features are clustered, in the figure's order."""
RANDOM = "random-init"
"""Name of the randomly initialised encoders' row (each seed's method is ``random-init/<seed>``)."""
ASSIGN_CHUNK = 1 << 18
"""Cells per chunk of the nearest-centre assignment (bounds the (chunk, k) distance matrix)."""


# ------------------------------------------------------------------------------ building blocks


@dataclass
class KMeansModel:
    """Fitted centres in standardised units: ``centres`` (k, C); features are first mapped
    through ``(f - mean) / std`` (both (C,))."""

    centres: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    inertia: float = 0.0
    """Sum of squared distances of the fitting cells to their centres (standardised units)."""

    @property
    def k(self) -> int:
        return int(self.centres.shape[0])

    def assign(self, cells: torch.Tensor) -> torch.Tensor:
        """Nearest centre of every row of ``cells`` (N, C) -> (N,) int64, on ``cells``' device."""
        dev = cells.device
        c = self.centres.to(dev)
        mean, std = self.mean.to(dev), self.std.to(dev)
        c_sq = (c * c).sum(1)
        out = torch.empty(cells.shape[0], dtype=torch.int64, device=dev)
        for i in range(0, cells.shape[0], ASSIGN_CHUNK):
            z = (cells[i:i + ASSIGN_CHUNK].float() - mean) / std
            # |z - c|^2 = |z|^2 - 2 z.c + |c|^2; |z|^2 is the same for every centre.
            out[i:i + ASSIGN_CHUNK] = (c_sq - 2.0 * z @ c.T).argmin(1)
        return out

    def assign_map(self, feat: torch.Tensor) -> torch.Tensor:
        """Cluster map ``(h, w)`` int64 of one feature map ``(C, h, w)``."""
        return self.assign(cells_of(feat)).reshape(feat.shape[-2:])


def cells_of(feat: torch.Tensor) -> torch.Tensor:
    """``(C, h, w)`` feature map -> ``(h * w, C)`` cells (row-major over the map)."""
    return feat.reshape(feat.shape[0], -1).T


def observed_cells(x: torch.Tensor) -> torch.Tensor:
    """``(H, W)`` bool: cells a model input ``x`` (1, 6, H, W) observed in both RGB (stereo mask,
    channel 4) and height (LiDAR mask, channel 5)."""
    return (x[0, 4] > 0.5) & (x[0, 5] > 0.5)


def fit_kmeans(cells: np.ndarray | torch.Tensor, k: int, seed: int = 0, n_init: int = 3,
               standardise: bool = True, threads: int | None = 1) -> KMeansModel:
    """k-means (scikit-learn ``KMeans``, Lloyd) on ``cells`` (N, C), after a per-channel z-score
    over these cells when ``standardise`` (constant channels keep unit scale); ``threads``: OpenMP
    threads (None: scikit-learn's default)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    x = torch.as_tensor(cells).detach().to("cpu", torch.float64)
    if x.dim() != 2 or x.shape[0] < k:
        raise InputError(f"k-means: need at least k={k} cells of shape (N, C), got {tuple(x.shape)}")
    if standardise:
        mean, std = x.mean(0), x.std(0)
        std = torch.where(std > 1e-8, std, torch.ones_like(std))
    else:
        mean, std = torch.zeros(x.shape[1], dtype=x.dtype), torch.ones(x.shape[1], dtype=x.dtype)
    z = ((x - mean) / std).numpy()
    with threadpool_limits(limits=threads):
        km = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(z)
    return KMeansModel(centres=torch.from_numpy(km.cluster_centers_).float(), mean=mean.float(), std=std.float(),
                       inertia=float(km.inertia_))


def upsample_labels(labels: torch.Tensor, factor: int, shape: tuple[int, int]) -> torch.Tensor:
    """Cluster map ``(h, w)`` at ``1 / factor`` of the grid -> ``shape`` ``(H, W)``: each feature
    cell covers ``factor x factor`` grid cells (nearest), cropped to the grid (the encoder's
    stage ``s`` map is ``ceil(H / factor)`` cells tall, ``factor = 2**(s-1)``)."""
    H, W = shape
    h, w = labels.shape[-2:]
    if h * factor < H or w * factor < W:
        raise ValueError(f"labels {tuple(labels.shape)} x {factor} do not cover the grid {shape}")
    up = labels.repeat_interleave(factor, dim=-2).repeat_interleave(factor, dim=-1)
    return up[..., :H, :W]


def cluster_fractions(labels: torch.Tensor, k: int) -> torch.Tensor:
    """Fraction of cells in each of ``k`` clusters, ``(k,)`` float64."""
    counts = torch.bincount(labels.reshape(-1), minlength=k).double()
    return counts / counts.sum().clamp_min(1.0)


def noisy_share(input_labels: torch.Tensor, label_labels: torch.Tensor, k: int,
                threshold: float = 0.05) -> tuple[float, list[int]]:
    """``(share, noisy)``: the clusters holding under ``threshold`` of the label row's cells
    (``noisy``, sorted ids) and the fraction of the input row's cells that fall in them."""
    frac_label = cluster_fractions(label_labels, k)
    noisy = torch.nonzero(frac_label < threshold).reshape(-1)
    share = float(cluster_fractions(input_labels, k)[noisy].sum())
    return share, [int(c) for c in noisy]


def adjusted_rand_index(a: torch.Tensor, b: torch.Tensor) -> float:
    """Adjusted Rand index of two labelings of the same cells (any integer ids, any shape), from
    their contingency table (Hubert and Arabie 1985); 1.0 when both put every cell in one group."""
    a = a.reshape(-1)
    b = b.reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"labelings differ in size: {a.numel()} vs {b.numel()}")
    n = a.numel()
    if n < 2:
        return 1.0
    _, ia = torch.unique(a, return_inverse=True)
    _, ib = torch.unique(b, return_inverse=True)
    nb = int(ib.max()) + 1
    table = torch.bincount(ia * nb + ib, minlength=(int(ia.max()) + 1) * nb).double()

    def pairs(x: torch.Tensor) -> float:
        return float((x * (x - 1.0) / 2.0).sum())

    index = pairs(table)
    sum_a = pairs(table.reshape(-1, nb).sum(1))
    sum_b = pairs(table.reshape(-1, nb).sum(0))
    expected = sum_a * sum_b / (n * (n - 1) / 2.0)
    maximum = (sum_a + sum_b) / 2.0
    if maximum == expected:  # both labelings trivial (one group, or every cell alone)
        return 1.0
    return (index - expected) / (maximum - expected)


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
    """``observed`` / ``known`` -> row -> number of grid cells scored."""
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
            "seconds": round(self.seconds, 2),
        }


@torch.no_grad()
def reconstruction_input(model: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The model's prediction of ``x`` (B, 6, H, W) as a dense model input (masks all 1), so it
    goes back through the encoder exactly like a fully observed map would."""
    from dbff.data import BevLayers
    from dbff.tensors import model_input, to_height_m, to_rgb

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
    cells of known class) and the true classes, flattened over samples; (None, None) without truth."""
    from dbff.sources.sim.reader import OUTSIDE_CLS

    if not all(t is not None for t in assigned.truth):
        return None, None
    cls = torch.cat([t.reshape(-1) for t in assigned.truth])
    known = cls != OUTSIDE_CLS
    scored = {"observed": {r: known & torch.cat(assigned.seen[r]) for r in ROWS}, "known": {r: known for r in ROWS}}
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
    from dbff.costmap import FrozenEncoder  # stage 1 alone, without the cost of stages 2-5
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


# ------------------------------------------------------------------------------------ store level


def cluster_store(
    ckpt: str | Path,
    store_path: str | Path,
    out: str | Path,
    cfg: ClusterConfig | None = None,
    progress: bool = True,
) -> ClusterResult:
    """Cluster a ``dbff train`` checkpoint's encoder stages on samples of a store; writes
    ``clusters.png``, ``clusters.json``, ``clusters.md`` and ``config.yaml`` into ``out``."""
    from dbff.checkpoints import grid_mismatch, load_checkpoint
    from dbff.config import to_dict as _plain
    from dbff.data import BevPairDataset
    from dbff.hardware import resolve_precision
    from dbff.store import DatasetStore
    from dbff.tensors import model_input

    cfg = cfg or ClusterConfig()
    device = torch.device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    log.info("precision of the encoders: %s", precision.describe())
    loaded = load_checkpoint(ckpt, map_location=device)
    store = DatasetStore.open(store_path)
    mismatch = grid_mismatch(loaded.grid, _plain(store.grid)) if loaded.grid else None
    if mismatch:
        log.warning("%s: %s (clustering %s)", ckpt, mismatch, store_path)
    ds = BevPairDataset(store_path, with_truth=store.with_truth)
    if len(ds) == 0:
        raise InputError(f"{store_path}: no complete samples to cluster")
    pick = sorted(set(np.linspace(0, len(ds) - 1, min(cfg.max_samples, len(ds))).round().astype(int).tolist()))
    if cfg.index is not None:
        where = np.nonzero(ds.slots == cfg.index)[0]
        if not where.size:
            raise InputError(f"{store_path}: sample {cfg.index} is not a complete sample of the store")
        pick = [int(where[0]), *(p for p in pick if p != int(where[0]))]

    baselines = (baseline_methods(loaded.model, cfg.seed, cfg.random_seeds) if cfg.baselines and store.with_truth
                 else [])
    band = band_rows(store.grid.shape[0], cfg.rows)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision.bf16):
        result = cluster_samples(loaded.model, _StoreSamples(ds, pick, device, band), cfg, baselines=baselines,
                                 progress=progress)
        first = _cut_pair(ds[pick[0]], band)
        with torch.no_grad():
            recon = reconstruction_input(loaded.model, model_input(first.input).to(device))[0].cpu()
    result.model = loaded.name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shown = dataclasses.replace(store.grid, width_m=(band.stop - band.start) * store.grid.res_m)  # centred band
    result.paths.append(save_cluster_figure(
        result, _row_pictures(first, recon), shown, out / "clusters.png",
        title=f"{loaded.name} (step {loaded.step}) on {Path(store_path).name}, sample {result.slots[0]}: "
              f"k-means (k={cfg.k}) per encoder stage",
    ))
    data = {**result.to_json(), "checkpoint": str(ckpt), "store": str(store_path), "step": loaded.step,
            "config": {**to_dict(cfg), "precision": precision.value}, "precision": precision.describe()}
    atomic_write_text(out / "clusters.json", json.dumps(data, indent=1))
    atomic_write_text(out / "clusters.md", render_markdown(result))
    write_config({"cluster": {**to_dict(cfg), "precision": precision.value}, "checkpoint": str(ckpt),
                  "store": str(store_path)}, out / "config.yaml",
                 extra={"command": "dbff cluster", "precision": precision.describe()})
    result.paths += [out / "clusters.json", out / "clusters.md", out / "config.yaml"]
    log.info("clustered %d samples in %.1f s; wrote %s", len(result.slots), result.seconds, out)
    return result


def band_rows(H: int, rows: int | None) -> slice:
    """The lateral rows used of an ``H``-row map: all, or ``rows`` centred on the ego row."""
    if rows is None or rows >= H:
        return slice(0, H)
    r0 = (H - rows) // 2
    return slice(r0, r0 + rows)


def _cut_pair(pair, band: slice):
    """``pair`` (a :class:`dbff.data.BevPair`) with its maps cut to the lateral rows ``band``
    (every map tensor has its rows in dimension -2)."""

    def cut(layers):
        if layers is None:
            return None
        return dataclasses.replace(layers, **{f.name: getattr(layers, f.name)[..., band, :]
                                              for f in dataclasses.fields(layers)})

    return dataclasses.replace(pair, input=cut(pair.input), label=cut(pair.label), truth=cut(pair.truth))


class _StoreSamples:
    """Samples ``pick`` of a dataset cut to the rows ``band``, read afresh on every iteration (one
    map in memory at a time)."""

    def __init__(self, ds, pick: Sequence[int], device: torch.device, band: slice = slice(None)) -> None:
        self.ds, self.pick, self.device, self.band = ds, list(pick), device, band

    def __len__(self) -> int:
        return len(self.pick)

    def __iter__(self) -> Iterator[Sample]:
        from dbff.tensors import model_input

        for k in self.pick:
            pair = _cut_pair(self.ds[k], self.band)
            x = {"input": model_input(pair.input).to(self.device), "label": model_input(pair.label).to(self.device)}
            yield Sample(slot=int(self.ds.slots[k]), x=x, cls=pair.truth.cls if pair.truth is not None else None)


def _row_pictures(pair, recon_x: torch.Tensor) -> dict[str, np.ndarray]:
    """``(H, W, 3)`` RGB picture per row (holes grey) for the figure's first column."""
    from dbff.figures import rgb_image
    from dbff.tensors import to_rgb

    def pic(layers) -> np.ndarray:
        rgb_u8 = (layers.rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        return rgb_image(rgb_u8, layers.mask_stereo.numpy())

    rec = (to_rgb(recon_x[None, :4])[0] * 255).round().to(torch.uint8).numpy()
    return {"input": pic(pair.input), "label": pic(pair.label), "reconstruction": rgb_image(rec, None)}


def save_cluster_figure(result: ClusterResult, pictures: dict[str, np.ndarray], grid, path: Path,
                        title: str = "") -> Path:
    """The paper's figure for the first sample: one row per kind (input, label, reconstruction),
    the RGB map, then one column per encoder stage with its cluster map upsampled to the grid
    (one colour per cluster id, the same in every row)."""
    from dbff.figures import _extent, _plt, _save

    plt = _plt()
    n_st = len(result.stages)
    cmap = plt.get_cmap("tab10" if result.k <= 10 else "tab20", result.k)
    fig, axes = plt.subplots(len(ROWS), n_st + 1, figsize=(2.9 * (n_st + 1), 1.0 + 2.6 * len(ROWS) * max(
        grid.width_m / grid.length_m, 0.35)), squeeze=False, constrained_layout=True)
    for i, row in enumerate(ROWS):
        ax = axes[i, 0]
        ax.imshow(pictures[row], extent=_extent(grid), interpolation="nearest", aspect="auto")
        ax.set_title(f"{row} (RGB)", fontsize=9)
        ax.set_ylabel("lateral (m)", fontsize=8)
        for j, st in enumerate(result.stages):
            ax = axes[i, j + 1]
            lab = result.upsampled("trained", row, 0, st.stage).numpy()
            ax.imshow(lab, extent=_extent(grid), cmap=cmap, vmin=-0.5, vmax=result.k - 0.5, interpolation="nearest",
                      aspect="auto")
            note = ""
            if row == "input":
                note = f"\nnoisy clusters: {st.noisy_share_input:.0%} of cells"
            elif row == "reconstruction":
                note = f"\nin noisy clusters: {st.noisy_share_reconstruction:.0%}"
            ax.set_title(f"stage {st.stage} ({st.channels} ch, 1/{st.factor}){note}", fontsize=8)
        for ax in axes[i]:
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("forward (m)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def render_markdown(result: ClusterResult) -> str:
    """``clusters.md``: the noisy-cluster shares per stage and the stage-1 ARI comparison."""
    lines = [
        f"# Stage-wise clustering: {result.model}, k = {result.k}, samples {result.slots}",
        "",
        "Noisy clusters: clusters holding under 5 % of the label row's cells; the share of each row's "
        "cells in them (grid cells, clusters upsampled to the grid).",
        "",
        "| stage | channels | resolution | noisy clusters | input cells in them | reconstruction cells in them |"
        + (" ARI input | ARI label | ARI reconstruction |" if result.stages and result.stages[0].ari else ""),
        "|---:|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if result.stages and result.stages[0].ari else ""),
    ]
    for s in result.stages:
        line = (f"| {s.stage} | {s.channels} | 1/{s.factor} | {len(s.noisy_clusters)} | {s.noisy_share_input:.1%} "
                f"| {s.noisy_share_reconstruction:.1%} |")
        if s.ari:
            line += "".join(f" {s.ari[r]:.3f} |" for r in ROWS)
        lines.append(line)
    if result.ari_stage1:
        n_rand = len(result.ari_random_seeds.get("observed", []))
        n_km = len(result.ari_kmeans_seeds.get("observed", {}).get("trained", []))
        lines += [
            "",
            "Stage-1 clusters against the true terrain classes (adjusted Rand index; 0 = chance, 1 = the same "
            "partition). Scored per row: the cells of known class that the row's map observed in RGB and height "
            "(the dense reconstruction: every known cell), the same cells for every method; beside it, every cell "
            f"of known class (holes included). Every value is the mean over {n_km} k-means seeds; {RANDOM}: also "
            f"over {n_rand} randomly initialised encoders.",
            "",
            "| features clustered | " + " | ".join(f"{r} (observed)" for r in ROWS) + " | "
            + " | ".join(f"{r} (all known)" for r in ROWS) + " |",
            "|---|" + "---:|" * (2 * len(ROWS)),
            *(f"| {m} | " + " | ".join(f"{v[r]:.3f}" for r in ROWS) + " | "
              + " | ".join(f"{result.ari_stage1_known[m][r]:.3f}" for r in ROWS) + " |"
              for m, v in result.ari_stage1.items()),
        ]
        if n_km > 1:
            lines.append("| trained, per k-means seed | " + " | ".join(
                " / ".join(f"{v[r]:.3f}" for v in result.ari_kmeans_seeds[kind]["trained"]) for kind in ("observed", "known")
                for r in ROWS) + " |")
        if n_rand > 1:
            lines.append(f"| {RANDOM}, per encoder | " + " | ".join(
                " / ".join(f"{v[r]:.3f}" for v in result.ari_random_seeds[kind]) for kind in ("observed", "known")
                for r in ROWS) + " |")
        if result.ari_cells:
            lines.append("| cells scored | " + " | ".join(f"{result.ari_cells[kind][r]:,}" for kind in ("observed", "known")
                                                         for r in ROWS) + " |")
    return "\n".join(lines) + "\n"
