"""Dataset generation over many runs in parallel with Ray: one store, byte-identical to a serial run.

:func:`generate_distributed` is :func:`dbff.fusion.generate.generate` spread over Ray workers, on a local
cluster started for the call (``ray.init`` with ``num_cpus=workers``) or on an existing cluster
(``address``, e.g. ``ray://head:10001`` or ``auto``). How it stays identical to the serial path,
conflict-free and resumable:

* **Slots.** Each run is opened and planned by a worker (:func:`dbff.fusion.plan.plan_run`), and the
  driver joins the per-run plans *in the order the runs were given* (:func:`dbff.fusion.plan.join_plans`,
  the same function the serial :func:`~dbff.fusion.plan.plan_runs` uses), so every sample's slot follows
  from its id ``(run, clock index)`` and never from which worker finished first.
* **Writes.** The driver creates (or resumes) the store before any worker starts. Each task then
  builds a run of consecutive samples of one run with its own
  :class:`~dbff.fusion.pairs.PairBuilder` and writes them into the shared store, which it opens itself
  (an open zarr store is never shipped to another process). Every array of a sample, metadata and
  ``complete`` flag included, has one chunk per sample along the sample axis, and each slot
  belongs to exactly one task, so no two writers ever touch the same chunk. A sample's maps depend
  only on its run and plan entry, not on what the task's frame cache held before, so splitting a
  run into tasks changes nothing in the output.
* **Temporary files.** Workers never delete anything; the driver removes ``*.partial`` files left
  by killed writers before the first task starts and after the last one has stopped
  (:meth:`dbff.dataset.store.DatasetStore.remove_partials`). One ``generate`` per store at a time.
* **Failures.** A run that cannot be opened or planned is reported (stage ``open``) and left out of
  the store's run list; an error while generating (stage ``generate``) or a lost worker (stage
  ``worker``) leaves that task's remaining samples incomplete and is reported with the first
  sample it could not write. All other tasks still run. Rerunning the same call resumes: complete
  samples are skipped, the missing ones retried.
* **Threads.** Each task sets ``torch.set_num_threads(1)``: workers already use every core given to
  Ray, and more threads per worker would oversubscribe them.

Paths: the store may be a local folder, a ``file://`` URL or any fsspec URL (``s3://bucket/x.zarr``)
when fsspec and the protocol's backend (s3fs, gcsfs, ...) are installed on the driver and on every
worker; on a multi-node cluster a local store path must be a shared filesystem. Runs are opened by
the workers, so their paths must be readable on every node (or pass in-memory :class:`Run`
objects, which are shipped to the workers). dbff must be installed on every node.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
import traceback
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dbff.errors import InputError, require
from dbff.fusion.generate import GenerateSummary, check_not_empty
from dbff.fusion.plan import Plan, SamplePlan, check_plan, join_plans, plan_run
from dbff.grid import BevGrid
from dbff.sections import FusionConfig
from dbff.sources.base import Run

if TYPE_CHECKING:
    from dbff.dataset.store import StoreConfig
    from dbff.fusion.mapping import MapperConfig

log = logging.getLogger(__name__)

TASKS_PER_WORKER = 4
"""With the automatic task size, each worker gets about this many tasks: enough to even out runs
of different lengths, few enough that re-registering the frames at each task's start (its first
sample's past and label windows) stays a small share of the work."""
SAMPLES_PER_TASK_MAX = 256


@dataclass(frozen=True)
class RunSpec:
    """A run for a worker to open itself: a path, the reader (None: guessed from the path, on the
    worker) and reader options by reader name (only the chosen reader's section is used)."""

    path: str
    source: str | None = None
    options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def open(self) -> Run:
        """Open the run as :func:`dbff.sources.open_run` would on the command line."""
        from dbff.sources import get_source, guess_source, open_run

        src = get_source(self.source) if self.source else guess_source(self.path)
        return open_run(self.path, source=src.name, **dict(self.options.get(src.name, {})))


RunLike = Run | RunSpec | str | Path


