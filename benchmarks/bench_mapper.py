"""LocalMapper end to end vs scipy.stats.binned_statistic_2d vs numpy ufunc.at, same layers.

Input: an accumulated, world-frame cloud in scan order, like the one future fusion hands the
mapper: F frames of a vehicle driving a gentle curve at 5 m/s (10 Hz); per frame the stereo points
(raster order of a forward camera, ground hits within the 40 m range cut, depth noise growing as
z^2) followed by the points of two VLP-32-like spinning LiDARs (firing order: all 32 beams per
azimuth, ground hits only). Density therefore falls with range; the LiDARs see all round, so a
large fraction lies behind the ego or beyond 30 m (reported as ``inside_fraction``). The map is
made in the ego frame of a pose 60 % along the path. Each point is counted once.

Layers, all three implementations: RGB Closest from stereo (minimum capture range, ties to the
earliest point), height IDW-Avg from LiDAR (weight 1 / max(range, d_min)), mask and count per
source. What each timed region computes, from the same world-frame float64 arrays:

``dbff.fusion.mapping.LocalMapper``
    ``LocalMapper(grid)(cloud, ego)`` with the paper defaults -> ``BevMap`` (on ``--device``).
``scipy.binned_statistic_2d``
    numpy world -> ego transform and finite / on-grid filter (scipy's last bin is closed, so the far
    edges must be cut first); per source one ``'count'`` by ``binned_statistic_dd`` (the engine
    of ``binned_statistic_2d``; it can reuse one binning through ``binned_statistic_result``)
    whose binning is reused for: stereo ``'min'`` of range, then a ``binned_statistic_2d``
    ``'min'`` of the point index over the points whose range equals their cell's minimum (the
    earliest closest point) -> colour; LiDAR ``'sum'`` of ``[w * z, w]`` -> height.
``numpy.ufunc.at``
    the same transform and filter; flat cell index; ``np.add.at`` counts; ``np.minimum.at`` of
    range, then of the index of the tying points -> colour; ``np.add.at`` of ``w * z`` and ``w``.

All three results are asserted equal (counts, masks and RGB exactly; height to 1e-5 m).
Times: median of ``--repeats`` after one warm-up for LocalMapper (at ``--threads``, and on the CPU
also at 1 thread, in the same run), median of ``--baseline-repeats``
for the baselines (their first, checked run is the warm-up). Peak memory: RSS growth over one
untimed call, sampled by a thread every 1 ms (psutil), for every implementation (for LocalMapper
after the warm-up, plus the scratch buffers it keeps between calls); for the numpy and
scipy paths also the tracemalloc peak (numpy reports its buffers to tracemalloc; torch does not);
on CUDA, ``torch.cuda.max_memory_allocated``.

    python benchmarks/bench_mapper.py            # 5 M stereo + 5 M LiDAR points
    python benchmarks/bench_mapper.py --smoke    # 100 k + 100 k, a few seconds
"""

from __future__ import annotations

import math
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy
import torch
from scipy.stats import binned_statistic_2d, binned_statistic_dd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RssPeak, emit, load_average, median_time, parser  # noqa: E402
from dbff.fusion.mapping import SOURCE_LIDAR, SOURCE_STEREO, LocalMapper, MapperConfig, PointCloud  # noqa: E402
from dbff.geometry import EgoFrame  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402

BENCH = "mapper"

# Sensor constants (TartanDrive 2.0's MultiSense S21 stereo camera and VLP-32C).
F_PX, BASELINE_M, SIGMA_D_PX = 477.6, 0.21, 0.25
IMG_W, IMG_H = 640, 400
CAM_XYZ, CAM_PITCH = np.array([0.6, 0.0, 1.6]), math.radians(12.0)
STEREO_RANGE_M = 40.0
LIDAR_MOUNTS = (np.array([0.2, 0.4, 1.8]), np.array([0.2, -0.4, 1.8]))
LIDAR_ELEV = np.radians(np.linspace(-25.0, 15.0, 32))
LIDAR_RANGE_M = 100.0


