"""Serial generation: plan the runs, preallocate the store, build and write the missing pairs (resumable).

:func:`dbff.fusion.distributed.generate_distributed` does the same on Ray workers; both write
byte-identical stores."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dbff.errors import InputError
from dbff.fusion.pairs import PairBuilder, sample_record
from dbff.fusion.plan import Plan, SamplePlan, check_plan, plan_runs
from dbff.grid import BevGrid
from dbff.sections import FusionConfig
from dbff.sources.base import Run

if TYPE_CHECKING:  # mapping imports torch; keep it out of module import for the CLI's --help
    from dbff.dataset.store import DatasetStore, StoreConfig
    from dbff.fusion.mapping import LocalMapper, MapperConfig

log = logging.getLogger(__name__)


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
    verify: bool = False,
) -> GenerateSummary:
    """Write the (input, label) pairs of one or several runs to a zarr store; resumable.

    ``store_path``: a local folder or an fsspec URL (``s3://...``; see :mod:`dbff.dataset.store`). For
    many runs in parallel, see :func:`dbff.fusion.distributed.generate_distributed`.
    Samples already marked complete in an existing store with the same plan and configs are
    skipped; any other sample is rewritten in full before its complete flag is set. A store with a
    different grid, configs or plan is refused unless ``overwrite``. The effective config is
    written to ``<store>/config.yaml``. ``verify``: first read every complete sample back (their
    chunks' checksums included) and generate again those that fail.
    """
    from dbff.dataset.store import DatasetStore, StoreConfig
    from dbff.fusion.mapping import LocalMapper

    t_start = time.perf_counter()
    runs, names, planned = _plan(run, grid, fusion_cfg)
    store = DatasetStore.open_or_create(
        store_path, plan=planned.samples, run_names=names, grid=grid, mapper_cfg=mapper_cfg, fusion_cfg=fusion_cfg,
        store_cfg=store_cfg or StoreConfig(), with_truth=all(r.truth is not None and r.true_poses is not None for r in runs),
        overwrite=overwrite,
    )
    if verify:
        store.verify(progress=progress)
    done = store.complete_mask()
    summary = GenerateSummary(planned=len(planned.samples), skipped_existing=int(done.sum()),
                              skipped_no_past=planned.skipped_no_past, skipped_no_future=planned.skipped_no_future)
    todo = [p for p in planned.samples if not done[p.slot]]
    log.info(
        "%s: %d samples planned (%d already complete%s; skipped %d poses without %.1f s of past and "
        "%d without %.0f m of future path)", store_path, summary.planned, summary.skipped_existing,
        ", read back whole" if verify else ", not read back: --verify reads them" if summary.skipped_existing else "",
        planned.skipped_no_past, fusion_cfg.past_s, planned.skipped_no_future, fusion_cfg.future_m,
    )
    _write_pairs(todo, runs, store, LocalMapper(grid, mapper_cfg, device=device), fusion_cfg, summary, progress)
    check_not_empty(names, summary, store)
    summary.finish(time.perf_counter() - t_start)
    log.info(
        "%s: wrote %d pairs in %.1f s (%.2f pairs/s, %.2e points/s); %d frames skipped (no pose)",
        store_path, summary.written, summary.elapsed_s, summary.pairs_per_s, summary.points_per_s,
        summary.frames_skipped,
    )
    return summary


def _plan(run: Run | Sequence[Run], grid: BevGrid, fusion_cfg: FusionConfig) -> tuple[list[Run], list[str], Plan]:
    """The runs as a list, their names and their checked plan (what :func:`generate` and
    :func:`estimate` both start from)."""
    runs = [run] if isinstance(run, Run) else list(run)
    if not runs:
        raise InputError("generate: no runs given")
    names = [r.name for r in runs]
    planned = plan_runs(runs, fusion_cfg, grid)
    check_plan(names, planned, fusion_cfg)
    return runs, names, planned


def check_not_empty(names: Sequence[str], summary: GenerateSummary, store: DatasetStore | None = None) -> None:
    """Refuse a generation whose every written sample is empty (no point landed in any map). The
    samples are left incomplete in ``store``, so nothing trains on them and a rerun refuses again."""
    if summary.written and not summary.label_cells_observed and not summary.skipped_existing:
        if store is not None:
            store.array("complete")[:] = False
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


@dataclass
class GenerateEstimate:
    """What a generation would cost, from pairs built here and now (:func:`estimate`)."""

    planned: int
    """Pairs the runs plan (the store's sample axis)."""
    to_write: int
    """Of those, the ones an existing store at the path does not hold yet (all of them otherwise)."""
    probe_pairs: int
    """Pairs built and written (into a temporary store) to measure the two rates below."""
    s_per_pair: float
    """Seconds per pair in one process on this machine (build + write; the median of the probes
    after the first, which also registers the frames later pairs share)."""
    bytes_per_pair: float
    """Compressed bytes per pair on disk (every array of the store, truth layers included when the
    runs have truth)."""
    with_truth: bool
    store_format: int

    @property
    def seconds(self) -> float:
        """Estimated wall time of the missing pairs in one process."""
        return self.s_per_pair * self.to_write

    @property
    def bytes(self) -> float:
        """Estimated size of the whole store."""
        return self.bytes_per_pair * self.planned

    def to_dict(self) -> dict[str, float | int | bool]:
        return {**dataclasses.asdict(self), "seconds": self.seconds, "bytes": self.bytes}


def estimate(
    run: Run | Sequence[Run],
    store_path: str | Path | None,
    grid: BevGrid,
    mapper_cfg: MapperConfig,
    fusion_cfg: FusionConfig,
    store_cfg: StoreConfig | None = None,
    *,
    probe_pairs: int = 3,
    device: str = "cpu",
) -> GenerateEstimate:
    """Plan the runs and build ``probe_pairs`` consecutive pairs from the middle of the longest
    run into a temporary store with ``store_cfg``: pairs planned, seconds and bytes per pair, so a
    user knows beforehand what :func:`generate` will take here. Nothing is written at
    ``store_path`` (an existing store there only says which pairs are still missing)."""
    import statistics

    from dbff.dataset.layout import is_unfinished, plan_fingerprint
    from dbff.dataset.location import where_of
    from dbff.dataset.store import DatasetStore, StoreConfig

    store_cfg = store_cfg or StoreConfig()
    runs, _, planned = _plan(run, grid, fusion_cfg)
    samples = planned.samples
    to_write = len(samples)
    if store_path is not None and where_of(store_path).exists() and not is_unfinished(store_path):
        try:
            existing = DatasetStore.open(store_path)
        except InputError:
            existing = None
        if existing is not None and existing.attrs.get("plan_sha256") == plan_fingerprint(samples):
            to_write = int(len(samples) - existing.complete_mask().sum())
    by_run = [[s for s in samples if s.run_index == i] for i in range(len(runs))]
    longest = max(range(len(runs)), key=lambda i: len(by_run[i]))
    mid = by_run[longest]
    k = max(1, min(probe_pairs, len(mid)))
    probes = mid[max(0, len(mid) // 2 - k // 2):][:k]
    with_truth = all(r.truth is not None and r.true_poses is not None for r in runs)
    times, size = _probe(runs, longest, probes, grid, mapper_cfg, fusion_cfg, store_cfg, with_truth, device)
    steady = times[1:] or times
    return GenerateEstimate(planned=len(samples), to_write=to_write, probe_pairs=len(probes),
                            s_per_pair=float(statistics.median(steady)), bytes_per_pair=size / len(probes),
                            with_truth=with_truth, store_format=store_cfg.format)


def _probe(runs: list[Run], r: int, probes: list[SamplePlan], grid: BevGrid, mapper_cfg: MapperConfig,
           fusion_cfg: FusionConfig, store_cfg: StoreConfig, with_truth: bool, device: str) -> tuple[list[float], int]:
    """Build and write ``probes`` (samples of run ``r``) into a temporary store: each pair's
    seconds and the store's chunk bytes."""
    import tempfile

    from dbff.dataset.store import DatasetStore
    from dbff.fusion.mapping import LocalMapper

    with tempfile.TemporaryDirectory(prefix="dbff_estimate_") as tmp:
        path = Path(tmp) / "probe.zarr"
        renumbered = [dataclasses.replace(p, slot=i) for i, p in enumerate(probes)]
        store = DatasetStore.create(path, plan=renumbered, run_names=[x.name for x in runs], grid=grid,
                                    mapper_cfg=mapper_cfg, fusion_cfg=fusion_cfg, store_cfg=store_cfg, with_truth=with_truth)
        builder = PairBuilder(runs[r], LocalMapper(grid, mapper_cfg, device=device), fusion_cfg)
        times = []
        for p in renumbered:
            t0 = time.perf_counter()
            store.write_sample(sample_record(p, builder.build(p), runs[r]))
            times.append(time.perf_counter() - t0)
        return times, sum(f.stat().st_size for f in path.rglob("c.*") if f.is_file())