@dataclass
class RunFailure:
    """A run (or part of one) that could not be generated."""

    run: str
    """Run name, or its path when it could not be opened."""
    stage: Literal["open", "generate", "worker"]
    """``open``: opening or planning failed, the run is not in the store; ``generate``: an error
    while building or writing a sample; ``worker``: the worker process was lost (after Ray's
    retries)."""
    error: str
    """``ExceptionType: message``."""
    sample: str | None = None
    """Id ``"<run>:<index>"`` of the first sample that could not be written (stage ``generate``)."""
    samples_missing: int = 0
    """The run's samples still incomplete in the store after this call."""
    traceback: str = ""
    """Worker-side traceback, for ``--debug``."""

    def describe(self) -> str:
        """One line for logs and the command line."""
        where = f" at sample {self.sample}" if self.sample else ""
        left = " (not in the store)" if self.stage == "open" else f", {self.samples_missing} samples missing"
        return f"run {self.run}: {self.stage} failed{where}: {self.error}{left}"


@dataclass
class DistributedSummary(GenerateSummary):
    """What :func:`generate_distributed` did: the serial summary's counts, summed over workers
    (each distinct frame counted once per run), plus the failures."""

    workers: int = 0
    """Most tasks in flight at once."""
    tasks: int = 0
    """Generation tasks run (each a block of consecutive samples of one run)."""
    runs_failed: int = 0
    """Runs with at least one failure (see ``failures``)."""
    samples_missing: int = 0
    """Samples of the store still incomplete after this call (0 when every run succeeded)."""
    runs: list[str] = field(default_factory=list)
    """Run names in store order (``runs[meta/run_index]``); runs that failed to open are absent."""
    run_paths: list[str | None] = field(default_factory=list)
    """Source path of each run in ``runs`` (None for an in-memory :class:`Run`)."""
    failures: list[RunFailure] = field(default_factory=list)


# --------------------------------------------------------------------------------------- worker side


@dataclass
class _Planned:
    """A worker's plan of one run (slots from 0), or the error that stopped it."""

    name: str = ""
    plan: Plan | None = None
    with_truth: bool = False
    error: str | None = None
    traceback: str = ""


@dataclass
class _TaskResult:
    """What one generation task did."""

    written: int = 0
    points_mapped: int = 0
    label_cells_observed: int = 0
    frames_skipped: set[tuple[int, int]] = field(default_factory=set)
    nonfinite: dict[tuple[int, int], int] = field(default_factory=dict)
    reloads: int = 0
    error: str | None = None
    sample: str | None = None
    traceback: str = ""


def _open(source: Run | RunSpec) -> Run:
    return source.open() if isinstance(source, RunSpec) else source


def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _plan_task(source: Run | RunSpec, fusion_cfg: FusionConfig) -> _Planned:
    """Ray task: open one run and plan it."""
    try:
        run = _open(source)
        return _Planned(run.name, plan_run(run, fusion_cfg), run.truth is not None and run.true_poses is not None)
    except Exception as exc:  # reported per run; the other runs go on
        return _Planned(error=_error(exc), traceback=traceback.format_exc())


def _generate_task(
    source: Run | RunSpec,
    samples: list[SamplePlan],
    store_path: Path | str,
    grid: BevGrid,
    mapper_cfg: MapperConfig,
    fusion_cfg: FusionConfig,
) -> _TaskResult:
    """Ray task: build and write a block of samples of one run, in the store it opens itself.

    Stops at the first error and returns it with the counts so far (the samples written before it
    are complete in the store).
    """
    import torch

    from dbff.dataset.store import DatasetStore
    from dbff.fusion.mapping import LocalMapper
    from dbff.fusion.pairs import PairBuilder, sample_record

    torch.set_num_threads(1)
    res = _TaskResult()
    builder: PairBuilder | None = None
    try:
        run = _open(source)
        store = DatasetStore.open(store_path, mode="r+")
        builder = PairBuilder(run, LocalMapper(grid, mapper_cfg, device="cpu"), fusion_cfg)
        for sample in samples:
            res.sample = sample.sample_id
            maps = builder.build(sample)
            store.write_sample(sample_record(sample, maps, run))
            res.written += 1
            res.points_mapped += maps.n_points
            res.label_cells_observed += int((maps.label.mask_stereo | maps.label.mask_lidar).sum())
        res.sample = None
    except Exception as exc:  # reported with its run and sample; the other tasks go on
        res.error, res.traceback = _error(exc), traceback.format_exc()
        res.sample = res.sample or (samples[0].sample_id if samples else None)
    if builder is not None:
        res.frames_skipped = set(builder.cache.skipped)
        res.nonfinite = dict(builder.cache.nonfinite)
        res.reloads = builder.cache.reloads
    return res


