"""The classical fills (dbff.evaluation.fills) against hand-computed cases and slow references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dbff.errors import InputError
from dbff.evaluation.fills import (
    FILLS,
    NORMCONV_MIN_CERTAINTY,
    biharmonic,
    biharmonic_factor,
    mean_fill,
    normalized_convolution,
    pull_push,
)
from dbff.evaluation.scoring import baselines
from dbff.sections import DEFAULT_FILLS, FILL_NAMES, EvalConfig


def test_pull_push_by_hand():
    v = torch.zeros(1, 4, 4)
    obs = torch.zeros(4, 4, dtype=torch.bool)
    v[0, 0, 0], v[0, 3, 3] = 1.0, 5.0
    obs[0, 0] = obs[3, 3] = True
    out = pull_push(v, obs)[0]
    assert out[0, 0] == 1 and out[3, 3] == 5  # observed cells kept
    assert out[0, 1] == 1 and out[1, 1] == 1  # the 2 x 2 block around them saw only (0, 0)
    assert out[2, 3] == 5
    assert out[0, 3] == 3 and out[3, 0] == 3  # their 2 x 2 blocks saw nothing: the 4 x 4 block's mean


def test_mean_fill_by_hand():
    v = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 4.0]], [[2.0, 9.0, 9.0], [9.0, 9.0, 8.0]]])
    obs = torch.tensor([[True, False, False], [False, False, True]])
    out = mean_fill(v, obs)
    assert torch.equal(out, torch.tensor([[[1.0, 2.5, 2.5], [2.5, 2.5, 4.0]], [[2.0, 5.0, 5.0], [5.0, 5.0, 8.0]]]))


def _kernel1d(sigma: float) -> np.ndarray:
    r = int(3.0 * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=float)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _slow_normconv(v: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Cell by cell: the Gaussian-weighted mean of the observed cells (zero outside the map) at
    the finest sigma in 1, 2, 4, ... whose weight on observed cells reaches the certainty."""
    c, h, w = v.shape
    out = v.copy()
    for i in range(h):
        for j in range(w):
            if obs[i, j]:
                continue
            sigma = 1.0
            while True:
                g = _kernel1d(sigma)
                r = len(g) // 2
                num, den = np.zeros(c), 0.0
                for a in range(max(0, i - r), min(h, i + r + 1)):
                    for b in range(max(0, j - r), min(w, j + r + 1)):
                        if obs[a, b]:
                            wt = g[a - i + r] * g[b - j + r]
                            num += wt * v[:, a, b]
                            den += wt
                last = 3.0 * sigma > 2 * max(h, w)
                if den >= NORMCONV_MIN_CERTAINTY or (last and den > 0):
                    out[:, i, j] = num / den
                    break
                sigma *= 2
    return out


