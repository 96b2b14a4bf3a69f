"""Dataset store: round trip, idempotent rerun, refusal of mismatched stores, and THE RESUME BAR
(generation killed with SIGKILL in a real subprocess, rerun, identical to an uninterrupted run)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from _synthetic import SMALL_GRID, make_run
from dbff.dataset.store import DatasetStore, StoreConfig
from dbff.errors import InputError
from dbff.fusion.generate import generate
from dbff.fusion.mapping import LocalMapper, MapperConfig
from dbff.fusion.pairs import PairBuilder
from dbff.fusion.plan import plan_samples
from dbff.grid import BevGrid
from dbff.sections import FusionConfig

torch.set_num_threads(2)

TESTS = Path(__file__).resolve().parent
FUSION = FusionConfig(sample_every_frames=5, future_m=6.0)
MAPPER = MapperConfig()
STORE = StoreConfig(rows_per_chunk=64)
SPARSE = dict(n_stereo=300, n_lidar=300)  # the store tests need content, not density
HALF_MM = 0.0005 + 1e-6
"""Format 2's height: nearest millimetre (plus float32 rounding of the decoded value)."""


def _all_arrays(path: Path) -> dict[str, bytes]:
    store = DatasetStore.open(path)
    return {name: np.ascontiguousarray(store.group[name][:]).tobytes() for name in store.array_names()}


