"""Comparisons over independent units (dbff.evaluation.evidence): per-world sums by hand, and
cluster-bootstrap intervals whose extremes can be computed by hand (with few worlds or seeds, the
extreme draws are likely enough to be the 2.5 % and 97.5 % percentiles)."""

from __future__ import annotations

import numpy as np
import pytest

from dbff.evaluation.evidence import best_of, compare, split_seed, unit_fields, world_sums, world_sums_of_samples
from dbff.evaluation.stats import paired_difference


def _row(per_sample_rgb: list[list[float]], per_sample_h: list[list[float]] | None = None) -> dict:
    h = per_sample_h or per_sample_rgb
    return {"per_sample": {"rgb_mae": {"all": per_sample_rgb, "20-30m": per_sample_rgb},
                           "height_mae": {"all": h, "20-30m": h}}}


def _world(rows: dict[str, dict], samples: int) -> dict:
    return {"tables": {"label": {"samples": samples, "rows": rows}}}


def test_split_seed():
    assert split_seed("UNet #2") == ("UNet", 2)
    assert split_seed("Baseline (NN fill)") == ("Baseline (NN fill)", None)
    assert split_seed("Bayes-UNet/e2 gated #10") == ("Bayes-UNet/e2 gated", 10)


def test_world_sums_add_up_each_worlds_samples_per_seed():
    per_world = {
        "w1": _world({"fill": _row([[1.0, 10], [2.0, 20]]), "M #0": _row([[0.5, 10], [1.0, 20]]),
                      "M #1": _row([[0.7, 10], [0.9, 20]])}, 2),
        "w2": _world({"fill": _row([[3.0, 30]]), "M #0": _row([[1.5, 30]]), "M #1": _row([[2.5, 30]])}, 1),
    }
    ws = world_sums(per_world)
    assert ws.worlds == ["w1", "w2"] and ws.samples == 3 and ws.seeds == {"fill": [None], "M": [0, 1]}
    np.testing.assert_array_equal(ws.sums["M"]["rgb_mae"]["all"], [[1.5, 1.5], [1.6, 2.5]])
    np.testing.assert_array_equal(ws.sums["fill"]["rgb_mae"]["all"], [[3.0, 3.0]])
    np.testing.assert_array_equal(ws.counts["rgb_mae"]["all"], [30, 30])
    assert ws.pooled("M", "rgb_mae", "all") == pytest.approx(((1.5 + 1.5) + (1.6 + 2.5)) / 2 / 60)
    with pytest.raises(ValueError, match="rows missing"):
        world_sums({**per_world, "w3": _world({"fill": _row([[1.0, 10]])}, 1)})


def test_two_worlds_one_seed_interval_spans_the_single_world_draws():
    # World A: a 10 / 100 cells, b 20 / 100; world B: both 30 / 100.
    per_world = {"A": _world({"a": _row([[10.0, 100]]), "b": _row([[20.0, 100]])}, 1),
                 "B": _world({"a": _row([[30.0, 100]]), "b": _row([[30.0, 100]])}, 1)}
    iv = compare(world_sums(per_world), "a", "b", "rgb_mae", "all")
    assert iv.value == pytest.approx(-0.05)  # (40 - 50) / 200
    # Draws: AA -0.1 (p 1/4), AB -0.05 (p 1/2), BB 0 (p 1/4): the percentiles are AA and BB.
    assert iv.low == pytest.approx(-0.1) and iv.high == pytest.approx(0.0)
    assert iv.n_samples == 2


def test_one_world_two_seeds_interval_spans_the_seed_draws():
    per_world = {"A": _world({"a #0": _row([[10.0, 100]]), "a #1": _row([[30.0, 100]]),
                              "b #0": _row([[20.0, 100]]), "b #1": _row([[20.0, 100]])}, 1)}
    iv = compare(world_sums(per_world), "a", "b", "rgb_mae", "all")
    # a's drawn seed mean is 0.1, 0.2 or 0.3 (p 1/4, 1/2, 1/4); b's is always 0.2.
    assert iv.value == pytest.approx(0.0) and iv.low == pytest.approx(-0.1) and iv.high == pytest.approx(0.1)


def test_the_world_is_the_unit_not_the_map():
    """Eight maps per world that share their world's error: the cluster interval is much wider
    than one that treats the 48 maps as independent, and it does not depend on how a world's
    error is spread over its maps."""
    rng = np.random.default_rng(0)
    per_world, iid_a, iid_b, cells = {}, [], [], []
    for w in range(6):
        effect = rng.normal(0.0, 0.05)
        a = [[(0.2 + effect + rng.normal(0, 0.002)) * 100, 100] for _ in range(8)]
        b = [[0.2 * 100, 100] for _ in range(8)]
        per_world[f"w{w}"] = _world({"a": _row(a), "b": _row(b)}, 8)
        iid_a += [x[0] for x in a]
        iid_b += [x[0] for x in b]
        cells += [100] * 8
    ws = world_sums(per_world)
    cluster = compare(ws, "a", "b", "rgb_mae", "all")
    iid = paired_difference(np.array(iid_a), np.array(iid_b), np.array(cells))
    assert cluster.value == pytest.approx(iid.value)
    assert (cluster.high - cluster.low) > 2.0 * (iid.high - iid.low)
    # The same world totals spread differently over the maps: the same interval.
    moved = {k: _world({"a": _row([[sum(x[0] for x in v["tables"]["label"]["rows"]["a"]["per_sample"]["rgb_mae"]["all"]), 800]]),
                        "b": _row([[160.0, 800]])}, 8) for k, v in per_world.items()}
    again = compare(world_sums(moved), "a", "b", "rgb_mae", "all")
    assert (again.value, again.low, again.high) == pytest.approx((cluster.value, cluster.low, cluster.high))


def test_best_of_and_unit_fields():
    per_world = {"A": _world({"nn": _row([[10.0, 100]], [[5.0, 100]]), "pp": _row([[8.0, 100]], [[6.0, 100]]),
                              "M #0": _row([[7.0, 100]]), "M #1": _row([[7.0, 100]])}, 3)}
    ws = world_sums(per_world)
    assert best_of(ws, ["nn", "pp"], "rgb_mae", "all") == "pp"
    assert best_of(ws, ["nn", "pp"], "height_mae", "all") == "nn"
    assert unit_fields(ws, "M", "pp") == {"unit": "world x seed", "n_independent": 1, "n_worlds": 1, "n_seeds": [2, 1],
                                          "n_samples": 3}
    assert unit_fields(ws, "nn", "pp")["unit"] == "world"


def test_world_sums_of_samples():
    s, c = world_sums_of_samples([[1, 10], [2, 20], [3, 30]], [2, 1])
    np.testing.assert_array_equal(s, [3, 3]) and np.testing.assert_array_equal(c, [30, 30])
    with pytest.raises(ValueError, match="3 samples, but the worlds hold 4"):
        world_sums_of_samples([[1, 10], [2, 20], [3, 30]], [2, 2])
