"""The config sections of the downstream stages (``costmap:``, ``cluster:``), typed and checked on
construction (torch-free)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dbff.errors import InputError
from dbff.sections import Precision

# ------------------------------------------------------------------------------------------- costmap


@dataclass
class CostmapConfig:
    """Training of the cost MLP."""

    hidden: int = 64
    """Width of the two hidden layers."""
    steps: int = 1500
    """Most Adam steps (training stops earlier when the selection slice stops improving)."""
    batch_cells: int = 4096
    lr: float = 1e-3
    weight_decay: float = 1e-4
    """Decoupled weight decay (AdamW): a little, against fitting each training ground cell."""
    loss: Literal["l1", "mse"] = "l1"
    """L1, as Table II scores MAE (the map-free baselines then use medians); ``mse``: HDIF's (means)."""
    select_fraction: float = 0.25
    """Share of the training data kept out of fitting to select the training step (early
    stopping): of the training runs (two or more), else of the run's longest stretch of
    training drive time (see :mod:`dbff.downstream.costmap`); 0: no selection, the last step is kept."""
    eval_every: int = 50
    """Steps between evaluations on the selection slice."""
    patience: int = 6
    """Stop after this many evaluations without a better selection MAE."""
    cells_per_sample: int = 4096
    """Labelled cells drawn per sample (each ground cell appears in several samples' maps)."""
    val_fraction: float = 0.2
    """Fraction of each run's labelled drive time held out (the middle of it)."""
    val_runs: list[str] | None = None
    """Hold out these runs instead."""
    rows: int | None = None
    """Lateral rows (centred on the ego row) features are computed on; None: full maps."""
    max_samples: int | None = None
    """Use at most this many samples per store (evenly spread); None: all."""
    precision: Precision = "auto"
    """Of the frozen encoder's forward passes (the MLP trains in fp32); ``auto`` as in ``train``."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("hidden", "steps", "batch_cells", "cells_per_sample", "eval_every", "patience"):
            if getattr(self, name) < 1:
                raise InputError(f"config costmap.{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("val_fraction", "select_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise InputError(f"config costmap.{name}: must lie in [0, 1), got {getattr(self, name)}")
        if self.weight_decay < 0:
            raise InputError(f"config costmap.weight_decay: must be >= 0, got {self.weight_decay}")
        if self.rows is not None and self.rows < 1:
            raise InputError(f"config costmap.rows: must be >= 1 or null, got {self.rows}")


# ---------------------------------------------------------------------------------------- clustering


@dataclass
class ClusterConfig:
    """Options of :func:`dbff.downstream.cluster_store.cluster_store` / ``dbff cluster``."""

    k: int = 10
    """Clusters per stage (the paper: 10)."""
    max_samples: int = 2
    """Store samples used, evenly spread over the complete ones (the figure draws the first)."""
    index: int | None = None
    """Store slot drawn in the figure (it is added to the samples used); default: the first used."""
    fit_cells: int = 20000
    """Cells per row per stage drawn at random for fitting (all of them when fewer exist)."""
    n_init: int = 3
    """k-means restarts (the best inertia wins)."""
    noisy_threshold: float = 0.05
    """A cluster is *noisy* when it holds under this fraction of the label row's cells."""
    baselines: bool = True
    """Also cluster the raw input channels and randomly initialised encoders (stage 1; needs truth)."""
    random_seeds: int = 3
    """Randomly initialised encoders compared with (weights seeded ``seed, seed + 1, ...``); the
    ARI of one random encoder varies with its draw, so the ``random-init`` row is their mean."""
    kmeans_seeds: int = 3
    """k-means seeds (``seed, seed + 1, ...``, each with ``n_init`` restarts, on the same fitting
    cells) whose stage-1 ARIs are averaged, for every method: on stage-1 features k-means lands in
    different partitions from seed to seed (ARI 0.12 vs 0.03 for one encoder on one store), so one
    seed's ARI is not a measurement. The figure and the noisy-cluster shares use the first seed."""
    rows: int | None = None
    """Lateral rows, centred on the ego row, of every map used (all forward columns); None: full maps."""
    seed: int = 0
    """Seeds the fitting subsample, k-means and the random encoders' weights."""
    fit_threads: int | None = 1
    """OpenMP threads of the k-means fit; the subsampled fits are small, and OpenMP's spin-waiting
    makes them many times slower on busy shared cores (0.13 s with 1 thread vs 3-6 s with 2 on
    this project's 2-core machine); null: scikit-learn's default (all cores)."""
    cache_mb: int = 2048
    """Keep encoder features between the fitting and the assignment pass up to this size (MiB);
    beyond it they are computed again (Bayes-UNet/e2 at base 16 on a full 1500 x 1500 map: about
    0.4 GiB per row, 1.2 GiB per sample, plus 0.2 GiB per row for the random encoder's stage 1)."""
    device: str = "cpu"
    precision: Precision = "auto"
    """Of the encoders' forward passes (k-means runs in fp32); ``auto`` as in ``train``."""

    def __post_init__(self) -> None:
        if self.k < 2:
            raise InputError(f"config cluster.k: must be >= 2, got {self.k}")
        if self.max_samples < 1:
            raise InputError(f"config cluster.max_samples: must be >= 1, got {self.max_samples}")
        if self.fit_cells < self.k:
            raise InputError(f"config cluster.fit_cells: must be >= k={self.k}, got {self.fit_cells}")
        if self.n_init < 1:
            raise InputError(f"config cluster.n_init: must be >= 1, got {self.n_init}")
        if not 0.0 < self.noisy_threshold < 1.0:
            raise InputError(f"config cluster.noisy_threshold: must lie in (0, 1), got {self.noisy_threshold}")
        if self.kmeans_seeds < 1:
            raise InputError(f"config cluster.kmeans_seeds: must be >= 1, got {self.kmeans_seeds}")
        if self.random_seeds < 1:
            raise InputError(f"config cluster.random_seeds: must be >= 1, got {self.random_seeds}")
        if self.rows is not None and self.rows < 1:
            raise InputError(f"config cluster.rows: must be >= 1 or null, got {self.rows}")
