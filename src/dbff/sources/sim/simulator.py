"""``simulate(cfg, out)``: build the world, drive it, render every sensor frame, write the run."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from dbff.config import write_config
from dbff.errors import InputError
from dbff.geometry import make_T
from dbff.sources.sim.config import SimConfig
from dbff.sources.sim.lidar import lidar_levels, render_rosette, render_sweep, rosette_angles
from dbff.sources.sim.render import TerrainTensors, sample_terrain
from dbff.sources.sim.route import plan_route
from dbff.sources.sim.stereo import render_stereo
from dbff.sources.sim.vehicle import Drive, drift_poses, pose_array, simulate_drive
from dbff.sources.sim.world import CLASS_NAMES, Terrain, TrailPath, build_terrain, make_trail
from dbff.sources.sim.writer import FORMAT, VERSION, StreamWriter, write_json, write_truth

log = logging.getLogger(__name__)

# Camera body (x forward, y left, z up) -> optical frame (z forward, x right, y down).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def mount_T(xyz_m, rpy_deg, optical: bool = False) -> np.ndarray:
    """``T_vehicle_sensor`` from a mount position (m) and roll, pitch, yaw (deg, intrinsic z-y-x)."""
    r = Rotation.from_euler("ZYX", [rpy_deg[2], rpy_deg[1], rpy_deg[0]], degrees=True).as_matrix()
    if optical:
        r = r @ R_BODY_OPTICAL
    return make_T(r, np.asarray(xyz_m, dtype=np.float64))


def sensor_mounts(cfg: SimConfig) -> dict[str, np.ndarray]:
    """``T_vehicle_sensor`` of every enabled stream, by stream name."""
    out = {}
    if cfg.stereo.enabled:
        out["stereo"] = mount_T(cfg.stereo.mount_xyz_m, cfg.stereo.mount_rpy_deg, optical=True)
    if cfg.velodyne.enabled:
        for i, m in enumerate(cfg.velodyne.mounts):
            out[f"velodyne_{i}"] = mount_T(m.xyz_m, m.rpy_deg)
    if cfg.livox.enabled:
        out["livox"] = mount_T(cfg.livox.mount_xyz_m, cfg.livox.mount_rpy_deg)
    return out


class World:
    """The deterministic world and drive of a config (no sensors): trail, terrain, drive."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng([cfg.seed, 0])
        s_end = cfg.length_m + cfg.world.ahead_m
        self.trail: TrailPath = make_trail(rng, cfg.world, s_end + 5.0, -cfg.world.behind_m - 5.0)
        t0 = time.perf_counter()
        self.terrain: Terrain = build_terrain(cfg.world, self.trail, -cfg.world.behind_m, s_end, cfg.seed)
        log.info("terrain built in %.1f s", time.perf_counter() - t0)
        self.route = plan_route(cfg.vehicle, self.trail, cfg.length_m, cfg.world.half_width_m,
                                np.random.default_rng([cfg.seed, 6]))
        self.drive: Drive = simulate_drive(cfg.vehicle, self.route.path, self.terrain, cfg.length_m,
                                           np.random.default_rng([cfg.seed, 4]), stops_m=self.route.stops_m)
        n = int(np.floor(self.drive.t[-1] * cfg.poses_hz + 1e-9)) + 1
        self.pose_times = np.arange(n) / cfg.poses_hz
        self.true_poses = pose_array(self.drive, self.pose_times)
        self.poses = drift_poses(self.true_poses, cfg.drift, np.random.default_rng([cfg.seed, 5]))


def _gen(seed: int, frame: int, sensor: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + frame * 97 + sensor) % (2**63))


