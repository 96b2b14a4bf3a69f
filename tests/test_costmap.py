"""Costmap (Table II): MLP structure, frozen stage-1 features, the held-out split, training and
evaluation on the tiny store (against quantities recomputed from the store), and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import fake_checkpoint, run_dbff
from dbff.dataset.store import DatasetStore
from dbff.dataset.tensors import model_input
from dbff.dataset.torch_dataset import BevPairDataset
from dbff.downstream.costmap import _select_split, _split, load_costmap, train_costmap
from dbff.downstream.costnet import CostMLP, FrozenEncoder, _fit, predict_costs, prediction_input, speed_features, truth_input
from dbff.downstream.costs import label_store, labelled_slots, read_costs, speed_bin
from dbff.downstream.sections import CostmapConfig
from dbff.downstream.table2 import ORACLE_ROW, RAW_ROW, SPEED_ROW, evaluate_costmap
from dbff.models import create_model, proximal_px_for

# The trained costmap (`trained`, over a minute) is shared: one test worker runs this module.
pytestmark = pytest.mark.xdist_group("costmap")

torch.set_num_threads(2)
TINY_CFG = CostmapConfig(steps=60, batch_cells=1024, cells_per_sample=512)


def _bayes(proximal_cols: int) -> torch.nn.Module:
    torch.manual_seed(0)
    return create_model("bayes-unet-e2", base_channels=4, proximal_px=proximal_px_for(proximal_cols))


def test_speed_features_and_mlp_structure():
    f = speed_features(torch.tensor([0.0, 10.0, 40.0, -10.0]))
    assert f.shape == (4, 5)
    assert f[0, 0] == 0 and f[1, 0] == pytest.approx(0.5) and f[2, 0] == 1 and torch.equal(f[1], f[3])
    mlp = CostMLP(8, hidden=16)
    kinds = [type(m).__name__ for m in mlp.net]
    assert kinds == ["Linear", "BatchNorm1d", "ReLU", "Linear", "BatchNorm1d", "ReLU", "Linear"]
    out = mlp(torch.randn(32, 8), torch.rand(32) * 12)
    assert out.shape == (32,) and (out >= 0).all() and (out <= 1).all()


def test_frozen_encoder_is_stage_one_of_encode_and_inputs_follow_the_convention():
    model = _bayes(60)
    enc = FrozenEncoder(model, rows=20)
    x = torch.randn(1, 6, 20, 100)
    f = enc(x)
    assert f.shape == (1, model.stage_channels[0], 20, 100) and not f.requires_grad
    torch.testing.assert_close(f, model.encode(x)[0])
    assert enc.band(60) == slice(20, 40) and FrozenEncoder(model).band(60) == slice(0, 60)
    y = torch.tensor([[2.0, -3.0, 0.5, 1.7]]).view(1, 4, 1, 1)
    xp = prediction_input(y)
    assert xp.view(-1).tolist() == pytest.approx([1.0, -1.0, 0.5, 1.7, 1.0, 1.0])
    xt, known = truth_input(torch.full((1, 3, 1, 2), 1.0), torch.tensor([[[1.0, float("nan")]]]))
    assert known.tolist() == [[[True, False]]]
    assert xt[0, :, 0, 0].tolist() == [1.0, 1.0, 1.0, 0.5, 1.0, 1.0] and xt[0, :, 0, 1].abs().sum() == 0


def test_held_out_middle_leaves_a_window_between_train_and_held_out():
    t = np.arange(0.0, 20.0, 0.05)
    cfg = CostmapConfig(val_fraction=0.25)
    train, held = _split(t, np.zeros(t.shape, np.int64), ["s:r"], cfg, margin_s=1.0)
    assert not (train & held).any()
    assert t[held].min() == pytest.approx(7.5, abs=0.05) and t[held].max() == pytest.approx(12.5, abs=0.05)
    # Every training time is at least one window (1 s) from every held-out time.
    assert np.abs(t[train][:, None] - t[held][None, :]).min() > 1.0
    assert train.sum() + held.sum() == pytest.approx(t.size - 2 * 20, abs=2)
    runs_train, runs_held = _split(t, (t > 10).astype(np.int64), ["s:a", "s:b"], CostmapConfig(val_runs=["b"]), 1.0)
    assert (runs_held == (t > 10)).all() and (runs_train == (t <= 10)).all()


def test_selection_slice_comes_from_training_cells_only():
    t = np.arange(0.0, 20.0, 0.05)
    cfg = CostmapConfig(val_fraction=0.25)
    one = np.zeros(t.shape, np.int64)
    train = (t < 6.0) | (t > 14.5)
    fit, sel = _select_split(t, one, train, 0.25, margin_s=1.0)
    assert not (sel & ~train).any() and not (fit & ~train).any() and not (fit & sel).any()
    # One run: the middle quarter of its longest training stretch (0-5.95 s, not 14.55-19.95 s),
    # one IMU window clear of the fitted cells.
    assert t[sel].min() == pytest.approx(2.23, abs=0.06) and t[sel].max() == pytest.approx(3.72, abs=0.06)
    assert fit.sum() == train.sum() - sel.sum() - 40
    assert np.abs(t[fit][:, None] - t[sel][None, :]).min() > 1.0
    # Several runs: whole runs select (the last quarter of them), nothing is dropped.
    runs = (np.arange(t.size) % 4).astype(np.int64)
    train4, _ = _split(t, runs, ["s:a", "s:b", "s:c", "s:d"], cfg, margin_s=1.0)
    fit4, sel4 = _select_split(t, runs, train4, 0.25, margin_s=1.0)
    assert (sel4 == (train4 & (runs == 3))).all() and (fit4 == (train4 & (runs != 3))).all()
    f0, s0 = _select_split(t, one, train, 0.0, margin_s=1.0)
    assert (f0 == train).all() and not s0.any()


def test_standardisation_is_the_training_statistics_and_removes_feature_scale():
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(2000, 6, generator=gen) * torch.tensor([1e-3, 0.1, 1.0, 3.0, 0.5, 0.0]) + 2.0
    mlp = CostMLP(6, hidden=8).eval()
    mlp.standardise_with(X)
    torch.testing.assert_close(mlp.feat_mean, X.mean(0))
    std = X.std(0)
    floor = 0.1 * std.median()
    torch.testing.assert_close(mlp.feat_std, torch.where(std < floor, floor, std))
    # The same MLP standardised with shifted and rescaled features predicts the same costs from
    # them (one scale for all channels: the floor is relative to the median channel).
    a, b = 10.0, torch.tensor([-1.0, 4.0, 0.0, 2.0, 1.0, 5.0])
    v = torch.rand(2000, generator=gen) * 12
    ref = mlp(X, v)
    mlp.standardise_with(X * a + b)
    torch.testing.assert_close(mlp(X * a + b, v), ref, rtol=1e-4, atol=1e-5)


def test_early_stopping_keeps_the_best_selection_step():
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(4096, 4, generator=gen)
    V = torch.rand(4096, generator=gen) * 12
    Y = torch.sigmoid(2 * X[:, 0])
    # The selection cells' costs run the other way: the better the fit, the worse the selection
    # MAE, so the first evaluation is the best and training stops `patience` evaluations later.
    Xs, Vs = X[:1024], V[:1024]
    Ys = 1 - torch.sigmoid(2 * Xs[:, 0])
    cfg = CostmapConfig(steps=400, batch_cells=256, lr=1e-2, eval_every=10, patience=3)
    torch.manual_seed(0)
    mlp = CostMLP(4, hidden=16)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matmuls: threads only contend on shared cores
    try:
        fl = _fit(mlp, torch.optim.Adam(mlp.parameters(), lr=cfg.lr), X, V, Y, cfg, torch.Generator().manual_seed(0),
                  (Xs, Vs, Ys))
    finally:
        torch.set_num_threads(threads)
    steps, maes = zip(*fl.select_mae)
    assert fl.best_step == steps[int(np.argmin(maes))]
    assert fl.steps_run < cfg.steps and fl.steps_run == steps[-1]
    assert len(steps) == list(steps).index(fl.best_step) + 1 + cfg.patience
    # The weights kept are the best step's: their selection MAE is the logged minimum.
    got = float((predict_costs(mlp, Xs, Vs) - Ys).abs().mean())
    assert got == pytest.approx(min(maes), abs=1e-6) and not mlp.training
    # Without a selection slice: every step runs and the last one is kept.
    mlp2 = CostMLP(4, hidden=16)
    fl2 = _fit(mlp2, torch.optim.Adam(mlp2.parameters()), X, V, Y, CostmapConfig(steps=30, batch_cells=256, eval_every=20),
               torch.Generator().manual_seed(0))
    assert fl2.best_step == fl2.steps_run == 30 and fl2.select_mae == [] and [s for s, _ in fl2.loss] == [20, 30]


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, tiny_store) -> Path:
    path = tmp_path_factory.mktemp("costmap") / "tiny.zarr"
    shutil.copytree(tiny_store, path)
    label_store(path, progress=False)
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, labelled) -> tuple[Path, torch.nn.Module]:
    model = _bayes(DatasetStore.open(labelled).grid.proximal_cols)
    out = tmp_path_factory.mktemp("costmap_train")
    return train_costmap(model, [labelled], out, TINY_CFG, progress=False), model


def test_training_writes_a_self_contained_checkpoint(trained, labelled):
    path, model = trained
    summary = json.loads((path.parent / "train_summary.json").read_text())
    assert summary["cells_train"] > 0 and summary["cells_held_out"] > 0
    assert 0 <= summary["held_out_mae_mlp"] <= 1 and 0 <= summary["held_out_mae_constant"] <= 1
    assert (path.parent / "config.yaml").is_file()
    # One drive: the selection slice is carved from the middle of its training stretch.
    assert summary["cells_select"] > 0 and summary["cells_fit"] + summary["cells_select"] <= summary["cells_train"]
    # When the cells left to fit after the slice are fewer than a quarter batch, training falls
    # back to all training cells and keeps the last step: a batch just large enough for that.
    import dataclasses

    big_batch = dataclasses.replace(TINY_CFG, batch_cells=4 * (summary["cells_fit"] + 1))
    greedy = train_costmap(model, [labelled], path.parent.parent / "greedy", big_batch, progress=False)
    fallback = json.loads((greedy.parent / "train_summary.json").read_text())
    assert fallback["cells_fit"] == fallback["cells_train"] and fallback["cells_select"] == 0
    assert fallback["selected_step"] == fallback["steps_run"] == TINY_CFG.steps
    cm = load_costmap(path)
    # The MLP's feature standardisation travels in the checkpoint (fitted, not the identity).
    ck = torch.load(path, weights_only=True)
    torch.testing.assert_close(cm.mlp.feat_std, ck["mlp"]["state_dict"]["feat_std"])
    assert not torch.equal(cm.mlp.feat_mean, torch.zeros_like(cm.mlp.feat_mean))
    assert not torch.equal(cm.mlp.feat_std, torch.ones_like(cm.mlp.feat_std))
    # A version-1 checkpoint (no standardisation) still loads, with the identity.
    ck["version"] = 1
    for k in ("feat_mean", "feat_std"):
        del ck["mlp"]["state_dict"][k]
    torch.save(ck, path.parent / "v1.pt")
    v1 = load_costmap(path.parent / "v1.pt")
    assert torch.equal(v1.mlp.feat_std, torch.ones_like(v1.mlp.feat_std)) and not v1.mlp.feat_mean.any()
    # The frozen encoder is the given model's (weights travel in the checkpoint).
    x = model_input(BevPairDataset(labelled)[0].label)
    torch.testing.assert_close(cm.encoder(x), model.eval().encode(x)[0])
    assert cm.info["cost_stats"]["source"] == "fit" and cm.info["encoder"]["name"] == "bayes-unet-e2"


def test_evaluation_tables_and_the_map_free_checks(trained, labelled, tmp_path):
    path, model = trained
    # A "held-out" store labelled with the training store's statistics (as the demo labels its test drive).
    held = tmp_path / "held.zarr"
    shutil.copytree(labelled, held)
    label_store(held, stats=labelled, overwrite=True, progress=False)
    unet = create_model("unet", base_channels=4)
    res = evaluate_costmap(path, [model, unet], [held], tmp_path / "eval", max_samples=4, progress=False)
    assert list(res.table2) == [RAW_ROW, "Bayes-UNet/e2", "UNet"]
    for table in (res.table2, res.vs_truth, res.sparse):
        for row in table.values():
            for b in ("0-4", "4-8", ">8"):
                assert row[b]["mae"] is None or 0 <= row[b]["mae"] <= 1
    md = (tmp_path / "eval" / "table2.md").read_text()
    assert "0.1238" in md and "Raw (input)" in md and "constant" in md
    data = json.loads((tmp_path / "eval" / "table2.json").read_text())
    assert data["table2"][RAW_ROW] == json.loads(json.dumps(res.table2[RAW_ROW]))
    # The constant predictor's sparse MAE, recomputed from the store: the same cells (labelled
    # and observed by the label in RGB and height), the training mean from the checkpoint.
    mean = load_costmap(path).baselines.constant
    store = DatasetStore.open(held)
    slots = labelled_slots(store)
    slots = slots[np.unique(np.round(np.linspace(0, len(slots) - 1, 4)).astype(int))]
    baselines = load_costmap(path).baselines
    err, err_speed, err_oracle, bins = [], [], [], []
    for slot in slots:
        c = read_costs(store, int(slot))
        lab = store.read_layers("label", int(slot))
        m = np.isfinite(c.cost) & lab["mask_stereo"] & lab["mask_lidar"]
        cost = c.cost[m].astype(np.float64)
        err.append(np.abs(mean - cost))
        err_speed.append(np.abs(baselines.speed_only(c.speed_mps[m]) - cost))
        cls = store.read_layers("truth", int(slot))["cls"][m]
        err_oracle.append(np.abs(baselines.class_oracle(c.speed_mps[m], cls) - cost))
        bins.append(speed_bin(c.speed_mps[m]))
    err, err_speed, err_oracle, bins = map(np.concatenate, (err, err_speed, err_oracle, bins))
    for b, name in enumerate(("0-4", "4-8", ">8")):
        got = res.sparse["constant"][name]
        assert got["cells"] == int((bins == b).sum())
        if got["cells"]:
            assert got["mae"] == pytest.approx(err[bins == b].mean(), rel=1e-6)
            assert res.sparse[SPEED_ROW][name]["mae"] == pytest.approx(err_speed[bins == b].mean(), rel=1e-6)
            assert res.sparse[ORACLE_ROW][name]["mae"] == pytest.approx(err_oracle[bins == b].mean(), rel=1e-6)
    # The paired intervals: per feature row and map-free predictor, the pooled difference (the
    # same cells) inside its interval, and a plain sentence for each in the markdown.
    vs = res.sparse_vs_baselines
    assert set(vs) == {"Label (future fusion)", RAW_ROW, "Bayes-UNet/e2", "UNet"}
    for row, refs in vs.items():
        assert set(refs) == {"constant", SPEED_ROW, ORACLE_ROW}
        for ref, d in refs.items():
            assert d["value"] == pytest.approx(res.sparse[row]["all"]["mae"] - res.sparse[ref]["all"]["mae"], abs=1e-9)
            assert d["ci"][0] <= d["value"] <= d["ci"][1] and d["n_samples"] == len(slots)
            assert d["lower"] == (d["ci"][1] < 0)
    assert "## Do the map features carry cost information?" in md and "through Bayes-UNet/e2's encoder" in md


@pytest.mark.slow  # subprocesses: about 40 s on the loaded 2 cores
def test_cli_train_and_evaluate_on_the_tiny_store(labelled, tmp_path):
    grid = DatasetStore.open(labelled).grid
    ckpt = fake_checkpoint(tmp_path / "bayes.ckpt", _bayes(grid.proximal_cols), grid)
    res = run_dbff("costmap", "train", ckpt, "--data", labelled, "--out", tmp_path / "cm",
                   "--set", "costmap.steps=20", "--set", "costmap.cells_per_sample=256", "--set", "costmap.max_samples=4",
                   "--set", "costmap.batch_cells=128")
    assert res.returncode == 0, res.stderr
    res = run_dbff("costmap", "evaluate", tmp_path / "cm", "--data", labelled, "--model", ckpt,
                   "--out", tmp_path / "eval", "--max-samples", "2")
    assert res.returncode == 0, res.stderr
    assert "Table II" in res.stdout and (tmp_path / "eval" / "table2.md").is_file()
    bad = run_dbff("costmap", "train", ckpt, "--data", tmp_path / "missing.zarr", "--out", tmp_path / "x")
    assert bad.returncode == 2 and "missing.zarr" in bad.stderr and "Traceback" not in bad.stderr


def test_map_free_baselines_against_hand_computed_bins():
    from dbff.downstream.baselines import Baselines, SpeedCurve

    # Bins of 0.5 m/s: [0, 0.5) holds costs 0.1, 0.3 and 0.35 (median 0.3, mean 0.25), [1.0, 1.5)
    # holds 0.6; [0.5, 1.0) is empty.
    speed = np.array([0.1, 0.2, 0.4, 1.2])
    cost = np.array([0.35, 0.1, 0.3, 0.6])
    curve = SpeedCurve.fit(speed, cost, min_cells=1)
    assert curve.centres == [0.25, 1.25] and curve.values == pytest.approx([0.3, 0.6])
    assert SpeedCurve.fit(speed, cost, min_cells=1, statistic="mean").values == pytest.approx([0.25, 0.6])
    # Linear between bin centres, flat beyond them.
    assert curve(np.array([0.0, 0.25, 0.75, 1.25, 9.0])) == pytest.approx([0.3, 0.3, 0.45, 0.6, 0.6])
    assert SpeedCurve.fit(speed, cost, min_cells=4) is None
    # Per class: class 1 has its own curve (>= MIN_CELLS cells), class 2 too few and falls back
    # to the global curve.
    rng = np.random.default_rng(0)
    v = rng.uniform(0, 4, 300)
    cls = np.where(np.arange(300) < 290, 1, 2)
    y = np.where(cls == 1, 0.8, 0.1) + 0.0 * v
    b = Baselines.fit(v, y, cls)
    assert set(b.by_class) == {1} and b.constant == pytest.approx(0.8) and b.statistic == "median"
    assert Baselines.fit(v, y, cls, statistic="mean").constant == pytest.approx(y.mean())
    got = b.class_oracle(np.array([1.0, 1.0]), np.array([1, 2]))
    assert got[0] == pytest.approx(0.8) and got[1] == pytest.approx(b.speed_only(np.array([1.0]))[0])
    again = Baselines.from_dict(json.loads(json.dumps(b.to_dict())))
    assert again.class_oracle(v, cls) == pytest.approx(b.class_oracle(v, cls)) and again.statistic == "median"
    # The speed-only curve uses only bins of at least MIN_CELLS cells: three cells of cost 5 at
    # 3.1 m/s do not pull the curve there (it was fitted with every bin).
    from dbff.downstream.baselines import MIN_CELLS

    v2 = np.concatenate([np.full(MIN_CELLS, 1.2), np.full(MIN_CELLS, 2.2), np.full(3, 3.1)])
    y2 = np.concatenate([np.full(MIN_CELLS, 0.2), np.full(MIN_CELLS, 0.4), np.full(3, 5.0)])
    thin = Baselines.fit(v2, y2)
    assert thin.speed.centres == [1.25, 2.25] and thin.speed_only(np.array([3.1]))[0] == pytest.approx(0.4)
    assert Baselines.fit(v2[-3:], y2[-3:]).speed.centres == [3.25]  # too thin for any bin: every bin
    # A costmap written before the statistic was a choice holds means under "means".
    old = Baselines.from_dict({"constant": 0.2, "speed": {"centres": [0.25], "means": [0.4]}, "by_class": {}})
    assert old.statistic == "mean" and old.speed_only(np.array([3.0]))[0] == pytest.approx(0.4)


@pytest.mark.parametrize("loss, target", [("l1", "median"), ("mse", "mean")])
def test_the_cost_mlp_fits_the_statistic_of_its_loss(loss, target):
    """Costs that carry nothing the features could know (80 % of cells 0.1, 20 % 0.9): an L1 fit
    predicts their median, an MSE fit their mean (0.26), the constants the baselines use."""
    from dbff.downstream.costnet import fit_cost_mlp
    from dbff.downstream.sections import CostmapConfig

    rng = np.random.default_rng(0)
    n = 20000
    X = torch.from_numpy(rng.normal(size=(n, 4)).astype(np.float32))
    V = np.full(n, 3.0, np.float32)
    Y = np.where(rng.random(n) < 0.2, 0.9, 0.1).astype(np.float32)
    cfg = CostmapConfig(steps=400, batch_cells=2048, loss=loss, lr=3e-3)
    mlp, _, _ = fit_cost_mlp(X, V, Y, np.ones(n, bool), np.zeros(n, bool), cfg, torch.device("cpu"))
    with torch.no_grad():
        pred = float(mlp(X[:4000], torch.from_numpy(V[:4000])).mean())
    want = float(np.median(Y) if target == "median" else Y.mean())
    assert pred == pytest.approx(want, abs=0.04), (loss, pred, want)


def test_each_model_through_its_own_encoder(trained, labelled, tmp_path):
    """The own-encoder Table II: each pair scored alone, its rows gathered; the sparse labels are
    the same for every model, so those columns compare models on one ground truth."""
    from dbff.downstream.table2 import evaluate_own_encoders

    bayes_costmap, bayes = trained
    unet = create_model("unet", base_channels=4)
    unet_costmap = train_costmap(unet, [labelled], tmp_path / "unet_mlp", TINY_CFG, progress=False)
    out = tmp_path / "own"
    results = evaluate_own_encoders([(bayes_costmap, bayes), (unet_costmap, unet)], [labelled], out, max_samples=3,
                                    progress=False)
    assert list(results) == ["Bayes-UNet/e2", "UNet"]
    data = json.loads((out / "table2_own.json").read_text())
    for name, res in results.items():
        assert res.info["encoder_model"] == {"Bayes-UNet/e2": "bayes-unet-e2", "UNet": "unet"}[name]
        assert data[name]["model_row"] == json.loads(json.dumps(res.table2[name]))  # its own row, through its encoder
        assert (out / name.replace("/", "_") / "table2.md").is_file()
        assert data[name]["sparse_mae"]["speed only"] == pytest.approx(res.sparse["speed only"]["all"]["mae"])
    md = (out / "table2_own.md").read_text()
    assert "each model through its own encoder" in md and "Raw (input), through UNet's encoder" in md


def test_sparse_comparisons_resample_whole_stores():
    """With two stores (one drive each) the interval's unit is the store: its extremes are the
    two stores' own differences (each drawn twice with probability 1/4); with one store, samples."""
    from dbff.downstream.table2 import _Acc

    acc = _Acc()
    for store, err_a, err_b in (("s1", 0.1, 0.3), ("s2", 0.2, 0.2)):
        for slot in range(3):
            acc.add("sparse", "mlp", 0, np.full(10, err_a), (store, slot))
            acc.add("sparse", "speed only", 0, np.full(10, err_b), (store, slot))
    d = acc.versus("sparse", ["mlp"], ["speed only"])["mlp"]["speed only"]
    assert d["unit"] == "store (one drive)" and d["n_independent"] == 2 and d["n_samples"] == 6
    assert d["value"] == pytest.approx(-0.1) and d["ci"] == pytest.approx([-0.2, 0.0])
    one = _Acc()
    for slot in range(4):
        one.add("sparse", "mlp", 0, np.full(10, 0.1 + 0.01 * slot), ("s1", slot))
        one.add("sparse", "speed only", 0, np.full(10, 0.3), ("s1", slot))
    d = one.versus("sparse", ["mlp"], ["speed only"])["mlp"]["speed only"]
    assert d["unit"].startswith("sample") and d["n_independent"] == 4
