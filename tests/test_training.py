"""Training: the sample stream, the split, loss going down, checkpoints, exact resume, DDP, CLI.

Tiny sizes throughout: the session's tiny store (12 m at 4 cm: 300 x 300 maps, 12 pairs), strips
of 64 rows, Bayes-UNet/e2 and its discriminator at base width 4, one thread.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_dbff
from dbff.dataset.store import DatasetStore
from dbff.dataset.torch_dataset import BevPairDataset
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.inference.checkpoints import load_checkpoint
from dbff.sections import TrainConfig
from dbff.training.loop import train
from dbff.training.module import build_model, collate_batch
from dbff.training.resume import LAST_CKPT
from dbff.training.sampler import StreamSampler, footprint_overlap, split_stores

MODEL = {"name": "bayes-unet-e2", "base_channels": 4, "latent_dim": 8}
LOSS = {"warmup_steps": 2, "perceptual": "feature-matching", "d_base_channels": 4, "cutmix": True}


def tiny_cfg(max_steps: int, **train_kw) -> TrainConfig:
    train_section = {
        "batch_size": 2, "crop": ["strip", 64], "max_steps": max_steps, "val_every_steps": 3,
        "ckpt_every_steps": 3, "log_every_steps": 1, "num_workers": 0, "deterministic": True,
        "lr_g": 2e-3, "lr_d": 2e-3,
        # The tiny drive covers 15 m of path under a 12 m map: a validation gap would leave two
        # training samples (the gap itself: test_validation_keeps_a_spatial_gap_from_training).
        "val_max_overlap": 1.0, **train_kw,
    }
    return TrainConfig.from_sections(dict(MODEL), dict(LOSS), train_section)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Two shared cores: one thread avoids oversubscription (and fixes the reduction order)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def run_a(tiny_store, tmp_path_factory) -> Path:
    """An uninterrupted 7-step run (adversarial terms from step 2, an epoch is 5 steps)."""
    out = tmp_path_factory.mktemp("train") / "a"
    train(tiny_cfg(7), [tiny_store], out, accelerator="cpu")
    return out


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


# ------------------------------------------------------------------------------------ sampler


def test_stream_covers_each_epoch_once_and_splits_global_batches_by_rank():
    n, batch, seed = 7, 4, 3
    one = StreamSampler(n, batch, seed)
    stream = [k for s in range(10) for k in one.keys(s)]  # 40 keys: epochs 0-4 and part of 5
    for e in range(5):
        idx = [i for (ep, i) in stream if ep == e]
        assert sorted(idx) == list(range(n)), f"epoch {e} is not a permutation"
    assert [ep for ep, _ in stream] == sorted(ep for ep, _ in stream)  # epochs follow each other
    ranks = [StreamSampler(n, batch, seed, rank=r, world_size=2) for r in range(2)]
    for s in range(10):
        assert ranks[0].keys(s) + ranks[1].keys(s) == one.keys(s)
    assert StreamSampler(n, batch, seed + 1).keys(0) != one.keys(0) or StreamSampler(n, batch, seed + 1).keys(1) != one.keys(1)
    resumed = StreamSampler(n, batch, seed, start_step=6)
    it = iter(resumed)
    assert [next(it) for _ in range(8)] == stream[24:32]
    with pytest.raises(InputError, match="world size"):
        StreamSampler(n, 3, seed, world_size=2)


def test_split_holds_out_the_last_samples_of_each_run(tiny_store):
    store = DatasetStore.open(tiny_store)
    frames = np.asarray(store.array("meta/frame_index")[:])
    split = split_stores([tiny_store], 0.25, None)
    train_slots, val_slots = split.train[0], split.val[0]
    n = len(store.complete_indices())
    assert len(val_slots) == int(np.ceil(0.25 * n)) and len(train_slots) + len(val_slots) == n
    assert frames[val_slots].min() > frames[train_slots].max()
    by_run = split_stores([tiny_store], 0.25, store.run_names)
    assert len(by_run.train[0]) == 0 and len(by_run.val[0]) == n
    with pytest.raises(InputError, match="nope"):
        split_stores([tiny_store], 0.1, ["nope"])


def _overlap_by_points(a, b, grid, n=20000, seed=0):
    """Monte-Carlo reference: the fraction of random points of footprint ``a`` (x, y, yaw) that
    fall inside footprint ``b``, by the point-in-rectangle test in ``b``'s ego frame."""
    rng = np.random.default_rng(seed)
    f, lat = rng.uniform(0, grid.length_m, n), rng.uniform(-grid.width_m / 2, grid.width_m / 2, n)
    wx = a[0] + np.cos(a[2]) * f - np.sin(a[2]) * lat
    wy = a[1] + np.sin(a[2]) * f + np.cos(a[2]) * lat
    dx, dy = wx - b[0], wy - b[1]
    fb, lb = np.cos(b[2]) * dx + np.sin(b[2]) * dy, -np.sin(b[2]) * dx + np.cos(b[2]) * dy
    return float(np.mean((fb >= 0) & (fb <= grid.length_m) & (np.abs(lb) <= grid.width_m / 2)))


