"""Future fusion: registration, per-point time, windows, planning and skip counts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from _synthetic import SMALL_GRID, T_VEH_LIDAR, T_VEH_STEREO, make_run, to_sensor, trajectory
from dbff.errors import InputError
from dbff.fusion.generate import generate
from dbff.fusion.mapping import LocalMapper, MapperConfig
from dbff.fusion.pairs import PairBuilder, footprint_bbox, frames_cloud, register_frame
from dbff.fusion.plan import SamplePlan, plan_runs, plan_samples
from dbff.geometry import EgoFrame, Trajectory, make_T
from dbff.sections import FusionConfig
from dbff.sources.base import PointFrame, Run, SensorStream

torch.set_num_threads(2)


def _single_frame_run(traj: Trajectory, T_vs: np.ndarray, frames: list[PointFrame], kind: str = "stereo") -> Run:
    times = np.array([f.t for f in frames])
    return Run("one", traj, [SensorStream("s", kind, T_vs, times, lambda i: frames[i])])


def _tilted_pose_traj(xyz: np.ndarray, yaw: float, roll: float, pitch: float) -> Trajectory:
    t = np.array([0.0, 10.0])
    q = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    return Trajectory(t, np.stack([xyz, xyz]), np.stack([q, q]), max_gap_s=20.0)


def test_registration_lands_in_the_hand_computed_cell():
    # A tilted vehicle (yaw 40 deg, roll and pitch) at a far-from-origin position; a rotated and
    # translated sensor sees one known world point. The ego frame is yaw-only, so the point's cell
    # follows from the yaw alone: ego x = 3.01 m, y = -1.01 m -> col floor(3.01 / 0.04) = 75,
    # row floor((4 + 1.01) / 0.04) = 125 on the 8 m x 8 m, 4 cm grid.
    yaw = math.radians(40.0)
    pos = np.array([1234.5, -678.25, 12.0])
    traj = _tilted_pose_traj(pos, yaw, roll=0.1, pitch=-0.15)
    ex, ey, ez = 3.01, -1.01, -0.4
    c, s = math.cos(yaw), math.sin(yaw)
    world = np.array([[pos[0] + c * ex - s * ey, pos[1] + s * ex + c * ey, pos[2] + ez]])
    T_vs = make_T(Rotation.from_euler("xyz", [0.3, -0.2, 1.1]), np.array([0.4, 0.3, 1.5]))
    xyz_s = to_sensor(traj, T_vs, np.array([2.0]), world)
    run = _single_frame_run(traj, T_vs, [PointFrame(2.0, xyz_s, np.array([[10, 20, 30]], np.uint8))])

    reg = register_frame(traj, run.streams[0], 0, origin=np.round(pos))
    np.testing.assert_allclose(reg.xyz[0] + np.round(pos), world[0], atol=2e-5)
    assert reg.range_m[0] == pytest.approx(np.linalg.norm(xyz_s[0]), rel=1e-6)

    builder = PairBuilder(run, LocalMapper(SMALL_GRID, MapperConfig(height_source="stereo")), FusionConfig())
    maps = builder.build(SamplePlan(0, 0, "one", 0, 2.0, 0.0, 3.0))
    mask = maps.input.mask_stereo.numpy()
    assert np.argwhere(mask).tolist() == [[125, 75]]
    assert maps.input.rgb_u8[:, 125, 75].tolist() == [10, 20, 30]
    assert maps.input.height_m[125, 75].item() == pytest.approx(ez, abs=1e-4)


def test_per_point_time_removes_sweep_smear():
    # At 10 m/s a 0.1 s sweep spans 1 m of travel. Registered with each point's own time the
    # points land where they are; with the frame stamp only, late points are off by up to 1 m.
    traj = trajectory(duration_s=3.0, speed=10.0, curve_radius=20.0)
    rng = np.random.default_rng(1)
    t0 = 1.0
    dt = np.sort(rng.uniform(0, 0.1, 500)).astype(np.float32)
    world = np.stack([rng.uniform(5, 30, 500), rng.uniform(-5, 5, 500), rng.uniform(-1, 1, 500)], 1)
    xyz_s = to_sensor(traj, T_VEH_LIDAR, t0 + dt.astype(np.float64), world)
    origin = np.zeros(3)
    stream = SensorStream("l", "lidar", T_VEH_LIDAR, np.array([t0]), lambda i: PointFrame(t0, xyz_s, None, dt))
    with_dt = register_frame(traj, stream, 0, origin)
    no_dt = register_frame(traj, SensorStream("l", "lidar", T_VEH_LIDAR, np.array([t0]), lambda i: PointFrame(t0, xyz_s)), 0, origin)
    err_dt = np.linalg.norm(with_dt.xyz - world, axis=1)
    err_stamp = np.linalg.norm(no_dt.xyz - world, axis=1)
    assert err_dt.max() < 1e-4
    assert err_stamp.max() > 0.5
    assert with_dt.t_min == pytest.approx(t0 + dt.min()) and with_dt.t_max == pytest.approx(t0 + dt.max())

    # In the map: with dt every point's cell is the cell of its true position.
    grid = SMALL_GRID
    run = Run("sweep", traj, [SensorStream("l", "lidar", T_VEH_LIDAR, np.array([t0]), lambda i: PointFrame(t0, xyz_s, None, dt))])
    ego = traj.ego_frame(t0 + 0.1)
    maps = PairBuilder(run, LocalMapper(grid), FusionConfig()).build(SamplePlan(0, 0, "sweep", 0, t0 + 0.1, t0 - 1, t0 + 1))
    T = ego.T_ego_world()
    e = world @ T[:3, :3].T + T[:3, 3]
    row, col, inside = grid.cells(torch.from_numpy(e[:, 0]), torch.from_numpy(e[:, 1]))
    expected = torch.zeros(grid.shape, dtype=torch.bool)
    expected[row[inside], col[inside]] = True
    assert inside.sum() > 20
    assert torch.equal(maps.input.mask_lidar, expected)


def test_input_has_no_future_frame_label_has_it():
    # Three frames: one before t (in both), one sweep that straddles t (label only: its last point
    # is captured after t), one after t (label only), one older than the past window (neither).
    traj = trajectory(duration_s=20.0, speed=1.0, tilt=False)
    t = 10.0
    ego = traj.ego_frame(t)
    targets = {"old": (1.01, 0.01), "past": (2.01, 0.01), "straddle": (3.01, 0.01), "future": (4.01, 0.01)}
    stamps = {"old": t - 5.0, "past": t - 0.5, "straddle": t - 0.05, "future": t + 1.0}
    frames = []
    for key in ("old", "past", "straddle", "future"):
        ex, ey = targets[key]
        w = np.array([[ego.xyz[0] + ex, ego.xyz[1] + ey, 0.0]])
        ts = stamps[key]
        dts = np.array([0.08], np.float32) if key == "straddle" else None
        xyz = to_sensor(traj, T_VEH_LIDAR, np.array([ts + (0.08 if dts is not None else 0.0)]), w)
        frames.append(PointFrame(ts, xyz, None, dts))
    run = _single_frame_run(traj, T_VEH_LIDAR, frames, kind="lidar")
    cfg = FusionConfig(past_s=4.0)
    maps = PairBuilder(run, LocalMapper(SMALL_GRID), cfg).build(SamplePlan(0, 0, "one", 100, t, t - cfg.past_s, t + 3.0))

    def cols(mask: torch.Tensor) -> set[int]:
        return {int(c) for c in torch.nonzero(mask)[:, 1]}

    col = {k: SMALL_GRID.col_of(v[0]) for k, v in targets.items()}
    assert cols(maps.input.mask_lidar) == {col["past"]}
    assert cols(maps.label.mask_lidar) == {col["past"], col["straddle"], col["future"]}


def test_plan_skips_and_counts_poses_without_future_or_past():
    # 12 s at 2 m/s, poses at 10 Hz: 121 poses, sampled every 5 -> 25 candidates at t = 0, 0.5,
    # ..., 12 s. With future_m = 8 m the vehicle needs 4 s more: t <= 8 s qualifies (17 samples).
    run = make_run(duration_s=12.0, speed=2.0)
    cfg = FusionConfig(sample_every_frames=5, future_m=8.0, require_full_past=False)
    planned = plan_runs([run], cfg, SMALL_GRID)
    plan = planned.samples
    assert [p.index for p in plan] == list(range(0, 81, 5))
    assert planned.skipped_no_future == 25 - 17 and planned.skipped_no_past == 0
    assert [p.slot for p in plan] == list(range(17))
    for p in plan:
        assert p.t_start == pytest.approx(p.t - cfg.past_s)
        # Arc length is 3-D and the ground undulates: slightly more than 2 m/s of path.
        assert p.t_end == pytest.approx(p.t + 4.0, abs=0.01) and p.t_end < p.t + 4.0
    # With the full 4 s past window required, t = 0 ... 3.5 s go too (8 more).
    full = plan_runs([run], FusionConfig(sample_every_frames=5, future_m=8.0, past_s=4.0), SMALL_GRID)
    assert [p.index for p in full.samples] == list(range(40, 81, 5))
    assert (full.skipped_no_past, full.skipped_no_future) == (8, 8)
    assert [p.slot for p in full.samples] == list(range(9))
    # A stop from 8 s to 13 s, 8 m of future = 4 s of driving, capped at 6.5 s: t <= 4 s reach it
    # by 8 s; t = 5..10 s wait out the stop (>= 7 s); t = 11, 12 s need 6 s and 5 s; t = 13..16 s
    # drive straight through; t >= 17 s run out of path (the run ends at 30 m driven).
    traj = trajectory(duration_s=20.0, speed=2.0, stop=(8.0, 13.0))
    stopped = Run("stop", traj, [])
    capped = plan_samples(
        stopped, FusionConfig(sample_every_frames=10, future_m=8.0, future_s_max=6.5, require_full_past=False), SMALL_GRID
    )
    assert [p.index for p in capped] == [0, 10, 20, 30, 40, 110, 120, 130, 140, 150, 160]


def test_plan_every_metres_and_clock_stereo():
    run = make_run(duration_s=12.0, speed=2.0)
    plan = plan_samples(run, FusionConfig(sample_every_m=3.0, future_m=8.0, require_full_past=False), SMALL_GRID)
    # Each sample is the first pose at or past the next multiple of 3 m driven.
    s = run.poses.arc_length()
    for k, p in enumerate(plan):
        assert s[p.index] >= 3.0 * k and (p.index == 0 or s[p.index - 1] < 3.0 * k)
    assert len(plan) == 6  # 0, 3, ..., 15 m; 18 m has no 8 m of path left in the 24 m run
    stereo = plan_samples(run, FusionConfig(clock="stereo", sample_every_frames=10, future_m=8.0), SMALL_GRID)
    assert [p.t for p in stereo] == pytest.approx(list(run.streams[0].times[[40, 50, 60, 70]]))
    with pytest.raises(InputError, match="sample_every_frames"):
        FusionConfig(sample_every_frames=0)
    with pytest.raises(InputError, match="unique"):
        plan_runs([run, run], FusionConfig(), SMALL_GRID)


def test_uncovered_frames_and_nonfinite_points_are_counted_not_fatal(tmp_path):
    full = trajectory(duration_s=10.0, speed=1.0, tilt=False)
    keep = (full.t < 5.0) | (full.t > 6.05)  # a 1.1 s pose gap, longer than max_gap_s
    traj = Trajectory(full.t[keep], full.xyz[keep], full.quat_xyzw[keep])
    ego = traj.ego_frame(3.0)
    good = to_sensor(traj, T_VEH_STEREO, np.array([3.0]), np.array([[ego.xyz[0] + 2.0, ego.xyz[1], 0.0]]))
    nan_pts = np.vstack([good, np.array([[np.nan, 0, 0], [np.inf, 1, 1]], np.float32)])
    frames = [
        PointFrame(3.0, nan_pts, np.full((3, 3), 7, np.uint8)),
        PointFrame(5.5, good, np.full((1, 3), 7, np.uint8)),  # inside the pose gap
    ]
    run = _single_frame_run(traj, T_VEH_STEREO, frames)
    summary = generate(run, tmp_path / "s.zarr", SMALL_GRID, MapperConfig(), FusionConfig(sample_every_frames=40, future_m=2.0),
                       progress=False)
    assert summary.frames_skipped == 1
    assert summary.points_nonfinite == 2
    assert summary.written == summary.planned > 0


def test_label_map_continues_the_input_map():
    """build() maps the input's points once: its maps are, bit for bit, the mapper's maps of the
    two clouds; the label cloud is the input's frames, then the future frames."""
    run = make_run(duration_s=10.0, curve_radius=15.0)
    cfg = FusionConfig(future_m=6.0)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID), cfg)
    for sample in plan_samples(run, cfg, SMALL_GRID)[1:4]:
        maps = builder.build(sample)
        clouds = builder.clouds(sample)
        n = len(clouds.input)
        assert 0 < n < len(clouds.label)
        assert torch.equal(clouds.label.xyz[:n], clouds.input.xyz)
        for got, cloud in ((maps.input, clouds.input), (maps.label, clouds.label)):
            want = LocalMapper(SMALL_GRID)(cloud, clouds.ego)
            assert got.stats == want.stats
            for name in ("rgb_u8", "height_m", "count_stereo", "count_lidar", "mask_stereo", "mask_lidar"):
                assert torch.equal(getattr(got, name), getattr(want, name)), name
        # the same points as every frame of the label window in capture order, reordered
        window = frames_cloud(builder._frames(sample.t_start, sample.t_end, footprint_bbox(SMALL_GRID, clouds.ego)))
        def points(c):
            return np.sort(np.concatenate([c.xyz.numpy(), c.range_m.numpy()[:, None]], 1).view("f4,f4,f4,f4"), axis=0)

        np.testing.assert_array_equal(points(builder.clouds(sample, crop=False).label), points(window))


