"""Future fusion: a :class:`~dbff.sources.base.Run` -> (input, label) BEV pairs.

For each sampled pose time ``t`` (every ``k`` clock ticks or every ``d`` metres driven):

* **input** = points of the frames captured within ``[t - past_s, t]``;
* **label** = points of the frames captured within ``[t - past_s, t_end]``, where ``t_end`` is the
  time at which the vehicle has driven ``future_m`` past its position at ``t`` (capped at
  ``t + future_s_max``); poses without that much future path are skipped and counted, and so
  are poses less than ``past_s`` after the trajectory start (``require_full_past``);

both rasterised by :class:`~dbff.mapping.LocalMapper` in the ego frame of the *estimated* pose at
``t``. Truth layers (simulated runs) are sampled at the *true* ego frame at ``t``.

A frame belongs to a window when its whole capture span lies inside it: the span is the frame stamp
plus the range of its per-point offsets ``dt_s`` (a spinning LiDAR sweep), so no input point was
captured after ``t``. Frames are registered into the world with the Run's estimated trajectory, each
point at its own capture time when ``dt_s`` is given (a sweep from a moving vehicle then lands
without smear), else at the frame stamp. Frames whose capture times the trajectory does not cover
(outside it, or inside a pose gap) are skipped and counted, not fatal. NaN/inf points pass through;
the mapper drops and counts them.

Registered frames are kept in an LRU cache because consecutive samples share most of their frames,
and whole frames whose bounding box misses a sample's map footprint are dropped before
concatenation. Cached points are float32 in a *run-local* world frame (world minus a whole-metre
run origin): this halves memory and keeps millimetre precision for kilometre-scale logs; the ego
frame handed to the mapper is shifted by the same origin, so the maps are unchanged.

Sample identity is ``(run name, clock index)`` and each sample's slot in the store comes from the
plan, so samples can be generated in any order or by separate workers: :func:`plan_runs` fixes the
sample axis (:func:`plan_run` per run, wherever it is opened, then :func:`join_plans` in run
order), :meth:`DatasetStore.open_or_create <dbff.store.DatasetStore.open_or_create>` preallocates
it, and a worker builds its slots with :class:`PairBuilder` and writes them with
:func:`sample_record` + ``DatasetStore.write_sample``. A sample's maps depend only on its run and
plan entry (not on the frame cache's state), so :func:`generate` (one process) and
:func:`dbff.distributed.generate_distributed` (Ray workers) write byte-identical stores.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from dbff.errors import InputError
from dbff.geometry import EgoFrame, Trajectory, time_at_arc
from dbff.grid import BevGrid
from dbff.sources.base import Run, SensorStream

if TYPE_CHECKING:  # mapping imports torch; keep it out of module import for the CLI's --help
    from dbff.mapping import BevMap, LocalMapper, MapperConfig, PointCloud
    from dbff.store import DatasetStore, SampleRecord, StoreConfig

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


@dataclass(frozen=True)
class FusionConfig:
    """How poses are sampled and which frames feed the input and label maps."""

    sample_every_frames: int | None = 5
    """Sample every k-th clock tick (with 10 Hz poses, 5 = every 0.5 s). Ignored when
    ``sample_every_m`` is set."""
    sample_every_m: float | None = None
    """Sample each time the vehicle has driven this many metres (m); takes precedence over
    ``sample_every_frames`` when set (a stopped vehicle then yields no duplicate samples)."""
    past_s: float = 4.0
    """Past window (s) for the input and the label. 4 s: at 3-6 m/s the vehicle was 12-24 m back
    and saw the proximal 6 m from close up (the dense, reliable input the paper describes), while
    older frames only add points behind the vehicle (outside the forward map) and odometry drift."""
    require_full_past: bool = True
    """Skip (and count) poses less than ``past_s`` after the trajectory's start: their input would
    lack history that every later sample has (the very first pose has none at all)."""
    future_m: float = 32.0
    """Distance (m) the vehicle must drive after ``t`` for the label: at least the grid's 30 m
    length, so the label's far end has been seen from close by; 2 m more covers the vehicle's
    own length past the map edge."""
    future_s_max: float = 30.0
    """Cap (s) on the future window: poses whose ``future_m`` takes longer (a long stop) are
    skipped, so a label never mixes in frames from minutes later."""
    clock: Literal["poses", "stereo"] = "poses"
    """Which timestamps are sampled: the Run's (estimated) pose stamps, or the stamps of its first
    stereo stream (then every sample has a camera frame exactly at ``t``). The clock index is the
    sample's frame index."""
    cache_mb: float = 2048.0
    """Memory budget (MiB) of the LRU cache of registered frames."""

    def __post_init__(self) -> None:
        if self.sample_every_m is None:
            if self.sample_every_frames is None or self.sample_every_frames < 1:
                raise InputError(
                    "fusion.sample_every_frames must be an integer >= 1 when fusion.sample_every_m "
                    f"is not set, got {self.sample_every_frames!r}"
                )
        elif not (math.isfinite(self.sample_every_m) and self.sample_every_m > 0):
            raise InputError(f"fusion.sample_every_m must be > 0 m, got {self.sample_every_m!r}")
        for name in ("past_s", "future_m", "future_s_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"fusion.{name} must be a finite number >= 0, got {value!r}")
        if self.cache_mb <= 0:
            raise InputError(f"fusion.cache_mb must be > 0, got {self.cache_mb!r}")


@dataclass(frozen=True)
class SamplePlan:
    """One planned (input, label) pair: which pose, which time windows, which store slot."""

    slot: int
    """Position along the store's sample axis."""
    run_index: int
    """Index of the run in the list given to :func:`plan_runs` (0 for a single run)."""
    run_name: str
    index: int
    """Clock index (pose index, or stereo frame index with ``clock="stereo"``): the sample id
    within its run."""
    t: float
    """Sample time (s)."""
    t_start: float
    """Start of the past window (s), ``t - past_s``."""
    t_end: float
    """End of the label window (s): when the vehicle has driven ``future_m`` past ``t``."""

    @property
    def sample_id(self) -> str:
        """Order-independent id ``"<run>:<index>"``."""
        return f"{self.run_name}:{self.index}"


@dataclass
class GenerateSummary:
    """What :func:`generate` did."""

    planned: int = 0
    """Samples in the plan (the store's sample axis)."""
    written: int = 0
    skipped_existing: int = 0
    """Samples already complete in the store (resume)."""
    skipped_no_past: int = 0
    """Candidate poses dropped at planning: less than ``past_s`` after the trajectory start (with
    ``require_full_past``)."""
    skipped_no_future: int = 0
    """Candidate poses dropped at planning (among the rest): not ``future_m`` of path ahead within
    ``future_s_max``."""
    frames_skipped: int = 0
    """Distinct frames, within some sample's window, that could not be registered: their capture
    time is outside the trajectory or in a pose gap."""
    points_nonfinite: int = 0
    """NaN/inf points in the registered frames (passed to the mapper, which drops them)."""
    points_mapped: int = 0
    """Points handed to the mapper, input and label maps together."""
    label_cells_observed: int = 0
    """Cells of the written label maps that some point landed in (0 for every sample: the clouds
    are empty, non-finite or outside every map, which :func:`generate` reports as an error)."""
    elapsed_s: float = 0.0
    """Wall time (s) of the whole call (planning, mapping, writing)."""
    pairs_per_s: float = 0.0
    """Written pairs per second of wall time."""
    points_per_s: float = 0.0
    """Mapped points per second of wall time."""

    def finish(self, elapsed_s: float) -> None:
        """Record the wall time and the rates it gives."""
        self.elapsed_s = elapsed_s
        if elapsed_s > 0:
            self.pairs_per_s = self.written / elapsed_s
            self.points_per_s = self.points_mapped / elapsed_s

    def to_dict(self) -> dict[str, float | int]:
        """Plain form, for logs and JSON."""
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------- planning


def _clock(run: Run, cfg: FusionConfig) -> np.ndarray:
    """Candidate sample times (s) on the configured clock."""
    if cfg.clock == "poses":
        return run.poses.t
    stereo = run.streams_of("stereo")
    if not stereo:
        raise InputError(f"run {run.name!r}: fusion.clock='stereo' but the run has no stereo stream")
    return np.asarray(stereo[0].times, dtype=np.float64)


def _arc_length_at(traj: Trajectory, times: np.ndarray) -> np.ndarray:
    """Distance driven (m) from the trajectory start at the given times (piecewise linear)."""
    return np.interp(times, traj.t, traj.arc_length())


@dataclass
class Plan:
    """The sample axis of a store, and how many candidate poses were left out and why."""

    samples: list[SamplePlan]
    skipped_no_past: int = 0
    skipped_no_future: int = 0


def _plan_one(run: Run, run_index: int, cfg: FusionConfig, slot0: int) -> Plan:
    """Plan one run, slots numbered from ``slot0``."""
    traj = run.poses
    clock = _clock(run, cfg)
    covered = traj.covers(clock)
    s_clock = np.where(covered, _arc_length_at(traj, clock), np.nan)
    if cfg.sample_every_m is not None:
        # First covered tick at or past each multiple of d metres driven.
        picks: list[int] = []
        next_s = -np.inf
        for i in np.flatnonzero(covered):
            if s_clock[i] >= next_s:
                picks.append(int(i))
                next_s = (math.floor(s_clock[i] / cfg.sample_every_m) + 1) * cfg.sample_every_m
        candidates = np.asarray(picks, dtype=np.int64)
    else:
        ticks = np.arange(0, len(clock), cfg.sample_every_frames)
        candidates = ticks[covered[ticks]]
    t = clock[candidates]
    has_past = (t - cfg.past_s >= traj.t[0] - 1e-9) if cfg.require_full_past else np.ones(t.shape, bool)
    # max(): with future_m = 0 a vehicle standing still would otherwise map to the stop's start.
    t_end = np.maximum(time_at_arc(traj.t, traj.arc_length(), s_clock[candidates] + cfg.future_m), t)  # NaN: no future
    has_future = np.isfinite(t_end) & (t_end - t <= cfg.future_s_max)
    ok = has_past & has_future
    samples = [
        SamplePlan(
            slot=slot0 + n,
            run_index=run_index,
            run_name=run.name,
            index=int(i),
            t=float(ti),
            t_start=float(ti - cfg.past_s),
            t_end=float(te),
        )
        for n, (i, ti, te) in enumerate(zip(candidates[ok], t[ok], t_end[ok]))
    ]
    return Plan(samples, int((~has_past).sum()), int((has_past & ~has_future).sum()))


def plan_run(run: Run, cfg: FusionConfig) -> Plan:
    """Plan one run on its own (slots from 0, run index 0); :func:`join_plans` puts several on one
    sample axis. Depends on nothing but the run and ``cfg``, so a worker can plan its run."""
    return _plan_one(run, 0, cfg, 0)


def join_plans(run_names: Sequence[str], plans: Sequence[Plan], cfg: FusionConfig, grid: BevGrid) -> Plan:
    """One sample axis from per-run plans (:func:`plan_run`), given in run order: slots run after
    run, then in time order, and each sample's run index is its run's position. The result depends
    only on the runs' order, not on where or in which order they were planned.

    Run names must be unique: with the clock index they are the sample ids.
    """
    names = list(run_names)
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"run names must be unique within a store; repeated: {', '.join(dupes)}")
    if cfg.future_m < grid.length_m:
        log.warning(
            "fusion.future_m=%.1f m is shorter than the grid's %.1f m: the label's far end will "
            "not have been driven through", cfg.future_m, grid.length_m,
        )
    plan = Plan([])
    for k, one in enumerate(plans):
        base = len(plan.samples)
        plan.samples.extend(dataclasses.replace(p, slot=base + n, run_index=k) for n, p in enumerate(one.samples))
        plan.skipped_no_past += one.skipped_no_past
        plan.skipped_no_future += one.skipped_no_future
    return plan


