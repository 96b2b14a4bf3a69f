"""Paired bootstrap intervals of pooled-MAE differences, against scipy's bootstrap and hand cases."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from dbff.evaluation.stats import paired_difference, paired_ratio


def _case(n: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    cells = rng.integers(500, 5000, n).astype(float)
    err_a = rng.normal(0.10, 0.02, n)
    err_b = err_a + rng.normal(0.01, 0.01, n)  # b is worse by about 0.01, sample by sample
    return err_a * cells, err_b * cells, cells


def test_one_seed_matches_scipys_paired_percentile_bootstrap():
    sa, sb, c = _case()
    got = paired_difference(sa, sb, c, n_boot=4000, seed=0)
    ref = scipy.stats.bootstrap((sa, sb, c), lambda a, b, cc, axis=-1: (a.sum(axis) - b.sum(axis)) / cc.sum(axis),
                                paired=True, vectorized=True, method="percentile", n_resamples=4000, random_state=1)
    assert got.value == pytest.approx((sa.sum() - sb.sum()) / c.sum(), rel=1e-12)
    width = ref.confidence_interval.high - ref.confidence_interval.low
    # Different random draws: the endpoints agree to a few percent of the width.
    assert got.low == pytest.approx(ref.confidence_interval.low, abs=0.08 * width)
    assert got.high == pytest.approx(ref.confidence_interval.high, abs=0.08 * width)
    assert got.excludes_zero and got.high < 0
    assert (got.n_samples, got.n_seeds) == (40, (1, 1))


def test_a_constant_per_cell_shift_has_no_spread_and_identical_methods_none_at_all():
    sa, _, c = _case()
    shifted = paired_difference(sa + 0.02 * c, sa, c, n_boot=500)
    assert shifted.value == pytest.approx(0.02) and shifted.low == pytest.approx(0.02) == shifted.high
    same = paired_difference(sa, sa, c, n_boot=500)
    assert (same.value, same.low, same.high) == (0.0, 0.0, 0.0) and not same.excludes_zero


def test_training_seeds_add_their_spread():
    """Three seeds of ``a`` that differ by a constant per-cell offset each: the value is the mean
    over seeds, and the interval widens against the single-seed one by the seed-to-seed spread."""
    sa, sb, c = _case(n=60)
    seeds = np.stack([sa + d * c for d in (-0.004, 0.0, 0.004)])
    one = paired_difference(sa, sb, c, n_boot=3000)
    three = paired_difference(seeds, sb, c, n_boot=3000)
    assert three.value == pytest.approx(one.value, abs=1e-12)  # the offsets average out
    assert (three.high - three.low) > (one.high - one.low) + 0.002
    assert three.n_seeds == (3, 1)
    with pytest.raises(ValueError, match="do not match 60 samples"):
        paired_difference(seeds[:, :10], sb, c)


def test_the_ratio_of_pooled_means():
    sa, sb, c = _case()
    iv = paired_ratio(sb, sa, c, n_boot=1000)  # b is about 0.01 worse on a mean of 0.1
    assert iv.value == pytest.approx(sb.sum() / sa.sum(), rel=1e-12)
    assert iv.low > 1.0 and iv.excludes(1.0) and iv.low <= iv.value <= iv.high
    exact = paired_ratio(2 * sa, sa, c, n_boot=200)
    assert exact.value == pytest.approx(2.0) and exact.low == pytest.approx(2.0) == exact.high


def test_paired_seeds_for_two_scorings_of_the_same_networks():
    """An ablation scores the same three networks twice. When the ablation scales every network's
    error by exactly 1.1, the ratio is 1.1 with no spread if the seeds are drawn together; drawn
    apart (as for two different models) the seed-to-seed spread widens it."""
    sa, _, c = _case(n=30)
    nets = np.stack([sa * f for f in (0.8, 1.0, 1.3)])  # three very different training seeds
    together = paired_ratio(1.1 * nets, nets, c, n_boot=500, paired_seeds=True)
    assert together.value == pytest.approx(1.1) and together.low == pytest.approx(1.1) == together.high
    apart = paired_ratio(1.1 * nets, nets, c, n_boot=500)
    assert apart.high - apart.low > 0.2
    same = paired_difference(nets, nets, c, n_boot=200, paired_seeds=True)
    assert (same.low, same.high) == (0.0, 0.0)
    with pytest.raises(ValueError, match="as many seeds on both sides"):
        paired_ratio(nets, nets[:2], c, paired_seeds=True)


def _slow_two_level_bootstrap(a, b, c, n_boot, rng):
    """The two-level bootstrap written as plainly as possible: per draw, resample the samples
    (shared), then each method's seeds, and average the drawn seeds' pooled MAEs."""
    out = []
    for _ in range(n_boot):
        idx = rng.integers(0, len(c), len(c))
        means = []
        for sums in (a, b):
            seeds = rng.integers(0, len(sums), len(sums))
            means.append(np.mean([sums[s][idx].sum() / c[idx].sum() for s in seeds]))
        out.append(means[0] - means[1])
    return np.percentile(out, [2.5, 97.5])


def test_several_seeds_on_both_sides_match_a_plain_loop():
    sa, sb, c = _case(n=25, seed=3)
    a = np.stack([sa + d * c for d in (-0.006, 0.001, 0.005)])
    b = np.stack([sb + d * c for d in (-0.003, 0.004)])
    got = paired_difference(a, b, c, n_boot=4000, seed=0)
    lo, hi = _slow_two_level_bootstrap(a, b, c, 4000, np.random.default_rng(7))
    assert got.value == pytest.approx(np.mean(a.sum(1)) / c.sum() - np.mean(b.sum(1)) / c.sum(), rel=1e-12)
    width = hi - lo
    assert got.low == pytest.approx(lo, abs=0.06 * width) and got.high == pytest.approx(hi, abs=0.06 * width)
    assert got.n_seeds == (3, 2)


def test_a_ratio_over_zero_has_no_value_and_no_interval():
    c = np.array([10.0, 10.0, 10.0])
    zero = paired_ratio(np.ones(3), np.zeros(3), c, n_boot=100)
    assert np.isnan(zero.value) and np.isnan(zero.low) and np.isnan(zero.high) and not zero.excludes(1.0)