def _on_map(xyz: np.ndarray, ego: EgoFrame, grid) -> np.ndarray:
    """Slow reference: which points land on the map (ego coordinates in float64, the grid's bounds
    with a rounding error's slack so that no point near an edge is missed)."""
    d = xyz[:, :2].astype(np.float64) - ego.xyz[:2]
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    eps = 1e-6
    with np.errstate(invalid="ignore"):
        return (u >= -eps) & (u < grid.length_m + eps) & (np.abs(v) <= grid.width_m / 2 + eps)


@pytest.mark.parametrize("seed", range(6))
def test_frame_crop_keeps_every_point_that_lands_on_the_map(seed):
    """RegisteredFrame.near keeps, in their order, a superset of the points that land on the map
    (against a slow per-point test), drops most of the others, and so leaves the maps unchanged."""
    from dbff.fusion.pairs import BLOCK_POINTS, RegisteredFrame

    rng = np.random.default_rng(seed)
    ego = EgoFrame(np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 0.3]), float(rng.uniform(-math.pi, math.pi)))
    P = 320 * BLOCK_POINTS + 17
    # a sweep-like frame: rings of 1-25 m around the ego, each ring's points ordered by azimuth
    ring = np.sort(rng.integers(0, 40, P))
    az = np.concatenate([np.sort(rng.uniform(-math.pi, math.pi, np.count_nonzero(ring == k))) for k in range(40)])
    r = 1.0 + 0.6 * ring + rng.normal(0, 0.05, P)
    xyz = np.stack([ego.xyz[0] + r * np.cos(az), ego.xyz[1] + r * np.sin(az), rng.normal(0, 0.3, P)], 1).astype(np.float32)
    bad = rng.choice(P, 12, replace=False)
    xyz[bad[:4], 0], xyz[bad[4:8], 1], xyz[bad[8:], 2] = np.nan, np.inf, np.nan
    rgb = rng.integers(0, 255, (P, 3), dtype=np.uint8)
    finite = np.isfinite(xyz).all(1)
    bbox = np.array([*xyz[finite, :2].min(0), *xyz[finite, :2].max(0)], np.float64)[[0, 1, 2, 3]]
    frame = RegisteredFrame(xyz, np.linalg.norm(xyz, axis=1).astype(np.float32), rgb, 0, 0.0, 0.1, bbox, 12)
    parts = frame.near(SMALL_GRID, ego)
    assert all(np.shares_memory(f.xyz, xyz) for f in parts)  # views, not copies
    kept = RegisteredFrame(*(np.concatenate([getattr(f, k) for f in parts]) for k in ("xyz", "range_m", "rgb_u8")),
                           0, 0.0, 0.1, bbox, 0)
    assert 0 < len(kept.range_m) < P
    # the kept points are the frame's points in their order, with every point that lands on the map
    on = _on_map(xyz, ego, SMALL_GRID)
    on_kept = _on_map(kept.xyz, ego, SMALL_GRID)
    np.testing.assert_array_equal(kept.xyz[on_kept], xyz[on])
    np.testing.assert_array_equal(kept.rgb_u8[on_kept], rgb[on])
    assert len(kept.range_m) < 0.75 * P  # most of the off-map points are gone (the map is 8 m x 8 m)
    # and the mapper's maps of the two clouds are identical
    mapper = LocalMapper(SMALL_GRID)
    full, cropped = (mapper(frames_cloud([f]), ego) for f in (frame, kept))
    for name in ("rgb_u8", "height_m", "count_stereo", "count_lidar"):
        assert torch.equal(getattr(full, name), getattr(cropped, name)), name
    assert full.stats["n_used"] == cropped.stats["n_used"] > 0