def plan_runs(runs: Sequence[Run], cfg: FusionConfig, grid: BevGrid) -> Plan:
    """Plan several runs into one sample axis (slots in run order, then time order)."""
    return join_plans([r.name for r in runs], [plan_run(r, cfg) for r in runs], cfg, grid)


def plan_samples(run: Run, fusion_cfg: FusionConfig, grid: BevGrid) -> list[SamplePlan]:
    """The samples :func:`generate` will write for one run (known before writing, to preallocate)."""
    return plan_runs([run], fusion_cfg, grid).samples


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

    @property
    def nbytes(self) -> int:
        return self.xyz.nbytes + self.range_m.nbytes + (0 if self.rgb_u8 is None else self.rgb_u8.nbytes)


def register_frame(
    traj: Trajectory, stream: SensorStream, i: int, origin: np.ndarray
) -> RegisteredFrame | None:
    """Register frame ``i`` of ``stream`` into the run-local world frame (world minus ``origin``).

    ``p_world = T_world_vehicle(t + dt_s) @ T_vehicle_sensor @ p_sensor`` per point (frame stamp
    when the frame has no ``dt_s``). Returns None when the trajectory does not cover the capture
    times (outside it or inside a pose gap).
    """
    from dbff.mapping import SOURCE_LIDAR, SOURCE_STEREO

    frame = stream.frame(i)
    xyz_s = np.asarray(frame.xyz)
    if xyz_s.ndim != 2 or xyz_s.shape[1] != 3:
        raise InputError(f"stream {stream.name!r} frame {i}: expected xyz of shape (P, 3), got {xyz_s.shape}")
    P = xyz_s.shape[0]
    # float32 throughout: sensor-frame points are float32 already and the result is run-local
    # (metres to kilometres), where float32 resolves 0.1 mm.
    p = xyz_s.astype(np.float32, copy=False)
    T_vs = np.asarray(stream.T_vehicle_sensor, dtype=np.float64)
    times = None
    t_min = t_max = float(frame.t)
    if frame.dt_s is not None:
        dt = np.asarray(frame.dt_s, dtype=np.float64).reshape(-1)
        if dt.shape[0] != P:
            raise InputError(f"stream {stream.name!r} frame {i}: dt_s has {dt.shape[0]} values for {P} points")
        # A NaN offset carries no timing information: use the frame stamp for that point.
        times = float(frame.t) + np.nan_to_num(dt, nan=0.0, posinf=0.0, neginf=0.0)
        if P:
            t_min, t_max = float(times.min()), float(times.max())
    if t_max > t_min:
        knots = np.linspace(t_min, t_max, max(2, math.ceil((t_max - t_min) / KNOT_S) + 1))
    else:
        knots = np.array([t_min])
    if not traj.covers(knots).all():
        return None
    T = traj.T_world_vehicle(knots) @ T_vs
    T[:, :3, 3] -= origin
    with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf points stay NaN/inf, by design
        if len(knots) == 1:
            world = p @ T[0, :3, :3].T.astype(np.float32)
            world += T[0, :3, 3].astype(np.float32)
        else:
            k = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, len(knots) - 2)
            w = ((times - knots[k]) / (knots[k + 1] - knots[k])).astype(np.float32)[:, None, None]
            T32 = T[:, :3, :].astype(np.float32)
            M = T32[k] * (1.0 - w) + T32[k + 1] * w
            world = np.einsum("pij,pj->pi", M[:, :, :3], p) + M[:, :, 3]
        range_m = np.sqrt(np.einsum("ij,ij->i", p, p))
        lo, hi = world.min(axis=0, initial=np.inf), world.max(axis=0, initial=-np.inf)
    if np.isfinite(lo).all() and np.isfinite(hi).all():
        n_nonfinite = 0
        bbox = np.array([lo[0], lo[1], hi[0], hi[1]], dtype=np.float64)
    else:  # some NaN/inf points (or none at all): bound the finite ones
        finite = np.isfinite(world).all(axis=1)
        n_nonfinite = int(P - finite.sum())
        f = world[finite]
        bbox = (np.array([f[:, 0].min(), f[:, 1].min(), f[:, 0].max(), f[:, 1].max()], dtype=np.float64)
                if len(f) else np.full(4, np.nan))
    rgb = None
    if stream.kind == "stereo":
        if frame.rgb_u8 is None:
            rgb = np.zeros((P, 3), dtype=np.uint8)
            log.debug("stream %s frame %d has no colours; using black", stream.name, i)
        else:
            rgb = np.ascontiguousarray(frame.rgb_u8, dtype=np.uint8)
            if rgb.shape != (P, 3):
                raise InputError(f"stream {stream.name!r} frame {i}: rgb_u8 has shape {rgb.shape}, expected ({P}, 3)")
    return RegisteredFrame(
        xyz=world,
        range_m=range_m,
        rgb_u8=rgb,
        source=SOURCE_STEREO if stream.kind == "stereo" else SOURCE_LIDAR,
        t_min=t_min,
        t_max=t_max,
        bbox=bbox,
        n_nonfinite=n_nonfinite,
    )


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


