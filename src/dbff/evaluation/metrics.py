"""Masked map metrics: MAE (with splits), SSIM and FID, for predictions in model units.

All inputs follow :mod:`dbff.dataset.tensors`: predictions and targets ``y`` are ``(B, 4, H, W)`` =
``[r, g, b, h]`` in normalised units, masks are per-cell booleans ``(B, H, W)``. Only cells the
target observed are scored (the label's stereo mask for RGB, its LiDAR mask for height; for the
true terrain of simulated runs, cells with a finite true height).

- MAE: RGB in [0, 1] units (prediction clamped to [0, 1]), the mean absolute error over the three
  channels and the scored cells; height in metres (not clamped). Dataset values pool all scored
  cells of all maps (a cell-weighted mean, so a map with few observed cells counts little). Splits:
  cells the *input* observed (its own mask for the same modality) vs not, and forward distance
  bins by the column's centre distance from the ego vehicle (0-6, 6-20, 20-30 m by default).
- SSIM: the full SSIM map (:func:`ssim_map`; gaussian window, sigma 1.5, 11 x 11, data range 1, K1 0.01,
  K2 0.03) on images in [0, 1]; height through :func:`dbff.dataset.tensors.height_unit` (the fixed
  :data:`dbff.dataset.tensors.HEIGHT_RANGE_M`). Before filtering, cells the target did not observe are set
  to :data:`FILL` (0.5, i.e. 0 in model units: mid-grey, ego ground level) in BOTH images, so they
  enter every local window with the same value on both sides. The map is averaged over channels,
  then over scored cells at least :data:`SSIM_BORDER` cells from the map edge (as scikit-image
  crops its mean, so an unmasked map gives exactly skimage's number), pooled over the dataset.
- FID: :func:`frechet_distance` of :class:`dbff.models.inception.FidInceptionV3` features on
  square tiles (:func:`tile_origins`: the fewest ``tile`` x ``tile`` windows covering the map,
  evenly spaced) whose target-observed fraction is at least ``min_observed``; the same tiles are
  cut from the target (real) and the prediction (fake), both with the target's unobserved cells
  set to :data:`FILL`; height tiles are replicated to three channels. The real tiles go through
  the network once for every predictor (:class:`FidSet`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from dbff.dataset.tensors import HEIGHT_SCALE_M, height_unit, to_rgb
from dbff.sections import DISTANCE_BINS_M, SSIM_BORDER, SSIM_KERNEL

log = logging.getLogger(__name__)

FILL = 0.5
"""Image value ([0, 1] units) of target-unobserved cells in both images for SSIM and FID."""
SSIM_SIGMA = 1.5
MODALITIES = ("rgb", "height")


def bin_name(lo: float, hi: float) -> str:
    """``"0-6m"`` for a distance bin."""
    return f"{lo:g}-{hi:g}m"


@dataclass
class Scored:
    """Masks for one batch: what the target observed and what the input observed, per modality.

    All ``(B, H, W)`` bool; ``dist_m`` is ``(W,)`` (or ``(B, W)``) forward distance of each column
    centre in metres.
    """

    target_rgb: torch.Tensor
    target_height: torch.Tensor
    input_rgb: torch.Tensor
    input_height: torch.Tensor
    dist_m: torch.Tensor

    def target(self, modality: str) -> torch.Tensor:
        return self.target_rgb if modality == "rgb" else self.target_height

    def input(self, modality: str) -> torch.Tensor:
        return self.input_rgb if modality == "rgb" else self.input_height


def abs_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-cell absolute errors ``(B, H, W)``: ``rgb`` in [0, 1] units averaged over channels
    (both clamped to [0, 1]), ``height`` in metres."""
    rgb = (to_rgb(pred) - to_rgb(target)).abs().mean(dim=1)
    height = ((pred[:, 3] - target[:, 3]) * HEIGHT_SCALE_M).abs()
    return {"rgb": rgb, "height": height}


