"""The clustering maths: k-means on standardised cells (scikit-learn), nearest-centre assignment in
torch chunks, cluster maps upsampled to the grid, the noisy-cluster share and the adjusted Rand
index. :mod:`dbff.downstream.clustering` runs them over encoder stages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dbff.errors import InputError

ASSIGN_CHUNK = 1 << 18
"""Cells per chunk of the nearest-centre assignment (bounds the (chunk, k) distance matrix)."""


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
    their contingency table (Hubert and Arabie 1985); 1.0 when both put every cell in one group,
    NaN for fewer than two cells (no pair to agree on: not a perfect score)."""
    a = a.reshape(-1)
    b = b.reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"labelings differ in size: {a.numel()} vs {b.numel()}")
    n = a.numel()
    if n < 2:
        return float("nan")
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
