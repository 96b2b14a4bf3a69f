"""Shared fixtures: one tiny simulated run (and its dataset) per test session, built through the
real command line, for the end-to-end tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TINY_PRESET = """\
# A tiny world for tests: 30 m of trail, decimated sensors that see 20 m (the maps reach 12 m)
# through a 10 m corridor, sampling the terrain coarsely from 3-4 m on, a 12 m x 12 m grid at
# 4 cm. 2.4x faster to simulate than the default sensors with the same samples (25 s vs 60 s).
grid: {length_m: 12.0, width_m: 12.0, res_m: 0.04, proximal_m: 2.4}
sim:
  name: tiny
  seed: 3
  length_m: 30.0
  world: {half_width_m: 10.0, ahead_m: 25.0}
  stereo: {decimation: 4, max_range_m: 20.0, sample_rings_m: [3.0, 6.0, 12.0]}
  velodyne: {n_azimuth: 600, max_range_m: 20.0, sample_rings_m: [4.0, 10.0]}
  livox: {max_range_m: 20.0, sample_rings_m: [4.0, 10.0]}
fusion: {past_s: 2.0, future_m: 13.0, sample_every_frames: 3}
"""


def run_dbff(*args: object, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run the real ``dbff`` command line in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "dbff", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def fake_checkpoint(path: Path, model, grid) -> Path:
    """A checkpoint of ``model`` on ``grid`` with the fields
    :func:`dbff.inference.checkpoints.load_checkpoint` reads (no training)."""
    import torch

    from dbff.inference.checkpoints import CKPT_KEY

    torch.save({CKPT_KEY: {"step": 0}, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": {"model": model.name, "model_config": model.config, "train": {}, "grid": grid.to_dict()}},
               path)
    return path


# No test downloads weights (this suite runs where there is no internet too); tests of the download
# path turn it back on with a local file:// URL.
os.environ["DBFF_OFFLINE"] = "1"


def _core_share() -> int:
    """Cores per test worker process (pytest-xdist runs several; see pyproject.toml)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, workers))


if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    # Several workers share the cores: each runs torch (and the dbff commands it starts, through
    # OMP_NUM_THREADS) on its share, and a test asking for more threads gets that share, so
    # workers never oversubscribe the cores (oversubscribed OpenMP threads spin and slow both).
    import torch

    _SHARE = _core_share()
    os.environ.setdefault("OMP_NUM_THREADS", str(_SHARE))
    _set_num_threads = torch.set_num_threads

    def _capped_set_num_threads(n: int) -> None:
        _set_num_threads(max(1, min(int(n), _SHARE)))

    torch.set_num_threads = _capped_set_num_threads
    _set_num_threads(_SHARE)

SLOW_TIMEOUT_S = 1200
"""Per-test limit of the tests marked slow (the rest get pyproject.toml's ``timeout``)."""


def pytest_collection_modifyitems(config, items):
    """Slow end-to-end tests get a longer limit of their own, unless they set one."""
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))


@pytest.fixture(scope="session")
def tiny_preset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("preset") / "tiny.yaml"
    path.write_text(TINY_PRESET)
    return path


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, tiny_preset) -> Path:
    """A tiny simulated run folder, written by `dbff simulate`."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    res = run_dbff("simulate", "--preset", tiny_preset, "--out", out)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory, tiny_preset, tiny_run) -> Path:
    """The tiny run's future-fusion dataset, written by `dbff generate`."""
    out = tmp_path_factory.mktemp("data") / "tiny.zarr"
    res = run_dbff("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.returncode == 0, res.stderr
    return out


TINY_TRAIN = """
model: {base_channels: 4}
loss: {warmup_steps: 1, perceptual: feature-matching}
train: {max_steps: 2, batch_size: 1, crop: [strip, 32], num_workers: 0, val_every_steps: 0, val_max_batches: 1,
        ckpt_every_steps: 100, log_every_steps: 1, val_max_overlap: 1.0}
"""
# (val_max_overlap 1: the tiny drive covers 15 m under a 12 m map, so a validation gap would
# leave two training samples; the gap is tested in test_training.py.)


@pytest.fixture(scope="session")
def tiny_train_preset(tmp_path_factory, tiny_preset) -> Path:
    """The tiny world's preset plus a two-step training of base-4 models."""
    preset = tmp_path_factory.mktemp("train") / "train.yaml"
    preset.write_text(tiny_preset.read_text() + TINY_TRAIN)
    return preset


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_train_preset, tiny_store) -> Path:
    """A UNet trained for two steps on the tiny store, by `dbff train`."""
    out = tiny_train_preset.parent / "unet"
    res = run_dbff("train", "--model", "unet", "--data", tiny_store, "--out", out, "--preset", tiny_train_preset)
    assert res.returncode == 0, res.stderr
    return out / "last.ckpt"