def split_masks(scored: Scored, modality: str, bins: Sequence[tuple[float, float]] = DISTANCE_BINS_M) -> dict[str, torch.Tensor]:
    """Scored cells of one modality and their splits, each ``(B, H, W)`` bool: ``all``,
    ``input_observed``, ``input_unobserved`` and one per distance bin (:func:`bin_name`)."""
    valid = scored.target(modality)
    seen = scored.input(modality)
    dist = scored.dist_m.to(valid.device)
    dist = dist.view(1, 1, -1) if dist.dim() == 1 else dist.unsqueeze(1)
    out = {"all": valid, "input_observed": valid & seen, "input_unobserved": valid & ~seen}
    last = len(bins) - 1
    for k, (lo, hi) in enumerate(bins):
        in_bin = (dist >= lo) & ((dist <= hi) if k == last else (dist < hi))
        out[bin_name(lo, hi)] = valid & in_bin
    return out


@dataclass
class MeanAccumulator:
    """Cell-weighted means of named groups over a dataset: float64 sums and counts, and each
    :meth:`add`'s own ``(sum, count)`` (one per sample when samples come one at a time), for
    paired intervals over samples (:func:`dbff.evaluation.stats.paired_difference`)."""

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    per_add: dict[str, list[tuple[float, int]]] = field(default_factory=dict)

    def add(self, name: str, values: torch.Tensor, mask: torch.Tensor) -> None:
        """Add ``values`` at ``mask`` (same shape) to group ``name``."""
        s, c = float(values[mask].double().sum()), int(mask.sum())
        self.sums[name] = self.sums.get(name, 0.0) + s
        self.counts[name] = self.counts.get(name, 0) + c
        self.per_add.setdefault(name, []).append((s, c))

    def means(self) -> dict[str, float]:
        """Mean per group; NaN for a group that never had a cell."""
        return {k: (self.sums[k] / self.counts[k] if self.counts[k] else math.nan) for k in self.sums}


def update_mae(acc: dict[str, MeanAccumulator], pred: torch.Tensor, target: torch.Tensor, scored: Scored,
               bins: Sequence[tuple[float, float]] = DISTANCE_BINS_M) -> None:
    """Accumulate MAE (all cells and every split) per modality into ``acc[modality]``."""
    errs = abs_errors(pred, target)
    for m in MODALITIES:
        for name, mask in split_masks(scored, m, bins).items():
            acc.setdefault(m, MeanAccumulator()).add(name, errs[m], mask)


def image01(y: torch.Tensor, modality: str) -> torch.Tensor:
    """``(B, C, H, W)`` image in [0, 1] of one modality from model units: RGB (C = 3) or height
    through :data:`dbff.dataset.tensors.HEIGHT_RANGE_M` (C = 1)."""
    if modality == "rgb":
        return to_rgb(y)
    return height_unit(y[:, 3:4] * HEIGHT_SCALE_M)