def simulate(cfg: SimConfig, out: str | Path, progress: bool = True, overwrite: bool = False,
             workers: int | None = None) -> Path:
    """Simulate a run and write it to the folder ``out`` atomically (built next to it, then
    renamed); refuses an existing ``out`` unless ``overwrite``. Sensor frames render in
    ``workers`` processes (default: min(2, CPU count)); the result does not depend on it."""
    from dbff.sources.sim.reader import guess

    out = Path(out)
    if out.exists():
        if not overwrite:
            raise InputError(f"{out}: already exists; choose another --out or pass --overwrite")
        if out.is_file() or (any(out.iterdir()) and not guess(out)):
            raise InputError(f"{out}: exists and is not a run folder written by `dbff simulate`; --overwrite "
                             "replaces only run folders (remove it yourself or choose another --out)")
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(out)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    t_start = time.perf_counter()
    # Per-frame tensors hold ~1e5 elements: intra-op threads cost more in synchronisation than they
    # gain (4-6x slower with 2 threads on 2 busy cores, measured), so render single-threaded.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
        meta = _simulate_into(cfg, tmp, progress, n_workers)
        meta["wall_s"] = time.perf_counter() - t_start
        write_json(tmp / "run.json", meta)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        torch.set_num_threads(threads)
    log.info("wrote %s in %.1f s", out, time.perf_counter() - t_start)
    return out


