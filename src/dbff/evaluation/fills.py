"""Classical (non-learned) hole fills of the input map: the bars a learned model must clear.

Each fill keeps the cells the input observed and fills the others, per layer: RGB from the
cells the stereo mask observed, height from the cells the LiDAR mask observed (model units,
:mod:`dbff.dataset.tensors`). Registered by name (``evaluate.fills``):

* ``mean``: the mean of the observed cells of the map (one constant per channel: the best constant
  a robot can know from what it saw, the bar a near-field-only predictor must clear far out);
* ``nn``: the value of the nearest observed cell (scipy ``distance_transform_edt``);
* ``pull-push``: the mean of the observed cells in the smallest 2^k x 2^k block around a hole
  (:func:`dbff.models.blocks.pull_push_fill`, the parameter-free prior inside every model, here
  over the whole map);
* ``normconv``: multi-scale normalised convolution (Knutsson and Westin): a Gaussian-weighted
  mean of the observed cells, ``G * (v m) / G * m``, taken at the finest scale (sigma 1, 2, 4, ...
  cells) where at least :data:`NORMCONV_MIN_CERTAINTY` of the window's weight lies on observed
  cells (scales from :data:`FFT_MIN_SIGMA` on by FFT, equal to the direct filter to ~1e-12);
* ``biharmonic``: smooth inpainting, scikit-image's ``restoration.inpaint_biharmonic`` (the
  biharmonic equation solved over each hole with the observed cells as boundary values). Its
  sparse solve grows faster than the map, so maps of more than ``max_cells`` cells are inpainted
  on a grid coarsened by an integer factor (masked block means), upsampled by nearest neighbour,
  and the observed cells put back at full resolution; the row's description says the factor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dbff.errors import InputError, require
from dbff.sections import DEFAULT_FILLS, FILL_NAMES  # noqa: F401 (DEFAULT_FILLS: re-exported)

NORMCONV_MIN_CERTAINTY = 0.05
"""Share of the Gaussian window's weight on observed cells needed to fill a hole at that scale."""
BIHARMONIC_MAX_CELLS = 160_000
"""Maps larger than this are inpainted on a coarser grid (375 x 375 at 8 cm is 140,625 cells)."""


