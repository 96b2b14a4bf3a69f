"""Future fusion: a :class:`~dbff.sources.base.Run` -> (input, label) BEV pairs.

For each sampled pose time ``t`` (every ``k`` clock ticks or every ``d`` metres driven):

* **input** = points of the frames captured within ``[t - past_s, t]``;
* **label** = points of the frames captured within ``[t - past_s, t_end]``, where ``t_end`` is the
  time at which the vehicle has driven ``future_m`` past its position at ``t`` (capped at
  ``t + future_s_max``); poses without that much future path are skipped and counted, and so
  are poses less than ``past_s`` after the trajectory start (``require_full_past``);

both rasterised by :class:`~dbff.fusion.mapping.LocalMapper` in the ego frame of the *estimated* pose at
``t``. Truth layers (simulated runs) are sampled at the *true* ego frame at ``t``. The label's cloud
is the input's frames followed by the future frames (each part in capture order), so the label map
continues the input map's sums and minima (:meth:`~dbff.fusion.mapping.LocalMapper.map_pair`) and
every input point is mapped once; Closest's exact ties go to the earlier point of that order.

A frame belongs to a window when its whole capture span lies inside it: the span is the frame stamp
plus the range of its per-point offsets ``dt_s`` (a spinning LiDAR sweep), so no input point was
captured after ``t``. Frames are registered into the world with the Run's estimated trajectory, each
point at its own capture time when ``dt_s`` is given (a sweep from a moving vehicle then lands
without smear), else at the frame stamp. Frames whose capture times the trajectory does not cover
(outside it, or inside a pose gap) are skipped and counted, not fatal. NaN/inf points pass through;
the mapper drops and counts them.

Registered frames are kept in an LRU cache because consecutive samples share most of their frames,
and whole frames whose bounding box misses a sample's map footprint are dropped before
concatenation; of the others, only the blocks of consecutive points whose bounding box meets the
footprint are concatenated (:meth:`RegisteredFrame.near`: the maps are unchanged). Cached points
are float32 in a *run-local* world frame (world minus a whole-metre run origin): this halves
memory and keeps millimetre precision for kilometre-scale logs; the ego frame handed to the mapper
is shifted by the same origin, so the maps are unchanged.

Sample identity is ``(run name, clock index)`` and each sample's slot in the store comes from the
plan, so samples can be generated in any order or by separate workers: :func:`~dbff.fusion.plan.plan_runs` fixes the
sample axis (:mod:`dbff.fusion.plan`: ``plan_run`` per run, wherever it is opened, then ``join_plans`` in run
order), :meth:`DatasetStore.open_or_create <dbff.dataset.store.DatasetStore.open_or_create>` preallocates
it, and a worker builds its slots with :class:`PairBuilder` and writes them with
:func:`sample_record` + ``DatasetStore.write_sample``. A sample's maps depend only on its run and
plan entry (not on the frame cache's state), so :func:`dbff.fusion.generate.generate` (one process) and
:func:`dbff.fusion.distributed.generate_distributed` (Ray workers) write byte-identical stores.
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dbff.errors import InputError
from dbff.fusion.plan import SamplePlan
from dbff.geometry import EgoFrame, Trajectory
from dbff.grid import BevGrid
from dbff.sections import FusionConfig
from dbff.sources.base import Run, SensorStream

if TYPE_CHECKING:  # mapping imports torch; keep it out of module import for the CLI's --help
    from dbff.dataset.store import SampleRecord
    from dbff.fusion.mapping import LocalMapper, PointCloud
    from dbff.layers import BevMap

log = logging.getLogger(__name__)

# Per-point offsets dt_s are assumed to stay within this much of the frame stamp (one sweep of a
# LiDAR spinning at >= 4 Hz); frames are looked up by stamp with this slack, then kept or dropped
# by their exact capture span.
SWEEP_SLACK_S = 0.25

# Per-point capture times: the pose is evaluated at knots at most KNOT_S apart across the sweep
# and each point's transform is interpolated linearly between its two knots. Against an exact
# per-point slerp the error is about r * (omega * KNOT_S)^2 / 8: 15 um at 30 m range for a yaw rate
# of 2 rad/s; evaluating scipy's slerp at every point's own time costs 10x more.
KNOT_S = 0.001

# Frames whose bounding box lies farther than this from the map footprint are not concatenated:
# their points could not land in the map anyway (the margin absorbs nothing but float rounding).
PRUNE_MARGIN_M = 0.5

BLOCK_POINTS = 256
"""Points per block of a registered frame (consecutive in capture order, so spatially compact: a
LiDAR sweep's azimuth sector, a run of an image row): a sample keeps the blocks whose bounding box
meets its map footprint (:meth:`RegisteredFrame.near`), so most points the mapper could only discard
are never concatenated or transformed."""


# ------------------------------------------------------------------------------------ registration


@dataclass
class RegisteredFrame:
    """One frame's points in the run-local world frame (world minus the run origin)."""

    xyz: np.ndarray
    """``(P, 3)`` float32 (m), run-local world frame."""
    range_m: np.ndarray
    """``(P,)`` float32 distance (m) to the sensor origin at capture (``|p_sensor|``)."""
    rgb_u8: np.ndarray | None
    source: int
    """``SOURCE_STEREO`` or ``SOURCE_LIDAR``."""
    t_min: float
    """Capture span (s): earliest and latest point time."""
    t_max: float
    bbox: np.ndarray
    """``(4,)`` xmin, ymin, xmax, ymax (m) of the finite points, run-local; NaN if none."""
    n_nonfinite: int
    blocks: np.ndarray | None = None
    """``(B, 4)`` float64 xmin, ymin, xmax, ymax of the finite points of each block of
    :data:`BLOCK_POINTS` consecutive points (NaN for a block without any), made on first use."""

    @property
    def nbytes(self) -> int:
        return (self.xyz.nbytes + self.range_m.nbytes + (0 if self.rgb_u8 is None else self.rgb_u8.nbytes)
                + (0 if self.blocks is None else self.blocks.nbytes))

    def _blocks(self) -> np.ndarray:
        if self.blocks is None:
            xy = self.xyz[:, :2]
            if self.n_nonfinite:  # bound each block's finite points only
                xy = np.where(np.isfinite(xy), xy, np.float32(np.nan))
            starts = np.arange(0, len(xy), BLOCK_POINTS)
            rows = np.ascontiguousarray(xy.T)  # (2, P): reductions along contiguous rows are ~5x faster
            with np.errstate(invalid="ignore"):
                lo = np.fmin.reduceat(rows, starts, axis=1) if len(xy) else np.zeros((2, 0), np.float32)
                hi = np.fmax.reduceat(rows, starts, axis=1) if len(xy) else np.zeros((2, 0), np.float32)
            self.blocks = np.concatenate([lo, hi], axis=0).T.astype(np.float64)
        return self.blocks

    def near(self, grid: BevGrid, ego: EgoFrame, footprint: np.ndarray | None = None) -> list[RegisteredFrame]:
        """The runs of this frame's blocks whose bounding box meets the map of ``ego`` (run-local)
        grown by :data:`PRUNE_MARGIN_M`, as frames that view its arrays (no copy), in order:
        ``[self]`` when every block does, ``[]`` when none does. The test is exact for two
        rectangles (their overlap on the world's and the ego's axes), so no dropped point could have
        landed on the map, and the maps are unchanged: the mapper sees the same on-map points in
        the same order. ``footprint``: :func:`footprint_bbox` of ``grid`` and ``ego``, if the caller
        has it."""
        bb = self._blocks()
        m = PRUNE_MARGIN_M
        fp = footprint_bbox(grid, ego) if footprint is None else footprint  # world-axis bbox, grown by the margin
        ok = (bb[:, 0] <= fp[2]) & (bb[:, 2] >= fp[0]) & (bb[:, 1] <= fp[3]) & (bb[:, 3] >= fp[1])
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        x0, x1 = bb[:, 0] - ego.xyz[0], bb[:, 2] - ego.xyz[0]
        y0, y1 = bb[:, 1] - ego.xyz[1], bb[:, 3] - ego.xyz[1]
        for a, b, lo, hi in ((c, s, -m, grid.length_m + m), (-s, c, -grid.width_m / 2 - m, grid.width_m / 2 + m)):
            # the box's extent along the ego axis (a, b): its corners' projections' min and max
            p_lo = np.minimum(a * x0, a * x1) + np.minimum(b * y0, b * y1)
            p_hi = np.maximum(a * x0, a * x1) + np.maximum(b * y0, b * y1)
            ok &= (p_lo <= hi) & (p_hi >= lo)
        if ok.all():
            return [self]
        edges = np.flatnonzero(np.diff(np.concatenate([[False], ok, [False]]).astype(np.int8))) * BLOCK_POINTS
        return [RegisteredFrame(self.xyz[i:j], self.range_m[i:j], None if self.rgb_u8 is None else self.rgb_u8[i:j],
                                self.source, self.t_min, self.t_max, self.bbox, 0)
                for i, j in zip(edges[::2].tolist(), edges[1::2].tolist())]


def register_frame(
    traj: Trajectory, stream: SensorStream, i: int, origin: np.ndarray
) -> RegisteredFrame | None:
    """Register frame ``i`` of ``stream`` into the run-local world frame (world minus ``origin``).

    ``p_world = T_world_vehicle(t + dt_s) @ T_vehicle_sensor @ p_sensor`` per point (frame stamp
    when the frame has no ``dt_s``). Returns None when the trajectory does not cover the capture
    times (outside it or inside a pose gap).
    """
    from dbff.fusion.mapping import SOURCE_LIDAR, SOURCE_STEREO

    frame = stream.frame(i)
    xyz_s = np.asarray(frame.xyz)
    if xyz_s.ndim != 2 or xyz_s.shape[1] != 3:
        raise InputError(f"stream {stream.name!r} frame {i}: expected xyz of shape (P, 3), got {xyz_s.shape}")
    P = xyz_s.shape[0]
    # float32 throughout: sensor-frame points are float32 already and the result is run-local
    # (metres to kilometres), where float32 resolves 0.1 mm.
    p = xyz_s.astype(np.float32, copy=False)
    times, t_min, t_max = _capture_times(frame, P, f"stream {stream.name!r} frame {i}")
    knots = np.linspace(t_min, t_max, max(2, math.ceil((t_max - t_min) / KNOT_S) + 1)) if t_max > t_min else np.array([t_min])
    if not traj.covers(knots).all():
        return None
    T = traj.T_world_vehicle(knots) @ np.asarray(stream.T_vehicle_sensor, dtype=np.float64)
    T[:, :3, 3] -= origin
    with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf points stay NaN/inf, by design
        world = _transform(p, T, knots, times)
        range_m = np.sqrt(np.einsum("ij,ij->i", p, p))
    bbox, n_nonfinite = _bbox(world)
    return RegisteredFrame(
        xyz=world,
        range_m=range_m,
        rgb_u8=_colours(frame, stream, i, P),
        source=SOURCE_STEREO if stream.kind == "stereo" else SOURCE_LIDAR,
        t_min=t_min,
        t_max=t_max,
        bbox=bbox,
        n_nonfinite=n_nonfinite,
    )


def _capture_times(frame, P: int, where: str) -> tuple[np.ndarray | None, float, float]:
    """Per-point capture times (None without ``dt_s``) and their span."""
    t_min = t_max = float(frame.t)
    if frame.dt_s is None:
        return None, t_min, t_max
    dt = np.asarray(frame.dt_s, dtype=np.float64).reshape(-1)
    if dt.shape[0] != P:
        raise InputError(f"{where}: dt_s has {dt.shape[0]} values for {P} points")
    # A NaN offset carries no timing information: use the frame stamp for that point.
    times = float(frame.t) + np.nan_to_num(dt, nan=0.0, posinf=0.0, neginf=0.0)
    if P:
        t_min, t_max = float(times.min()), float(times.max())
    return times, t_min, t_max


def _transform(p: np.ndarray, T: np.ndarray, knots: np.ndarray, times: np.ndarray | None) -> np.ndarray:
    """Points into the world with the sensor poses ``T`` at ``knots``: one pose, or each point's
    pose interpolated linearly between its two knots."""
    if len(knots) == 1:
        world = p @ T[0, :3, :3].T.astype(np.float32)
        world += T[0, :3, 3].astype(np.float32)
        return world
    k = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, len(knots) - 2)
    w = ((times - knots[k]) / (knots[k + 1] - knots[k])).astype(np.float32)[:, None, None]
    T32 = T[:, :3, :].astype(np.float32)
    M = T32[k] * (1.0 - w) + T32[k + 1] * w
    return np.einsum("pij,pj->pi", M[:, :, :3], p) + M[:, :, 3]