def fill_unobserved(img: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``img`` (B, C, H, W) with cells where ``observed`` (B, H, W) is False set to :data:`FILL`."""
    return torch.where(observed.unsqueeze(1), img, torch.full_like(img, FILL))


def ssim_map(pred01: torch.Tensor, target01: torch.Tensor) -> torch.Tensor:
    """The SSIM map ``(B, H, W)`` (averaged over channels) of images in [0, 1]: Gaussian window
    (sigma :data:`SSIM_SIGMA`, :data:`SSIM_KERNEL` taps), data range 1, K1 0.01, K2 0.03, as
    torchmetrics and scikit-image (``gaussian_weights``, population covariance) compute it. The
    window is applied as two 1-D passes (22 multiply-adds per cell instead of 121), in the input's
    dtype; cells within :data:`SSIM_BORDER` of the edge see reflected padding and are not scored."""
    B, C, H, W = pred01.shape
    x = torch.arange(SSIM_KERNEL, dtype=pred01.dtype, device=pred01.device) - (SSIM_KERNEL - 1) / 2
    g = torch.exp(-(x / SSIM_SIGMA) ** 2 / 2)
    g = g / g.sum()
    stats = torch.cat([pred01, target01, pred01 * pred01, target01 * target01, pred01 * target01], dim=1)
    stats = F.pad(stats, (SSIM_BORDER,) * 4, mode="reflect")
    n = stats.shape[1]
    stats = F.conv2d(stats, g.view(1, 1, -1, 1).expand(n, 1, -1, 1), groups=n)
    stats = F.conv2d(stats, g.view(1, 1, 1, -1).expand(n, 1, 1, -1), groups=n)
    mu_x, mu_y, xx, yy, xy = stats.split(C, dim=1)
    c1, c2 = 0.01**2, 0.03**2
    sxx, syy, sxy = xx - mu_x * mu_x, yy - mu_y * mu_y, xy - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (sxx + syy + c2))
    return ssim.mean(dim=1)


def ssim_scored(observed: torch.Tensor) -> torch.Tensor:
    """Cells scored for SSIM: ``observed`` (B, H, W) and at least :data:`SSIM_BORDER` from the edge."""
    keep = torch.zeros_like(observed)
    b = SSIM_BORDER
    keep[:, b:observed.shape[1] - b, b:observed.shape[2] - b] = True
    return observed & keep


def update_ssim(acc: MeanAccumulator, pred: torch.Tensor, target: torch.Tensor, scored: Scored) -> None:
    """Accumulate masked SSIM per modality (group names ``rgb``, ``height``) into ``acc``."""
    for m in MODALITIES:
        observed = scored.target(m)
        a = fill_unobserved(image01(pred, m), observed)
        b = fill_unobserved(image01(target, m), observed)
        acc.add(m, ssim_map(a, b), ssim_scored(observed))


def tile_origins(size: int, tile: int) -> list[int]:
    """Start offsets of the fewest ``tile``-long windows covering ``size`` cells, evenly spaced
    (neighbours overlap by a few cells when ``size`` is not a multiple of ``tile``)."""
    if tile >= size:
        return [0]
    n = math.ceil(size / tile)
    return [round(k * (size - tile) / (n - 1)) for k in range(n)]


@dataclass(frozen=True)
class TileSpec:
    """FID tiles: side ``tile`` cells (clipped to the map), kept when at least ``min_observed`` of
    their cells were observed by the target."""

    tile: int = 256
    min_observed: float = 0.5

    def select(self, observed: torch.Tensor) -> list[tuple[int, int, int, int]]:
        """``(b, row0, col0, side)`` of the kept tiles of ``observed`` (B, H, W)."""
        B, H, W = observed.shape
        side = min(self.tile, H, W)
        out = []
        for b in range(B):
            for r in tile_origins(H, side):
                for c in tile_origins(W, side):
                    if float(observed[b, r:r + side, c:c + side].float().mean()) >= self.min_observed:
                        out.append((b, r, c, side))
        return out


def cut_tiles(img01: torch.Tensor, observed: torch.Tensor, tiles: list[tuple[int, int, int, int]]) -> torch.Tensor:
    """``(N, 3, side, side)`` tiles of ``img01`` (B, C, H, W) with unobserved cells at :data:`FILL`;
    one-channel images are replicated to three."""
    filled = fill_unobserved(img01, observed)
    if filled.shape[1] == 1:
        filled = filled.expand(-1, 3, -1, -1)
    if not tiles:
        return filled.new_zeros((0, 3, 1, 1))
    return torch.stack([filled[b, :, r:r + s, c:c + s] for b, r, c, s in tiles])


def kernel_inception_distance(real: torch.Tensor, fake: torch.Tensor) -> float:
    """KID: the unbiased estimate of the squared maximum mean discrepancy between feature sets
    ``(m, d)`` and ``(n, d)`` under the cubic polynomial kernel ``k(x, y) = (x . y / d + 1)^3``,
    over all pairs (no subsets), in float64. Unlike FID it has no bias at small sample sizes, so
    it stays comparable when the tiles are fewer than the feature dimensions; it can be slightly
    negative when two sets are alike."""
    x, y = real.double(), fake.double()
    m, n, d = x.shape[0], y.shape[0], x.shape[1]
    if m < 2 or n < 2:
        return math.nan
    kxx, kyy, kxy = [(a @ b.T / d + 1) ** 3 for a, b in ((x, x), (y, y), (x, y))]
    sxx = (kxx.sum() - kxx.diagonal().sum()) / (m * (m - 1))
    syy = (kyy.sum() - kyy.diagonal().sum()) / (n * (n - 1))
    return float(sxx + syy - 2 * kxy.mean())


def frechet_distance(real: torch.Tensor, fake: torch.Tensor) -> float:
    """The Frechet distance of two feature sets ``(n1, d)`` and ``(n2, d)`` (their Gaussians:
    sample means and covariances with ``n - 1``), computed in float64.

    ``|mu1 - mu2|^2 + tr S1 + tr S2 - 2 tr sqrt(S1 S2)``. With ``A``, ``B`` the centred features over
    ``sqrt(n - 1)`` (``S1 = A^T A``, ``S2 = B^T B``), the non-zero eigenvalues of ``S1 S2`` are the
    squared singular values of the ``n1 x n2`` matrix ``A B^T``, so ``tr sqrt(S1 S2)`` is its
    nuclear norm: exact, and for the few hundred tiles of an evaluation far cheaper than the
    eigenvalues of a 2048 x 2048 product (about 4 s each on 2 cores). With more samples than
    dimensions the ``d x d`` form is the smaller one and is used instead."""
    x, y = real.double(), fake.double()
    n1, n2 = x.shape[0], y.shape[0]
    if n1 < 2 or n2 < 2:
        raise ValueError(f"Frechet distance needs at least 2 samples per set, got {n1} and {n2}")
    mu1, mu2 = x.mean(0), y.mean(0)
    a = (x - mu1) / math.sqrt(n1 - 1)
    b = (y - mu2) / math.sqrt(n2 - 1)
    d = x.shape[1]
    if n1 * n2 <= d * d:
        cross = torch.linalg.matrix_norm(a @ b.T, ord="nuc")
    else:
        cross = torch.linalg.eigvals((a.T @ a) @ (b.T @ b)).sqrt().real.sum()
    return float((mu1 - mu2).square().sum() + a.square().sum() + b.square().sum() - 2 * cross)


class FidSet(nn.Module):
    """FIDs of several predictors against one real set.

    The real tiles go through ``extractor`` once; each predictor's tiles once per predictor; the
    features (``(n, d)`` per set, float64) are kept and :func:`frechet_distance` compares them.
    """

    def __init__(self, extractor: nn.Module, names: Sequence[str], batch: int = 8) -> None:
        super().__init__()
        self.batch = int(batch)
        self.extractor = extractor
        self.names = list(names)
        self._real: list[torch.Tensor] = []
        self._fake: dict[str, list[torch.Tensor]] = {n: [] for n in self.names}

    @torch.no_grad()
    def _features(self, tiles: torch.Tensor) -> list[torch.Tensor]:
        return [self.extractor(tiles[i:i + self.batch]).reshape(min(self.batch, tiles.shape[0] - i), -1).double().cpu()
                for i in range(0, tiles.shape[0], self.batch)]

    def update_real(self, tiles: torch.Tensor) -> None:
        """Real (target) tiles ``(N, 3, s, s)`` in [0, 1]."""
        if tiles.shape[0]:
            self._real += self._features(tiles)

    def update_fake(self, name: str, tiles: torch.Tensor) -> None:
        """Predicted tiles of predictor ``name``, cut at the same places as the real ones."""
        if tiles.shape[0]:
            self._fake[name] += self._features(tiles)

    @property
    def n_real(self) -> int:
        return sum(int(f.shape[0]) for f in self._real)

    @property
    def feature_dim(self) -> int:
        """Dimensions of the extractor's features (0 before any real tile)."""
        return int(self._real[0].shape[1]) if self._real else 0

    def compute_kid(self) -> dict[str, float]:
        """KID (:func:`kernel_inception_distance`) per predictor; NaN with fewer than two tiles."""
        real = torch.cat(self._real) if self._real else None
        out = {}
        for name in self.names:
            fake = self._fake[name]
            out[name] = (kernel_inception_distance(real, torch.cat(fake))
                         if real is not None and fake and real.shape[0] >= 2 else math.nan)
        return out

    def compute(self) -> dict[str, float]:
        """FID per predictor; NaN (with a warning) where fewer than two tiles were kept."""
        out = {}
        real = torch.cat(self._real) if self._real else None
        for name in self.names:
            n_fake = sum(int(f.shape[0]) for f in self._fake[name])
            if self.n_real < 2 or n_fake < 2:
                log.warning("FID %s: %d real / %d predicted tiles; at least 2 of each are needed, reporting NaN",
                            name, self.n_real, n_fake)
                out[name] = math.nan
                continue
            out[name] = frechet_distance(real, torch.cat(self._fake[name]))
        return out