def terrain_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Gentle bumps (m) so heights vary from cell to cell."""
    return 0.15 * np.sin(0.7 * x) * np.cos(0.5 * y) + 0.03 * np.sin(7.0 * x + 3.0 * y)


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Procedural colour (uint8) of the ground at world (x, y)."""
    r = 120 + 80 * np.sin(3.1 * x) * np.cos(2.3 * y)
    g = 110 + 60 * np.sin(1.7 * y + 0.4 * x)
    b = 90 + 50 * np.cos(5.3 * x - 1.1 * y)
    return np.clip(np.stack([r, g, b], 1), 0, 255).astype(np.uint8)


def pose(k: float) -> tuple[np.ndarray, float]:
    """Vehicle position (m) and yaw (rad) at frame k: 5 m/s, 10 Hz, a slow left curve."""
    yaw = 0.3 + 0.01 * k
    s = 0.5 * k
    return np.array([1000.0 + s * math.cos(0.3 + 0.005 * k), 2000.0 + s * math.sin(0.3 + 0.005 * k), 50.0]), yaw


def _to_world(p_v: np.ndarray, k: int) -> np.ndarray:
    xyz, yaw = pose(k)
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.empty_like(p_v)
    out[:, 0] = xyz[0] + c * p_v[:, 0] - s * p_v[:, 1]
    out[:, 1] = xyz[1] + s * p_v[:, 0] + c * p_v[:, 1]
    out[:, 2] = xyz[2] + p_v[:, 2]
    return out


def _subsample(rng: np.random.Generator, n_have: int, n_want: int) -> np.ndarray:
    """Sorted random subset (keeps scan order)."""
    if n_want >= n_have:
        return np.arange(n_have)
    return np.sort(rng.choice(n_have, n_want, replace=False))


