"""Inference: Completer against the model called directly, `dbff predict` outputs, `dbff demo`."""

from __future__ import annotations

import json

import numpy as np
import torch

from conftest import run_dbff
from dbff.dataset.tensors import HEIGHT_SCALE_M, model_input
from dbff.dataset.torch_dataset import BevPairDataset
from dbff.layers import BevMap


def test_completer_matches_the_model(tiny_ckpt, tiny_store):
    from dbff.inference.checkpoints import load_checkpoint
    from dbff.inference.predict import Completer

    # fp32, as the reference forward runs (precision auto is bf16 on a CPU with native bf16)
    completer = Completer.from_checkpoint(tiny_ckpt, precision="32")
    model = load_checkpoint(tiny_ckpt).model
    pair = BevPairDataset(tiny_store)[0]
    with torch.no_grad():
        y = model(model_input(pair.input))[0]
    out = completer(pair.input)
    H, W = pair.input.height_m.shape
    assert out.rgb_u8.shape == (3, H, W) and out.rgb_u8.dtype == torch.uint8
    assert out.height_m.shape == (H, W)
    expect_rgb = ((y[:3] + 1) * 0.5).clamp(0, 1) * 255
    assert (out.rgb_u8.float() - expect_rgb).abs().max() <= 0.5 + 1e-4
    assert torch.allclose(out.height_m, y[3] * HEIGHT_SCALE_M)
    # The robot-side type (a LocalMapper BevMap) gives the same answer as the dataset's layers.
    inp = pair.input
    bev = BevMap(
        rgb_u8=(inp.rgb * 255).round().to(torch.uint8), height_m=inp.height_m, mask_stereo=inp.mask_stereo,
        mask_lidar=inp.mask_lidar, count_stereo=inp.mask_stereo.int(), count_lidar=inp.mask_lidar.int(),
    )
    again = completer(bev)
    assert torch.equal(again.rgb_u8, out.rgb_u8) and torch.allclose(again.height_m, out.height_m)


def test_predict_command_writes_maps_panels_and_config(tiny_ckpt, tiny_store, tmp_path):
    out = tmp_path / "pred"
    res = run_dbff("predict", tiny_ckpt, "--data", tiny_store, "--out", out, "--max-samples", 2, "--panels", 1)
    assert res.returncode == 0, res.stderr
    maps = sorted((out / "maps").glob("*.npz"))
    assert len(maps) == 2
    with np.load(maps[0]) as z:
        assert z["rgb_u8"].dtype == np.uint8 and z["rgb_u8"].shape[0] == 3
        assert z["height_m"].shape == z["rgb_u8"].shape[1:]
    assert len(list(out.glob("panels_*.png"))) == 1
    assert (out / "config.yaml").exists()
    assert len(json.loads((out / "index.json").read_text())["maps"]) == 2


def test_predict_refuses_a_foreign_file(tmp_path, tiny_store):
    bogus = tmp_path / "x.ckpt"
    torch.save({"state_dict": {}}, bogus)
    res = run_dbff("predict", bogus, "--data", tiny_store, "--out", tmp_path / "p")
    assert res.returncode == 2
    assert str(bogus) in res.stderr and "not a dbff checkpoint" in res.stderr