def _files(path: Path) -> dict[str, float]:
    return {str(p.relative_to(path)): p.stat().st_mtime_ns for p in path.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, object]:
    """An uninterrupted run of the synthetic world into a store."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    run = make_run(duration_s=12.0, **SPARSE)
    summary = generate(run, path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    return path, summary


def test_round_trip_matches_the_maps_and_metadata(reference):
    path, summary = reference
    run = make_run(duration_s=12.0, **SPARSE)
    plan = plan_samples(run, FUSION, SMALL_GRID)
    assert summary.planned == summary.written == len(plan) > 5
    store = DatasetStore.open(path)
    assert store.n == len(plan) and store.complete_mask().all()
    assert store.run_names == ["synth"] and store.grid == SMALL_GRID and store.with_truth
    assert store.attrs["fusion"]["future_m"] == 6.0 and store.attrs["mapper"]["rgb_strategy"] == "closest"
    # The effective config doubles as a preset.
    from dbff.config import load_config

    assert load_config(FusionConfig, path / "config.yaml", section="fusion") == FUSION
    assert load_config(StoreConfig, path / "config.yaml", section="store") == STORE
    k = 4
    maps = PairBuilder(run, LocalMapper(SMALL_GRID, MAPPER), FUSION).build(plan[k])
    for section, m in (("input", maps.input), ("label", maps.label)):
        got = store.read_layers(section, k)
        np.testing.assert_array_equal(got["rgb_u8"], m.rgb_u8.numpy())
        # Format 2 (the default) keeps the height to the millimetre (see the format tests below).
        np.testing.assert_allclose(got["height_m"], m.height_m.numpy(), rtol=0, atol=HALF_MM)
        assert got["height_m"].dtype == np.float32
        np.testing.assert_array_equal(got["mask_stereo"], m.mask_stereo.numpy())
        np.testing.assert_array_equal(got["mask_lidar"], m.mask_lidar.numpy())
        np.testing.assert_array_equal(got["count_lidar"], m.count_lidar.numpy())
    truth = run.truth.sample_bev(SMALL_GRID, run.true_poses.ego_frame(plan[k].t))
    np.testing.assert_allclose(store.read_layers("truth", k)["height_m"], truth["height_m"], rtol=0, atol=HALF_MM)
    meta = store.read_meta(k)
    assert meta["frame_index"] == plan[k].index and meta["time"] == plan[k].t and meta["run_index"] == 0
    rot, xyz = run.poses.interpolate(np.array([plan[k].t]))
    np.testing.assert_allclose(meta["pose"], np.concatenate([xyz[0], rot.as_quat()[0]]))
    assert meta["speed"] == pytest.approx(2.0, rel=0.01)
    # Chunks: one sample per chunk, rows_per_chunk lateral rows x the full forward width.
    assert store.group["input/rgb"].chunks == (1, 3, 64, SMALL_GRID.n_cols)
    assert store.group["label/height_mm"].chunks == (1, 64, SMALL_GRID.n_cols)
    assert store.group["complete"].chunks == (1,)


def test_rerun_is_idempotent_and_writes_nothing(reference, tmp_path):
    path, _ = reference
    before = _files(path)
    summary = generate(make_run(duration_s=12.0, **SPARSE), path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    assert summary.written == 0 and summary.skipped_existing == summary.planned
    assert _files(path) == before


def test_incomplete_sample_is_rewritten_in_full(reference, tmp_path):
    import shutil

    ref, _ = reference
    path = tmp_path / "copy.zarr"
    shutil.copytree(ref, path)
    store = DatasetStore.open(path, mode="r+")
    store.group["complete"][3] = False
    store.group["input/height_mm"][3] = 99
    store.group["label/rgb"][3] = 1
    store.group["meta/time"][3] = -5.0
    summary = generate(make_run(duration_s=12.0, **SPARSE), path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    assert summary.written == 1
    assert _all_arrays(path) == _all_arrays(ref)


def test_mismatched_store_is_refused_unless_overwrite(reference, tmp_path):
    import shutil

    ref, _ = reference
    path = tmp_path / "copy.zarr"
    shutil.copytree(ref, path)
    run = make_run(duration_s=8.0, **SPARSE)
    other = FusionConfig(sample_every_frames=5, future_m=6.0, past_s=2.0)
    with pytest.raises(InputError, match="different fusion"):
        generate(run, path, SMALL_GRID, MAPPER, other, STORE, progress=False)
    with pytest.raises(InputError, match="different grid"):
        generate(run, path, BevGrid(8.0, 8.0, 0.08, 2.0), MAPPER, FUSION, STORE, progress=False)
    summary = generate(run, path, SMALL_GRID, MAPPER, other, STORE, progress=False, overwrite=True)
    assert summary.written == summary.planned
    assert DatasetStore.open(path).attrs["fusion"]["past_s"] == 2.0
    # A folder that is not a store is never deleted, even with overwrite.
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not a zarr store"):
        generate(run, tmp_path / "notes", SMALL_GRID, MAPPER, FUSION, STORE, progress=False, overwrite=True)
    assert (tmp_path / "notes" / "keep.txt").exists()


def test_interrupted_creation_is_recreated(tmp_path):
    path = tmp_path / "s.zarr"
    run = make_run(duration_s=8.0, **SPARSE)
    generate(run, path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    meta = json.loads((path / "zarr.json").read_text())
    del meta["attributes"]["initialized"]  # as if killed while creating the arrays
    (path / "zarr.json").write_text(json.dumps(meta))
    summary = generate(run, path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    assert summary.written == summary.planned


def test_counts_saturate_and_several_runs_share_one_store(tmp_path):
    from dbff.layers import MAP_LAYERS

    counts = np.array([[0, 5, 70000, 2**31 - 1]], dtype=np.int32)
    (count_lidar,) = [la for la in MAP_LAYERS if la.name == "count_lidar"]
    assert count_lidar.check(counts, 1, 4, "x").tolist() == [[0, 5, 65535, 65535]]
    with pytest.raises(ValueError, match="x: layer count_lidar has shape"):
        count_lidar.check(counts, 4, 1, "x")
    runs = [make_run("a", duration_s=8.0, **SPARSE), make_run("b", duration_s=9.0, curve_radius=12.0, seed=3, **SPARSE)]
    path = tmp_path / "two.zarr"
    summary = generate(runs, path, SMALL_GRID, MAPPER, FUSION, STORE, progress=False)
    store = DatasetStore.open(path)
    n_a = len(plan_samples(runs[0], FUSION, SMALL_GRID))
    n_b = len(plan_samples(runs[1], FUSION, SMALL_GRID))
    assert store.n == summary.written == n_a + n_b
    assert store.run_names == ["a", "b"]
    run_index = store.read_meta()["run_index"]
    assert run_index.tolist() == [0] * n_a + [1] * n_b


def test_full_default_grid_layout(tmp_path):
    grid = BevGrid()
    run = make_run(duration_s=8.0)
    plan = plan_samples(run, FUSION, grid)
    store = DatasetStore.create(tmp_path / "full.zarr", plan=plan, run_names=["synth"], grid=grid,
                                mapper_cfg=MAPPER, fusion_cfg=FUSION, with_truth=True)
    assert store.group["input/rgb"].shape == (len(plan), 3, 1500, 1500)
    assert store.group["input/rgb"].chunks == (1, 3, 250, 1500)
    assert store.group["truth/cls"].dtype == np.uint8
    assert not store.complete_mask().any()


# ------------------------------------------------------------------------------------ resume bar

SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import torch
torch.set_num_threads(1)
from _synthetic import SMALL_GRID, make_run
from dbff.fusion.generate import generate
from dbff.sections import FusionConfig
from dbff.fusion.mapping import MapperConfig
from dbff.dataset.store import StoreConfig
run = make_run(duration_s=12.0, n_stereo=300, n_lidar=300, loader_delay_s=0.01)  # slow frames: a kill lands mid-run
generate(run, {out!r}, SMALL_GRID, MapperConfig(), FusionConfig(sample_every_frames=5, future_m=6.0),
         StoreConfig(rows_per_chunk=64), progress=False)
"""


