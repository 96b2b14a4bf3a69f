"""Store format 2 against format 1: the same run written both ways reads back as the same fields
(colour, masks and counts exactly, height to the nearest millimetre), in fewer bytes; the height's
fixed point on hand-computed values; what format 2 refuses to store."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from _synthetic import SMALL_GRID, make_run
from dbff.dataset.layout import HEIGHT_NAN, decode_height, encode_height
from dbff.dataset.store import DatasetStore, SampleMeta, SampleRecord, StoreConfig
from dbff.errors import InputError
from dbff.fusion.generate import generate
from dbff.fusion.mapping import MapperConfig
from dbff.fusion.plan import plan_samples
from dbff.layers import MAP_LAYERS, TRUTH_LAYERS
from dbff.sections import FusionConfig

torch.set_num_threads(2)

FUSION = FusionConfig(sample_every_frames=5, future_m=6.0)


def _bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("c.*"))


@pytest.fixture(scope="module")
def both(tmp_path_factory) -> tuple[DatasetStore, DatasetStore]:
    """One synthetic run written in format 1 and in format 2."""
    root = tmp_path_factory.mktemp("formats")
    run = make_run(duration_s=8.0)
    for fmt in (1, 2):
        generate(run, root / f"f{fmt}.zarr", SMALL_GRID, MapperConfig(), FUSION, StoreConfig(rows_per_chunk=64, format=fmt),
                 progress=False)
    return DatasetStore.open(root / "f1.zarr"), DatasetStore.open(root / "f2.zarr")


def test_height_fixed_point_on_hand_computed_values():
    h = np.array([0.0, 1.2344, 1.2346, -0.0004, -0.0006, 2.5, np.nan, 32.767, 40.0, -40.0], np.float32)
    q = encode_height(h)
    assert q.dtype == np.int16
    assert q.tolist() == [0, 1234, 1235, 0, -1, 2500, HEIGHT_NAN, 32767, 32767, -32767]
    back = decode_height(q)
    assert back.dtype == np.float32 and np.isnan(back[6]) and not np.isnan(back[np.arange(10) != 6]).any()
    np.testing.assert_allclose(back[[0, 1, 2, 4, 5]], [0.0, 1.234, 1.235, -0.001, 2.5], rtol=0, atol=1e-6)


def test_heights_beyond_the_range_saturate_with_a_warning_naming_the_layer(caplog):
    with caplog.at_level(logging.WARNING, logger="dbff.dataset.layout"):
        encode_height(np.array([1.0, 33.0, -50.0], np.float32), "s.zarr: sample 3: label/height_m")
    assert "s.zarr: sample 3: label/height_m: 2 cell(s) beyond +/-32.767 m saturated" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dbff.dataset.layout"):
        encode_height(np.array([1.0, 32.0], np.float32))
    assert not caplog.text


def test_format_2_reads_the_same_fields_as_format_1(both):
    f1, f2 = both
    assert (f1.format, f2.format) == (1, 2)
    assert f1.n == f2.n >= 3 and f2.complete_mask().all()
    worst = 0.0
    for slot in range(f1.n):
        for section, layers in (("input", MAP_LAYERS), ("label", MAP_LAYERS), ("truth", TRUTH_LAYERS)):
            a, b = f1.read_layers(section, slot), f2.read_layers(section, slot)
            assert list(a) == list(b) == [la.name for la in layers]
            for name in a:
                assert a[name].dtype == b[name].dtype, name
                if name == "height_m":
                    np.testing.assert_array_equal(np.isnan(a[name]), np.isnan(b[name]))
                    err = np.abs(np.nan_to_num(a[name]) - np.nan_to_num(b[name]))
                    worst = max(worst, float(err.max()))
                else:
                    np.testing.assert_array_equal(a[name], b[name], err_msg=f"{section}/{name}")
    # Nearest millimetre: never more than half a step, and the heights are not all on the grid.
    assert 0.0004 < worst <= 0.0005 + 1e-6
    # A crop reads the same cells as the full map.
    rows, cols = slice(10, 90), slice(50, 200)
    full, crop = f2.read_layers("label", 2), f2.read_layers("label", 2, rows, cols)
    for name in crop:
        np.testing.assert_array_equal(crop[name], full[name][..., rows, cols])


def test_format_2_stores_no_masks_and_takes_fewer_bytes(both):
    f1, f2 = both
    assert "input/mask_stereo" in f1.array_names() and "input/height" in f1.array_names()
    assert not any("mask" in n for n in f2.array_names())
    assert {"input/height_mm", "label/height_mm", "truth/height_mm"} <= set(f2.array_names())
    meta = json.loads((f2.path / "label" / "height_mm" / "zarr.json").read_text())
    assert meta["data_type"] == "int16" and meta["attributes"] == {"field": "height_m", "unit": "mm", "nan": HEIGHT_NAN}
    codecs = json.loads((f2.path / "label" / "count_lidar" / "zarr.json").read_text())["codecs"]
    assert any(c["name"] == "blosc" and c["configuration"]["shuffle"] == "bitshuffle" for c in codecs)
    assert _bytes(f2.path) < 0.8 * _bytes(f1.path)
    assert f2.attrs["store"]["format"] == 2 and f2.attrs["format_version"] == 2


def test_a_mask_that_is_not_count_above_zero_is_refused_by_format_2(tmp_path):
    run = make_run(duration_s=8.0, n_stereo=100, n_lidar=100)
    plan = plan_samples(run, FUSION, SMALL_GRID)
    H, W = SMALL_GRID.shape
    layers = {"rgb_u8": np.zeros((3, H, W), np.uint8), "height_m": np.zeros((H, W), np.float32),
              "mask_stereo": np.zeros((H, W), bool), "mask_lidar": np.zeros((H, W), bool),
              "count_stereo": np.zeros((H, W), np.uint16), "count_lidar": np.zeros((H, W), np.uint16)}
    bad = {**layers, "mask_lidar": layers["mask_lidar"].copy()}
    bad["mask_lidar"][3, 4] = True  # a mask with no point under it
    meta = SampleMeta(0, 0, 0.0, np.zeros(7), 0.0, 0.0, np.full(7, np.nan))
    for fmt in (1, 2):
        store = DatasetStore.create(tmp_path / f"f{fmt}.zarr", plan=plan, run_names=["synth"], grid=SMALL_GRID,
                                    mapper_cfg=MapperConfig(), fusion_cfg=FUSION, store_cfg=StoreConfig(format=fmt))
        if fmt == 1:  # format 1 stores what it is given
            store.write_sample(SampleRecord(0, bad, layers, None, meta))
            assert store.read_layers("input", 0)["mask_lidar"][3, 4]
            continue
        with pytest.raises(ValueError, match=r"f2.zarr: sample 0: input/mask_lidar: differs from count_lidar > 0 in 1 cell"):
            store.write_sample(SampleRecord(0, bad, layers, None, meta))
        assert not store.complete_mask()[0]


def test_an_unknown_format_is_refused_by_name(tmp_path):
    with pytest.raises(InputError, match="store.format must be one of 1, 2, 3, got 4"):
        StoreConfig(format=4)


def test_a_format_1_store_resumes_in_format_1_and_is_refused_for_the_default_format_by_name(both, tmp_path):
    import shutil

    f1, _ = both
    path = Path(shutil.copytree(f1.path, tmp_path / "f1.zarr"))
    run = make_run(duration_s=8.0)
    with pytest.raises(InputError, match=r"different store \(store.format: stored 1, now 3\)"):
        generate(run, path, SMALL_GRID, MapperConfig(), FUSION, StoreConfig(rows_per_chunk=64), progress=False)
    summary = generate(run, path, SMALL_GRID, MapperConfig(), FUSION, StoreConfig(rows_per_chunk=64, format=1), progress=False)
    assert summary.written == 0 and DatasetStore.open(path).format == 1


def test_compare_stores_counts_equal_elements_and_the_worst_difference(tmp_path, monkeypatch, capsys):
    """benchmarks/compare_stores.py on two hand-made groups: one colour element off by 3 levels,
    one NaN in both (equal), metadata identical."""
    import importlib.util
    import json
    import sys

    import zarr

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "compare_stores.py"
    spec = importlib.util.spec_from_file_location("compare_stores_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setattr(sys, "path", list(sys.path))
    spec.loader.exec_module(mod)
    rgb = np.arange(2 * 3 * 4 * 5, dtype=np.uint8).reshape(2, 3, 4, 5)
    h = np.full((2, 4, 5), 0.5, np.float32)
    h[1, 2, 3] = np.nan
    for name, bump in (("a.zarr", 0), ("b.zarr", 3)):
        g = zarr.open_group(str(tmp_path / name), mode="w")
        x = rgb.copy()
        x[1, 2, 0, 4] += bump
        g.create_group("label").create_array("rgb", data=x)
        g.create_group("meta").create_array("h", data=h)
    monkeypatch.setattr(sys, "argv", ["compare_stores.py", str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr")])
    mod.main()
    lines = {(d["impl"], d["metric"]): d["value"] for d in map(json.loads, capsys.readouterr().out.splitlines())}
    assert lines["label/rgb", "equal_fraction"] == (rgb.size - 1) / rgb.size
    assert lines["label/rgb", "max_abs_diff"] == 3.0
    assert lines["meta/h", "equal_fraction"] == 1.0 and lines["meta/h", "max_abs_diff"] == 0.0
    assert lines["all", "arrays_identical"] == 1
