"""LocalMapper against a slow, obvious per-point reference (a Python loop with a dict per cell)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbff.errors import InputError
from dbff.fusion.mapping import SOURCE_LIDAR, SOURCE_STEREO, LocalMapper, MapperConfig, PointCloud
from dbff.geometry import EgoFrame, transform_points
from dbff.grid import BevGrid
from dbff.layers import BevMap

STRATEGIES = ("avg", "idw", "closest")
SOURCES = ("stereo", "lidar", "all")


# -- the reference ---------------------------------------------------------------------------


def reference_map(grid: BevGrid, cfg: MapperConfig, cloud: PointCloud, ego: EgoFrame) -> dict:
    """One point at a time: world -> ego with the 4x4 matrix, cells by the grid's formula, then
    per-cell lists, reduced by the textbook definition of each strategy."""
    H, W = grid.shape
    xyz_w = cloud.xyz.cpu().double().numpy()
    rng = cloud.range_m.cpu().numpy()
    src = cloud.source.cpu().numpy()
    rgb = None if cloud.rgb_u8 is None else cloud.rgb_u8.cpu().numpy()
    T = ego.T_ego_world()
    stats = {"n_in": len(cloud), "n_nonfinite": 0, "n_outside": 0, "n_voxel_dropped": 0, "n_used": 0}
    pts = []  # (index, row, col, z_m, range, source, voxel z slice)
    for i in range(len(cloud)):
        p = xyz_w[i]
        if not (np.isfinite(p).all() and math.isfinite(float(rng[i]))):
            stats["n_nonfinite"] += 1
            continue
        e = T[:3, :3] @ p + T[:3, 3]
        col = math.floor(e[0] * grid.inv_res)
        row = math.floor((grid.y_left_m - e[1]) * grid.inv_res)
        if not (0 <= col < W and 0 <= row < H):
            stats["n_outside"] += 1
            continue
        z = float(np.float32(p[2] - ego.xyz[2]))
        zbin = math.floor((p[2] - ego.xyz[2]) * grid.inv_res)  # voxel slice from the float64 height
        pts.append((i, row, col, z, float(rng[i]), int(src[i]), zbin))
    if cfg.voxel_downsample:
        best: dict[tuple, tuple] = {}
        for pt in pts:
            i, row, col, z, r, s, zbin = pt
            key = (row, col, zbin, s)
            if key not in best or r < best[key][4]:
                best[key] = pt
        kept = sorted(best.values())
        stats["n_voxel_dropped"] = len(pts) - len(kept)
        pts = kept
    stats["n_used"] = len(pts)

    count = {0: np.zeros((H, W), np.int32), 1: np.zeros((H, W), np.int32)}
    for _, row, col, _, _, s, _ in pts:
        count[s][row, col] += 1

    def want(s: int, which: str) -> bool:
        return which == "all" or s == {"stereo": 0, "lidar": 1}[which]

    def reduce(values: list[tuple[float, float]], strategy: str) -> float:
        """values: (value, range) in point order."""
        if strategy == "closest":
            best_v, best_r = values[0]
            for v, r in values[1:]:
                if r < best_r:  # strict: ties keep the earlier point
                    best_v, best_r = v, r
            return best_v
        if strategy == "avg":
            return sum(v for v, _ in values) / len(values)
        w = [1.0 / max(r, cfg.idw_d_min_m) for _, r in values]
        return sum(wi * v for wi, (v, _) in zip(w, values)) / sum(w)

    rgb_cells: dict[tuple[int, int], list] = {}
    h_cells: dict[tuple[int, int], list] = {}
    for i, row, col, z, r, s, _ in pts:
        if want(s, cfg.rgb_source):
            colour = (0, 0, 0) if rgb is None else tuple(int(c) for c in rgb[i])
            rgb_cells.setdefault((row, col), []).append((colour, r))
        if want(s, cfg.height_source):
            h_cells.setdefault((row, col), []).append((z, r))
    rgb_map = np.zeros((3, H, W), np.uint8)
    for (row, col), vals in rgb_cells.items():
        for ch in range(3):
            v = reduce([(c[ch], r) for c, r in vals], cfg.rgb_strategy)
            rgb_map[ch, row, col] = int(np.round(v))
    height = np.zeros((H, W), np.float32)
    for (row, col), vals in h_cells.items():
        height[row, col] = reduce(vals, cfg.height_strategy)
    return {
        "rgb_u8": rgb_map,
        "height_m": height,
        "mask_stereo": count[0] > 0,
        "mask_lidar": count[1] > 0,
        "count_stereo": count[0],
        "count_lidar": count[1],
        "stats": stats,
    }


def assert_maps_equal(got: BevMap, ref: dict, cfg: MapperConfig) -> None:
    out = got.numpy()
    assert out["stats"] == ref["stats"]
    for name in ("mask_stereo", "mask_lidar", "count_stereo", "count_lidar"):
        assert out[name].dtype == ref[name].dtype, name
        np.testing.assert_array_equal(out[name], ref[name], err_msg=name)
    assert out["rgb_u8"].dtype == np.uint8 and out["height_m"].dtype == np.float32
    if cfg.rgb_strategy == "idw":
        # weights are float32 in the mapper: a mean at x.5 may round either way
        diff = np.abs(out["rgb_u8"].astype(int) - ref["rgb_u8"].astype(int))
        assert diff.max(initial=0) <= 1
    else:
        np.testing.assert_array_equal(out["rgb_u8"], ref["rgb_u8"])
    np.testing.assert_allclose(out["height_m"], ref["height_m"], rtol=1e-5, atol=1e-5)


# -- fixtures --------------------------------------------------------------------------------


def random_cloud(rng: np.random.Generator, P: int, grid: BevGrid, ego: EgoFrame, *, snap: bool) -> PointCloud:
    """Points over (and a bit beyond) the grid; with ``snap`` many sit exactly on cell edges and
    many share a range, to exercise the half-open edges and the tie rule."""
    ex = rng.uniform(-0.2 * grid.length_m, 1.2 * grid.length_m, P)
    ey = rng.uniform(-0.7 * grid.width_m, 0.7 * grid.width_m, P)
    if snap:
        on_edge = rng.random(P) < 0.5
        ex[on_edge] = np.round(ex[on_edge] / grid.res_m) * grid.res_m
        ey[on_edge] = np.round(ey[on_edge] / grid.res_m) * grid.res_m
    ez = rng.normal(0.0, 0.5, P)
    T = ego.T_world_ego()
    xyz = transform_points(T, np.stack([ex, ey, ez], 1))
    r = rng.uniform(0.0, 3.0, P).astype(np.float32)
    if snap:
        r = rng.choice(np.array([0.0, 0.5, 1.0, 1.5], np.float32), P)  # many exact ties
    src = rng.integers(0, 2, P).astype(np.uint8)
    rgb = rng.integers(0, 256, (P, 3)).astype(np.uint8)
    return PointCloud(torch.from_numpy(xyz), torch.from_numpy(r), torch.from_numpy(rgb), torch.from_numpy(src))


SMALL = BevGrid(length_m=1.0, width_m=1.0, res_m=0.1, proximal_m=0.2)
POW2 = BevGrid(length_m=2.0, width_m=1.0, res_m=0.125, proximal_m=0.5)


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("grid", [SMALL, POW2], ids=["res0.1", "res0.125"])
@pytest.mark.parametrize("snap", [False, True], ids=["random", "edges+ties"])
def test_matches_reference_all_strategies(strategy, grid, snap):
    rng = np.random.default_rng(hash((strategy, grid.res_m, snap)) % 2**32)
    ego = EgoFrame(np.zeros(3), 0.0) if snap else EgoFrame(np.array([3.0, -2.0, 0.7]), 0.4)
    cloud = random_cloud(rng, 600, grid, ego, snap=snap)
    for rgb_source, height_source in (("stereo", "lidar"), ("all", "all"), ("lidar", "stereo")):
        cfg = MapperConfig(strategy, rgb_source, strategy, height_source, idw_d_min_m=0.7)
        got = LocalMapper(grid, cfg)(cloud, ego)
        assert_maps_equal(got, reference_map(grid, cfg, cloud, ego), cfg)


@pytest.mark.parametrize("voxel", [False, True])
def test_paper_defaults_and_voxel_downsampling(voxel):
    rng = np.random.default_rng(7)
    ego = EgoFrame(np.array([100.0, 200.0, 5.0]), -2.0)
    cloud = random_cloud(rng, 1500, SMALL, ego, snap=False)
    # many points in few voxels so that downsampling really drops some
    cfg = MapperConfig(voxel_downsample=voxel)
    got = LocalMapper(SMALL, cfg)(cloud, ego)
    ref = reference_map(SMALL, cfg, cloud, ego)
    assert_maps_equal(got, ref, cfg)
    if voxel:
        assert ref["stats"]["n_voxel_dropped"] > 0


@pytest.mark.parametrize("voxel", [False, True])
def test_chunked_mapping_matches_reference(voxel):
    """Chunks of 37 points: ties, voxels and cells that span chunk boundaries."""
    rng = np.random.default_rng(5)
    ego = EgoFrame(np.zeros(3), 0.0)
    cloud = random_cloud(rng, 1000, POW2, ego, snap=True)
    for strategy in STRATEGIES:
        cfg = MapperConfig(strategy, "all", strategy, "lidar", voxel_downsample=voxel)
        got = LocalMapper(POW2, cfg, chunk_points=37)(cloud, ego)
        assert_maps_equal(got, reference_map(POW2, cfg, cloud, ego), cfg)


def test_voxel_downsampling_keeps_closest_result():
    rng = np.random.default_rng(3)
    ego = EgoFrame(np.zeros(3), 0.0)
    cloud = random_cloud(rng, 2000, POW2, ego, snap=True)
    cfg = MapperConfig(height_strategy="closest")
    plain = LocalMapper(POW2, cfg)(cloud, ego)
    thin = LocalMapper(POW2, MapperConfig(height_strategy="closest", voxel_downsample=True))(cloud, ego)
    assert torch.equal(plain.rgb_u8, thin.rgb_u8)
    assert torch.equal(plain.height_m, thin.height_m)
    assert torch.equal(plain.mask_stereo, thin.mask_stereo)
    assert thin.stats["n_voxel_dropped"] > 0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.lists(
        st.tuples(
            st.integers(-3, 12),  # x in units of res (edges exactly) ...
            st.integers(-3, 12),
            st.sampled_from([0.0, 0.03125, 0.0625, 0.1]),  # ... plus an offset (0: on the edge)
            st.sampled_from([0.0, 0.25, 1.0, 2.0, math.nan, math.inf]),  # ranges: ties, bad ones
            st.integers(0, 1),
            st.integers(0, 255),
            st.sampled_from([0.0, 0.5, -1.0, math.nan]),
        ),
        max_size=40,
    ),
    strategy=st.sampled_from(STRATEGIES),
    rgb_source=st.sampled_from(SOURCES),
    height_source=st.sampled_from(SOURCES),
    chunk=st.integers(1, 50),
)
def test_property_against_reference(data, strategy, rgb_source, height_source, chunk):
    res = POW2.res_m
    xyz = torch.tensor([[(i + f) * res, 0.5 - (j + f) * res, z] for i, j, f, _, _, _, z in data], dtype=torch.float64).reshape(-1, 3)
    r = torch.tensor([d[3] for d in data], dtype=torch.float32)
    src = torch.tensor([d[4] for d in data], dtype=torch.uint8)
    rgb = torch.tensor([[d[5], 255 - d[5], d[5] // 2] for d in data], dtype=torch.uint8).reshape(-1, 3)
    cloud = PointCloud(xyz, r, rgb, src)
    ego = EgoFrame(np.zeros(3), 0.0)
    cfg = MapperConfig(strategy, rgb_source, strategy, height_source)
    got = LocalMapper(POW2, cfg, chunk_points=chunk)(cloud, ego)
    assert_maps_equal(got, reference_map(POW2, cfg, cloud, ego), cfg)


def assert_same_map(got: BevMap, want: BevMap) -> None:
    """Every layer bit for bit (height included) and the same statistics."""
    assert got.stats == want.stats
    a, b = got.numpy(), want.numpy()
    for name in ("rgb_u8", "height_m", "mask_stereo", "mask_lidar", "count_stereo", "count_lidar"):
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31),
    P=st.integers(0, 300),
    cut=st.floats(0.0, 1.0),
    strategy=st.sampled_from(STRATEGIES),
    rgb_source=st.sampled_from(SOURCES),
    height_source=st.sampled_from(SOURCES),
    chunk=st.integers(1, 64),
    voxel=st.booleans(),
    snap=st.booleans(),
)
def test_map_pair_is_mapping_each_part(seed, P, cut, strategy, rgb_source, height_source, chunk, voxel, snap):
    """map_pair(cloud, n) against two separate calls on fresh mappers, bit for bit, and the slow
    reference; bad points, ties and chunk boundaries included, the same mapper reused."""
    rng = np.random.default_rng(seed)
    ego = EgoFrame(np.zeros(3), 0.0) if snap else EgoFrame(np.array([3.0, -2.0, 0.7]), 0.4)
    cloud = random_cloud(rng, P, POW2, ego, snap=snap)
    if P:
        cloud.range_m[rng.integers(0, P, max(1, P // 20))] = math.nan
        cloud.xyz[rng.integers(0, P, max(1, P // 20)), 1] = math.inf
    n = int(round(cut * P))
    cfg = MapperConfig(strategy, rgb_source, strategy, height_source, voxel_downsample=voxel, idw_d_min_m=0.7)
    mapper = LocalMapper(POW2, cfg, chunk_points=chunk)
    marks = []
    for _ in range(2):  # a second call on the same mapper: reused buffers hold nothing over
        first, whole = mapper.map_pair(cloud, n, ego, mark=lambda: marks.append(1))
        assert_same_map(first, LocalMapper(POW2, cfg, chunk_points=chunk)(cloud.head(n), ego))
        assert_same_map(whole, LocalMapper(POW2, cfg)(cloud, ego))
    assert marks == [1, 1]
    assert_maps_equal(first, reference_map(POW2, cfg, cloud.head(n), ego), cfg)
    assert_maps_equal(whole, reference_map(POW2, cfg, cloud, ego), cfg)


def test_map_pair_paper_grid_cloud():
    """A cloud of the paper's size class at the default grid, split as a pair's is: a few
    hundred thousand points, several of them per cell, both maps bit for bit."""
    grid = BevGrid(length_m=30.0, width_m=30.0, res_m=0.02, proximal_m=6.0)
    rng = np.random.default_rng(11)
    ego = EgoFrame(np.array([10.0, 5.0, 1.0]), 0.3)
    cloud = random_cloud(rng, 400_000, grid, ego, snap=False)
    first, whole = LocalMapper(grid).map_pair(cloud, 150_000, ego)
    assert_same_map(first, LocalMapper(grid)(cloud.head(150_000), ego))
    assert_same_map(whole, LocalMapper(grid)(cloud, ego))
    with pytest.raises(InputError, match="n_first"):
        LocalMapper(grid).map_pair(cloud, 400_001, ego)


# -- hand-computed cases ---------------------------------------------------------------------


def one_point_map(x: float, y: float, z: float, ego: EgoFrame, source: int = SOURCE_STEREO) -> BevMap:
    cloud = PointCloud.from_origin(
        torch.tensor([[x, y, z]], dtype=torch.float64),
        torch.tensor(ego.xyz),
        torch.tensor([[10, 20, 30]], dtype=torch.uint8),
        source,
    )
    return LocalMapper(BevGrid(), MapperConfig(height_source="all"))(cloud, ego)


def test_asymmetric_placement_default_grid():
    """5 m forward, 3 m left -> column 250, row 600; the mirrored cells stay empty."""
    m = one_point_map(5.0, 3.0, 0.25, EgoFrame(np.zeros(3), 0.0))
    assert torch.nonzero(m.mask_stereo).tolist() == [[600, 250]]
    assert m.rgb_u8[:, 600, 250].tolist() == [10, 20, 30]
    assert m.height_m[600, 250].item() == 0.25
    assert m.count_stereo.sum().item() == 1 and not m.mask_lidar.any()
    assert not m.mask_stereo[900, 250] and not m.mask_stereo[600, 1250]
    # 3 m to the right lands in row (15 + 3) / 0.02 = 900
    right = one_point_map(5.0, -3.0, 0.0, EgoFrame(np.zeros(3), 0.0))
    assert torch.nonzero(right.mask_stereo).tolist() == [[900, 250]]
    # behind the vehicle is off the grid
    behind = one_point_map(-5.0, 3.0, 0.0, EgoFrame(np.zeros(3), 0.0))
    assert not behind.mask_stereo.any() and behind.stats["n_outside"] == 1


@pytest.mark.parametrize("yaw_deg", [30.0, 90.0, -135.0])
def test_rotated_ego_hand_computed(yaw_deg):
    """A point 5.01 m ahead and 3.01 m left of an ego at (10, 20, 1) with heading yaw: by hand,
    world = ego + (cos yaw * 5.01 - sin yaw * 3.01, sin yaw * 5.01 + cos yaw * 3.01)."""
    yaw = math.radians(yaw_deg)
    ego = EgoFrame(np.array([10.0, 20.0, 1.0]), yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    x = 10.0 + c * 5.01 - s * 3.01
    y = 20.0 + s * 5.01 + c * 3.01
    m = one_point_map(x, y, 1.5, ego, SOURCE_LIDAR)
    # col floor(5.01 * 50) = 250, row floor((15 - 3.01) * 50) = floor(599.5) = 599
    assert torch.nonzero(m.mask_lidar).tolist() == [[599, 250]]
    assert m.height_m[599, 250].item() == pytest.approx(0.5, abs=1e-6)


def test_ties_go_to_the_earliest_point():
    ego = EgoFrame(np.zeros(3), 0.0)
    xyz = torch.tensor([[1.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    rng = torch.tensor([2.0, 1.0, 1.0, 3.0])
    rgb = torch.tensor([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]], dtype=torch.uint8)
    cloud = PointCloud(xyz, rng, rgb, torch.zeros(4, dtype=torch.uint8))
    m = LocalMapper(BevGrid())(cloud, ego)
    assert m.rgb_u8[:, 750, 50].tolist() == [2, 2, 2]
    # -0.0 is a valid range and ties with +0.0 (the sign bit must not make it win)
    cloud = PointCloud(xyz[:2], torch.tensor([0.0, -0.0]), rgb[:2], torch.zeros(2, dtype=torch.uint8))
    assert LocalMapper(BevGrid())(cloud, ego).rgb_u8[:, 750, 50].tolist() == [1, 1, 1]


def test_idw_weights_hand_computed():
    ego = EgoFrame(np.zeros(3), 0.0)
    xyz = torch.tensor([[1.0, 0.0, 1.0], [1.0, 0.0, 3.0], [1.0, 0.0, 7.0]], dtype=torch.float64)
    rng = torch.tensor([0.1, 2.0, 4.0])  # 0.1 is clamped to d_min = 1 m: weights 1, 1/2, 1/4
    cloud = PointCloud(xyz, rng, None, torch.ones(3, dtype=torch.uint8))
    m = LocalMapper(BevGrid(), MapperConfig(idw_d_min_m=1.0))(cloud, ego)
    assert m.height_m[750, 50].item() == pytest.approx((1 + 3 / 2 + 7 / 4) / (1 + 1 / 2 + 1 / 4), rel=1e-6)
    assert m.count_lidar[750, 50].item() == 3


def test_nonfinite_outside_and_empty():
    g = BevGrid()
    ego = EgoFrame(np.zeros(3), 0.0)
    xyz = torch.tensor(
        [[1.0, 0.0, 0.0], [math.nan, 0.0, 0.0], [1.0, math.inf, 0.0], [1.0, 0.0, -math.inf], [40.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
        dtype=torch.float64,
    )
    rng = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, math.nan])
    m = LocalMapper(g)(PointCloud(xyz, rng, None, torch.ones(6, dtype=torch.uint8)), ego)
    assert m.stats == {"n_in": 6, "n_nonfinite": 4, "n_outside": 1, "n_voxel_dropped": 0, "n_used": 1}
    assert m.count_lidar.sum().item() == 1 and torch.isfinite(m.height_m).all()
    empty = LocalMapper(g)(PointCloud.empty(), ego)
    assert empty.rgb_u8.shape == (3, 1500, 1500) and empty.height_m.shape == (1500, 1500)
    assert not empty.mask_stereo.any() and not empty.mask_lidar.any() and empty.stats["n_in"] == 0
    assert empty.rgb_u8.dtype == torch.uint8 and empty.count_lidar.dtype == torch.int32


def test_cloud_helpers_and_errors():
    a = PointCloud.from_origin(np.array([[3.0, 4.0, 0.0]]), np.zeros(3), np.array([[1, 2, 3]], np.uint8), SOURCE_STEREO)
    assert a.range_m.tolist() == [5.0] and a.range_m.dtype == torch.float32
    b = PointCloud.from_origin(torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]), torch.tensor([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]]))
    assert b.range_m.tolist() == [1.0, 2.0] and b.source.tolist() == [SOURCE_LIDAR] * 2
    c = PointCloud.cat([a, b])
    assert len(c) == 3 and c.xyz.dtype == torch.float64
    assert c.rgb_u8.tolist() == [[1, 2, 3], [0, 0, 0], [0, 0, 0]] and c.source.tolist() == [0, 1, 1]
    assert len(PointCloud.cat([])) == 0
    with pytest.raises(InputError, match="range_m"):
        PointCloud(torch.zeros(2, 3), torch.zeros(3), None, torch.zeros(2, dtype=torch.uint8))
    with pytest.raises(InputError, match="origin"):
        PointCloud.from_origin(np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(InputError, match=">= 0"):
        LocalMapper(SMALL)(PointCloud(torch.zeros(1, 3), torch.tensor([-1.0]), None, torch.zeros(1, dtype=torch.uint8)),
                           EgoFrame(np.zeros(3), 0.0))
    with pytest.raises(InputError, match="source"):
        LocalMapper(SMALL)(PointCloud(torch.zeros(1, 3), torch.ones(1), None, torch.full((1,), 2, dtype=torch.uint8)),
                           EgoFrame(np.zeros(3), 0.0))
    with pytest.raises(InputError, match="rgb_strategy"):
        MapperConfig(rgb_strategy="median")
    with pytest.raises(InputError, match="height_source"):
        MapperConfig(height_source="radar")


def test_float32_world_points_and_map_to():
    ego = EgoFrame(np.array([0.5, 0.5, 0.0]), 0.0)
    xyz = torch.tensor([[0.75, 0.5, 1.0]], dtype=torch.float32)
    m = LocalMapper(SMALL)(PointCloud(xyz, torch.ones(1), None, torch.ones(1, dtype=torch.uint8)), ego)
    assert m.mask_lidar[5, 2] and m.height_m[5, 2].item() == 1.0
    assert m.to("cpu").numpy()["mask_lidar"].sum() == 1


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_cuda_matches_cpu(strategy):
    rng = np.random.default_rng(11)
    ego = EgoFrame(np.array([1.0, 2.0, 0.3]), 0.9)
    # continuous positions: snapped ones sit within rounding of a cell edge after the rotated
    # round trip, where CPU and GPU matmuls may legitimately disagree; discrete ranges for ties
    cloud = random_cloud(rng, 200_000, BevGrid(), ego, snap=False)
    cloud.range_m = torch.from_numpy(rng.choice(np.array([0.5, 1.0, 2.0], np.float32), len(cloud)))
    cfg = MapperConfig(strategy, "stereo", strategy, "lidar")
    cpu = LocalMapper(BevGrid(), cfg, "cpu")(cloud, ego)
    gpu = LocalMapper(BevGrid(), cfg, "cuda")(cloud, ego)
    assert gpu.height_m.device.type == "cuda"
    gpu = gpu.to("cpu")
    for name in ("mask_stereo", "mask_lidar", "count_stereo", "count_lidar"):
        assert torch.equal(getattr(cpu, name), getattr(gpu, name)), name
    if strategy == "closest":
        assert torch.equal(cpu.rgb_u8, gpu.rgb_u8) and torch.equal(cpu.height_m, gpu.height_m)
    else:  # summation order differs on the GPU
        assert (cpu.rgb_u8.int() - gpu.rgb_u8.int()).abs().max() <= 1
        torch.testing.assert_close(cpu.height_m, gpu.height_m, rtol=1e-5, atol=1e-5)
    assert cpu.stats == gpu.stats
