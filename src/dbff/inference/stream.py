"""``dbff stream``: replay a run in time order, the way a robot receives it, and complete a map at
every tick of a fixed rate.

Per tick at source time ``t`` (every ``1 / rate_hz`` seconds from the first pose):

1. **map**: the frames captured up to ``t`` join a rolling buffer as they arrive (registered
   with the estimated poses; a sweep joins once its last point is captured) and frames older
   than ``t - past_s`` leave it; the buffered frames that meet the map's footprint are mapped
   in the ego frame of the pose at ``t``, exactly as ``dbff generate`` maps a sample's input
   (same frames, same order, same mapper), so a streamed map equals the stored input map of a
   sample at the same time;
2. **complete**: the model completes the map (:class:`dbff.inference.predict.Completer`, or an
   exported model's :class:`dbff.inference.export.OnnxCompleter`), with its per-cell uncertainty
   when it has a head;
3. **write**: the completed map, the input's observation masks, the stamp and the pose go to a
   zarr sequence and, with ``bag``, a ROS 2 bag (:mod:`dbff.inference.sequence`).

Each stage is timed per tick (``ticks.jsonl``: one JSON line per tick, with the resident memory,
anonymous and file-backed apart: :func:`memory_mb`),
and ``summary.json`` gives the achieved rate, p50 / p95 latency per stage and the drift of rate
and memory between the first and the last tenth of the ticks. Memory stays bounded: the buffer
holds ``past_s`` of frames and nothing else accumulates, and glibc's mmap threshold is fixed per
stage (:func:`pin_mmap_threshold`): low while a tick maps its cloud, whose buffers change size
with every tick and are then returned when freed, high while the model completes and the writers
write, whose buffers have the same sizes every tick and are reused from the heap. So the
allocator's high-water mark does not keep the largest cloud's memory, and the model does not pay
for fresh pages each tick. Before the first tick the mapper and the
model run once, untimed, on an empty map (the first call of a network builds its kernels). With ``realtime`` a tick waits for its
source time (a robot's clock); otherwise ticks run back to back and the rate is what the machine
sustains. Registration interpolates the estimated trajectory at each point's capture time; the
replay knows the poses a robot would have by then.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbff.errors import InputError
from dbff.fusion.pairs import (
    SWEEP_SLACK_S,
    RegisteredFrame,
    bbox_overlaps,
    footprint_bbox,
    frames_cloud,
    pose7,
    register_frame,
)
from dbff.geometry import EgoFrame
from dbff.sources.base import Run

log = logging.getLogger(__name__)

STAGES = ("map", "complete", "write")


@dataclass
class StreamOptions:
    """How a run is replayed."""

    rate_hz: float = 2.0
    """Ticks per second of source time."""
    start_s: float = 0.0
    """First tick this long after the first pose (plus one tick period)."""
    duration_s: float | None = None
    """Replay at most this much source time; None: to the last pose."""
    realtime: bool = False
    """Wait for each tick's source time (a robot's clock) instead of running ticks back to back."""
    bag: bool = False
    """Also write a ROS 2 bag (mcap; the ``ros`` extra)."""
    pin_malloc: bool = True
    """Fix glibc's mmap threshold per stage (:data:`MMAP_THRESHOLD_BYTES`; :func:`pin_mmap_threshold`)."""

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise InputError(f"stream: --rate must be a positive number of Hz, got {self.rate_hz}")
        if self.start_s < 0 or (self.duration_s is not None and self.duration_s <= 0):
            raise InputError(f"stream: --start must be >= 0 and --duration > 0, got {self.start_s} / {self.duration_s}")


MMAP_THRESHOLD_BYTES = {"map": 1 << 20, "complete": 32 << 20}
"""The mmap thresholds of a tick's stages: 1 MiB while mapping (the buffers of a cloud, whose size
changes every tick, are mappings returned when freed); glibc's largest, 32 MiB, while completing
and writing (the same sizes every tick: reused from the heap instead of faulted in afresh). The
first alone bounds memory but costs the model its heap reuse (measured on a 10-minute drive:
+38 % per tick). Per stage, ``benchmarks/bench_stream.py`` measured anonymous memory within 5 %
from the first to the last tenth of ticks in both of two runs (-2.2 %, +4.6 %), where glibc's
adaptive threshold drifted between -1.8 % and +22 % in five, for +6 to +15 % per tick (the
model's call still faults in pages glibc's fixed 128 KiB trim threshold handed back; a 64 MiB
trim threshold removed that cost but let memory grow 32 %)."""


