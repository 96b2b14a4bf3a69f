"""Intervals for comparisons on held-out data: the paired bootstrap over samples, and over
training seeds where a method was trained more than once.

A cell-weighted MAE pools its cells over samples: ``MAE = sum_i s_i / sum_i c_i`` with ``s_i``
the summed absolute error and ``c_i`` the scored cells of sample ``i``. Two methods scored on the
same samples share the ``c_i`` (the cells come from the target), so their difference is
``sum_i (s_a,i - s_b,i) / sum_i c_i``. The bootstrap resamples samples with replacement (the same
draw for both methods: paired), and, for a method with several training seeds, first the seeds
(with replacement, independently per method: seeds of different models are not paired); a draw's
difference is the mean over its drawn seeds of each method's pooled MAE. The interval is the
percentile interval of ``n_boot`` draws.

``paired_seeds=True`` is for two scorings of the same trained models (an ablation against the
intact checkpoint): seed ``k`` of ``a`` and of ``b`` is one network, so the seeds are drawn
together too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A difference ``a - b`` of pooled means, its percentile interval, and what is behind it."""

    value: float
    low: float
    high: float
    level: float
    n_samples: int
    n_seeds: tuple[int, int]

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0 or self.high < 0

    def excludes(self, x: float) -> bool:
        """The interval lies entirely on one side of ``x`` (e.g. 1 for a ratio)."""
        return self.low > x or self.high < x

    def describe(self, digits: int = 4) -> str:
        return (f"{self.value:+.{digits}f} [{self.low:+.{digits}f}, {self.high:+.{digits}f}] "
                f"({self.level:.0%}; {self.n_samples} samples, seeds {self.n_seeds[0]} vs {self.n_seeds[1]})")


def pooled(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Pooled mean per seed: ``sums`` (S, N), ``counts`` (N,) -> (S,)."""
    total = counts.sum()
    return sums.sum(axis=1) / total if total else np.full(sums.shape[0], np.nan)


def paired_difference(sums_a: np.ndarray, sums_b: np.ndarray, counts: np.ndarray, n_boot: int = 2000,
                      level: float = 0.95, seed: int = 0, paired_seeds: bool = False) -> Interval:
    """Pooled mean of ``a`` minus that of ``b`` with a paired bootstrap interval.

    ``sums_a`` ``(S_a, N)`` and ``sums_b`` ``(S_b, N)``: per training seed and held-out sample,
    the summed error; ``counts`` ``(N,)``: the cells scored per sample (shared)."""
    return paired_bootstrap(sums_a, sums_b, counts, lambda a, b: a - b, n_boot, level, seed, paired_seeds)


def paired_ratio(sums_a: np.ndarray, sums_b: np.ndarray, counts: np.ndarray, n_boot: int = 2000,
                 level: float = 0.95, seed: int = 0, paired_seeds: bool = False) -> Interval:
    """Pooled mean of ``a`` over that of ``b`` (e.g. 1.08: 8 % higher), paired as
    :func:`paired_difference`."""
    return paired_bootstrap(sums_a, sums_b, counts, _ratio, n_boot, level, seed,
                            paired_seeds)


def _ratio(a, b):
    """``a / b``, NaN where ``b`` is 0 (scalars or arrays)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(b != 0, a / np.where(b != 0, b, 1.0), np.nan)


def paired_bootstrap(sums_a: np.ndarray, sums_b: np.ndarray, counts: np.ndarray, stat, n_boot: int = 2000,
                     level: float = 0.95, seed: int = 0, paired_seeds: bool = False) -> Interval:
    """``stat(pooled mean of a, pooled mean of b)`` (each the mean over its seeds) with a paired
    bootstrap interval: samples resampled together, seeds of each method on their own (or
    together, with ``paired_seeds``: the same networks scored two ways)."""
    a, b = np.atleast_2d(np.asarray(sums_a, float)), np.atleast_2d(np.asarray(sums_b, float))
    c = np.asarray(counts, float)
    n = c.shape[0]
    if a.shape[1] != n or b.shape[1] != n:
        raise ValueError(f"per-sample sums {a.shape}, {b.shape} do not match {n} samples")
    if paired_seeds and a.shape[0] != b.shape[0]:
        raise ValueError(f"paired seeds need as many seeds on both sides, got {a.shape[0]} and {b.shape[0]}")
    value = float(stat(pooled(a, c).mean(), pooled(b, c).mean()))
    rng = np.random.default_rng(seed)
    draws = np.empty(n_boot)
    chunk = max(1, 2_000_000 // max(1, n * max(a.shape[0], b.shape[0])))  # draws per block, bounded memory
    for k0 in range(0, n_boot, chunk):
        k = min(chunk, n_boot - k0)
        idx = rng.integers(0, n, (k, n))  # resampled samples, shared by a and b (paired)
        ia = rng.integers(0, a.shape[0], (k, a.shape[0]))  # resampled seeds of a, per draw
        ib = ia if paired_seeds else rng.integers(0, b.shape[0], (k, b.shape[0]))
        cc = c[idx].sum(axis=1)  # (k,) cells of each draw
        with np.errstate(invalid="ignore", divide="ignore"):
            pa = a[:, idx].sum(axis=2) / cc  # (S_a, k): each seed's pooled mean in each draw
            pb = b[:, idx].sum(axis=2) / cc
        cols = np.arange(k)[:, None]
        draws[k0:k0 + k] = stat(pa[ia, cols].mean(axis=1), pb[ib, cols].mean(axis=1))
    finite = draws[np.isfinite(draws)]  # a draw of only empty samples, or a ratio over 0, has no value
    lo, hi = (np.percentile(finite, [100 * (1 - level) / 2, 100 * (1 + level) / 2]) if finite.size
              else (np.nan, np.nan))
    return Interval(value, float(lo), float(hi), level, n, (a.shape[0], b.shape[0]))