def test_footprint_overlap_against_hand_cases_and_points_in_rectangles():
    grid = BevGrid(length_m=30.0, width_m=30.0, res_m=0.5)
    # Straight ahead by d: (30 - d) / 30 of the map is shared; sideways by 30 m or behind by 30 m: nothing.
    for d in (0.0, 1.5, 10.0, 28.5):
        got = footprint_overlap(np.array([[0.0, 0.0]]), np.zeros(1), np.array([[d, 0.0]]), np.zeros(1), grid)[0]
        assert got == pytest.approx((30 - d) / 30, abs=0.02)
    assert footprint_overlap(np.array([[0.0, 0.0]]), np.zeros(1), np.array([[0.0, 30.5], [-30.5, 0.0]]),
                             np.zeros(2), grid)[0] == pytest.approx(0.0, abs=0.02)
    assert footprint_overlap(np.array([[0.0, 0.0]]), np.zeros(1), np.zeros((0, 2)), np.zeros(0), grid)[0] == 0.0
    rng = np.random.default_rng(1)
    for _ in range(6):
        a, b = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)], np.r_[rng.uniform(-20, 20, 2), rng.uniform(-np.pi, np.pi)]
        got = footprint_overlap(a[None, :2], a[2:], b[None, :2], b[2:], grid)[0]
        assert got == pytest.approx(_overlap_by_points(a, b, grid), abs=0.03)


def test_validation_keeps_a_spatial_gap_from_training(tiny_store):
    """With the default ``val_max_overlap`` no validation sample shares more than 5 % of its ground
    with a training sample (by the point-in-rectangle reference); without the gap the last
    training maps cover most of the first validation map's ground."""
    store = DatasetStore.open(tiny_store)
    pose, yaw = np.asarray(store.array("meta/pose")[:]), np.asarray(store.array("meta/yaw")[:])

    def worst(split):
        return max(_overlap_by_points((*pose[v, :2], yaw[v]), (*pose[t, :2], yaw[t]), store.grid, n=4000)
                   for v in split.val[0] for t in split.train[0])

    no_gap = split_stores([tiny_store], 0.1, None, val_max_overlap=1.0)
    assert worst(no_gap) > 0.5
    gap = split_stores([tiny_store], 0.1, None, val_max_overlap=0.05)
    assert len(gap.train[0]) > 0 and np.array_equal(gap.val[0], no_gap.val[0])
    assert set(gap.train[0]) < set(no_gap.train[0])
    assert worst(gap) <= 0.05 + 0.02  # the reference's own sampling error
    with pytest.raises(InputError, match="every training sample shares more than 0% of its ground"):
        split_stores([tiny_store], 0.9, None, val_max_overlap=0.0)


def test_config_sections_round_trip_and_errors():
    cfg = tiny_cfg(5)
    back = TrainConfig.from_sections(**cfg.sections())
    assert back == cfg and back.crop == ("strip", 64)
    with pytest.raises(InputError, match="train.max_stepz"):
        TrainConfig.from_sections({}, {}, {"max_stepz": 3})
    with pytest.raises(InputError, match="loss"):
        TrainConfig.from_sections({}, {}, {"loss": {}})
    with pytest.raises(InputError, match="strip"):
        build_model(TrainConfig.from_sections(dict(MODEL), {}, {"crop": ["crop", 64, 64]}), BevGrid(12.0, 12.0, 0.04, 2.4))