def _bbox(world: np.ndarray) -> tuple[np.ndarray, int]:
    """The x/y bounding box of the finite points (NaN when there are none) and the count of the others."""
    with np.errstate(invalid="ignore", over="ignore"):
        # A NaN or inf anywhere makes the sum non-finite (an overflow only sends finite points to
        # the exact path below); min and max along contiguous rows are ~20x faster than along axis 0.
        if len(world) and math.isfinite(float(world.sum())):
            xy = np.ascontiguousarray(world[:, :2].T)
            lo, hi = xy.min(axis=1), xy.max(axis=1)
            return np.array([lo[0], lo[1], hi[0], hi[1]], dtype=np.float64), 0
    finite = np.isfinite(world).all(axis=1)  # some NaN/inf points (or none at all): bound the finite ones
    f = world[finite]
    bbox = (np.array([f[:, 0].min(), f[:, 1].min(), f[:, 0].max(), f[:, 1].max()], dtype=np.float64)
            if len(f) else np.full(4, np.nan))
    return bbox, int(world.shape[0] - finite.sum())


def _colours(frame, stream: SensorStream, i: int, P: int) -> np.ndarray | None:
    """A stereo frame's colours (black when it has none); None for LiDAR."""
    if stream.kind != "stereo":
        return None
    if frame.rgb_u8 is None:
        log.debug("stream %s frame %d has no colours; using black", stream.name, i)
        return np.zeros((P, 3), dtype=np.uint8)
    rgb = np.ascontiguousarray(frame.rgb_u8, dtype=np.uint8)
    if rgb.shape != (P, 3):
        raise InputError(f"stream {stream.name!r} frame {i}: rgb_u8 has shape {rgb.shape}, expected ({P}, 3)")
    return rgb


