"""Store format 3 against format 2: the same maps read back bit for bit (whole maps and crops that
start and end inside chunks), the packed chunks on disk are what a slow cell-by-cell packing of
format 2's values gives, every mapper source packs by its own counts, and a layer that is not zero
where its source saw nothing is refused by name."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr

from _synthetic import SMALL_GRID, make_run
from dbff.dataset.layout import block_rows, pack, unpack
from dbff.dataset.store import DatasetStore, SampleMeta, SampleRecord, StoreConfig
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig
from dbff.fusion.plan import plan_samples
from dbff.sections import FusionConfig

torch.set_num_threads(2)

FUSION = FusionConfig(sample_every_frames=5, future_m=6.0)
ROWS = 64
"""Rows per chunk: SMALL_GRID's 200 rows make blocks of 64, 64, 64 and 8 (a short last one)."""


def slow_pack(a: np.ndarray, cells: np.ndarray, rows: int) -> np.ndarray:
    """Format 3's packing written out cell by cell: per channel and block, the observed values in
    row-major order, then zeros."""
    a = a.reshape(-1, *a.shape[-2:])
    out = np.zeros_like(a)
    H, W = a.shape[-2:]
    for c in range(a.shape[0]):
        for r0 in range(0, H, rows):
            values = [a[c, i, j] for i in range(r0, min(r0 + rows, H)) for j in range(W) if cells[i, j]]
            for k, v in enumerate(values):
                out[c, r0 + k // W, k % W] = v
    return out


def _bytes(path, prefix) -> int:
    return sum(p.stat().st_size for p in (path / prefix).rglob("c.*"))


@pytest.fixture(scope="module")
def both(tmp_path_factory) -> tuple[DatasetStore, DatasetStore]:
    """One synthetic run written in format 2 and in format 3."""
    root = tmp_path_factory.mktemp("format3")
    run = make_run(duration_s=8.0)
    for fmt in (2, 3):
        generate(run, root / f"f{fmt}.zarr", SMALL_GRID, MapperConfig(), FUSION,
                 StoreConfig(rows_per_chunk=ROWS, format=fmt), progress=False)
    return DatasetStore.open(root / "f2.zarr"), DatasetStore.open(root / "f3.zarr")


def test_pack_on_a_hand_computed_case_and_against_the_slow_packing():
    a = np.array([[1, 0, 2], [0, 3, 0]], np.int16)
    assert pack(a, a != 0, 2, "x").tolist() == [[1, 2, 3], [0, 0, 0]]
    assert pack(a, a != 0, 1, "x").tolist() == [[1, 2, 0], [3, 0, 0]]
    rng = np.random.default_rng(0)
    cells = rng.random((13, 7)) < 0.4
    a = np.where(cells, rng.integers(1, 256, (3, 13, 7)), 0).astype(np.uint8)
    for rows in (1, 5, 13, 64):
        p = pack(a, cells, rows, "x")
        np.testing.assert_array_equal(p, slow_pack(a, cells, rows))
        np.testing.assert_array_equal(unpack(p, cells, rows), a)
        for want in (slice(2, 9), slice(0, 1), slice(4, 5), slice(12, 13), slice(6, 6), slice(1, 12, 3)):
            np.testing.assert_array_equal(unpack(p, cells, rows, want), a[:, want], err_msg=f"{rows} {want}")
    assert block_rows(slice(3, 9), 13, 5) == (slice(0, 10), slice(3, 9, 1))
    assert block_rows(slice(None), 13, 5) == (slice(0, 13), slice(0, 13, 1))


def test_format_3_reads_what_format_2_reads_whole_and_cropped(both):
    f2, f3 = both
    assert (f2.format, f3.format) == (2, 3) and f2.n == f3.n >= 3 and f3.complete_mask().all()
    crops = [(slice(None), slice(None)), (slice(10, 90), slice(50, 200)), (slice(63, 65), slice(None)),
             (slice(64, 128), slice(0, 1)), (slice(190, 200), slice(3, 7)), (slice(150, 250), slice(None)),
             (slice(5, 5), slice(None))]
    for slot in range(f2.n):
        for rows, cols in crops:
            a = f2.read_sections(("input", "label", "truth"), slot, rows, cols)
            b = f3.read_sections(("input", "label", "truth"), slot, rows, cols)
            for section in a:
                assert list(a[section]) == list(b[section])
                for name in a[section]:
                    assert a[section][name].dtype == b[section][name].dtype
                    np.testing.assert_array_equal(a[section][name], b[section][name],
                                                  err_msg=f"{section}/{name} {slot} {rows} {cols}")


def test_format_3_chunks_hold_the_observed_cells_first_and_take_fewer_bytes(both):
    f2, f3 = both
    raw = zarr.open_group(str(f3.path), mode="r")
    for section in ("input", "label"):
        for slot in (0, f2.n - 1):
            ref = f2.read_layers(section, slot)
            np.testing.assert_array_equal(raw[section]["rgb"][slot], slow_pack(ref["rgb_u8"], ref["mask_stereo"], ROWS))
            mm = np.rint(ref["height_m"] / 0.001).astype(np.int16)
            np.testing.assert_array_equal(raw[section]["height_mm"][slot][None], slow_pack(mm, ref["mask_lidar"], ROWS))
        meta = json.loads((f3.path / section / "rgb" / "zarr.json").read_text())
        assert meta["attributes"] == {"packed_by": ["count_stereo"], "packed_rows": ROWS}
    # The truth (no counts) lies as in format 2.
    for name in ("rgb", "height_mm", "cls"):
        assert json.loads((f3.path / "truth" / name / "zarr.json").read_text()) == \
            json.loads((f2.path / "truth" / name / "zarr.json").read_text())
    maps2 = _bytes(f2.path, "input") + _bytes(f2.path, "label")
    maps3 = _bytes(f3.path, "input") + _bytes(f3.path, "label")
    assert maps3 < maps2


def _layers(rng, H, W, observed_stereo, observed_lidar, rgb_cells, height_cells):
    return {"rgb_u8": np.where(rgb_cells, rng.integers(1, 256, (3, H, W)), 0).astype(np.uint8),
            "height_m": np.where(height_cells, rng.normal(0, 1, (H, W)), 0).astype(np.float32),
            "mask_stereo": observed_stereo, "mask_lidar": observed_lidar,
            "count_stereo": observed_stereo * rng.integers(1, 9, (H, W)).astype(np.uint16),
            "count_lidar": observed_lidar * rng.integers(1, 9, (H, W)).astype(np.uint16)}


@pytest.mark.parametrize("rgb_source,height_source", [("lidar", "stereo"), ("all", "all")])
def test_every_source_packs_by_its_own_counts(tmp_path, rgb_source, height_source):
    run = make_run(duration_s=8.0, n_stereo=100, n_lidar=100)
    plan = plan_samples(run, FUSION, SMALL_GRID)
    H, W = SMALL_GRID.shape
    rng = np.random.default_rng(1)
    st, li = rng.random((H, W)) < 0.2, rng.random((H, W)) < 0.3
    of = {"stereo": st, "lidar": li, "all": st | li}
    layers = _layers(rng, H, W, st, li, of[rgb_source], of[height_source])
    meta = SampleMeta(0, 0, 0.0, np.zeros(7), 0.0, 0.0, np.full(7, np.nan))
    mapper = MapperConfig(rgb_source=rgb_source, height_source=height_source)
    got = {}
    for fmt in (2, 3):
        store = DatasetStore.create(tmp_path / f"f{fmt}.zarr", plan=plan, run_names=["synth"], grid=SMALL_GRID,
                                    mapper_cfg=mapper, fusion_cfg=FUSION, store_cfg=StoreConfig(format=fmt, rows_per_chunk=ROWS))
        store.write_sample(SampleRecord(0, layers, layers, None, meta))
        got[fmt] = DatasetStore.open(store.path).read_layers("label", 0, slice(30, 140), slice(7, 180))
    for name in got[2]:
        np.testing.assert_array_equal(got[2][name], got[3][name], err_msg=name)
    raw = zarr.open_group(str(tmp_path / "f3.zarr"), mode="r")
    np.testing.assert_array_equal(raw["label"]["rgb"][0], slow_pack(layers["rgb_u8"], of[rgb_source], ROWS))


def test_a_value_where_the_source_saw_nothing_is_refused_by_name(tmp_path):
    run = make_run(duration_s=8.0, n_stereo=100, n_lidar=100)
    plan = plan_samples(run, FUSION, SMALL_GRID)
    H, W = SMALL_GRID.shape
    rng = np.random.default_rng(2)
    st, li = rng.random((H, W)) < 0.2, rng.random((H, W)) < 0.3
    good = _layers(rng, H, W, st, li, st, li)
    bad = {**good, "rgb_u8": good["rgb_u8"].copy()}
    i, j = np.argwhere(~st)[0]
    bad["rgb_u8"][1, i, j] = 7  # colour in a cell no stereo point landed in
    meta = SampleMeta(0, 0, 0.0, np.zeros(7), 0.0, 0.0, np.full(7, np.nan))
    store = DatasetStore.create(tmp_path / "f3.zarr", plan=plan, run_names=["synth"], grid=SMALL_GRID,
                                mapper_cfg=MapperConfig(), fusion_cfg=FUSION, store_cfg=StoreConfig(format=3))
    with pytest.raises(ValueError, match=r"f3.zarr: sample 0: label/rgb_u8: 1 cell\(s\) are non-zero where the layer's "
                                         r"source observed nothing"):
        store.write_sample(SampleRecord(0, good, bad, None, meta))
    assert not store.complete_mask()[0]


def test_a_store_resumes_in_its_own_format(both, tmp_path, caplog):
    import logging
    import shutil

    f2, _ = both
    copy = tmp_path / "resumed.zarr"
    shutil.copytree(f2.path, copy)
    zarr.open_group(str(copy), mode="r+")["complete"][f2.n - 1] = False  # as if killed before its last sample
    with caplog.at_level(logging.INFO, logger="dbff"):
        generate(make_run(duration_s=8.0), copy, SMALL_GRID, MapperConfig(), FUSION,
                 StoreConfig(rows_per_chunk=ROWS, format=3), progress=False)
    resumed = DatasetStore.open(copy)
    assert resumed.format == 2 and resumed.complete_mask().all() and "resumes in its own format 2" in caplog.text
    for i in range(f2.n):
        a, b = f2.read_layers("label", i), resumed.read_layers("label", i)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{i} {name}")