def _footprint_bbox(grid: BevGrid, ego: EgoFrame) -> np.ndarray:
    """Axis-aligned bbox (xmin, ymin, xmax, ymax) of the map footprint, in ego.xyz's frame."""
    corners = np.array(
        [[0.0, -grid.width_m / 2], [0.0, grid.width_m / 2], [grid.length_m, -grid.width_m / 2], [grid.length_m, grid.width_m / 2]]
    )
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    xy = corners @ np.array([[c, s], [-s, c]]) + ego.xyz[:2]
    return np.array([xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()]) + np.array(
        [-PRUNE_MARGIN_M, -PRUNE_MARGIN_M, PRUNE_MARGIN_M, PRUNE_MARGIN_M]
    )


def _overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3])


def _cloud(frames: list[RegisteredFrame]) -> PointCloud:
    """Concatenate frames (already in capture order) into one mapper cloud."""
    import torch

    from dbff.mapping import PointCloud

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
                if np.isfinite(reg.bbox).all() and not _overlaps(reg.bbox, footprint):
                    continue
                picked.append((reg.t_min, s, i, reg))
        picked.sort(key=lambda x: x[:3])
        return [p[3] for p in picked]

    def clouds(self, sample: SamplePlan) -> PairClouds:
        """The input and label clouds of one planned sample, with the ego frame to map them in
        (all in the run-local world frame): e.g. to map them again with other strategies."""
        ego = self.run.poses.ego_frame(sample.t)
        ego_local = EgoFrame(ego.xyz - self.origin, ego.yaw)
        footprint = _footprint_bbox(self.grid, ego_local)
        inp = _cloud(self._frames(sample.t_start, sample.t, footprint))
        lab = _cloud(self._frames(sample.t_start, sample.t_end, footprint))
        return PairClouds(inp, lab, ego_local)

    def build(self, sample: SamplePlan) -> PairMaps:
        """Input, label (and truth) maps of one planned sample."""
        clouds = self.clouds(sample)
        inp = self.mapper(clouds.input, clouds.ego)
        lab = self.mapper(clouds.label, clouds.ego)
        truth = None
        if self.run.truth is not None and self.run.true_poses is not None:
            truth = self.run.truth.sample_bev(self.grid, self.run.true_poses.ego_frame(sample.t))
        ego = EgoFrame(clouds.ego.xyz + self.origin, clouds.ego.yaw)
        return PairMaps(inp, lab, truth, ego, len(clouds.input) + len(clouds.label))


