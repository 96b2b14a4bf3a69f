"""Cost labels: bandpower against hand-computed sinusoids, resampling, footprint cells against a
slow point-in-polygon reference, a straight drive's tyre tracks, normalisation statistics round
trip, the costs/ group in a store (old stores still open, resume, refusal), and the CLI."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.path import Path as Polygon
from scipy.integrate import simpson
from scipy.signal import welch
from scipy.spatial.transform import Rotation

from conftest import run_dbff
from dbff.dataset.store import DatasetStore
from dbff.dataset.torch_dataset import BevPairDataset
from dbff.downstream.bandpower import HDIF_IMU_STATS, BandStats, CostConfig, CostStats, bandpower, fit_stats, resample_series, run_costs
from dbff.downstream.costs import cost_attrs, footprint_hits, label_store, labelled_slots, read_costs, sample_costs, speed_bin
from dbff.errors import InputError
from dbff.geometry import Trajectory
from dbff.grid import BevGrid
from dbff.sources.base import Run, TimeSeries

FS = 100.0


# ------------------------------------------------------------------------------------ bandpower


@pytest.mark.parametrize("f_hz, factor", [(10, 5 / 9), (11, 4 / 9)])
def test_bandpower_of_a_sinusoid_by_hand(f_hz, factor):
    # Hann window, N = 100 at 100 Hz (1 Hz bins), A sin at an integer bin: the density PSD is
    # A^2/3 at f and A^2/12 at f +- 1 (|X| = A N / 4 and A N / 8, scaled by 2 / (fs sum w^2),
    # sum w^2 = 3N/8). Simpson over the bins 1..30 Hz weighs them 1/3 (1, 4, 2, 4, ...): at 10 Hz
    # the peak gets 4/3 and its neighbours 2/3, giving 5 A^2 / 9; at 11 Hz the reverse, 4 A^2 / 9.
    # Gravity's constant 9.81 is removed by the detrend.
    A = 0.7
    t = np.arange(100) / FS
    x = 9.81 + A * np.sin(2 * np.pi * f_hz * t)
    assert bandpower(x, FS, (1.0, 30.0)) == pytest.approx(factor * A * A, rel=1e-9)


def test_bandpower_ignores_power_outside_the_band_and_matches_scipy():
    t = np.arange(100) / FS
    assert bandpower(9.81 + np.sin(2 * np.pi * 40 * t), FS, (1.0, 30.0)) < 1e-12
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 100))
    f, p = welch(x, fs=FS, nperseg=50, axis=-1)  # scipy's defaults: Hann, half overlap, constant detrend
    sel = (f >= 1) & (f <= 30)
    np.testing.assert_allclose(bandpower(x, FS, (1.0, 30.0), nperseg=50), simpson(p[:, sel], x=f[sel], axis=-1))


def test_resample_series_is_anti_aliased_and_marks_gaps():
    t = np.arange(0, 4, 1 / 200)
    x = np.sin(2 * np.pi * 5 * t) + 0.5 * np.sin(2 * np.pi * 80 * t)  # 80 Hz would alias to 20 Hz at 100 Hz
    keep = (t < 2.0) | (t > 2.3)
    tg, v, valid = resample_series(t[keep], x[keep], 100.0, "test")
    assert np.allclose(np.diff(tg), 0.01)
    inner = valid & (tg > 0.3) & (tg < 3.7) & ((tg < 1.8) | (tg > 2.5))
    np.testing.assert_allclose(v[inner, 0], np.sin(2 * np.pi * 5 * tg[inner]), atol=0.03)
    assert not valid[(tg > 2.02) & (tg < 2.28)].any() and valid[tg < 1.9].all()


# ------------------------------------------------------------------------------------ footprint


def _reference_hits(grid: BevGrid, centres, yaws, lengths, widths) -> set[tuple[int, int]]:
    """Every (rectangle, cell) whose cell centre lies inside the rectangle, by testing every cell
    of the grid against each rectangle as a polygon (matplotlib)."""
    x, y = grid.cell_centers()
    pts = np.stack([x.ravel(), y.ravel()], 1)
    out = set()
    for s, ((cx, cy), yaw, L, W) in enumerate(zip(centres, yaws, lengths, widths)):
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-math.sin(yaw), math.cos(yaw)])
        c = np.array([cx, cy])
        corners = [c + a * L / 2 * u + b * W / 2 * v for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        inside = Polygon(np.array(corners)).contains_points(pts)
        out |= {(s, int(k)) for k in np.flatnonzero(inside)}
    return out


def test_footprint_cells_match_a_slow_reference():
    grid = BevGrid(length_m=3.0, width_m=2.0, res_m=0.04, proximal_m=1.0)
    rng = np.random.default_rng(1)
    S = 25
    centres = np.stack([rng.uniform(-0.2, 3.2, S), rng.uniform(-1.1, 1.1, S)], 1)  # some overhang the edges
    yaws = rng.uniform(-np.pi, np.pi, S)
    lengths, widths = rng.uniform(0.1, 0.5, S), rng.uniform(0.1, 0.3, S)
    idx, cells = footprint_hits(grid, centres, yaws, lengths, widths, chunk=7)
    got = set(zip(idx.tolist(), cells.tolist()))
    assert len(got) == len(idx)  # no duplicates
    assert got == _reference_hits(grid, centres, yaws, lengths, widths)


def _straight_run(speed=5.0, duration=12.0, amp=0.5, f_hz=10.0, gap=None) -> Run:
    """Driving along +x at a constant speed, level, with a vertical sinusoid on the IMU at 400 Hz."""
    t = np.arange(0, duration + 1e-9, 0.1)
    xyz = np.stack([speed * t + 3.0, np.full_like(t, -2.0), np.zeros_like(t)], 1)
    quat = np.tile(Rotation.identity().as_quat(), (len(t), 1))
    ti = np.arange(0, duration, 1 / 400)
    if gap is not None:
        ti = ti[(ti < gap[0]) | (ti > gap[1])]
    imu = np.zeros((len(ti), 6))
    imu[:, 5] = 9.81 + amp * np.sin(2 * np.pi * f_hz * ti)
    return Run("straight", Trajectory(t, xyz, quat), [], imu=TimeSeries(ti, imu, ("wx", "wy", "wz", "ax", "ay", "az"), ""))


def test_straight_drive_labels_the_two_tyre_tracks():
    run = _straight_run()
    # 22 cm patches: stamps (every 4 cm) never fall exactly on a cell centre's edge distance.
    cfg = CostConfig(tyre_length_m=0.22)
    series = run_costs(run, cfg)
    interior = series.valid
    np.testing.assert_allclose(series.bp_imu[interior], 5 / 9 * 0.25, rtol=2e-3)  # A = 0.5 at 10 Hz
    stats = CostStats(BandStats(lo=0.0, hi=5 / 9 * 0.25 * 2))  # constant half-way cost
    cost = series.cost(cfg, stats)
    grid = BevGrid(length_m=6.0, width_m=4.0, res_m=0.04, proximal_m=1.0)
    t = 4.0
    layers = sample_costs(run, series, cost, grid, t, cfg)
    # Expected by hand: cells whose centre is within a tyre half-width of y = +-track/2 (the
    # tracks of the front and the rear tyres coincide on a straight line), anywhere ahead (x >= 0,
    # the whole map: the rear tyres roll over x in [0, 1 m) after t and the path continues past the
    # map's end); nothing else.
    x, y = grid.cell_centers()
    want = np.zeros(grid.shape, bool)
    for side in (1, -1):
        want |= np.abs(y - side * cfg.track_m / 2) <= cfg.tyre_width_m / 2
    assert (np.isfinite(layers.cost) == want).all()
    np.testing.assert_allclose(layers.cost[want], 0.5, atol=2e-3)
    np.testing.assert_allclose(layers.speed_mps[want], 5.0, atol=1e-3)
    # Time ahead: the mean over the stamps covering the cell of (distance ahead of each tyre / speed).
    col = grid.n_cols - 1
    row = int(np.flatnonzero(want[:, col])[0])
    xc = x[row, col]
    lo, hi = xc - cfg.tyre_length_m / 2, xc + cfg.tyre_length_m / 2
    front = (np.mean([lo, hi]) - cfg.wheelbase_m / 2) / 5.0
    rear = (np.mean([lo, hi]) + cfg.wheelbase_m / 2) / 5.0
    assert layers.dt_s[row, col] == pytest.approx((front + rear) / 2, abs=0.02)


def test_body_footprint_covers_the_body_width():
    run = _straight_run()
    cfg = CostConfig(footprint="body")
    series = run_costs(run, cfg)
    cost = series.cost(cfg, CostStats(BandStats(0.0, 1.0)))
    grid = BevGrid(length_m=6.0, width_m=4.0, res_m=0.04, proximal_m=1.0)
    layers = sample_costs(run, series, cost, grid, 4.0, cfg)
    _, y = grid.cell_centers()
    assert (np.isfinite(layers.cost) == (np.abs(y) <= cfg.body_width_m / 2)).all()


def test_gaps_and_missing_imu_are_handled():
    run = _straight_run(gap=(6.0, 6.4))
    series = run_costs(run, CostConfig())
    assert not series.valid[(series.t > 5.6) & (series.t < 6.8)].any()
    assert series.valid[(series.t > 1.0) & (series.t < 5.4)].all()
    no_imu = Run("bare", run.poses, [])
    with pytest.raises(InputError, match="'bare'.*'imu'"):
        run_costs(no_imu, CostConfig())
    with pytest.raises(InputError, match="'straight'.*'shock'"):
        run_costs(run, CostConfig(shock_weight=0.5))


# -------------------------------------------------------------------------------- normalisation


def test_stats_fit_normalise_and_round_trip():
    cfg = CostConfig(quantiles=(0.0, 1.0), min_speed_mps=0.0)
    slow, fast = _straight_run(amp=0.2), _straight_run(amp=0.6, f_hz=7.0)
    series = [run_costs(slow, cfg), run_costs(fast, cfg)]
    st = fit_stats(series, cfg, ["slow", "fast"])
    bp = np.concatenate([s.bp_imu[s.valid] for s in series])
    assert st.imu.lo == pytest.approx(bp.min()) and st.imu.hi == pytest.approx(bp.max())
    assert st.imu.n == bp.size and st.runs == ["slow", "fast"]
    c = np.concatenate([s.cost(cfg, st)[s.valid] for s in series])
    assert c.min() == pytest.approx(0.0, abs=1e-12) and c.max() == pytest.approx(1.0)
    again = CostStats.from_dict(json.loads(json.dumps(st.to_dict())))
    assert again == st
    hdif = fit_stats(series, CostConfig(normalisation="hdif"))
    assert hdif.imu == HDIF_IMU_STATS and hdif.source == "hdif"
    with pytest.raises(InputError, match="HDIF"):
        CostConfig(normalisation="hdif", nperseg=50)


def test_speed_bins():
    assert speed_bin(np.array([0.0, 3.99, 4.0, 7.9, 8.0, 15.0, np.nan])).tolist() == [0, 0, 1, 1, 2, 2, -1]


# ------------------------------------------------------------------------------------- the store


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, tiny_store) -> Path:
    path = tmp_path_factory.mktemp("costs") / "tiny.zarr"
    shutil.copytree(tiny_store, path)
    summary = label_store(path, progress=False)
    assert summary.written > 0 and summary.labelled_cells > 0
    return path


def test_an_unlabelled_store_still_opens_and_says_what_to_run(tiny_store):
    store = DatasetStore.open(tiny_store)
    assert cost_attrs(store) is None
    with pytest.raises(InputError, match="dbff costmap label"):
        read_costs(store, 0)


def test_labelled_store_reads_as_before_plus_costs(labelled, tiny_store):
    old, new = DatasetStore.open(tiny_store), DatasetStore.open(labelled)
    assert new.array_names() == old.array_names() and new.n == old.n
    a, b = BevPairDataset(tiny_store)[0], BevPairDataset(labelled)[0]
    assert (a.label.rgb == b.label.rgb).all() and (a.input.height_m == b.input.height_m).all()
    attrs = cost_attrs(new)
    assert attrs["recipe"]["footprint"] == "tyres" and attrs["stats"]["source"] == "fit"
    slots = labelled_slots(new)
    assert slots.tolist() == new.complete_indices().tolist()
    c = read_costs(new, int(slots[0]))
    m = np.isfinite(c.cost)
    assert m.any() and (m == np.isfinite(c.speed_mps)).all() and (m == np.isfinite(c.dt_s)).all()
    assert (c.cost[m] >= 0).all() and (c.cost[m] <= 1).all() and (c.dt_s[m] >= 0).all()


def test_stored_stats_are_the_runs_stats(labelled):
    from dbff.sources import open_run

    store = DatasetStore.open(labelled)
    attrs = cost_attrs(store)
    run = open_run(store.attrs["run_paths"][0])
    st = fit_stats([run_costs(run, CostConfig())], CostConfig(), store.run_names)
    assert CostStats.from_dict(attrs["stats"]) == st


def test_labelling_resumes_refuses_other_recipes_and_copies_stats(labelled, tmp_path, tiny_store):
    again = label_store(labelled, progress=False)
    assert again.written == 0 and again.skipped_existing == DatasetStore.open(labelled).n
    with pytest.raises(InputError, match="different recipe"):
        label_store(labelled, CostConfig(footprint="body"), progress=False)
    other = tmp_path / "other.zarr"
    shutil.copytree(tiny_store, other)
    label_store(other, stats=labelled, progress=False)
    a, b = cost_attrs(DatasetStore.open(labelled)), cost_attrs(DatasetStore.open(other))
    assert a["stats"]["imu"] == b["stats"]["imu"] and b["stats"]["source"].startswith("copied from")
    np.testing.assert_array_equal(read_costs(DatasetStore.open(labelled), 0).cost, read_costs(DatasetStore.open(other), 0).cost)
    label_store(other, CostConfig(footprint="body"), overwrite=True, progress=False)
    assert cost_attrs(DatasetStore.open(other))["recipe"]["footprint"] == "body"
    assert DatasetStore.open(other).complete_mask().all()


@pytest.mark.slow  # subprocesses: about 40 s on the loaded 2 cores
def test_cli_label_on_the_tiny_store(tmp_path, tiny_store):
    path = tmp_path / "cli.zarr"
    shutil.copytree(tiny_store, path)
    res = run_dbff("costmap", "label", path, "--set", "costs.footprint=body", timeout=600)
    assert res.returncode == 0, res.stderr
    assert cost_attrs(DatasetStore.open(path))["recipe"]["footprint"] == "body"
    bad = run_dbff("costmap", "label", path, "--set", "costs.footprint=tyres")
    assert bad.returncode == 2 and "overwrite" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_fit_all_fits_on_every_store_and_refuses_mixed_sources(tmp_path, tiny_store):
    from dbff.dataset.store import RUN_PATHS_ATTR
    from dbff.downstream.bandpower import run_costs
    from dbff.sources import open_run

    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    shutil.copytree(tiny_store, a)
    shutil.copytree(tiny_store, b)
    res = run_dbff("costmap", "label", a, b, "--fit-all", timeout=600)
    assert res.returncode == 0, res.stderr
    runs = [open_run(Path(p)) for s in (a, b) for p in DatasetStore.open(s).attrs[RUN_PATHS_ATTR]]
    cfg = CostConfig()
    expect = fit_stats([run_costs(r, cfg) for r in runs], cfg, [r.name for r in runs]).to_dict()
    for s in (a, b):
        got = cost_attrs(DatasetStore.open(s))["stats"]
        assert got["imu"] == expect["imu"] and got["runs"] == expect["runs"] == ["tiny", "tiny"]
    bad = run_dbff("costmap", "label", a, "--fit-all", "--stats-from", b)
    assert bad.returncode == 2 and "--fit-all" in bad.stderr and "Traceback" not in bad.stderr