@pytest.mark.parametrize("case", ["finite", "nan", "inf", "all nan", "empty", "huge", "short"])
def test_frame_bounds_match_a_per_point_loop(case):
    """A registered frame's bbox and non-finite count, and each block's bounds, against plain
    Python loops over the points (finite points only, a point with any NaN/inf coordinate left out
    of the frame's bbox; a block bounds its finite x and y values)."""
    from dbff.fusion.pairs import BLOCK_POINTS, RegisteredFrame, _bbox

    rng = np.random.default_rng(len(case))
    P = {"empty": 0, "short": 5}.get(case, 3 * BLOCK_POINTS + 41)
    xyz = rng.normal(0, 30, (P, 3)).astype(np.float32)
    if case == "nan":
        xyz[rng.choice(P, 7, replace=False), rng.integers(0, 3, 7)] = np.nan
    if case == "inf":
        xyz[rng.choice(P, 5, replace=False), rng.integers(0, 3, 5)] = np.inf
        xyz[3, 2] = -np.inf
    if case == "all nan":
        xyz[:] = np.nan
    if case == "huge":  # finite, but their float32 sum overflows
        xyz[:, 0] = 3e38
    rows = [tuple(float(v) for v in p) for p in xyz]
    fin = [p for p in rows if all(math.isfinite(v) for v in p)]
    want = [min(p[0] for p in fin), min(p[1] for p in fin), max(p[0] for p in fin), max(p[1] for p in fin)] if fin else [math.nan] * 4
    bbox, bad = _bbox(xyz)
    np.testing.assert_array_equal(bbox, np.array(want))
    assert bad == len(rows) - len(fin)
    blocks = RegisteredFrame(xyz, np.zeros(P, np.float32), None, 1, 0.0, 0.0, bbox, bad)._blocks()
    assert blocks.shape == (-(-P // BLOCK_POINTS), 4)
    for b, i in enumerate(range(0, P, BLOCK_POINTS)):
        xs = [p[0] for p in rows[i:i + BLOCK_POINTS] if math.isfinite(p[0])]
        ys = [p[1] for p in rows[i:i + BLOCK_POINTS] if math.isfinite(p[1])]
        exp = [min(xs, default=math.nan), min(ys, default=math.nan), max(xs, default=math.nan), max(ys, default=math.nan)]
        np.testing.assert_array_equal(blocks[b], np.array(exp), err_msg=f"block {b}")


def _compact(stream: SensorStream) -> SensorStream:
    """The stream with each frame's points in sensor-frame 0.5 m bands of x, then by y (spatially
    compact runs of points, as a sweep's sectors or an image's rows are)."""
    def load(i: int) -> PointFrame:
        f = stream.frame(i)
        order = np.lexsort((f.xyz[:, 1], np.floor(f.xyz[:, 0] / 0.5)))
        def pick(a):
            return None if a is None else a[order]
        return PointFrame(f.t, f.xyz[order], pick(f.rgb_u8), pick(f.dt_s))
    return SensorStream(stream.name, stream.kind, stream.T_vehicle_sensor, stream.times, load)


def test_builder_maps_are_those_of_the_uncropped_clouds():
    run = make_run(duration_s=10.0, curve_radius=15.0, n_stereo=6000, n_lidar=6000, reach_m=14.0)
    run = Run(run.name, run.poses, [_compact(s) for s in run.streams], run.true_poses, run.truth)
    cfg = FusionConfig(future_m=6.0)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID), cfg)
    cropped_any = False
    for sample in plan_samples(run, cfg, SMALL_GRID)[1:6]:
        maps = builder.build(sample)
        full = builder.clouds(sample, crop=False)
        cropped_any |= len(builder.clouds(sample).label) < len(full.label)
        want_in, want_lab = LocalMapper(SMALL_GRID).map_pair(full.label, len(full.input), full.ego)
        for got, want in ((maps.input, want_in), (maps.label, want_lab)):
            for name in ("rgb_u8", "height_m", "count_stereo", "count_lidar"):
                assert torch.equal(getattr(got, name), getattr(want, name)), name
    assert cropped_any