class FrameCache:
    """LRU cache of registered frames keyed by ``(stream index, frame index)``, bounded in bytes.

    Also remembers which frames could not be registered, so each is counted once.
    """

    def __init__(self, run: Run, origin: np.ndarray, budget_bytes: int) -> None:
        self.run = run
        self.origin = origin
        self.budget = int(budget_bytes)
        self._lru: OrderedDict[tuple[int, int], RegisteredFrame] = OrderedDict()
        self._bytes = 0
        self.skipped: set[tuple[int, int]] = set()
        self.seen: set[tuple[int, int]] = set()
        self.nonfinite: dict[tuple[int, int], int] = {}
        """NaN/inf points per registered frame that has any (workers' counts merge by key)."""
        self.reloads = 0
        """Frames registered again after eviction (the budget is smaller than one sample's window)."""

    @property
    def points_nonfinite(self) -> int:
        """NaN/inf points in the frames registered so far (each frame counted once)."""
        return sum(self.nonfinite.values())

    def get(self, s: int, i: int) -> RegisteredFrame | None:
        """The registered frame, or None if it cannot be registered."""
        key = (s, i)
        if key in self.skipped:
            return None
        hit = self._lru.get(key)
        if hit is not None:
            self._lru.move_to_end(key)
            return hit
        reg = register_frame(self.run.poses, self.run.streams[s], i, self.origin)
        if reg is None:
            self.skipped.add(key)
            log.debug("skipping %s frame %d: capture time not covered by the trajectory", self.run.streams[s].name, i)
            return None
        reg._blocks()  # counted in its bytes; every sample's crop reads them
        if key in self.seen:
            self.reloads += 1
        else:
            self.seen.add(key)
            if reg.n_nonfinite:
                self.nonfinite[key] = reg.n_nonfinite
        self._lru[key] = reg
        self._bytes += reg.nbytes
        while self._bytes > self.budget and len(self._lru) > 1:
            _, old = self._lru.popitem(last=False)
            self._bytes -= old.nbytes
        return reg


