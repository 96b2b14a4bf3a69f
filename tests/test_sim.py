"""The built-in world: determinism, physics of the drive, sensor models against truth, run folder I/O."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy import ndimage, signal

from dbff.config import from_dict, load_yaml
from dbff.errors import InputError
from dbff.geometry import EgoFrame, make_T
from dbff.grid import BevGrid
from dbff.sources import open_run
from dbff.sources.sim import SimConfig, reader, simulate
from dbff.sources.sim.config import LivoxConfig, StereoConfig, VehicleConfig, VelodyneConfig, WorldConfig
from dbff.sources.sim.lidar import lidar_levels, render_rosette, render_sweep, rosette_angles
from dbff.sources.sim.render import TerrainTensors, sample_terrain
from dbff.sources.sim.simulator import World, mount_T
from dbff.sources.sim.stereo import render_stereo
from dbff.sources.sim.vehicle import speed_profile
from dbff.sources.sim.world import BUSHES, CLASS_NAMES, GRAVEL, ROCKS, TRAIL, Terrain, _CoarseField, make_trail


def tiny_cfg(seed: int = 0, length_m: float = 4.0, half_width_m: float = 12.0, **world) -> SimConfig:
    """A few metres of a narrow world with low-resolution, short-range sensors: seconds to simulate."""
    return SimConfig(
        seed=seed,
        length_m=length_m,
        world=WorldConfig(half_width_m=half_width_m, ahead_m=16.0, behind_m=3.0, **world),
        vehicle=VehicleConfig(rest_s=0.6, a_accel_mps2=3.0),
        stereo=StereoConfig(decimation=4, max_range_m=16.0, sample_rings_m=(4.0, 8.0, 12.0)),
        velodyne=VelodyneConfig(n_azimuth=450, max_range_m=16.0, sample_rings_m=(6.0, 12.0)),
        livox=LivoxConfig(points_per_frame=2000, max_range_m=16.0, bin_deg=0.6, sample_rings_m=(6.0, 12.0)),
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    simulate(tiny_cfg(), out, progress=False)
    return out


def flat_terrain(size_m: float = 40.0, res: float = 0.02, seed: int = 0) -> Terrain:
    """Flat gravel (strong texture, so the stereo matcher never drops for lack of it) at z = 0,
    spanning x in [-5, size_m - 5), y in [-size_m / 2, size_m / 2)."""
    n = int(round(size_m / res))
    rng = np.random.default_rng(seed)
    rgb = rng.integers(60, 200, (n, n, 3), dtype=np.uint8)
    return Terrain(np.zeros((n, n), np.float32), rgb, np.full((n, n), GRAVEL, np.uint8), -5.0, -size_m / 2, res)


# --- determinism -------------------------------------------------------------------------------


def test_same_seed_identical_other_seed_different(run_dir, tmp_path):
    again = simulate(tiny_cfg(), tmp_path / "again", progress=False, workers=1)  # fixture: 2 workers
    other = simulate(tiny_cfg(seed=1, length_m=1.0), tmp_path / "other", progress=False)
    for rel in ("poses.npy", "true_poses.npy", "imu.npy", "shock.npy", "streams/stereo/points.npy",
                "streams/stereo/rgb.npy", "streams/velodyne_0/points.npy", "streams/velodyne_0/dt.npy",
                "streams/livox/points.npy"):
        np.testing.assert_array_equal(np.load(run_dir / rel), np.load(again / rel), err_msg=rel)
    a, b = np.load(run_dir / "streams/stereo/points.npy"), np.load(other / "streams/stereo/points.npy")
    n = min(len(a), len(b))
    assert not np.array_equal(a[:n], b[:n])
    h_a, h_b = reader.SimTruth(run_dir / "truth/terrain.zarr"), reader.SimTruth(other / "truth/terrain.zarr")
    assert not np.array_equal(np.asarray(h_a.height[:100, :100]), np.asarray(h_b.height[:100, :100]))


# --- drive physics -----------------------------------------------------------------------------


def test_imu_at_rest_reads_gravity_on_z():
    for flat in (True, False):
        cfg = tiny_cfg(length_m=2.0, half_width_m=3.0, flat=flat)
        world = World(cfg)
        imu = world.drive.imu
        rest = imu[(imu[:, 0] > 0.1) & (imu[:, 0] < cfg.vehicle.rest_s - 0.1)]
        assert len(rest) > 50
        f = rest[:, 4:7].mean(0)
        np.testing.assert_allclose(np.linalg.norm(f), 9.81, atol=0.01)
        np.testing.assert_allclose(rest[:, 1:4].mean(0), 0.0, atol=0.002)
        # Gravity seen in the vehicle frame: R^T (0, 0, g) with the true attitude at rest.
        R = world.drive.rot[0].as_matrix()
        np.testing.assert_allclose(f, R.T @ [0, 0, 9.81], atol=0.01)
        if flat:
            np.testing.assert_allclose(f, [0, 0, 9.81], atol=0.01)
        assert world.drive.speed.max() > 2.0  # then it drives off


def _bandpower_z(world: World) -> float:
    """Welch PSD of vertical specific force over the moving part, integrated over 1-30 Hz."""
    imu = world.drive.imu
    moving = imu[imu[:, 0] > world.cfg.vehicle.rest_s + 0.5]
    fs = world.cfg.vehicle.imu_hz
    f, p = signal.welch(moving[:, 6] - moving[:, 6].mean(), fs=fs, nperseg=fs)
    band = (f >= 1) & (f <= 30)
    return float(np.trapezoid(p[band], f[band]))


def test_flat_terrain_drops_vertical_bandpower():
    rough = _bandpower_z(World(tiny_cfg(length_m=25.0, half_width_m=3.0)))
    flat = _bandpower_z(World(tiny_cfg(length_m=25.0, half_width_m=3.0, flat=True)))
    assert rough > 0.1
    assert flat < 0.2 * rough


def test_drifted_poses_close_but_not_equal():
    world = World(tiny_cfg(length_m=25.0, half_width_m=3.0))
    est, true = world.poses, world.true_poses
    dist = np.linalg.norm(np.diff(true[:, 1:4], axis=0), axis=1).sum()
    err = np.linalg.norm(est[:, 1:4] - true[:, 1:4], axis=1)
    assert err[0] == 0.0
    assert 0.0 < err.max() < 0.02 * dist + 0.05
    # Standing still does not drift.
    rest = true[:, 0] < world.cfg.vehicle.rest_s - 0.1
    assert err[rest].max() < 1e-6


def test_speed_profile_spans_rest_to_top_speed():
    cfg = SimConfig(length_m=150.0, vehicle=VehicleConfig(stop_at_m=60.0))
    trail = make_trail(np.random.default_rng([cfg.seed, 0]), cfg.world, 200.0, -10.0)
    v, s = speed_profile(cfg.vehicle, trail, cfg.length_m, 1e-3)
    assert v[0] == 0.0 and v.max() > 11.5 and v.max() <= 12.0 + 1e-6
    # It slows for curves: speed is lower where the trail bends most.
    kappa = np.abs(trail.curvature(trail.x_of_s(s)))
    moving = s > 40
    assert v[moving][kappa[moving] > np.percentile(kappa[moving], 90)].mean() < v[moving].max() - 1.0
    # And it stops at 60 m for stop_s.
    stopped = (v < 0.05) & (s > 55) & (s < 65)
    assert stopped.sum() * 1e-3 > 0.7 * cfg.vehicle.stop_s


# --- terrain truth -----------------------------------------------------------------------------


def test_rocks_and_bushes_stand_above_the_trail():
    world = World(tiny_cfg(length_m=1.0, undulation_m=0.0, rock_density_per_m2=0.05, bush_density_per_m2=0.05))
    t = world.terrain
    trail = np.median(t.height_m[t.cls == TRAIL])
    for cls_id in (ROCKS, BUSHES):
        tops = t.height_m[t.cls == cls_id]
        assert tops.size > 1000, CLASS_NAMES[cls_id]
        assert np.percentile(tops, 90) > trail + 0.2, CLASS_NAMES[cls_id]
    assert set(np.unique(t.cls)) <= set(range(len(CLASS_NAMES)))


# --- stereo ------------------------------------------------------------------------------------


def test_stereo_depth_noise_grows_with_range_squared():
    cfg = StereoConfig(dropout=0.0, texture_dropout=0.0, flying_prob=0.0, max_range_m=30.0)
    tt = TerrainTensors(flat_terrain())
    T = make_T(np.eye(3), np.zeros(3)) @ mount_T((0.0, 0.0, 1.6), (0.0, 12.0, 0.0), optical=True)
    f = render_stereo(tt, T, cfg, torch.Generator().manual_seed(0))
    z_obs = f.xyz[:, 2].numpy()
    z_true = f.depth_true.view(-1)[f.pix].numpy()
    # The noise-free z-buffer depth of a flat plane equals the ray-plane intersection.
    H, W = f.depth_true.shape
    assert (f.depth_true > 0).float().mean() > 0.4
    expected = cfg.sigma_disparity_px / (cfg.fx_px * cfg.baseline_m)
    ratios = []
    for z0 in (4.0, 8.0, 16.0):
        sel = np.abs(z_true - z0) < 0.25
        assert sel.sum() > 500
        err = z_obs[sel] - z_true[sel]
        ratios.append(err.std() / z0 ** 2)
        assert abs(err.mean()) < 3 * err.std() / np.sqrt(sel.sum()) + 0.01
    np.testing.assert_allclose(ratios, expected, rtol=0.15)


def test_stereo_points_lie_on_the_surface_near_the_camera():
    cfg = StereoConfig(sigma_disparity_px=0.0, dropout=0.0, texture_dropout=0.0, flying_prob=0.0)
    tt = TerrainTensors(flat_terrain())
    T = mount_T((0.0, 0.0, 1.6), (0.0, 12.0, 0.0), optical=True)
    f = render_stereo(tt, T, cfg, torch.Generator().manual_seed(0))
    world = f.xyz.numpy().astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    near = np.linalg.norm(world[:, :2], axis=1) < 10
    assert np.abs(world[near, 2]).max() < 0.01


# --- occlusion ---------------------------------------------------------------------------------


def test_ground_behind_a_tall_rock_is_not_observed():
    """A 1.2 m block 8 m ahead hides the ground right behind it from every sensor; without the
    block that ground is observed."""

    def observed_behind(terrain: Terrain) -> dict[str, int]:
        tt = TerrainTensors(terrain)
        T_wv = np.eye(4)
        gen = torch.Generator().manual_seed(0)
        counts = {}
        T = T_wv @ mount_T((0.6, 0.0, 1.6), (0.0, 12.0, 0.0), optical=True)
        p = render_stereo(tt, T, StereoConfig(), gen).xyz.numpy()
        counts["stereo"] = _in_shadow(p @ T[:3, :3].T + T[:3, 3])
        vc = VelodyneConfig()
        Tv = mount_T((0.2, 0.0, 1.8), (0.0, 0.0, 0.0))
        s = sample_terrain(tt, np.zeros(3), lidar_levels(vc.sample_rings_m, vc.max_range_m + 1.5))
        fr = render_sweep(tt, s, np.zeros(3), np.repeat(Tv[None], 51, axis=0), vc, gen)
        counts["velodyne"] = _in_shadow(fr.xyz.numpy() @ Tv[:3, :3].T + Tv[:3, 3])
        lc = LivoxConfig(points_per_frame=40000)
        Tl = mount_T(lc.mount_xyz_m, lc.mount_rpy_deg)
        s = sample_terrain(tt, Tl[:3, 3], lidar_levels(lc.sample_rings_m, lc.max_range_m))
        fr = render_rosette(tt, s, Tl[:3, 3], Tl, rosette_angles(lc, 0, 0.4), lc, gen)
        counts["livox"] = _in_shadow(fr.xyz.numpy() @ Tl[:3, :3].T + Tl[:3, 3])
        return counts

    open_ground = flat_terrain(seed=1)
    blocked = flat_terrain(seed=1)
    res = blocked.res_m
    # Block: x in [8, 8.6), |y| < 1 m, 1.2 m tall.
    j0, j1 = int((8.0 - blocked.x0) / res), int((8.6 - blocked.x0) / res)
    i0, i1 = int((-1.0 - blocked.y0) / res), int((1.0 - blocked.y0) / res)
    blocked.height_m[i0:i1, j0:j1] = 1.2
    blocked.cls[i0:i1, j0:j1] = ROCKS
    seen_open, seen_blocked = observed_behind(open_ground), observed_behind(blocked)
    for name in seen_open:
        assert seen_open[name] > 20, name
        assert seen_blocked[name] == 0, name


def _in_shadow(world_xyz: np.ndarray) -> int:
    """Points on the ground just behind the block (x in [8.8, 10.5] m, |y| < 0.5 m, z < 0.3 m):
    from 1.6-1.8 m up, a 1.2 m block at 8.6 m shadows the ground to beyond 20 m."""
    x, y, z = world_xyz.T
    return int(((x > 8.8) & (x < 10.5) & (np.abs(y) < 0.5) & (z < 0.3)).sum())


# --- LiDAR -------------------------------------------------------------------------------------


def test_sweep_points_have_time_offsets_and_sit_on_the_ground(run_dir):
    run = open_run(run_dir)
    stream = next(s for s in run.streams if s.name == "velodyne_0")
    truth = run.truth
    cfg = VelodyneConfig()
    errs = []
    for i in range(len(stream)):
        f = stream.frame(i)
        assert f.dt_s is not None and f.dt_s.shape == (len(f),)
        assert np.all(np.abs(f.dt_s) <= cfg.sweep_s / 2)
        T = run.true_poses.T_world_vehicle(f.t + f.dt_s.astype(np.float64)) @ stream.T_vehicle_sensor
        p = np.einsum("pij,pj->pi", T[:, :3, :3], f.xyz.astype(np.float64)) + T[:, :3, 3]
        near = np.linalg.norm(f.xyz, axis=1) < 15
        errs.append(p[near, 2] - _truth_height(truth, p[near, 0], p[near, 1]))
    err = np.concatenate(errs)
    assert np.median(np.abs(err)) < 0.05


def _truth_height(truth: reader.SimTruth, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h = np.asarray(truth.height[...])
    j = np.floor((x - truth.x0) / truth.res_m).astype(int)
    i = np.floor((y - truth.y0) / truth.res_m).astype(int)
    return h[np.clip(i, 0, h.shape[0] - 1), np.clip(j, 0, h.shape[1] - 1)]


# --- run folder --------------------------------------------------------------------------------


def test_reader_round_trip(run_dir):
    assert reader.guess(run_dir)
    run = open_run(run_dir)
    assert run.meta["source"] == "sim"
    assert [s.name for s in run.streams] == ["stereo", "velodyne_0", "velodyne_1", "livox"]
    assert [s.kind for s in run.streams] == ["stereo", "lidar", "lidar", "lidar"]
    true = np.load(run_dir / "true_poses.npy")
    np.testing.assert_allclose(run.true_poses.to_array(), true)
    assert run.poses.t.shape == run.true_poses.t.shape
    for s in run.streams:
        assert s.T_vehicle_sensor.shape == (4, 4)
        assert len(s) == len(run.poses) - 2
        f = s.frame(len(s) // 2)
        assert f.xyz.dtype == np.float32 and f.xyz.shape[1] == 3 and len(f) > 100
        assert (f.rgb_u8 is not None) == (s.kind == "stereo")
        assert (f.dt_s is not None) == s.name.startswith("velodyne")
        assert run.poses.covers(np.array([f.t]))[0]
    # Frames are read on demand, equal to np.load's rows, and the run's arrays are never mapped
    # into the process (a map keeps every page a replay touched resident).
    folder = run_dir / "streams" / run.streams[0].name
    points, rgb, offsets = (np.load(folder / f) for f in ("points.npy", "rgb.npy", "offsets.npy"))
    for i in (0, len(run.streams[0]) - 1):
        f = run.streams[0].frame(i)
        np.testing.assert_array_equal(f.xyz, points[offsets[i]:offsets[i + 1]])
        np.testing.assert_array_equal(f.rgb_u8, rgb[offsets[i]:offsets[i + 1]])
    with open("/proc/self/maps") as maps:
        assert str(run_dir) not in maps.read()
    assert run.imu.columns == ("wx", "wy", "wz", "ax", "ay", "az") and run.imu.values.shape[1] == 6
    assert run.shock.values.shape[1] == 4 and run.wheel_speed.values.shape[1] == 4
    assert np.all(np.diff(run.imu.t) > 0)


def test_truth_sample_bev_matches_nearest_cell(run_dir):
    run = open_run(run_dir)
    grid = BevGrid(length_m=4.0, width_m=2.0, res_m=0.1, proximal_m=1.0)
    pose = run.true_poses.to_array()[len(run.true_poses) // 2]
    ego = EgoFrame.from_pose(pose[1:4], pose[4:8])
    bev = run.truth.sample_bev(grid, ego)
    assert bev["rgb_u8"].shape == (3, 20, 40) and bev["height_m"].shape == (20, 40) and bev["cls"].shape == (20, 40)
    h = np.asarray(run.truth.height[...])
    rgb = np.asarray(run.truth.rgb[...])
    # Slow reference: one cell at a time.
    for r, c in ((0, 0), (19, 39), (10, 3), (5, 30)):
        x = (c + 0.5) * grid.res_m
        y = grid.y_left_m - (r + 0.5) * grid.res_m
        wx = ego.xyz[0] + np.cos(ego.yaw) * x - np.sin(ego.yaw) * y
        wy = ego.xyz[1] + np.sin(ego.yaw) * x + np.cos(ego.yaw) * y
        i, j = int(np.floor((wy - run.truth.y0) / run.truth.res_m)), int(np.floor((wx - run.truth.x0) / run.truth.res_m))
        assert bev["height_m"][r, c] == pytest.approx(h[i, j] - ego.xyz[2], abs=1e-5)
        assert tuple(bev["rgb_u8"][:, r, c]) == tuple(rgb[i, j])
    # The vehicle stands on the trail: ground right ahead is near ego height.
    assert abs(np.median(bev["height_m"][:, :10])) < 0.15


def test_truth_sample_bev_reuses_its_window_exactly(run_dir):
    """Consecutive poses share the decompressed block: every cell still equals the nearest cell of
    the whole raster held in memory (the reference), also where the map leaves the raster."""
    run = open_run(run_dir)
    h, cls, rgb = (np.asarray(a[...]) for a in (run.truth.height, run.truth.cls, run.truth.rgb))
    ny, nx = h.shape
    grid = BevGrid(length_m=6.0, width_m=4.0, res_m=0.1, proximal_m=1.0)
    x, y = grid.cell_centers()
    poses = run.true_poses.to_array()
    picks = [*range(20), *range(20, len(poses), max(1, len(poses) // 12))]
    egos = [EgoFrame.from_pose(poses[k, 1:4], poses[k, 4:8]) for k in picks]
    # in order, so most calls reuse the block; then a map that reaches past the raster's corner
    egos.append(EgoFrame(np.array([run.truth.x0 + 1.0, run.truth.y0 + 1.0, 0.0]), 1.25 * np.pi))
    for ego in egos:
        bev = run.truth.sample_bev(grid, ego)
        wx = ego.xyz[0] + np.cos(ego.yaw) * x - np.sin(ego.yaw) * y
        wy = ego.xyz[1] + np.sin(ego.yaw) * x + np.cos(ego.yaw) * y
        i = np.floor((wy - run.truth.y0) / run.truth.res_m).astype(int)
        j = np.floor((wx - run.truth.x0) / run.truth.res_m).astype(int)
        ok = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        ic, jc = np.clip(i, 0, ny - 1), np.clip(j, 0, nx - 1)
        want_h = np.where(ok, h[ic, jc] - np.float32(ego.xyz[2]), np.nan).astype(np.float32)
        np.testing.assert_array_equal(bev["height_m"], want_h)
        np.testing.assert_array_equal(bev["cls"], np.where(ok, cls[ic, jc], 255))
        np.testing.assert_array_equal(bev["rgb_u8"], np.where(ok, np.moveaxis(rgb[ic, jc], -1, 0), 0))
    assert ok.any() and not ok.all()


def test_missing_and_corrupt_files_are_named(run_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    (broken / "poses.npy").unlink()
    with pytest.raises(InputError, match="poses.npy"):
        open_run(broken)
    shutil.copy(run_dir / "poses.npy", broken / "poses.npy")
    np.save(broken / "streams" / "livox" / "offsets.npy", np.array([0, 5]))
    with pytest.raises(InputError, match=r"livox.*offsets.npy"):
        open_run(broken)
    (broken / "run.json").write_text("{not json")
    with pytest.raises(InputError, match="run.json"):
        reader.open_run(broken)
    assert not reader.guess(broken)
    with pytest.raises(InputError, match="run.json"):
        reader.open_run(tmp_path)


def test_existing_output_refused_unless_overwrite(run_dir, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    with pytest.raises(InputError, match="already exists"):
        simulate(tiny_cfg(length_m=0.5), out, progress=False)
    simulate(tiny_cfg(length_m=0.5, half_width_m=4.0), out, progress=False, overwrite=True)
    assert reader.guess(out)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_presets_load():
    for name in ("small", "sim"):
        cfg = from_dict(SimConfig, load_yaml(name)["sim"], "sim")
        assert cfg.length_m > 0
    assert from_dict(SimConfig, {"world": {"flat": True}, "velodyne": {"mounts": [{"xyz_m": [0, 0, 2]}]}}).world.flat
    with pytest.raises(InputError, match="unknown key"):
        from_dict(SimConfig, {"world": {"bumpiness": 1}})
    assert replace(SimConfig(), seed=3).seed == 3


def test_coarse_noise_upsampling_matches_scipy_bilinear():
    f = _CoarseField(np.random.default_rng(0), (300, 400), 7, 1.0)
    rows, cols = np.arange(13, 200), np.arange(400)
    u, v = np.meshgrid((rows + 0.5) / 7, (cols + 0.5) / 7, indexing="ij")
    ref = ndimage.map_coordinates(f.grid.astype(np.float64), [u, v], order=1)
    np.testing.assert_allclose(f.rows(13, 200, 400), ref, atol=1e-5)


def test_sweep_motion_distortion_is_undone_by_per_point_time():
    """Driving away at 12 m/s from a 1 m wall 4 m behind (where the sweep starts and ends): the
    wall's points registered with the pose at their firing time lie on the wall; with the
    frame-stamp pose they smear by up to +/-0.6 m."""
    terrain = flat_terrain(seed=2)
    j_wall = int((-4.0 - terrain.x0) / terrain.res_m)
    terrain.height_m[:, j_wall - 25:j_wall] = 1.0
    tt = TerrainTensors(terrain)
    cfg = VelodyneConfig(noise_m=0.0)
    mount = mount_T((0.2, 0.0, 1.8), (0.0, 0.0, 0.0))
    dts = np.linspace(-cfg.sweep_s / 2, cfg.sweep_s / 2, 51)
    table = np.stack([make_T(np.eye(3), np.array([12.0 * t, 0.0, 0.0])) @ mount for t in dts])
    s = sample_terrain(tt, np.zeros(3), lidar_levels(cfg.sample_rings_m, cfg.max_range_m + 1.5))
    fr = render_sweep(tt, s, np.zeros(3), table, cfg, torch.Generator().manual_seed(0), noise=False)
    xyz, dt = fr.xyz.numpy().astype(np.float64), fr.dt_s.numpy()
    idx = np.clip(np.rint((dt - dts[0]) / (dts[1] - dts[0])).astype(int), 0, len(dts) - 1)
    per_point = np.einsum("pij,pj->pi", table[idx, :3, :3], xyz) + table[idx, :3, 3]
    stamp = xyz @ table[25, :3, :3].T + table[25, :3, 3]
    wall_x = terrain.x0 + j_wall * terrain.res_m

    def wall_error(p: np.ndarray) -> np.ndarray:
        face = (p[:, 2] > 0.2) & (p[:, 2] < 0.8) & (np.abs(p[:, 1]) < 3) & (p[:, 0] > -6) & (p[:, 0] < -2)
        assert face.sum() > 50
        return np.abs(p[face, 0] - wall_x)

    assert np.median(wall_error(per_point)) < 0.03
    assert np.percentile(wall_error(stamp), 90) > 0.3