def _n_complete(path: Path) -> int:
    # Complete flags are one chunk file per sample, written only when True (empty chunks are not
    # stored): counting files polls progress without opening zarr in this process.
    d = path / "complete"
    return sum(1 for p in d.glob("c.*") if not p.name.endswith(".partial")) if d.exists() else 0


def _run_and_kill(script: Path, out: Path, kill_after: int, timeout_s: float = 120.0) -> int:
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise AssertionError(f"generator finished before the kill: {proc.stderr.read().decode()[-2000:]}")
            if _n_complete(out) >= kill_after:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return _n_complete(out)
            time.sleep(0.002)
        raise AssertionError("generator did not progress in time")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_resume_after_sigkill_is_identical_to_an_uninterrupted_run(reference, tmp_path):
    ref, ref_summary = reference
    out = tmp_path / "killed.zarr"
    script = tmp_path / "gen.py"
    script.write_text(textwrap.dedent(SCRIPT.format(tests=str(TESTS), out=str(out))))
    n = ref_summary.planned
    # Kill twice at different points, then let a third run finish.
    first = _run_and_kill(script, out, kill_after=2)
    assert 0 < first < n
    second = _run_and_kill(script, out, kill_after=first + 3)
    assert first < second < n
    done = subprocess.run([sys.executable, str(script)], capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]

    store = DatasetStore.open(out)
    assert store.complete_mask().all()
    meta = store.read_meta()
    ids = list(zip(meta["run_index"].tolist(), meta["frame_index"].tolist()))
    assert len(set(ids)) == len(ids) == n  # every sample exactly once
    assert not list(out.rglob("*.partial"))
    assert _all_arrays(out) == _all_arrays(ref)  # byte for byte, every array


@pytest.mark.slow
def test_generate_at_the_full_default_grid(tmp_path):
    # The paper's 1500 x 1500 grid end to end on the synthetic world (sensors reach 32 m): the
    # label is denser than the input far out, and both read back at full size.
    grid = BevGrid()
    run = make_run(duration_s=14.0, speed=5.0, n_stereo=20_000, n_lidar=20_000, reach_m=32.0)
    fusion = FusionConfig(sample_every_frames=20)
    summary = generate(run, tmp_path / "full.zarr", grid, MAPPER, fusion, progress=False)
    assert summary.written == summary.planned >= 2
    store = DatasetStore.open(tmp_path / "full.zarr")
    far = grid.cols_between(24.0, 30.0)
    inp, lab = store.read_layers("input", 0), store.read_layers("label", 0)
    assert inp["rgb_u8"].shape == (3, 1500, 1500) and lab["height_m"].shape == (1500, 1500)
    assert lab["mask_lidar"][:, far].mean() > 2 * inp["mask_lidar"][:, far].mean()


def test_the_stored_names_are_those_of_format_1_and_every_field_has_its_unit():
    """The schema may rename fields, never the arrays on disk (stores written before must open:
    ``test_compat.py`` opens one); every float field but the unitless cost names its unit."""
    from dbff.layers import COST_LAYERS, MAP_LAYERS, TRUTH_LAYERS

    assert [la.stored_as for la in MAP_LAYERS] == ["rgb", "height", "mask_stereo", "mask_lidar", "count_stereo", "count_lidar"]
    assert [la.stored_as for la in TRUTH_LAYERS] == ["rgb", "height", "cls"]
    assert [la.stored_as for la in COST_LAYERS] == ["cost", "speed", "dt"]
    for la in (*MAP_LAYERS, *TRUTH_LAYERS, *COST_LAYERS):
        if np.dtype(la.dtype).kind == "f" and la.name != "cost":
            assert la.name.rsplit("_", 1)[-1] in ("m", "mps", "s"), la.name
        if la.name.startswith("rgb"):
            assert la.name == "rgb_u8" and la.dtype is np.uint8
