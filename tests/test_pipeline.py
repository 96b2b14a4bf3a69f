"""End to end through the real command line: simulate -> generate -> show, resume, bad input, and
issue 2's world bar at the paper's grid."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml

from conftest import run_dbff

pytestmark = pytest.mark.slow


def test_simulate_generate_show(tiny_store, tiny_run, tmp_path):
    import matplotlib.image as mpimg

    from dbff.dataset.store import DatasetStore

    store = DatasetStore.open(tiny_store)
    assert store.n >= 4 and store.complete_mask().all()
    assert (tiny_run / "config.yaml").exists() and (tiny_store / "config.yaml").exists()
    res = run_dbff("show", tiny_store, "--index", 2, "--out", tmp_path / "figs")
    assert res.returncode == 0, res.stderr
    for name in ("panels_2.png", "zoom_2.png", "range_profile.png", "attribution_2.png"):
        img = mpimg.imread(tmp_path / "figs" / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.05, f"{name} looks blank"
    cfg = yaml.safe_load((tmp_path / "figs" / "config.yaml").read_text())
    assert cfg["command"] == "dbff show" and cfg["index"] == 2
    summary = json.loads((tmp_path / "figs" / "range_profile.json").read_text())["summary"]
    assert 0 < summary["input_obs_any_far"] < summary["label_obs_any_far"] <= 1


def test_rerun_writes_nothing_and_show_refuses_a_bad_index(tiny_store, tiny_run, tiny_preset, tmp_path):
    res = run_dbff("generate", tiny_run, "--preset", tiny_preset, "--out", tiny_store)
    assert res.returncode == 0, res.stderr
    assert "wrote 0 pairs" in " ".join(res.stderr.split())
    res = run_dbff("show", tiny_store, "--index", 999, "--out", tmp_path)
    assert res.returncode == 2 and "out of range" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize(
    "corrupt, fragments",
    [
        (lambda run: np.save(run / "poses.npy", np.load(run / "poses.npy")[:, :7]), ["poses.npy", "(N, 8)"]),
        (
            lambda run: np.save(run / "poses.npy", np.load(run / "poses.npy")[[0, 2, 1, *range(3, 20)]]),
            ["poses.npy", "strictly increasing", "t[1]"],
        ),
        (lambda run: (run / "streams" / "livox" / "points.npy").unlink(), ["livox", "points.npy", "missing"]),
        (lambda run: (run / "run.json").write_text("{not json"), ["run.json", "JSON"]),
    ],
    ids=["malformed-poses", "non-monotonic-timestamps", "missing-file", "corrupt-metadata"],
)
def test_bad_run_folder_is_a_clear_error(tiny_run, tiny_preset, tmp_path, corrupt, fragments):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    corrupt(run)
    res = run_dbff("generate", run, "--source", "sim", "--preset", tiny_preset, "--out", tmp_path / "x.zarr")
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    flat = " ".join(res.stderr.split())
    for f in fragments:
        assert f in flat, flat


def test_world_makes_the_papers_problem(tmp_path):
    """Issue 2's bar at the paper's grid (30 m x 30 m at 2 cm) and default fusion settings:
    input dense near / sparse far, label dense far, label closer to the truth far out."""
    from dbff.dataset.store import DatasetStore
    from dbff.fusion.generate import generate
    from dbff.fusion.mapping import MapperConfig
    from dbff.grid import BevGrid
    from dbff.sections import FusionConfig
    from dbff.sources import open_run
    from dbff.viz.profile import paper_problem_summary, range_profile
    from dbff.viz.show import read_sample

    res = run_dbff("simulate", "--seed", 1, "--length", 60, "--out", tmp_path / "run")
    assert res.returncode == 0, res.stderr
    grid = BevGrid()
    generate(open_run(tmp_path / "run"), tmp_path / "d.zarr", grid=grid, mapper_cfg=MapperConfig(),
             fusion_cfg=FusionConfig(sample_every_frames=4), progress=False)
    store = DatasetStore.open(tmp_path / "d.zarr")
    assert store.n >= 5
    s = paper_problem_summary(range_profile((read_sample(store, int(i)) for i in store.complete_indices()), grid), grid)
    assert s["input_obs_any_0_6m"] >= 3 * s["input_obs_any_far"], s
    assert s["label_obs_any_far"] >= 2 * s["input_obs_any_far"], s
    assert s["label_mae_height_far"] < s["input_mae_height_far"], s
    assert s["label_mae_rgb_far"] < s["input_mae_rgb_far"], s
