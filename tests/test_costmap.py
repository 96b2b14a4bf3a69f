"""Costmap (Table II): MLP structure, frozen stage-1 features, the held-out split, training and
evaluation on the tiny store (against quantities recomputed from the store), and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_dbff
from dbff.costmap import (
    RAW_ROW, CostMLP, CostmapConfig, FrozenEncoder, _split, evaluate_costmap, load_costmap, prediction_input,
    speed_features, train_costmap, truth_input,
)
from dbff.costs import label_store, labelled_slots, read_costs, speed_bin
from dbff.data import BevPairDataset
from dbff.models import create_model, proximal_px_for
from dbff.store import DatasetStore
from dbff.tensors import model_input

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
    assert 0 <= summary["held_out_mae_mlp"] <= 1 and 0 <= summary["held_out_mae_constant_mean"] <= 1
    assert (path.parent / "config.yaml").is_file()
    cm = load_costmap(path)
    # The frozen encoder is the given model's (weights travel in the checkpoint).
    x = model_input(BevPairDataset(labelled)[0].label)
    torch.testing.assert_close(cm.encoder(x), model.eval().encode(x)[0])
    assert cm.info["cost_stats"]["source"] == "fit" and cm.info["encoder"]["name"] == "bayes-unet-e2"


def test_evaluation_tables_and_the_constant_mean_check(trained, labelled, tmp_path):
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
    assert "0.1238" in md and "Raw (input)" in md and "constant mean" in md
    data = json.loads((tmp_path / "eval" / "table2.json").read_text())
    assert data["table2"][RAW_ROW] == json.loads(json.dumps(res.table2[RAW_ROW]))
    # The constant predictor's sparse MAE, recomputed from the store: the same cells (labelled
    # and observed by the label in RGB and height), the training mean from the checkpoint.
    mean = load_costmap(path).info["summary"]["train_mean_cost"]
    store = DatasetStore.open(held)
    slots = labelled_slots(store)
    slots = slots[np.unique(np.round(np.linspace(0, len(slots) - 1, 4)).astype(int))]
    err, bins = [], []
    for slot in slots:
        c = read_costs(store, int(slot))
        lab = store.read_layers("label", int(slot))
        m = np.isfinite(c.cost) & lab["mask_stereo"] & lab["mask_lidar"]
        err.append(np.abs(mean - c.cost[m].astype(np.float64)))
        bins.append(speed_bin(c.speed[m]))
    err, bins = np.concatenate(err), np.concatenate(bins)
    for b, name in enumerate(("0-4", "4-8", ">8")):
        got = res.sparse["constant mean"][name]
        assert got["cells"] == int((bins == b).sum())
        if got["cells"]:
            assert got["mae"] == pytest.approx(err[bins == b].mean(), rel=1e-6)


def _fake_checkpoint(path: Path, model: torch.nn.Module, grid) -> Path:
    """A checkpoint with the fields :func:`dbff.training.load_checkpoint` reads (no training)."""
    from dbff.training import CKPT_KEY

    torch.save({CKPT_KEY: {"step": 0}, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": {"model": model.name, "model_config": model.config, "train": {}, "grid": grid.to_dict()}},
               path)
    return path


@pytest.mark.slow  # subprocesses: about 40 s on the loaded 2 cores
def test_cli_train_and_evaluate_on_the_tiny_store(labelled, tmp_path):
    grid = DatasetStore.open(labelled).grid
    ckpt = _fake_checkpoint(tmp_path / "bayes.ckpt", _bayes(grid.proximal_cols), grid)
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