def footprint_bbox(grid: BevGrid, ego: EgoFrame) -> np.ndarray:
    """Axis-aligned bbox (xmin, ymin, xmax, ymax) of the map footprint, in ego.xyz's frame."""
    corners = np.array(
        [[0.0, -grid.width_m / 2], [0.0, grid.width_m / 2], [grid.length_m, -grid.width_m / 2], [grid.length_m, grid.width_m / 2]]
    )
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    xy = corners @ np.array([[c, s], [-s, c]]) + ego.xyz[:2]
    return np.array([xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()]) + np.array(
        [-PRUNE_MARGIN_M, -PRUNE_MARGIN_M, PRUNE_MARGIN_M, PRUNE_MARGIN_M]
    )


def bbox_overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3])


def frames_cloud(frames: list[RegisteredFrame]) -> PointCloud:
    """Concatenate frames (already in capture order) into one mapper cloud."""
    import torch

    from dbff.fusion.mapping import PointCloud

    if not frames:
        return PointCloud.empty()
    xyz = np.concatenate([f.xyz for f in frames])
    rng = np.concatenate([f.range_m for f in frames])
    rgb = np.concatenate(
        [f.rgb_u8 if f.rgb_u8 is not None else np.zeros((len(f.range_m), 3), np.uint8) for f in frames]
    )
    src = np.concatenate([np.full(len(f.range_m), f.source, dtype=np.uint8) for f in frames])
    return PointCloud(
        xyz=torch.from_numpy(xyz),
        range_m=torch.from_numpy(rng),
        rgb_u8=torch.from_numpy(rgb),
        source=torch.from_numpy(src),
    )