# -------------------------------------------------------------------------------------- driver side


@contextlib.contextmanager
def ray_session(workers: int | None = None, address: str | None = None) -> Iterator[Any]:
    """The ``ray`` module with a session: an already initialised one as it is (and left running),
    else a new local cluster with ``num_cpus=workers`` (default: all cores), or the existing cluster
    at ``address``; a session started here is shut down on exit."""
    ray = require("ray", "ray")
    if ray.is_initialized():
        yield ray
        return
    if address:
        try:
            ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise InputError(f"ray address {address!r}: cannot join the cluster ({_error(exc)})") from exc
    else:
        # "local": always a fresh cluster, never whatever RAY_ADDRESS points at.
        ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, include_dashboard=False,
                 logging_level=logging.WARNING)
    try:
        yield ray
    finally:
        ray.shutdown()


def _as_source(run: RunLike) -> Run | RunSpec:
    # Absolute, so a worker finds the run whatever its working directory.
    return RunSpec(os.path.abspath(run)) if isinstance(run, (str, Path)) else run


def _label(source: Run | RunSpec) -> str:
    return source.name if isinstance(source, Run) else source.path


def _get_plan(ray: Any, ref: Any) -> _Planned:
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:  # the worker died (after retries)
        return _Planned(error=_error(exc))


def _blocks(samples: list[SamplePlan], size: int) -> list[list[SamplePlan]]:
    """Consecutive blocks of at most ``size`` samples, never across runs."""
    out: list[list[SamplePlan]] = []
    for s in samples:
        if out and len(out[-1]) < size and out[-1][-1].run_index == s.run_index:
            out[-1].append(s)
        else:
            out.append([s])
    return out


def generate_distributed(
    runs: Sequence[RunLike],
    store_path: str | Path,
    grid: BevGrid,
    mapper_cfg: MapperConfig,
    fusion_cfg: FusionConfig,
    store_cfg: StoreConfig | None = None,
    progress: bool = True,
    *,
    workers: int | None = None,
    address: str | None = None,
    samples_per_task: int | None = None,
    overwrite: bool = False,
) -> DistributedSummary:
    """Write the (input, label) pairs of several runs to one zarr store with Ray workers; resumable.

    The same store, byte for byte, as :func:`dbff.fusion.generate.generate` on the same runs (see the module
    docstring for how). ``runs``: run paths or :class:`RunSpec` (opened by the workers) or
    in-memory :class:`Run` objects, in store order. ``store_path``: a local folder or an fsspec
    URL. ``workers``: most tasks at once (a local cluster gets that many CPUs; default: all
    cores, or the existing cluster's size). ``address``: join that Ray cluster instead of starting
    one (an already initialised session is always used as it is). ``samples_per_task``: samples
    per task (default: about ``TASKS_PER_WORKER`` tasks per worker). Failed runs are reported in
    ``summary.failures`` while the rest complete; the call raises only when no run can be opened
    or nothing can be sampled.
    """
    from dbff.dataset.store import StoreConfig

    t_start = time.perf_counter()
    sources = _check_request(runs, workers, samples_per_task)
    with ray_session(workers, address) as ray:
        n_workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        # In-memory runs go to the object store once, not once per task.
        shipped = [ray.put(s) if isinstance(s, Run) else s for s in sources]
        joined = _plan_on_workers(ray, sources, shipped, fusion_cfg, grid)
        store = _open_store(store_path, joined, grid, mapper_cfg, fusion_cfg, store_cfg or StoreConfig(), overwrite)
        done = store.complete_mask()
        todo = [p for p in joined.plan.samples if not done[p.slot]]
        size = samples_per_task or min(SAMPLES_PER_TASK_MAX, max(1, math.ceil(len(todo) / (TASKS_PER_WORKER * n_workers))))
        blocks = _blocks(todo, size)
        summary = DistributedSummary(
            planned=len(joined.plan.samples), skipped_existing=int(done.sum()), skipped_no_past=joined.plan.skipped_no_past,
            skipped_no_future=joined.plan.skipped_no_future, workers=n_workers, tasks=len(blocks), runs=joined.names,
            run_paths=[None if isinstance(sources[k], Run) else sources[k].path for k in joined.good],
        )
        log.info("%s: %d samples of %d runs planned (%d already complete), %d tasks on %d workers",
                 store.path, summary.planned, len(joined.names), summary.skipped_existing, len(blocks), n_workers)
        tally = _run_tasks(ray, blocks, shipped, joined, store, (grid, mapper_cfg, fusion_cfg), n_workers, summary, progress)
        store.remove_partials()  # every worker has stopped
    _finish(summary, tally, joined, store, fusion_cfg, t_start)
    return summary