def nearest_fill(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``values`` (C, H, W) with each cell where ``observed`` (H, W) is False set to the value of the
    nearest observed cell (Euclidean distance in cells; scipy's ``distance_transform_edt`` picks
    among equally near ones). Unchanged when no cell, or every cell, was observed."""
    from scipy.ndimage import distance_transform_edt

    obs = observed.detach().cpu().numpy().astype(bool)
    if obs.all() or not obs.any():
        return values.clone()
    rows, cols = distance_transform_edt(~obs, return_distances=False, return_indices=True)
    r = torch.from_numpy(rows).to(values.device)
    c = torch.from_numpy(cols).to(values.device)
    return values[:, r, c]


def mean_fill(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``values`` (C, H, W) with each cell where ``observed`` (H, W) is False set to the mean of
    the observed cells, per channel. Unchanged when no cell, or every cell, was observed."""
    if observed.all() or not observed.any():
        return values.clone()
    mean = values[:, observed].double().mean(dim=1).to(values.dtype)
    return torch.where(observed[None], values, mean[:, None, None].expand_as(values))


def pull_push(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """The pull-push pyramid fill of ``values`` (C, H, W) from the cells ``observed`` (H, W)."""
    from dbff.models.blocks import pull_push_fill

    filled = pull_push_fill(values[None].float(), observed[None, None].float())[0].to(values.dtype)
    return torch.where(observed[None], values, filled)  # observed cells exactly, whatever the dtype


FFT_MIN_SIGMA = 8.0
"""Gaussians this wide or wider are applied by FFT (the direct filter's cost grows with the width:
at 2 cm the widest scales of a 1500 x 1500 map took minutes)."""


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """``img`` (C, H, W) blurred over H and W by scipy's truncated Gaussian (3 sigma), zero outside
    the map: beyond the edge nothing is observed (weights and values alike)."""
    from scipy.ndimage import gaussian_filter
    from scipy.signal import fftconvolve

    if sigma < FFT_MIN_SIGMA:
        return gaussian_filter(img, sigma=(0, sigma, sigma), mode="constant", cval=0.0, truncate=3.0)
    radius = int(3.0 * sigma + 0.5)  # scipy's kernel: the same taps, normalised the same way
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    out = fftconvolve(img, k[None, None, :], mode="same", axes=2)  # symmetric: convolution = correlation
    out = fftconvolve(out, k[None, :, None], mode="same", axes=1)
    # FFT rounding leaves ~1e-17 where no observed cell is within the window: those are exactly 0
    out[np.abs(out) < 1e-12 * max(float(np.abs(img).max()), 1.0)] = 0.0
    return out


def normalized_convolution(values: torch.Tensor, observed: torch.Tensor,
                           min_certainty: float = NORMCONV_MIN_CERTAINTY) -> torch.Tensor:
    """Multi-scale normalised convolution fill of ``values`` (C, H, W) (see the module doc)."""
    obs = observed.detach().cpu().numpy().astype(bool)
    v = values.detach().cpu().double().numpy()
    if obs.all() or not obs.any():
        return values.clone()
    m = obs.astype(np.float64)[None]
    out = np.where(obs[None], v, 0.0)
    todo = ~obs
    sigma = 1.0
    while todo.any():
        den = _gaussian(m, sigma)
        num = _gaussian(v * m, sigma)
        last = 3.0 * sigma > 2 * max(obs.shape)  # the window covers the whole map: take what there is
        ok = todo & ((den[0] >= min_certainty) | (last & (den[0] > 0)))
        out[:, ok] = num[:, ok] / den[0][ok]
        todo &= ~ok
        if last:
            break
        sigma *= 2.0
    return torch.from_numpy(out).to(values.dtype).to(values.device)


def _block_mean(v: np.ndarray, obs: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    """Masked means of ``f x f`` blocks of ``v`` (C, H, W) and which blocks saw anything."""
    c, h, w = v.shape
    hh, ww = math.ceil(h / f), math.ceil(w / f)
    vp = np.zeros((c, hh * f, ww * f))
    mp = np.zeros((hh * f, ww * f))
    vp[:, :h, :w] = v * obs
    mp[:h, :w] = obs
    s = vp.reshape(c, hh, f, ww, f).sum(axis=(2, 4))
    n = mp.reshape(hh, f, ww, f).sum(axis=(1, 3))
    return s / np.maximum(n, 1), n > 0


def biharmonic(values: torch.Tensor, observed: torch.Tensor, max_cells: int = BIHARMONIC_MAX_CELLS) -> torch.Tensor:
    """Biharmonic inpainting of ``values`` (C, H, W) (see the module doc)."""
    restoration = require("skimage.restoration", "fills")
    obs = observed.detach().cpu().numpy().astype(bool)
    v = values.detach().cpu().double().numpy()
    if obs.all() or not obs.any():
        return values.clone()
    f = biharmonic_factor(obs.shape, max_cells)
    if f == 1:
        filled = restoration.inpaint_biharmonic(v, ~obs, channel_axis=0)
    else:
        coarse, seen = _block_mean(v, obs, f)
        small = restoration.inpaint_biharmonic(coarse, ~seen, channel_axis=0)
        filled = small.repeat(f, axis=1).repeat(f, axis=2)[:, : obs.shape[0], : obs.shape[1]]
    out = np.where(obs[None], v, filled)
    return torch.from_numpy(out).to(values.dtype).to(values.device)


def biharmonic_factor(shape: tuple[int, int], max_cells: int = BIHARMONIC_MAX_CELLS) -> int:
    """The coarsening factor :func:`biharmonic` uses on a map of ``shape`` (1: full resolution)."""
    return max(1, math.ceil(math.sqrt(shape[0] * shape[1] / max_cells)))


@dataclass(frozen=True)
class Fill:
    """One registered fill: its Table I row and what it does."""

    name: str
    row: str
    fill: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    describe: str

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The filled RGB + height ``(B, 4, H, W)`` of the model input ``x`` (B, 6, H, W)."""
        out = []
        for b in range(x.shape[0]):
            rgb = self.fill(x[b, :3], x[b, 4] > 0.5)
            h = self.fill(x[b, 3:4], x[b, 5] > 0.5)
            out.append(torch.cat([rgb, h], dim=0))
        return torch.stack(out)


FILLS = {
    f.name: f
    for f in (
        Fill("mean", "Baseline (mean fill)", mean_fill,
             "the mean of the input-observed cells of the map, per layer (one constant per channel)"),
        Fill("nn", "Baseline (NN fill)", nearest_fill,
             "nearest input-observed cell per layer (scipy distance_transform_edt)"),
        Fill("pull-push", "Baseline (pull-push fill)", pull_push,
             "pull-push pyramid: mean of the observed cells in the smallest 2^k block (the models' prior)"),
        Fill("normconv", "Baseline (normalised convolution)", normalized_convolution,
             f"multi-scale normalised convolution (Gaussian sigma 1, 2, 4, ... cells; certainty >= {NORMCONV_MIN_CERTAINTY})"),
        Fill("biharmonic", "Baseline (biharmonic inpainting)", biharmonic,
             "scikit-image inpaint_biharmonic per layer"),
    )
}
"""Every fill by its ``evaluate.fills`` name."""
assert tuple(FILLS) == FILL_NAMES
FILL_ROWS = tuple(f.row for f in FILLS.values())


def check_fills(names: list[str]) -> None:
    """An unknown or repeated name in ``evaluate.fills`` is one line listing the known ones."""
    if set(names) - set(FILLS) or len(set(names)) != len(names):
        raise InputError(f"evaluate.fills: each of {', '.join(FILLS)} at most once, got {names}")