# ---------------------------------------------------------------------------------- training


def _masked_l1_reference(pred: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> float:
    p, t, m = (a.double().numpy() for a in (pred, y, mask))
    return float(np.abs(p - t)[m > 0].mean())


def test_a_few_steps_lower_the_masked_l1_on_a_fixed_batch(run_a, tiny_store):
    cfg = tiny_cfg(7)
    ds = BevPairDataset(tiny_store, crop=cfg.crop, seed=11)
    batch = collate_batch([ds[i] for i in range(4)])
    torch.manual_seed(cfg.seed)
    untrained = build_model(cfg, DatasetStore.open(tiny_store).grid).eval()
    trained = load_checkpoint(run_a / LAST_CKPT).model
    with torch.no_grad():
        before = _masked_l1_reference(untrained(batch.x), batch.y, batch.mask)
        after = _masked_l1_reference(trained(batch.x), batch.y, batch.mask)
    assert after < 0.9 * before, (before, after)


def test_checkpoint_round_trip(run_a, tiny_store, tmp_path):
    path = run_a / LAST_CKPT
    ckpt = _state(path)
    loaded = load_checkpoint(path)
    assert loaded.name == "bayes-unet-e2" and loaded.step == 7 and not loaded.model.training
    assert loaded.model.config["proximal_px"] == 64  # the tiny grid's 60 proximal columns, snapped to 16
    assert loaded.parameter_count == sum(p.numel() for p in loaded.model.parameters())
    assert loaded.config["loss"]["warmup_steps"] == 2 and loaded.grid["res_m"] == 0.04
    weights = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    assert weights.keys() == loaded.model.state_dict().keys()
    assert all(torch.equal(v, weights[k]) for k, v in loaded.model.state_dict().items())
    x = collate_batch([BevPairDataset(tiny_store, crop=("strip", 64))[0]]).x
    with torch.no_grad():
        assert torch.equal(loaded.model(x), load_checkpoint(path).model(x))
    # every ckpt_every_steps, and last.ckpt is the newest
    assert sorted(p.name for p in run_a.glob("step-*.ckpt")) == ["step-000003.ckpt", "step-000006.ckpt", "step-000007.ckpt"]
    assert (run_a / "config.yaml").exists() and list((run_a / "tb").glob("events.*"))
    bogus = tmp_path / "bogus.ckpt"
    torch.save({"state_dict": {}}, bogus)
    with pytest.raises(InputError, match="bogus.ckpt.*not a dbff checkpoint"):
        load_checkpoint(bogus)
    (tmp_path / "text.ckpt").write_text("hello")
    with pytest.raises(InputError, match="text.ckpt"):
        load_checkpoint(tmp_path / "text.ckpt")
    with pytest.raises(InputError, match="missing.ckpt"):
        load_checkpoint(tmp_path / "missing.ckpt")


def test_resume_mid_epoch_ends_with_identical_weights(run_a, tiny_store, tmp_path):
    """THE RESUME BAR: stop after 3 steps (mid-epoch: 10 training samples, batch 2, adversarial
    terms active from step 2), resume to 7 (across the epoch boundary at step 5, with DataLoader
    workers this time) -> bit-identical generator, discriminator and optimiser states."""
    out = tmp_path / "b"
    train(tiny_cfg(3), [tiny_store], out, accelerator="cpu")
    assert _state(out / LAST_CKPT)["dbff"]["step"] == 3
    with pytest.raises(FileExistsError, match="--resume"):
        train(tiny_cfg(7), [tiny_store], out, accelerator="cpu")
    with pytest.raises(InputError, match="lr_g"):
        train(tiny_cfg(7, lr_g=1e-3), [tiny_store], out, accelerator="cpu", resume=True)
    train(tiny_cfg(7, num_workers=2), [tiny_store], out, accelerator="cpu", resume=True)
    a, b = _state(run_a / LAST_CKPT), _state(out / LAST_CKPT)
    assert a["dbff"]["step"] == b["dbff"]["step"] == 7
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert any(k.startswith("loss.discriminator.") for k in a["state_dict"])
    different = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert not different, different[:5]
    for oa, ob in zip(a["optimizer_states"], b["optimizer_states"], strict=True):
        for key, sa in oa["state"].items():
            assert all(torch.equal(sa[n], ob["state"][key][n]) for n in sa)
    assert torch.equal(a["dbff"]["rng"]["torch"], b["dbff"]["rng"]["torch"])


# ------------------------------------------------------------------------------------ DDP, CLI


DDP_SCRIPT = """\
import sys, torch
from lightning.pytorch.callbacks import Callback
sys.path.insert(0, {tests!r})
from test_training import tiny_cfg
from dbff.training.loop import train

class SaveRankWeights(Callback):
    def on_train_end(self, trainer, module):
        torch.save(module.state_dict(), {out!r} + f"/rank{{trainer.global_rank}}.pt")

torch.set_num_threads(1)
train(tiny_cfg(3, batch_size=2, val_every_steps=2), [{store!r}], {out!r}, devices=2, accelerator="cpu",
      callbacks=[SaveRankWeights()])
"""


@pytest.mark.slow
def test_ddp_two_cpu_processes_end_with_the_same_weights(tiny_store, tmp_path):
    out = tmp_path / "ddp"
    out.mkdir()
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out), store=str(tiny_store)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    r0, r1 = torch.load(out / "rank0.pt", weights_only=True), torch.load(out / "rank1.pt", weights_only=True)
    assert r0.keys() == r1.keys()
    assert all(torch.equal(r0[k], r1[k]) for k in r0), [k for k in r0 if not torch.equal(r0[k], r1[k])][:5]
    ckpt = _state(out / LAST_CKPT)
    assert ckpt["dbff"]["step"] == 3
    assert all(torch.equal(ckpt["state_dict"][k], r0[k]) for k in r0)
    assert "world_size: 2" in (out / "config.yaml").read_text()