@dataclass
class _Joined:
    """The runs planned on the workers, joined in the given order."""

    plan: Plan
    names: list[str]
    """Names of the runs that could be opened (the store's run list)."""
    good: list[int]
    """Their indices in the given runs."""
    failures: list[RunFailure]
    """The runs that could not be opened or planned."""
    with_truth: bool


@dataclass
class _Tally:
    """What the tasks reported, per opened run (index into ``_Joined.names``)."""

    skipped: list[set[tuple[int, int]]]
    nonfinite: list[dict[tuple[int, int], int]]
    reloads: list[int]
    errors: dict[int, list[tuple[int, RunFailure]]] = field(default_factory=dict)
    """Run index -> (first slot not written, failure) of each failed task."""

    @classmethod
    def for_runs(cls, n: int) -> _Tally:
        return cls([set() for _ in range(n)], [{} for _ in range(n)], [0] * n)


def _check_request(runs: Sequence[RunLike], workers: int | None, samples_per_task: int | None) -> list[Run | RunSpec]:
    if workers is not None and workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    if samples_per_task is not None and samples_per_task < 1:
        raise InputError(f"samples_per_task must be >= 1, got {samples_per_task}")
    sources = [_as_source(r) for r in runs]
    if not sources:
        raise InputError("generate: no runs given")
    return sources


def _plan_on_workers(ray: Any, sources: list[Run | RunSpec], shipped: list[Any], fusion_cfg: FusionConfig,
                     grid: BevGrid) -> _Joined:
    """Open and plan every run on the workers; join in the given order (slots never depend on timing)."""
    plan_remote = ray.remote(num_cpus=1)(_plan_task)
    planned = [_get_plan(ray, ref) for ref in [plan_remote.remote(s, fusion_cfg) for s in shipped]]
    failures = [RunFailure(_label(s), "open", p.error, traceback=p.traceback)
                for s, p in zip(sources, planned) if p.error is not None]
    good = [k for k, p in enumerate(planned) if p.error is None]
    if not good:
        raise InputError("no run could be opened: " + "; ".join(f.describe() for f in failures))
    names = [planned[k].name for k in good]
    plan = join_plans(names, [planned[k].plan for k in good], fusion_cfg, grid)
    check_plan(names, plan, fusion_cfg)
    return _Joined(plan, names, good, failures, all(planned[k].with_truth for k in good))


def _open_store(store_path: str | Path, joined: _Joined, grid: BevGrid, mapper_cfg: MapperConfig, fusion_cfg: FusionConfig,
                store_cfg: StoreConfig, overwrite: bool):
    """Create or resume the store (also removes temporary files of killed writers: no worker is running yet)."""
    from dbff.dataset.store import DatasetStore

    return DatasetStore.open_or_create(
        store_path, plan=joined.plan.samples, run_names=joined.names, grid=grid, mapper_cfg=mapper_cfg,
        fusion_cfg=fusion_cfg, store_cfg=store_cfg, with_truth=joined.with_truth, overwrite=overwrite,
    )