def pin_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES["map"]) -> int | None:
    """Fix glibc's mmap threshold at ``nbytes`` for this process; returns the threshold in effect
    (``MALLOC_MMAP_THRESHOLD_`` when the environment already sets it), None where the C library
    is not glibc or refuses.

    Why a stream needs it: glibc gives each allocation above the threshold its own mapping,
    returned to the system when freed, but by default the threshold adapts: each such block
    freed raises it to the block's size (up to 32 MiB on 64-bit). From then on, buffers of a
    tick's size (a cloud of a million points is tens of MiB) come from the heap, and freed heap
    memory stays resident while anything allocated above it lives. Resident memory then climbs to
    the largest tick seen and stays there, which looks like a leak for the first minutes of a
    drive. A fixed threshold turns the adaptation off: every large buffer stays a mapping and
    resident memory follows what the current tick uses."""
    import ctypes
    import platform

    if os.environ.get("MALLOC_MMAP_THRESHOLD_", "").isdigit():
        return int(os.environ["MALLOC_MMAP_THRESHOLD_"])
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    m_mmap_threshold = -3  # <malloc.h>
    try:
        ok = ctypes.CDLL(None).mallopt(ctypes.c_int(m_mmap_threshold), ctypes.c_int(int(nbytes)))
    except (OSError, AttributeError):
        return None
    return int(nbytes) if ok == 1 else None


def tick_times(run: Run, opts: StreamOptions) -> np.ndarray:
    """Source times of the ticks: every ``1 / rate_hz`` s from one period after the first pose
    (plus ``start_s``) to the last pose (or ``duration_s`` later)."""
    t = np.asarray(run.poses.t, dtype=np.float64)
    first = t[0] + opts.start_s + 1.0 / opts.rate_hz
    last = t[-1] if opts.duration_s is None else min(t[-1], first + opts.duration_s)
    if last < first:
        raise InputError(f"run {run.name!r}: {t[-1] - t[0]:.1f} s of poses leave no tick after --start {opts.start_s} s")
    return first + np.arange(int(math.floor((last - first) * opts.rate_hz + 1e-9)) + 1) / opts.rate_hz


class FrameBuffer:
    """The registered frames of the last ``past_s`` seconds, filled in arrival order."""

    def __init__(self, run: Run, origin: np.ndarray, past_s: float) -> None:
        self.run, self.origin, self.past_s = run, origin, float(past_s)
        self.next = [0] * len(run.streams)
        self.pending: list[tuple[int, int, RegisteredFrame]] = []
        """Registered, but their capture (sweep) is not over yet."""
        self.frames: deque[tuple[int, int, RegisteredFrame]] = deque()
        self.skipped = 0
        """Frames the trajectory does not cover (not registered)."""

    def advance(self, t: float) -> None:
        """Take in every frame captured by ``t``; drop those that began before ``t - past_s``."""
        for s, stream in enumerate(self.run.streams):
            times = np.asarray(stream.times, dtype=np.float64)
            while self.next[s] < len(times) and times[self.next[s]] <= t + SWEEP_SLACK_S:
                reg = register_frame(self.run.poses, stream, self.next[s], self.origin)
                if reg is None:
                    self.skipped += 1
                else:
                    self.pending.append((s, self.next[s], reg))
                self.next[s] += 1
        done = [p for p in self.pending if p[2].t_max <= t]
        self.pending = [p for p in self.pending if p[2].t_max > t]
        self.frames.extend(done)
        t0 = t - self.past_s
        self.frames = deque(f for f in self.frames if f[2].t_min >= t0)

    def cloud(self, footprint: np.ndarray):
        """The buffered frames that meet ``footprint``, in capture order (as ``dbff generate``)."""
        picked = [(f.t_min, s, i, f) for s, i, f in self.frames
                  if not np.isfinite(f.bbox).all() or bbox_overlaps(f.bbox, footprint)]
        picked.sort(key=lambda x: x[:3])
        return frames_cloud([p[3] for p in picked])

    @property
    def nbytes(self) -> int:
        return sum(f.nbytes for _, _, f in (*self.frames, *self.pending))


@dataclass
class TickLog:
    """One tick: its source time, the points mapped and each stage's wall time."""

    tick: int
    stamp_s: float
    n_points: int
    map_s: float
    complete_s: float
    write_s: float
    total_s: float
    rss_anon_mb: float
    """Anonymous resident memory (see :func:`memory_mb`)."""
    rss_file_mb: float
    """File-backed resident memory (mapped files: libraries, and logs a reader maps)."""
    buffer_mb: float


