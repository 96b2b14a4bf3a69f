"""Table I: the nearest-neighbour baseline against brute force, and evaluate() / `dbff evaluate` on
the tiny simulated store with toy predictors (an identity on the input, a label-copying oracle)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import yaml

from conftest import run_dbff
from dbff.dataset.tensors import model_input, model_target
from dbff.dataset.torch_dataset import BevPairDataset, collate_pairs
from dbff.evaluation.scoring import FILL_ROW, INPUT_ROW, Method, nearest_fill, nn_fill, sample_indices
from dbff.evaluation.table1 import evaluate, paired_intervals, tables_from_json
from dbff.models.inception import FidExtractor, fid_extractor
from dbff.sections import EvalConfig

torch.set_num_threads(2)


def test_nearest_fill_matches_brute_force():
    rng = np.random.default_rng(0)
    values = rng.random((2, 12, 15))
    observed = rng.random((12, 15)) < 0.2
    got = nearest_fill(torch.from_numpy(values), torch.from_numpy(observed)).numpy()
    obs_rc = np.argwhere(observed)
    for i in range(12):
        for j in range(15):
            if observed[i, j]:
                assert (got[:, i, j] == values[:, i, j]).all()
                continue
            d = np.hypot(obs_rc[:, 0] - i, obs_rc[:, 1] - j)
            nearest = obs_rc[d == d.min()]  # ties: any of the equally near cells is right
            assert any((got[:, i, j] == values[:, r, c]).all() for r, c in nearest), (i, j)


def test_nn_fill_uses_each_layers_own_mask():
    x = torch.zeros(1, 6, 4, 5)
    x[0, :3, 0, 0] = torch.tensor([0.1, 0.2, 0.3])
    x[0, 4, 0, 0] = 1.0  # stereo saw (0, 0) only
    x[0, 3, 3, 4] = 0.7
    x[0, 5, 3, 4] = 1.0  # LiDAR saw (3, 4) only
    y = nn_fill(x)
    assert torch.allclose(y[0, :3], torch.tensor([0.1, 0.2, 0.3]).view(3, 1, 1).expand(3, 4, 5))
    assert torch.allclose(y[0, 3], torch.full((4, 5), 0.7))
    assert torch.equal(nn_fill(torch.zeros(1, 6, 3, 3)), torch.zeros(1, 4, 3, 3))  # nothing observed: unchanged


def _oracle(store, max_samples):
    """A predictor that returns the label of whichever evaluated sample it is given."""
    ds = BevPairDataset(store, with_truth=False)
    pairs = []
    for i in sample_indices(len(ds), max_samples):
        p = collate_pairs([ds[i]])
        pairs.append((model_input(p.input), model_target(p.label)[0]))

    def predict(x):
        for xi, yi in pairs:
            if torch.equal(xi, x):
                return yi.clone()
        raise AssertionError("oracle: unknown input")

    return predict


class FirstFeatures(torch.nn.Module):
    """The first 64 pool features of the FID InceptionV3: 16 eigen-decompositions of 2048 x 2048
    covariance products would take minutes on a loaded 2-core machine."""

    num_features = 64

    def __init__(self):
        super().__init__()
        self.net = fid_extractor("random", resize_to=None).net

    def forward(self, x):
        return self.net(x)[:, :self.num_features]


def test_evaluate_writes_table_i_with_every_row(tiny_store, tmp_path):
    cfg = EvalConfig(max_samples=2, fid_tile=80, fid_max_tiles_per_map=1, fills=["nn"])
    methods = [Method("identity", lambda x: x[:, :4].clone()), Method("oracle", _oracle(tiny_store, 2))]
    out = tmp_path / "eval"
    fx = FidExtractor(FirstFeatures(), "InceptionV3 first 64 pool features, RANDOM init", None, False)
    result = evaluate([], [tiny_store], out, cfg, progress=False, methods=methods, print_table=False, extractor=fx)
    data = json.loads((out / "table1.json").read_text())
    md = (out / "table1.md").read_text()
    assert yaml.safe_load((out / "config.yaml").read_text())["evaluate"]["max_samples"] == 2
    names = [INPUT_ROW, FILL_ROW, "identity", "oracle"]
    assert set(data["tables"]) == {"label", "truth"}  # the simulated store has truth
    for table in data["tables"].values():
        assert list(table["rows"]) == names and table["samples"] == 2
        assert table["fid_tiles"]["rgb"] >= 2 and table["fid_tiles"]["height"] >= 2
    for name in names:
        # Main and split tables, and (but for the reference) the paired comparison, label and truth.
        assert md.count(f"| {name} |") == (4 if name == FILL_ROW else 6), name
    assert "FID feature extractor: InceptionV3" in md and "RANDOM" in md and "[-3, 3] m" in md

    rows = data["tables"]["label"]["rows"]
    oracle = rows["oracle"]
    assert oracle["rgb_mae"] == 0.0 and oracle["height_mae_m"] == 0.0
    assert oracle["rgb_ssim"] == pytest.approx(1.0, abs=1e-6) and oracle["height_ssim"] == pytest.approx(1.0, abs=1e-6)
    assert abs(oracle["rgb_fid"]) < 1e-6 and abs(oracle["height_fid"]) < 1e-6
    assert all(v in (0.0, None) for s in oracle["mae_splits"].values() for v in s.values())
    # The identity is the input baseline; the fill changes only the input's holes.
    base, ident, fill = rows[INPUT_ROW], rows["identity"], rows[FILL_ROW]
    for k in ("rgb_mae", "rgb_ssim", "height_mae_m", "height_ssim", "rgb_fid", "height_fid"):
        assert ident[k] == pytest.approx(base[k], rel=1e-9, abs=1e-12), k
    for mod in ("rgb", "height"):
        assert fill["mae_splits"][mod]["input_observed"] == pytest.approx(base["mae_splits"][mod]["input_observed"])
    assert base["parameters"] is None
    # The 12 m tiny grid has no cell beyond 20 m: that bin is empty (null), the others are scored.
    assert base["mae_splits"]["rgb"]["20-30m"] is None and base["mae_splits"]["rgb"]["0-6m"] > 0
    truth = data["tables"]["truth"]["rows"]["oracle"]
    assert truth["height_mae_m"] > 0 and math.isfinite(truth["rgb_ssim"])  # the label is not the truth

    # Per-sample records pool back to the table's numbers; the paired comparison uses them.
    for row in rows.values():
        for mod, key in (("rgb", "rgb_mae"), ("height", "height_mae_m")):
            per = np.asarray(row["per_sample"][f"{mod}_mae"]["all"], float)
            assert per.shape == (2, 2) and per[:, 0].sum() / per[:, 1].sum() == pytest.approx(row[key], rel=1e-12)
        ssim = np.asarray(row["per_sample"]["ssim"]["rgb"], float)
        assert ssim[:, 0].sum() / ssim[:, 1].sum() == pytest.approx(row["rgb_ssim"], rel=1e-12)
    paired = paired_intervals(result.tables["label"], FILL_ROW)
    fill_mae = rows[FILL_ROW]["rgb_mae"]
    oracle_iv = paired["oracle"]["RGB MAE"]
    # The oracle's error is 0 on every sample: the difference is minus the fill's, whatever the draw.
    assert oracle_iv.value == pytest.approx(-fill_mae) and oracle_iv.high < 0
    assert "RGB MAE, far bin" not in paired["oracle"]  # the 12 m grid has no cell in 20-30 m
    assert "| Baseline (input) |" in md.split("against the NN fill")[1]


def test_cli_evaluate_baselines_on_strips(tiny_store, tmp_path):
    out = tmp_path / "cli"
    res = run_dbff("evaluate", "--data", tiny_store, "--out", out, "--max-samples", "1", "--strip-rows", "64",
                   "--set", "evaluate.fid=false")
    assert res.returncode == 0, res.stderr
    md = (out / "table1.md").read_text()
    assert INPUT_ROW in md and FILL_ROW in md and "strips of 64 rows" in md and "FID not computed" in md
    bad = run_dbff("evaluate", "--data", tiny_store, "--out", out, "--set", "evaluate.fid_tile=4")
    assert bad.returncode == 2 and "evaluate.fid_tile" in bad.stderr


def test_evaluate_without_ssim_scores_the_same_mae_and_no_ssim(tiny_store, tmp_path):
    """``evaluate.ssim: false`` (the quality benchmark's doses and ablations, read by their MAE):
    every MAE and per-sample record as with SSIM, bit for bit; SSIM missing, not a number."""
    methods = [Method("identity", lambda x: x[:, :4].clone())]
    runs = {}
    for ssim in (True, False):
        cfg = EvalConfig(max_samples=2, fid=False, fills=["nn"], ssim=ssim)
        evaluate([], [tiny_store], tmp_path / str(ssim), cfg, progress=False, methods=methods, print_table=False)
        runs[ssim] = json.loads((tmp_path / str(ssim) / "table1.json").read_text())
    for target, table in runs[True]["tables"].items():
        for name, row in table["rows"].items():
            off = runs[False]["tables"][target]["rows"][name]
            for k in ("rgb_mae", "height_mae_m", "mae_splits", "cells"):
                assert off[k] == row[k], (target, name, k)
            assert off["per_sample"]["rgb_mae"] == row["per_sample"]["rgb_mae"]
            assert off["per_sample"]["height_mae"] == row["per_sample"]["height_mae"]
            assert math.isfinite(row["rgb_ssim"]) and off["rgb_ssim"] is None and off["height_ssim"] is None
            assert off["per_sample"]["ssim"] == {} and row["per_sample"]["ssim"]["rgb"]
    table = tables_from_json(runs[False])["label"]
    paired = paired_intervals(table, FILL_ROW)
    assert "RGB MAE" in paired["identity"] and "RGB SSIM" not in paired["identity"]
    off, on = ((tmp_path / str(k) / "table1.md").read_text() for k in (False, True))
    assert "nan" not in off.lower() and off.count("n/a") > on.count("n/a")  # the SSIM cells read n/a