def _run_tasks(ray: Any, blocks: list[list[SamplePlan]], shipped: list[Any], joined: _Joined, store: Any,
               configs: tuple[BevGrid, MapperConfig, FusionConfig], n_workers: int, summary: DistributedSummary,
               progress: bool) -> _Tally:
    """Keep ``n_workers`` generation tasks in flight until every block is done; add their counts
    to ``summary`` and return what they skipped and where they failed."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    gen_remote = ray.remote(num_cpus=1, max_retries=2)(_generate_task)
    tally = _Tally.for_runs(len(joined.names))
    queue = deque(blocks)
    pending: dict[Any, list[SamplePlan]] = {}
    columns = (TextColumn("[bold]generate"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, disable=not progress) as bar:
            task = bar.add_task("generate", total=sum(len(b) for b in blocks))
            while queue or pending:
                while queue and len(pending) < n_workers:
                    block = queue.popleft()
                    ref = gen_remote.remote(shipped[joined.good[block[0].run_index]], block, store.path, *configs)
                    pending[ref] = block
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    block = pending.pop(ref)
                    _collect(ray, ref, block, joined.names, summary, tally)
                    bar.advance(task, len(block))
    except BaseException:
        # Interrupted: stop the workers; their temporary files go at the next start.
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return tally


def _collect(ray: Any, ref: Any, block: list[SamplePlan], names: list[str], summary: DistributedSummary,
             tally: _Tally) -> None:
    """One finished task's counts into ``summary`` and ``tally`` (a lost worker is a failure of its block)."""
    k = block[0].run_index
    try:
        res: _TaskResult = ray.get(ref)
    except ray.exceptions.RayError as exc:  # the worker died (after retries)
        tally.errors.setdefault(k, []).append((block[0].slot, RunFailure(names[k], "worker", _error(exc), block[0].sample_id)))
        return
    summary.written += res.written
    summary.points_mapped += res.points_mapped
    summary.label_cells_observed += res.label_cells_observed
    tally.skipped[k] |= res.frames_skipped
    tally.nonfinite[k].update(res.nonfinite)
    tally.reloads[k] += res.reloads
    if res.error is not None:
        slot = next(p.slot for p in block if p.sample_id == res.sample)
        tally.errors.setdefault(k, []).append(
            (slot, RunFailure(names[k], "generate", res.error, res.sample, traceback=res.traceback)))


def _finish(summary: DistributedSummary, tally: _Tally, joined: _Joined, store: Any, fusion_cfg: FusionConfig,
            t_start: float) -> None:
    """Failures (the earliest of each run, with its missing samples), totals, warnings and rates."""
    missing = ~store.complete_mask()
    failures = list(joined.failures)
    for k in sorted(tally.errors):
        first = min(tally.errors[k], key=lambda e: e[0])[1]  # the earliest failure of the run, by slot
        first.samples_missing = int(sum(missing[p.slot] for p in joined.plan.samples if p.run_index == k))
        failures.append(first)
    summary.failures = failures
    summary.runs_failed = len(failures)
    summary.samples_missing = int(missing.sum())
    summary.frames_skipped = sum(len(s) for s in tally.skipped)
    summary.points_nonfinite = sum(sum(d.values()) for d in tally.nonfinite)
    for k, n in enumerate(tally.reloads):
        if n:
            log.warning("run %s: %d frames were registered more than once; raise fusion.cache_mb (now %g MiB) "
                        "above one sample's label window", joined.names[k], n, fusion_cfg.cache_mb)
    for f in failures:
        log.error("%s", f.describe())
    check_not_empty(joined.names, summary, store)
    summary.finish(time.perf_counter() - t_start)
    log.info("%s: wrote %d pairs in %.1f s on %d workers (%.2f pairs/s, %.2e points/s); %d runs failed",
             store.path, summary.written, summary.elapsed_s, summary.workers, summary.pairs_per_s,
             summary.points_per_s, summary.runs_failed)