def test_label_matches_truth_on_synthetic_world(tmp_path):
    # Registered with exact poses, the label's colours equal the world's checkerboard except in
    # cells that straddle a square edge, and heights are within the ground's variation in a cell.
    run = make_run(duration_s=10.0, curve_radius=15.0)
    builder = PairBuilder(run, LocalMapper(SMALL_GRID), FusionConfig(future_m=6.0))
    plan = plan_samples(run, FusionConfig(future_m=6.0), SMALL_GRID)
    maps = builder.build(plan[2])
    truth = run.truth.sample_bev(SMALL_GRID, run.true_poses.ego_frame(plan[2].t))
    m = maps.label.mask_lidar.numpy()
    assert m.mean() > 0.3
    assert np.abs(maps.label.height_m.numpy() - truth["height_m"])[m].max() < 0.01
    ms = maps.label.mask_stereo.numpy()
    assert (maps.label.rgb_u8.numpy() != truth["rgb_u8"]).any(0)[ms].mean() < 0.1
    # The input is a subset of the label (same frames up to t, plus the future).
    assert not (maps.input.mask_lidar.numpy() & ~m).any()
    assert maps.label.mask_lidar.sum() > maps.input.mask_lidar.sum()


def test_a_run_too_short_for_the_windows_is_a_clear_error(tmp_path):
    run = make_run(duration_s=5.0)
    with pytest.raises(InputError, match="no pose to sample.*past_s=4.0.*future_m=32.0"):
        generate(run, tmp_path / "s.zarr", SMALL_GRID, MapperConfig(), FusionConfig(), progress=False)
    assert not (tmp_path / "s.zarr").exists()