def stereo_frame(rng: np.random.Generator, k: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` coloured ground points (world, m), their ranges (m) and colours, in raster order."""
    u, v = np.meshgrid(np.arange(IMG_W, dtype=np.float64), np.arange(IMG_H, dtype=np.float64))
    # optical frame (x right, y down, z forward) -> vehicle (x forward, y left, z up), pitched down
    d_cam = np.stack([np.ones(u.size), -(u.ravel() - IMG_W / 2) / F_PX, -(v.ravel() - IMG_H / 2) / F_PX], 1)
    cp, sp = math.cos(CAM_PITCH), math.sin(CAM_PITCH)
    d = np.stack([cp * d_cam[:, 0] + sp * d_cam[:, 2], d_cam[:, 1], -sp * d_cam[:, 0] + cp * d_cam[:, 2]], 1)
    down = d[:, 2] < -1e-3
    t = np.where(down, CAM_XYZ[2] / np.maximum(-d[:, 2], 1e-3), np.inf)
    depth = t * (cp * d[:, 0] - sp * d[:, 2])  # along the optical axis
    rng_m = t * np.linalg.norm(d, axis=1)
    ok = np.flatnonzero(down & (rng_m < STEREO_RANGE_M))
    ok = ok[_subsample(rng, ok.size, n)]
    noise = rng.normal(0.0, 1.0, ok.size) * depth[ok] ** 2 * SIGMA_D_PX / (F_PX * BASELINE_M)
    t_n = t[ok] * (1.0 + noise / np.maximum(depth[ok], 1e-6))
    p_v = CAM_XYZ + t_n[:, None] * d[ok]
    p_w = _to_world(p_v, k)
    p_w[:, 2] += terrain_z(p_w[:, 0], p_w[:, 1])
    r = (t_n * np.linalg.norm(d[ok], axis=1)).astype(np.float32)
    return p_w, r, texture(p_w[:, 0], p_w[:, 1])


def lidar_frame(rng: np.random.Generator, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` ground returns (world, m) of two spinning LiDARs and their ranges, in firing order."""
    # beams that reach the ground within range, per azimuth, decide the azimuth resolution that
    # yields n returns (a denser sweep than a real VLP-32C's: fewer frames for the same points)
    hits_per_az = sum(
        int(((LIDAR_ELEV < 0) & (m[2] / np.maximum(-np.sin(LIDAR_ELEV), 1e-3) < LIDAR_RANGE_M)).sum())
        for m in LIDAR_MOUNTS
    )
    n_az = max(16, int(math.ceil(n / max(hits_per_az, 1))))
    az = np.linspace(0.0, 2 * math.pi, n_az, endpoint=False)
    A, E = np.meshgrid(az, LIDAR_ELEV, indexing="ij")  # all beams at one azimuth, then the next
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    pts, rngs = [], []
    for mount in LIDAR_MOUNTS:
        down = d[:, 2] < -1e-3
        t = np.where(down, mount[2] / np.maximum(-d[:, 2], 1e-3), np.inf)
        ok = np.flatnonzero(down & (t < LIDAR_RANGE_M))
        t_n = t[ok] + rng.normal(0.0, 0.03, ok.size)  # +-3 cm range accuracy
        pts.append(mount + t_n[:, None] * d[ok])
        rngs.append(t_n)
    p_v = np.concatenate(pts)
    r = np.concatenate(rngs)
    assert p_v.shape[0] >= n, "LiDAR sweep too coarse for the requested points"
    keep = _subsample(rng, p_v.shape[0], n)
    p_w = _to_world(p_v[keep], k)
    p_w[:, 2] += terrain_z(p_w[:, 0], p_w[:, 1])
    return p_w, r[keep].astype(np.float32)


def make_cloud(n_stereo: int, n_lidar: int, frames: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The accumulated cloud as numpy arrays (see the module docstring)."""
    rng = np.random.default_rng(seed)
    xyz, rr, rgb, src = [], [], [], []
    ns = np.diff(np.linspace(0, n_stereo, frames + 1).astype(int))
    nl = np.diff(np.linspace(0, n_lidar, frames + 1).astype(int))
    for k in range(frames):
        p, r, c = stereo_frame(rng, k, int(ns[k]))
        xyz.append(p), rr.append(r), rgb.append(c), src.append(np.full(len(r), SOURCE_STEREO, np.uint8))
        p, r = lidar_frame(rng, k, int(nl[k]))
        xyz.append(p), rr.append(r), rgb.append(np.zeros((len(r), 3), np.uint8))
        src.append(np.full(len(r), SOURCE_LIDAR, np.uint8))
    src_all = np.concatenate(src)
    assert (src_all == SOURCE_STEREO).sum() == n_stereo and (src_all == SOURCE_LIDAR).sum() == n_lidar
    return {
        "xyz": np.concatenate(xyz),
        "range_m": np.concatenate(rr),
        "rgb_u8": np.concatenate(rgb),
        "source": src_all,
    }


# -- baselines -------------------------------------------------------------------------------


def _ego_uv(data: dict, ego: EgoFrame, grid: BevGrid):
    """World -> continuous cell coordinates ``u`` (col) and ``v`` (row) in float64 by the ego
    frame's 4x4 transform (the mapper's definition; BLAS rounding may differ by ~1e-13 m, which
    only matters for points that sit exactly on a cell edge), heights (float32, relative to the
    ego) and the on-grid, finite mask."""
    xyz = data["xyz"]
    T = ego.T_ego_world()
    ex, ey = (xyz @ T[:2, :3].T + T[:2, 3]).T
    u = ex * grid.inv_res
    v = (grid.y_left_m - ey) * grid.inv_res
    z = (xyz[:, 2] - ego.xyz[2]).astype(np.float32)
    H, W = grid.shape
    finite = np.isfinite(xyz).all(1) & np.isfinite(data["range_m"])
    ok = finite & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return u, v, z, ok


def scipy_layers(data: dict, ego: EgoFrame, grid: BevGrid, d_min: float) -> dict[str, np.ndarray]:
    H, W = grid.shape
    u, v, z, ok = _ego_uv(data, ego, grid)
    src, rng_m = data["source"], data["range_m"]
    edges = [np.arange(H + 1, dtype=np.float64), np.arange(W + 1, dtype=np.float64)]
    out = {}
    st = ok & (src == SOURCE_STEREO)
    vs, us, rs = v[st], u[st], rng_m[st]
    # binned_statistic_dd is binned_statistic_2d's engine; unlike the 2-D wrapper it can reuse
    # one binning (binned_statistic_result) for several statistics
    cnt_s = binned_statistic_dd([vs, us], None, "count", bins=edges)
    out["count_stereo"] = cnt_s.statistic.astype(np.int32)
    rmin = binned_statistic_dd([vs, us], rs, "min", binned_statistic_result=cnt_s).statistic
    bi, bj = np.divmod(cnt_s.binnumber, W + 2)  # linear index into the grid padded by outlier bins
    tie = rs == rmin[bi - 1, bj - 1]
    order = np.flatnonzero(st)[tie].astype(np.float64)  # global index: ties go to the earliest
    first = binned_statistic_2d(vs[tie], us[tie], order, "min", bins=edges).statistic
    has = out["count_stereo"] > 0
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[has] = data["rgb_u8"][first[has].astype(np.int64)]
    out["rgb_u8"] = rgb.transpose(2, 0, 1)
    li = ok & (src == SOURCE_LIDAR)
    w = (1.0 / np.maximum(rng_m[li], np.float32(d_min))).astype(np.float64)
    zl = z[li].astype(np.float64)
    vl, ul = v[li], u[li]
    cnt_l = binned_statistic_dd([vl, ul], None, "count", bins=edges)
    out["count_lidar"] = cnt_l.statistic.astype(np.int32)
    sums = binned_statistic_dd([vl, ul], [w * zl, w], "sum", binned_statistic_result=cnt_l).statistic
    hl = out["count_lidar"] > 0
    height = np.zeros((H, W), np.float32)
    height[hl] = (sums[0][hl] / sums[1][hl]).astype(np.float32)
    out["height_m"] = height
    out["mask_stereo"], out["mask_lidar"] = has, hl
    return out


def ufunc_at_layers(data: dict, ego: EgoFrame, grid: BevGrid, d_min: float) -> dict[str, np.ndarray]:
    H, W = grid.shape
    u, v, z, ok = _ego_uv(data, ego, grid)
    src, rng_m = data["source"], data["range_m"]
    cell = v.astype(np.int64) * W + u.astype(np.int64)  # u, v >= 0 where ok: truncation = floor
    out = {}
    st = np.flatnonzero(ok & (src == SOURCE_STEREO))
    cs, rs = cell[st], rng_m[st]
    cnt = np.zeros(H * W, np.int32)
    np.add.at(cnt, cs, 1)
    out["count_stereo"] = cnt.reshape(H, W)
    rmin = np.full(H * W, np.inf, np.float32)
    np.minimum.at(rmin, cs, rs)
    tie = rs == rmin[cs]
    first = np.full(H * W, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(first, cs[tie], st[tie])
    has = cnt > 0
    rgb = np.zeros((H * W, 3), np.uint8)
    rgb[has] = data["rgb_u8"][first[has]]
    out["rgb_u8"] = rgb.T.reshape(3, H, W)
    li = np.flatnonzero(ok & (src == SOURCE_LIDAR))
    cl = cell[li]
    w = (1.0 / np.maximum(rng_m[li], np.float32(d_min))).astype(np.float64)
    cnt_l = np.zeros(H * W, np.int32)
    np.add.at(cnt_l, cl, 1)
    swz = np.zeros(H * W)
    sw = np.zeros(H * W)
    np.add.at(swz, cl, w * z[li].astype(np.float64))
    np.add.at(sw, cl, w)
    hl = cnt_l > 0
    height = np.zeros(H * W, np.float32)
    height[hl] = (swz[hl] / sw[hl]).astype(np.float32)
    out["count_lidar"] = cnt_l.reshape(H, W)
    out["height_m"] = height.reshape(H, W)
    out["mask_stereo"], out["mask_lidar"] = has.reshape(H, W), hl.reshape(H, W)
    return out


def check_same(name: str, ref: dict, got: dict) -> None:
    """Assert a baseline produced the mapper's maps."""
    for key in ("count_stereo", "count_lidar", "mask_stereo", "mask_lidar", "rgb_u8"):
        assert np.array_equal(np.asarray(ref[key]), np.asarray(got[key])), f"{name}: {key} differs from LocalMapper"
    np.testing.assert_allclose(got["height_m"], ref["height_m"], rtol=0, atol=1e-5, err_msg=f"{name}: height_m")


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="torch device for LocalMapper (cpu, cuda)")
    p.add_argument("--stereo", type=int, default=5_000_000, help="stereo points")
    p.add_argument("--lidar", type=int, default=5_000_000, help="LiDAR points")
    p.add_argument("--frames", type=int, default=40, help="frames the cloud is accumulated over")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--baseline-repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--no-baselines", action="store_true", help="time LocalMapper only")
    args = p.parse_args()
    if args.smoke:
        args.stereo, args.lidar, args.frames = 100_000, 100_000, 4
        args.repeats, args.baseline_repeats = 2, 1
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)

    grid = BevGrid()
    cfg = MapperConfig()
    data = make_cloud(args.stereo, args.lidar, args.frames)
    n = int(data["xyz"].shape[0])
    # between two frames' poses, as a sampled pose usually is: a map made exactly in one
    # frame's pose puts that frame's centre pixel column exactly on a row edge
    xyz, yaw = pose(int(0.6 * args.frames) + 0.37)
    ego = EgoFrame(xyz, yaw)
    cloud = PointCloud(
        torch.from_numpy(data["xyz"]),
        torch.from_numpy(data["range_m"]),
        torch.from_numpy(data["rgb_u8"]),
        torch.from_numpy(data["source"]),
    ).to(dev)
    mapper = LocalMapper(grid, cfg, device=dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def run_mapper():
        out = mapper(cloud, ego)
        sync()
        return out

    region = "LocalMapper(cloud, ego): world-frame PointCloud (float64 xyz) on the device -> BevMap, all layers"
    extra = {"device": str(dev), "threads": args.threads, "torch": torch.__version__}
    result = run_mapper().numpy()
    inside = result["stats"]["n_used"] / n
    t_med, times, cpu = median_time(run_mapper, args.repeats, warmup=1)
    emit(BENCH, "dbff.LocalMapper", "throughput", n / t_med, "points/s", region, n,
         median_s=t_med, times_s=times, cpu_s=cpu, inside_fraction=inside, load_avg_1min=load_average(), **extra)
    # On cores shared with other work, OpenMP regions stall whenever one of their threads is
    # descheduled; the single-thread figure in the same run shows how much that costs.
    t_one = None
    if dev.type == "cpu" and args.threads != 1:
        torch.set_num_threads(1)
        t_one, times1, cpu1 = median_time(run_mapper, args.repeats, warmup=1)
        torch.set_num_threads(args.threads)
        emit(BENCH, "dbff.LocalMapper", "throughput", n / t_one, "points/s", region, n, median_s=t_one,
             times_s=times1, cpu_s=cpu1, load_avg_1min=load_average(), **{**extra, "threads": 1})
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        run_mapper()
        emit(BENCH, "dbff.LocalMapper", "peak_cuda_memory", torch.cuda.max_memory_allocated(), "bytes", region, n, **extra)
    else:
        with RssPeak() as mem:
            run_mapper()
        emit(BENCH, "dbff.LocalMapper", "peak_rss_delta", mem.peak_delta, "bytes", region + " (after warm-up)", n, **extra)
    emit(BENCH, "dbff.LocalMapper", "scratch_bytes", mapper.scratch_bytes, "bytes",
         "scratch buffers the mapper keeps between calls (allocated by the warm-up)", n, **extra)
    if args.no_baselines:
        return

    for name, fn, what in (
        ("scipy.binned_statistic_2d", scipy_layers, f"scipy {scipy.__version__}: numpy transform + binned_statistic_2d count/min/min/sum"),
        ("numpy.ufunc.at", ufunc_at_layers, f"numpy {np.__version__}: numpy transform + np.add.at / np.minimum.at"),
    ):
        def run_baseline(fn=fn):
            return fn(data, ego, grid, cfg.idw_d_min_m)

        check_same(name, result, run_baseline())
        b_med, b_times, b_cpu = median_time(run_baseline, args.baseline_repeats, warmup=0)
        emit(BENCH, name, "throughput", n / b_med, "points/s", what, n, median_s=b_med, times_s=b_times,
             cpu_s=b_cpu, load_avg_1min=load_average())
        emit(BENCH, "dbff.LocalMapper", f"speedup_vs_{name}", b_med / t_med, "x",
             "ratio of median times, same run, same points and layers", n, **extra)
        if t_one is not None:
            emit(BENCH, "dbff.LocalMapper", f"speedup_vs_{name}", b_med / t_one, "x",
                 "ratio of median times, same run, same points and layers", n, **{**extra, "threads": 1})
        with RssPeak() as mem:
            run_baseline()
        emit(BENCH, name, "peak_rss_delta", mem.peak_delta, "bytes", what, n)
        tracemalloc.start()
        run_baseline()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        emit(BENCH, name, "tracemalloc_peak", peak, "bytes", what, n)


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    emit(BENCH, "script", "wall_time", time.perf_counter() - t0, "s", "whole script incl. data generation", 0)