def _layers(m: BevMap) -> dict[str, np.ndarray]:
    m = m.to("cpu")
    return {
        "rgb": m.rgb_u8.numpy(),
        "height": m.height_m.numpy(),
        "mask_stereo": m.mask_stereo.numpy(),
        "mask_lidar": m.mask_lidar.numpy(),
        "count_stereo": m.count_stereo.numpy(),
        "count_lidar": m.count_lidar.numpy(),
    }


def _pose7(traj: Trajectory, t: float) -> np.ndarray:
    rot, xyz = traj.interpolate(np.array([t]))
    return np.concatenate([xyz[0], rot.as_quat()[0]])


def sample_record(sample: SamplePlan, maps: PairMaps, run: Run) -> SampleRecord:
    """The store record of one built sample (layers as numpy arrays plus metadata)."""
    from dbff.store import SampleMeta, SampleRecord

    truth = None
    if maps.truth is not None:
        truth = {"rgb": maps.truth["rgb_u8"], "height": maps.truth["height_m"], "cls": maps.truth["cls"]}
    pose_true = _pose7(run.true_poses, sample.t) if run.true_poses is not None else np.full(7, np.nan)
    meta = SampleMeta(
        run_index=sample.run_index,
        frame_index=sample.index,
        time=sample.t,
        pose=_pose7(run.poses, sample.t),
        yaw=maps.ego.yaw,
        speed=float(run.poses.speed(np.array([sample.t]))[0]),
        pose_true=pose_true,
    )
    return SampleRecord(sample.slot, _layers(maps.input), _layers(maps.label), truth, meta)