def test_cli_train_then_resume(tiny_store, tmp_path):
    """`dbff train` in-process (typer's runner: a subprocess would spend most of its time importing)."""
    from typer.testing import CliRunner

    from dbff.cli import app

    out = tmp_path / "cli"
    sets = [
        "--set", "model.base_channels=4", "--set", "model.latent_dim=8", "--set", "train.crop=[strip, 64]",
        "--set", "train.batch_size=2", "--set", "train.num_workers=0", "--set", "loss.warmup_steps=1",
        "--set", "loss.perceptual=feature-matching", "--set", "loss.d_base_channels=4", "--set", "train.max_steps=2",
    ]
    runner = CliRunner()
    common = ["train", "--data", str(tiny_store), "--out", str(out), "--preset", "small", *sets, "--accelerator", "cpu"]
    res = runner.invoke(app, [*common, "--model", "bayes-unet-e2"])
    assert res.exit_code == 0, res.output
    assert load_checkpoint(out / LAST_CKPT).step == 2
    text = (out / "config.yaml").read_text()
    assert "name: bayes-unet-e2" in text and "perceptual: discriminator feature matching (chosen)" in text
    again = runner.invoke(app, common)
    assert again.exit_code == 2 and "--resume" in again.output
    more = runner.invoke(app, [*common, "--resume", "--set", "train.max_steps=3"])
    assert more.exit_code == 0, more.output
    assert load_checkpoint(out / LAST_CKPT).step == 3
    bad = runner.invoke(app, ["train", "--data", str(tmp_path / "nothing.zarr"), "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "nothing.zarr" in bad.output


@pytest.mark.slow
def test_cli_subprocess_help_and_error():
    assert "--num-nodes" in run_dbff("train", "--help").stdout
    res = run_dbff("train", "--out", "x")
    assert res.returncode == 2 and "--data" in res.stderr and "Traceback" not in res.stderr