def _remove_stale(out: Path) -> None:
    """Delete the temporary folders (``.<name>.tmp-<pid>``, ``.<name>.old-<pid>``) that a killed
    ``simulate`` of ``out`` left behind; a folder whose process is still alive is left alone."""
    for p in out.parent.glob(f".{out.name}.*-*"):
        kind, _, pid = p.name[len(out.name) + 2:].partition("-")
        if kind not in ("tmp", "old") or not pid.isdigit() or not p.is_dir() or _alive(int(pid)):
            continue
        log.info("removing %s, left by an interrupted simulation", p)
        shutil.rmtree(p, ignore_errors=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # a folder of this very process can only be left from an earlier call
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


class _FrameRenderer:
    """Renders every sensor of one frame; built once, then called per frame (in workers too)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.cfg = world.cfg
        self.tt = TerrainTensors(world.terrain)
        self.mounts = sensor_mounts(world.cfg)

    def __call__(self, k: int) -> dict[str, tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
        """``{stream: (xyz, rgb or None, dt or None)}`` for frame ``k`` (numpy arrays)."""
        cfg, drive, tt, mounts = self.cfg, self.world.drive, self.tt, self.mounts
        vcfg, lcfg = cfg.velodyne, cfg.livox
        t = float(self.world.pose_times[k])
        T_wv = drive.T_world_vehicle(np.array([t]))[0]
        origin = T_wv[:3, 3].copy()
        out = {}
        if "stereo" in mounts:
            f = render_stereo(tt, T_wv @ mounts["stereo"], cfg.stereo, _gen(cfg.seed, k, 0))
            out["stereo"] = (f.xyz.numpy(), f.rgb_u8.numpy(), None)
        if vcfg.enabled:
            # One set of samples serves both heads (they sit a metre apart).
            s = sample_terrain(tt, origin, lidar_levels(vcfg.sample_rings_m, vcfg.max_range_m + 1.5))
            times = t - vcfg.sweep_s / 2 + np.linspace(0.0, vcfg.sweep_s, SWEEP_POSES)
            T_table = drive.T_world_vehicle(times)
            for i in range(len(vcfg.mounts)):
                name = f"velodyne_{i}"
                f = render_sweep(tt, s, origin, T_table @ mounts[name], vcfg, _gen(cfg.seed, k, 1 + i))
                out[name] = (f.xyz.numpy(), None, f.dt_s.numpy())
        if lcfg.enabled:
            T_ws = T_wv @ mounts["livox"]
            fwd = T_ws[:3, 0]
            heading = fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-9)
            s = sample_terrain(tt, T_ws[:3, 3], lidar_levels(lcfg.sample_rings_m, lcfg.max_range_m),
                               heading, np.radians(lcfg.fov_deg / 2 + 12))
            f = render_rosette(tt, s, T_ws[:3, 3], T_ws, rosette_angles(lcfg, k, 1.0 / cfg.poses_hz), lcfg,
                               _gen(cfg.seed, k, 9))
            out["livox"] = (f.xyz.numpy(), None, None)
        return out


SWEEP_POSES = 51
"""True poses per spinning sweep (every 2 ms at 10 Hz) for the per-point motion."""

_WORKER_RENDERER: _FrameRenderer | None = None


def _worker_init(cfg: SimConfig) -> None:
    """Build the world in the worker from its config (the same world: it depends on the seed only),
    so workers start from a fork server instead of forking the caller."""
    global _WORKER_RENDERER
    torch.set_num_threads(1)
    _WORKER_RENDERER = _FrameRenderer(World(cfg))


def _worker_ready() -> None:
    """A no-op task: submitting one per worker starts them (and their world builds) at once."""


def _worker_frame(k: int):
    assert _WORKER_RENDERER is not None
    return _WORKER_RENDERER(k)


def _frame_results(world: World, frames: range, pool):
    """``(k, result)`` for every frame in order, rendered on ``pool`` (a :class:`~dbff.workers.WorkerPool`
    whose workers built the same world) or in-process when it is None; results come back as
    arrays and the caller writes them in order. A dead worker raises
    :class:`~dbff.errors.WorkerDied` within a second."""
    if pool is None:
        renderer = _FrameRenderer(world)
        for k in frames:
            yield k, renderer(k)
    else:
        yield from zip(frames, pool.map_ordered(_worker_frame, frames))


def _simulate_into(cfg: SimConfig, root: Path, progress: bool, workers: int) -> dict:
    with contextlib.ExitStack() as stack:
        pool = None
        if workers > 1:
            from dbff.workers import WorkerPool

            pool = stack.enter_context(WorkerPool(workers, "simulate", initializer=_worker_init, initargs=(cfg,)))
            for _ in range(workers):  # start them now: they build their worlds while this process builds its own
                pool.submit(_worker_ready)
        return _simulate_with(cfg, root, progress, pool)


def _simulate_with(cfg: SimConfig, root: Path, progress: bool, pool) -> dict:
    world = World(cfg)
    drive, terrain = world.drive, world.terrain
    write_config(cfg, root / "config.yaml")
    np.save(root / "poses.npy", world.poses)
    np.save(root / "true_poses.npy", world.true_poses)
    np.save(root / "imu.npy", drive.imu)
    np.save(root / "shock.npy", drive.shock)
    np.save(root / "wheel_speed.npy", drive.wheel_speed)

    mounts = sensor_mounts(cfg)
    writers = {name: StreamWriter(root, name, rgb=name == "stereo", dt=name.startswith("velodyne"))
               for name in mounts}
    frames = range(1, len(world.pose_times) - 1)  # sweeps need poses half a period either side
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("simulating sensors"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("frames", total=len(frames))
        for k, result in _frame_results(world, frames, pool):
            t = float(world.pose_times[k])
            for name, (xyz, rgb, dt) in result.items():
                writers[name].add(t, xyz, rgb, dt)
            bar.advance(task)
    if pool is not None:
        pool.close()  # the workers' worlds are not needed any more
    write_truth(root, terrain)
    streams = []
    for name, w in writers.items():
        info = w.finish()
        kind = "stereo" if name == "stereo" else "lidar"
        streams.append({"name": name, "kind": kind, "T_vehicle_sensor": mounts[name].tolist(), **info})
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": cfg.name,
        "seed": cfg.seed,
        "length_m": cfg.length_m,
        "duration_s": float(drive.t[-1]),
        "n_poses": int(len(world.pose_times)),
        "class_names": list(CLASS_NAMES),
        "streams": streams,
        "series": {
            "imu": {"file": "imu.npy", "columns": ["wx", "wy", "wz", "ax", "ay", "az"], "unit": "rad/s, m/s^2",
                    "hz": cfg.vehicle.imu_hz},
            "shock": {"file": "shock.npy", "columns": ["FL", "FR", "RL", "RR"], "unit": "m", "hz": cfg.vehicle.shock_hz},
            "wheel_speed": {"file": "wheel_speed.npy", "columns": ["FL", "FR", "RL", "RR"], "unit": "m/s",
                            "hz": cfg.vehicle.wheel_hz},
        },
        "truth": {"file": "truth/terrain.zarr", "shape": list(terrain.shape), "res_m": terrain.res_m},
    }