# ------------------------------------------------------------------------------------------ generate


def generate(
    run: Run | Sequence[Run],
    store_path: str | Path,
    grid: BevGrid,
    mapper_cfg: MapperConfig,
    fusion_cfg: FusionConfig,
    store_cfg: StoreConfig | None = None,
    progress: bool = True,
    *,
    overwrite: bool = False,
    device: str = "cpu",
) -> GenerateSummary:
    """Write the (input, label) pairs of one or several runs to a zarr store; resumable.

    ``store_path``: a local folder or an fsspec URL (``s3://...``; see :mod:`dbff.store`). For
    many runs in parallel, see :func:`dbff.distributed.generate_distributed`.
    Samples already marked complete in an existing store with the same plan and configs are
    skipped; any other sample is rewritten in full before its complete flag is set. A store with a
    different grid, configs or plan is refused unless ``overwrite``. The effective config is
    written to ``<store>/config.yaml``.
    """
    from dbff.mapping import LocalMapper
    from dbff.store import DatasetStore, StoreConfig

    t_start = time.perf_counter()
    runs = [run] if isinstance(run, Run) else list(run)
    if not runs:
        raise InputError("generate: no runs given")
    names = [r.name for r in runs]
    planned = plan_runs(runs, fusion_cfg, grid)
    check_plan(names, planned, fusion_cfg)
    store = DatasetStore.open_or_create(
        store_path, plan=planned.samples, run_names=names, grid=grid, mapper_cfg=mapper_cfg, fusion_cfg=fusion_cfg,
        store_cfg=store_cfg or StoreConfig(), with_truth=all(r.truth is not None and r.true_poses is not None for r in runs),
        overwrite=overwrite,
    )
    done = store.complete_mask()
    summary = GenerateSummary(planned=len(planned.samples), skipped_existing=int(done.sum()),
                              skipped_no_past=planned.skipped_no_past, skipped_no_future=planned.skipped_no_future)
    todo = [p for p in planned.samples if not done[p.slot]]
    log.info(
        "%s: %d samples planned (%d already complete; skipped %d poses without %.1f s of past and "
        "%d without %.0f m of future path)", store_path, summary.planned, summary.skipped_existing,
        planned.skipped_no_past, fusion_cfg.past_s, planned.skipped_no_future, fusion_cfg.future_m,
    )
    _write_pairs(todo, runs, store, LocalMapper(grid, mapper_cfg, device=device), fusion_cfg, summary, progress)
    check_not_empty(names, summary)
    summary.finish(time.perf_counter() - t_start)
    log.info(
        "%s: wrote %d pairs in %.1f s (%.2f pairs/s, %.2e points/s); %d frames skipped (no pose)",
        store_path, summary.written, summary.elapsed_s, summary.pairs_per_s, summary.points_per_s,
        summary.frames_skipped,
    )
    return summary