def memory_mb() -> tuple[float, float]:
    """Resident memory of this process (MiB): ``(anonymous, file-backed)`` from
    ``/proc/self/status`` on Linux (elsewhere the peak resident size and 0).

    The two differ in kind. Anonymous memory is what the process allocated: buffers, tensors,
    writers' state; growth there is a leak. File-backed pages are the parts of memory-mapped
    files that have been touched: the libraries, and a log a reader maps. They stay counted while
    the kernel keeps them cached, and it drops them under pressure. A replay that read a
    10-minute log through maps showed them growing by the log's size (~4.4 GB), which a robot fed
    by its sensors never does, so the simulated run's reader reads rows instead
    (:class:`dbff.sources._common.NpyRows`)."""
    try:
        fields = {}
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(("RssAnon:", "RssFile:", "RssShmem:")):
                    name, value = line.split(":", 1)
                    fields[name] = int(value.split()[0]) / 1024.0
        return fields["RssAnon"], fields["RssFile"] + fields.get("RssShmem", 0.0)
    except (OSError, ValueError, KeyError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 0.0


@dataclass
class StreamSummary:
    """What ``summary.json`` holds (see :func:`summarise`)."""

    ticks: int
    rate_hz_target: float
    seconds: float
    achieved_hz: float
    """Ticks per second of processing alone (map, complete, write): the rate back to back."""
    delivered_hz: float = 0.0
    """Ticks per wall-clock second of the whole replay (with ``realtime``, the waits included)."""
    latency_s: dict[str, dict[str, float]] = field(default_factory=dict)
    first_tenth: dict[str, float] = field(default_factory=dict)
    last_tenth: dict[str, float] = field(default_factory=dict)
    rate_drop: float = 0.0
    """``1 - last tenth's rate / first tenth's``: positive when the stream slows down."""
    rss_growth: float = 0.0
    """``last tenth's median anonymous resident memory / first tenth's - 1`` (:func:`memory_mb`)."""
    rss_total_growth: float = 0.0
    """The same for all resident memory, anonymous and file-backed."""
    outputs: dict[str, str] = field(default_factory=dict)
    mmap_threshold: dict[str, int] | None = None
    """glibc's mmap threshold per stage (bytes; None: the library's adaptive default)."""


def summarise(logs: list[TickLog], rate_hz: float, seconds: float, outputs: dict[str, str]) -> StreamSummary:
    """Rate, p50 / p95 per stage and the first / last tenth's rate and memory."""
    tot = np.array([g.total_s for g in logs])
    lat = {st: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)), "mean": float(np.mean(v))}
           for st in (*STAGES, "total") for v in [np.array([getattr(g, f"{st}_s") for g in logs])]}
    k = max(1, len(logs) // 10)

    def tenth(part: list[TickLog]) -> dict[str, float]:
        return {"ticks": len(part), "hz": len(part) / max(sum(g.total_s for g in part), 1e-12),
                "rss_anon_mb": float(np.median([g.rss_anon_mb for g in part])),
                "rss_file_mb": float(np.median([g.rss_file_mb for g in part]))}

    first, last = tenth(logs[:k]), tenth(logs[-k:])
    return StreamSummary(ticks=len(logs), rate_hz_target=rate_hz, seconds=seconds,
                         achieved_hz=len(logs) / max(float(tot.sum()), 1e-12), delivered_hz=len(logs) / max(seconds, 1e-12),
                         latency_s=lat, first_tenth=first,
                         last_tenth=last, rate_drop=1.0 - last["hz"] / first["hz"],
                         rss_growth=last["rss_anon_mb"] / first["rss_anon_mb"] - 1.0,
                         rss_total_growth=(last["rss_anon_mb"] + last["rss_file_mb"])
                         / (first["rss_anon_mb"] + first["rss_file_mb"]) - 1.0, outputs=outputs)


def stream_run(run: Run, completer, out: str | Path, mapper_cfg=None, past_s: float = 4.0,
               opts: StreamOptions | None = None, device: str = "cpu", progress: bool = True) -> StreamSummary:
    """Replay ``run`` through ``completer`` into ``out`` (module docstring); returns the summary."""
    from dbff.config import to_dict, write_config
    from dbff.fusion.mapping import LocalMapper
    from dbff.grid import BevGrid
    from dbff.inference.sequence import RosBagSequence, ZarrSequence, require_rosbags

    opts = opts or StreamOptions()
    if opts.bag:
        require_rosbags()  # before any work
    if not completer.grid:
        raise InputError("stream: the model's checkpoint names no training grid to map on")
    grid = BevGrid(**completer.grid)
    ticks = tick_times(run, opts)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    attrs = {"run": run.name, "model": completer.name, "rate_hz": opts.rate_hz, "grid": grid.to_dict(), "past_s": past_s}
    unc = bool(getattr(completer, "has_uncertainty", False))
    writers = [ZarrSequence(out / "stream.zarr", len(ticks), grid.shape, uncertainty=unc, attrs=attrs)]
    if opts.bag:
        writers.append(RosBagSequence(out / "stream_bag", uncertainty=unc))
    state = _Tick(run, FrameBuffer(run, np.round(run.poses.xyz[0]), past_s),
                  LocalMapper(grid, mapper_cfg, device=device), completer, grid, writers)
    pinned = None
    if opts.pin_malloc and pin_mmap_threshold(MMAP_THRESHOLD_BYTES["complete"]) == MMAP_THRESHOLD_BYTES["complete"]:
        pinned = state.thresholds = dict(MMAP_THRESHOLD_BYTES)  # (not where glibc is absent or the environment sets it)
    state.warm_up()
    write_config({"stream": asdict(opts), "past_s": past_s, "mapper": to_dict(state.mapper.cfg)}, out / "config.yaml",
                 extra={"command": "dbff stream", "run": run.name, "model": completer.name, "precision": completer.precision,
                        "device": device, "grid": grid.to_dict(), "ticks": len(ticks), "mmap_threshold": pinned,
                        "dbff_version": __import__("dbff").__version__})
    logs: list[TickLog] = []
    t_wall = time.perf_counter()
    try:
        with open(out / ".ticks.jsonl.partial", "w") as f:
            for i, t in enumerate(_progress(ticks, progress, run.name)):
                if opts.realtime:
                    time.sleep(max(0.0, (t - ticks[0]) - (time.perf_counter() - t_wall)))
                logs.append(state(i, float(t)))
                f.write(json.dumps(asdict(logs[-1])) + "\n")
        outputs = {type(w).__name__: str(w.close()) for w in writers}
    except BaseException:
        for w in writers:
            w.abort()
        raise
    os.replace(out / ".ticks.jsonl.partial", out / "ticks.jsonl")
    summary = summarise(logs, opts.rate_hz, time.perf_counter() - t_wall, outputs)
    summary.mmap_threshold = pinned
    from dbff.config import atomic_write_text, json_safe

    atomic_write_text(out / "summary.json", json.dumps(json_safe(asdict(summary)), indent=1))
    return summary


@dataclass
class _Tick:
    """One tick's three stages, over state kept between ticks."""

    run: Run
    buffer: FrameBuffer
    mapper: Any
    completer: Any
    grid: Any
    writers: list
    thresholds: dict[str, int] | None = None
    """glibc's mmap threshold for the map stage and for the rest (None: left alone)."""

    def warm_up(self) -> None:
        """One untimed pass of the mapper and the model on an empty map (a robot starts warm:
        the first call of a network builds its kernels, seconds on a CPU)."""
        from dbff.fusion.mapping import PointCloud

        self.completer(self.mapper(PointCloud.empty(), self.run.poses.ego_frame(float(self.run.poses.t[0]))))

    def __call__(self, i: int, t: float) -> TickLog:
        t0 = time.perf_counter()
        if self.thresholds:
            pin_mmap_threshold(self.thresholds["map"])
        self.buffer.advance(t)
        ego = self.run.poses.ego_frame(t)
        local = EgoFrame(ego.xyz - self.buffer.origin, ego.yaw)
        cloud = self.buffer.cloud(footprint_bbox(self.grid, local))
        bev = self.mapper(cloud, local)
        n_points = len(cloud)
        del cloud
        if self.thresholds:
            pin_mmap_threshold(self.thresholds["complete"])
        t1 = time.perf_counter()
        done = self.completer(bev).numpy()
        t2 = time.perf_counter()
        inp = {"mask_stereo": bev.mask_stereo.cpu().numpy(), "mask_lidar": bev.mask_lidar.cpu().numpy()}
        pose = pose7(self.run.poses, t)
        for w in self.writers:
            w.write(i, t, pose, done, inp)
        t3 = time.perf_counter()
        return TickLog(i, t, n_points, t1 - t0, t2 - t1, t3 - t2, t3 - t0, *memory_mb(), self.buffer.nbytes / 2**20)


def _progress(ticks: np.ndarray, progress: bool, name: str):
    from rich.progress import track

    return track(ticks, description=f"stream {name}", disable=not progress)
