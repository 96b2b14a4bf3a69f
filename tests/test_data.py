"""BevPairDataset: full maps, strips and crops; only complete samples; deterministic windows;
DataLoader with worker processes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from _synthetic import SMALL_GRID, make_run
from dbff.dataset.store import DatasetStore, StoreConfig
from dbff.dataset.torch_dataset import BevPair, BevPairDataset, collate_pairs
from dbff.errors import InputError
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig
from dbff.sections import FusionConfig

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d.zarr"
    generate(make_run(duration_s=10.0), path, SMALL_GRID, MapperConfig(), FusionConfig(sample_every_frames=5, future_m=6.0),
             StoreConfig(rows_per_chunk=64), progress=False)
    # Mark one sample incomplete, as a killed writer would leave it.
    DatasetStore.open(path, mode="r+").group["complete"][2] = False
    return path


def test_reads_only_complete_samples_full_maps(store_path):
    store = DatasetStore.open(store_path)
    ds = BevPairDataset(store_path)
    assert len(ds) == store.n - 1 and 2 not in ds.slots.tolist()
    item = ds[3]
    H, W = SMALL_GRID.shape
    assert isinstance(item, BevPair)
    assert item.input.rgb.shape == (3, H, W) and item.input.rgb.dtype == torch.float32
    assert 0.0 <= item.label.rgb.min() and item.label.rgb.max() <= 1.0
    assert item.label.height_m.shape == (H, W) and item.label.mask_lidar.dtype == torch.bool
    slot = int(item.meta.slot)
    raw = store.read_layers("label", slot)
    np.testing.assert_array_equal(item.label.rgb.numpy(), raw["rgb_u8"] / np.float32(255.0))
    np.testing.assert_array_equal(item.label.height_m.numpy(), raw["height_m"])
    assert int(item.meta.frame_index) == int(store.read_meta(slot)["frame_index"])
    assert item.truth is None


def test_strips_and_crops_are_windows_of_the_full_map(store_path):
    full = BevPairDataset(store_path, with_truth=True)
    strip = BevPairDataset(store_path, crop=("strip", 50), seed=7, with_truth=True)
    crop = BevPairDataset(store_path, crop=("crop", 40, 60), seed=7)
    H, W = SMALL_GRID.shape
    for i in range(len(strip)):
        s = strip[i]
        assert s.input.rgb.shape == (3, 50, W) and s.label.mask_stereo.shape == (50, W)
        assert int(s.meta.col0) == 0  # strips keep the whole forward extent
        r0 = int(s.meta.row0)
        f = full[i]
        assert torch.equal(s.label.height_m, f.label.height_m[r0:r0 + 50])
        assert torch.equal(s.truth.cls, f.truth.cls[r0:r0 + 50])
    c = crop[1]
    r0, c0 = int(c.meta.row0), int(c.meta.col0)
    assert c.input.rgb.shape == (3, 40, 60)
    assert torch.equal(c.input.rgb, full[1].input.rgb[:, r0:r0 + 40, c0:c0 + 60])


def test_window_offsets_are_deterministic_in_seed_epoch_index(store_path):
    a = BevPairDataset(store_path, crop=("strip", 20), seed=1)
    b = BevPairDataset(store_path, crop=("strip", 20), seed=1)
    offsets = [a.window_of(i) for i in range(len(a))]
    assert offsets == [b.window_of(i) for i in range(len(b))]
    assert len(set(offsets)) > 1
    a.set_epoch(1)
    assert [a.window_of(i) for i in range(len(a))] != offsets
    b.set_epoch(1)
    assert [a.window_of(i) for i in range(len(a))] == [b.window_of(i) for i in range(len(b))]


def test_bad_arguments_are_clear_errors(store_path):
    with pytest.raises(InputError, match="does not fit"):
        BevPairDataset(store_path, crop=("strip", 10_000))
    with pytest.raises(InputError, match="crop"):
        BevPairDataset(store_path, crop=("tile", 5))
    with pytest.raises(InputError, match="unknown run"):
        BevPairDataset(store_path, runs=["nope"])
    with pytest.raises(InputError, match="not a dataset store"):
        BevPairDataset(store_path.parent / "missing.zarr")


def test_indices_and_runs_select_samples(store_path):
    ds = BevPairDataset(store_path, indices=[0, 1, 2, 3], runs=["synth"])
    assert ds.slots.tolist() == [0, 1, 3]  # 2 is incomplete


def test_dataloader_with_two_workers(store_path):
    ds = BevPairDataset(store_path, crop=("strip", 32), seed=3)
    ds._open()  # a store opened in the parent must not be reused by the forked workers
    loader = DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate_pairs)
    batches = list(loader)
    assert sum(b.input.rgb.shape[0] for b in batches) == len(ds)
    b = batches[0]
    assert b.input.rgb.shape == (3, 3, 32, SMALL_GRID.n_cols)
    assert b.label.mask_lidar.shape == (3, 32, SMALL_GRID.n_cols)
    assert b.meta.pose.shape == (3, 7) and b.truth is None
    slots = torch.cat([x.meta.slot for x in batches]).tolist()
    assert slots == ds.slots.tolist()
    # Workers read exactly what the main process reads.
    assert torch.equal(b.label.height_m[1], ds[1].label.height_m)