@dataclass
class PairClouds:
    """The clouds of one sample, in the run-local world frame (world minus the run origin)."""

    input: PointCloud
    label: PointCloud
    ego: EgoFrame
    """Estimated ego frame at ``t``, run-local (its xyz minus the run origin)."""


@dataclass
class PairMaps:
    """The maps of one sample: input, label, and truth (dict of arrays) for simulated runs."""

    input: BevMap
    label: BevMap
    truth: dict[str, np.ndarray] | None
    ego: EgoFrame
    """Estimated ego frame at ``t`` (world frame)."""
    n_points: int
    """Points handed to the mapper (input + label)."""


class PairBuilder:
    """Builds the (input, label) maps of planned samples of one run, sharing a frame cache."""

    def __init__(self, run: Run, mapper: LocalMapper, cfg: FusionConfig) -> None:
        self.run = run
        self.mapper = mapper
        self.grid = mapper.grid
        self.cfg = cfg
        self.origin = np.round(run.poses.xyz[0])
        self.cache = FrameCache(run, self.origin, int(cfg.cache_mb * 2**20))

    def _frames(self, t0: float, t1: float, footprint: np.ndarray) -> list[RegisteredFrame]:
        """Registered frames whose capture span lies in ``[t0, t1]`` and whose bbox meets the map,
        sorted by capture start (then stream, frame) so point order is capture order."""
        picked: list[tuple[float, int, int, RegisteredFrame]] = []
        for s, stream in enumerate(self.run.streams):
            times = np.asarray(stream.times, dtype=np.float64)
            lo = int(np.searchsorted(times, t0 - SWEEP_SLACK_S, side="left"))
            hi = int(np.searchsorted(times, t1 + SWEEP_SLACK_S, side="right"))
            for i in range(lo, hi):
                reg = self.cache.get(s, i)
                if reg is None or reg.t_min < t0 or reg.t_max > t1:
                    continue
                # A frame without finite points (NaN bbox) still goes in: the mapper counts them.
                if np.isfinite(reg.bbox).all() and not bbox_overlaps(reg.bbox, footprint):
                    continue
                picked.append((reg.t_min, s, i, reg))
        picked.sort(key=lambda x: x[:3])
        return [p[3] for p in picked]

    def clouds(self, sample: SamplePlan, crop: bool = True) -> PairClouds:
        """The input and label clouds of one planned sample, with the ego frame to map them in
        (all in the run-local world frame): e.g. to map them again with other strategies. The label
        cloud is the input's frames, then the future frames; the input cloud is its first points.
        ``crop``: only the points of the blocks that meet the map (:meth:`RegisteredFrame.near`);
        False: every point of every frame whose bbox meets it."""
        ego = self.run.poses.ego_frame(sample.t)
        ego_local = EgoFrame(ego.xyz - self.origin, ego.yaw)
        footprint = footprint_bbox(self.grid, ego_local)
        past = self._frames(sample.t_start, sample.t, footprint)
        future = [f for f in self._frames(sample.t_start, sample.t_end, footprint) if f.t_max > sample.t]
        if crop:  # views of the frames' arrays: frames_cloud copies each point once
            past, future = ([g for f in part for g in f.near(self.grid, ego_local, footprint)] for part in (past, future))
        lab = frames_cloud(past + future)
        return PairClouds(lab.head(sum(len(f.range_m) for f in past)), lab, ego_local)

    def build(self, sample: SamplePlan, stamps: list[float] | None = None) -> PairMaps:
        """Input, label (and truth) maps of one planned sample. ``stamps``: a list to append the
        ``time.perf_counter()`` after each stage to (clouds, input map, label map, truth), for profiles."""
        mark = stamps.append if stamps is not None else (lambda _: None)
        clouds = self.clouds(sample)
        mark(time.perf_counter())
        # the label's sums continue from the input's: the input's points are mapped once
        inp, lab = self.mapper.map_pair(clouds.label, len(clouds.input), clouds.ego, lambda: mark(time.perf_counter()))
        mark(time.perf_counter())
        truth = None
        if self.run.truth is not None and self.run.true_poses is not None:
            truth = self.run.truth.sample_bev(self.grid, self.run.true_poses.ego_frame(sample.t))
        mark(time.perf_counter())
        ego = EgoFrame(clouds.ego.xyz + self.origin, clouds.ego.yaw)
        return PairMaps(inp, lab, truth, ego, len(clouds.input) + len(clouds.label))



def pose7(traj: Trajectory, t: float) -> np.ndarray:
    rot, xyz = traj.interpolate(np.array([t]))
    return np.concatenate([xyz[0], rot.as_quat()[0]])


def sample_record(sample: SamplePlan, maps: PairMaps, run: Run) -> SampleRecord:
    """The store record of one built sample (layers as numpy arrays plus metadata)."""
    from dbff.dataset.store import SampleMeta, SampleRecord

    pose_true = pose7(run.true_poses, sample.t) if run.true_poses is not None else np.full(7, np.nan)
    meta = SampleMeta(
        run_index=sample.run_index,
        frame_index=sample.index,
        time=sample.t,
        pose=pose7(run.poses, sample.t),
        yaw=maps.ego.yaw,
        speed=float(run.poses.speed(np.array([sample.t]))[0]),
        pose_true=pose_true,
    )
    return SampleRecord(sample.slot, maps.input.arrays(), maps.label.arrays(), maps.truth, meta)