def test_normalised_convolution_matches_a_cell_by_cell_reference():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(2, 14, 17))
    obs = rng.random((14, 17)) < 0.15
    obs[:, 12:] = False  # a wide hole: needs the coarser scales
    got = normalized_convolution(torch.from_numpy(v), torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(got, _slow_normconv(v, obs), rtol=1e-10, atol=1e-12)
    assert np.array_equal(got[:, obs], v[:, obs])


@pytest.mark.parametrize("sigma", [8.0, 20.0, 100.0])
def test_wide_gaussians_by_fft_are_scipys_direct_filter(sigma):
    """From FFT_MIN_SIGMA on the blur is an FFT convolution: the same truncated kernel and zero
    edges as scipy's direct filter (a kernel wider than the map included), and exactly 0 where no
    nonzero cell lies within the window."""
    from scipy.ndimage import gaussian_filter

    from dbff.evaluation import fills

    rng = np.random.default_rng(int(sigma))
    img = np.where(rng.random((2, 90, 130)) < 0.1, rng.normal(size=(2, 90, 130)), 0.0)
    img[:, :, 70:] = 0.0  # a hole wider than 3 sigma for the narrow scales
    want = gaussian_filter(img, sigma=(0, sigma, sigma), mode="constant", cval=0.0, truncate=3.0)
    got = fills._gaussian(img, sigma)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.array_equal(got == 0, want == 0)


def test_normalised_convolution_by_fft_equals_the_direct_filter(monkeypatch):
    """A map with holes that need the FFT scales: the fill equals the all-direct one."""
    from dbff.evaluation import fills

    rng = np.random.default_rng(3)
    v = rng.normal(size=(3, 120, 200))
    obs = rng.random((120, 200)) < 0.02
    obs[:, 90:] = False
    got = normalized_convolution(torch.from_numpy(v), torch.from_numpy(obs)).numpy()
    monkeypatch.setattr(fills, "FFT_MIN_SIGMA", float("inf"))
    want = normalized_convolution(torch.from_numpy(v), torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11)


def test_biharmonic_is_scikit_images_per_channel_and_coarsens_large_maps():
    """Full resolution: scikit-image's inpainting of each channel on its own (the observed cells
    kept). Coarsened (a 4x smaller grid): close to the full solve on a smooth plane, but not it."""
    from skimage.restoration import inpaint_biharmonic

    h, w = 40, 60
    rr, cc = np.mgrid[0:h, 0:w]
    v = np.stack([0.02 * rr - 0.01 * cc + 0.3, np.sin(rr / 7.0) * np.cos(cc / 9.0)])
    rng = np.random.default_rng(1)
    obs = rng.random((h, w)) < 0.3
    obs[10:25, 20:45] = False
    full = biharmonic(torch.from_numpy(v), torch.from_numpy(obs), max_cells=h * w).numpy()
    for k in range(2):
        np.testing.assert_allclose(full[k], inpaint_biharmonic(v[k], ~obs), rtol=1e-12, atol=1e-12)
    assert biharmonic_factor((h, w), max_cells=h * w // 16) == 4
    coarse = biharmonic(torch.from_numpy(v), torch.from_numpy(obs), max_cells=h * w // 16).numpy()
    assert np.array_equal(coarse[:, obs], v[:, obs])
    err = np.abs(coarse[0] - full[0])[~obs]
    assert err.max() <= 4 * (0.02 + 0.01) + 0.05 and err.max() > 1e-6


@pytest.mark.parametrize("name", FILL_NAMES)
def test_every_fill_keeps_observed_cells_and_uses_each_layers_own_mask(name):
    rng = np.random.default_rng(2)
    x = torch.zeros(1, 6, 24, 30, dtype=torch.float64)
    x[0, :4] = torch.from_numpy(rng.normal(size=(4, 24, 30)))
    x[0, 4] = torch.from_numpy(rng.random((24, 30)) < 0.3).double()
    x[0, 5] = torch.from_numpy(rng.random((24, 30)) < 0.6).double()
    y = FILLS[name](x)
    rgb_seen, h_seen = x[0, 4] > 0.5, x[0, 5] > 0.5
    assert torch.equal(y[0, :3][:, rgb_seen], x[0, :3][:, rgb_seen])
    assert torch.equal(y[0, 3][h_seen], x[0, 3][h_seen])
    # Each layer is filled from its own mask: the fill of the height equals a fill of that layer alone.
    alone = FILLS[name].fill(x[0, 3:4], h_seen)
    torch.testing.assert_close(y[0, 3:4], alone)
    assert torch.isfinite(y).all()
    assert torch.equal(FILLS[name](torch.zeros(1, 6, 5, 5)), torch.zeros(1, 4, 5, 5))  # nothing observed


def test_fills_are_configured_by_name():
    assert [m.name for m in baselines()][1:] == [FILLS[f].row for f in DEFAULT_FILLS]
    assert EvalConfig(fills=["biharmonic"]).fills == ["biharmonic"]
    for bad in (["nn", "nn"], ["telea"]):
        with pytest.raises(InputError, match="evaluate.fills: each of mean, nn, pull-push, normconv, biharmonic"):
            EvalConfig(fills=bad)
    assert math.isclose(NORMCONV_MIN_CERTAINTY, 0.05)