def check_plan(names: Sequence[str], planned: Plan, fusion_cfg: FusionConfig) -> None:
    """Refuse a plan without samples, saying which window left the poses out."""
    if not planned.samples:
        raise InputError(
            f"{', '.join(names)}: no pose to sample: {planned.skipped_no_past} candidate "
            f"poses lack fusion.past_s={fusion_cfg.past_s} s of history and {planned.skipped_no_future} "
            f"lack fusion.future_m={fusion_cfg.future_m} m of path ahead (within fusion.future_s_max="
            f"{fusion_cfg.future_s_max} s); use longer runs or shorter windows"
        )


def check_not_empty(names: Sequence[str], summary: GenerateSummary) -> None:
    """Refuse a generation whose every written sample is empty (no point landed in any map)."""
    if summary.written and not summary.label_cells_observed and not summary.skipped_existing:
        raise InputError(
            f"{', '.join(names)}: every one of the {summary.written} samples is empty: no point landed in "
            f"any map ({summary.points_mapped} points mapped, {summary.points_nonfinite} of the frames' points NaN or "
            "infinite); check that the clouds hold finite points and the extrinsics put them around the vehicle")


def _write_pairs(todo: list[SamplePlan], runs: list[Run], store: DatasetStore, mapper: LocalMapper, fusion_cfg: FusionConfig,
                 summary: GenerateSummary, progress: bool) -> None:
    """Build and write every planned sample of ``todo`` (in run order, one run's frame cache at a time)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    builder: PairBuilder | None = None
    columns = (TextColumn("[bold]generate"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("generate", total=len(todo))
        for sample in todo:
            if builder is None or builder.run is not runs[sample.run_index]:
                _close_builder(builder, summary, fusion_cfg)
                builder = PairBuilder(runs[sample.run_index], mapper, fusion_cfg)
            maps = builder.build(sample)
            store.write_sample(sample_record(sample, maps, runs[sample.run_index]))
            summary.written += 1
            summary.points_mapped += maps.n_points
            summary.label_cells_observed += int((maps.label.mask_stereo | maps.label.mask_lidar).sum())
            bar.advance(task)
    _close_builder(builder, summary, fusion_cfg)


def _close_builder(b: PairBuilder | None, summary: GenerateSummary, fusion_cfg: FusionConfig) -> None:
    """A finished run's frame-cache counts into ``summary``; a warning if frames were registered twice."""
    if b is None:
        return
    summary.frames_skipped += len(b.cache.skipped)
    summary.points_nonfinite += b.cache.points_nonfinite
    if b.cache.reloads:
        log.warning("run %s: %d frames were registered more than once; raise fusion.cache_mb (now %g MiB) above one "
                    "sample's label window", b.run.name, b.cache.reloads, fusion_cfg.cache_mb)


