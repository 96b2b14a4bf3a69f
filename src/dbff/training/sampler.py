"""The training sample stream (exact resume at any step, any world size) and the validation split.

See :mod:`dbff.training.loop` for the data order and the split rules."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import ConcatDataset, Sampler

from dbff.dataset.store import DatasetStore
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.inference.checkpoints import (
    LoadedModel,  # noqa: F401
    grid_mismatch,  # noqa: F401
    load_checkpoint,  # noqa: F401
    )

log = logging.getLogger(__name__)


class StreamSampler(Sampler):
    """Endless ``(epoch, index)`` keys for one rank; see the module docstring.

    ``n`` samples, global ``batch_size`` split over ``world_size`` ranks, first step ``start_step``
    (a resumed run's position). The order depends only on ``(seed, epoch)``.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 start_step: int = 0) -> None:
        if n < 1:
            raise InputError("training split is empty: no complete samples to train on")
        if batch_size % world_size:
            raise InputError(f"config train.batch_size={batch_size} does not divide by the world size {world_size}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world_size, self.start_step = rank, world_size, start_step
        self.per_rank = batch_size // world_size
        self._perm_epoch, self._perm = -1, np.arange(0)

    def permutation(self, epoch: int) -> np.ndarray:
        """Sample order of ``epoch``."""
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            self._perm_epoch = epoch
        return self._perm

    def keys(self, step: int) -> list[tuple[int, int]]:
        """This rank's ``(epoch, index)`` keys of ``step``."""
        base = step * self.batch_size + self.rank * self.per_rank
        out = []
        for p in range(base, base + self.per_rank):
            epoch, j = divmod(p, self.n)
            out.append((epoch, int(self.permutation(epoch)[j])))
        return out

    def __iter__(self) -> Iterator[tuple[int, int]]:
        step = self.start_step
        while True:
            yield from self.keys(step)
            step += 1


class EpochConcatDataset(ConcatDataset):
    """:class:`ConcatDataset` of :class:`BevPairDataset` indexed by ``(epoch, index)`` keys: the
    sub-dataset's epoch (its crop offsets) is set from the key before reading, so the window of
    an item does not depend on which process reads it or when."""

    def __getitem__(self, key):
        epoch, i = key
        k = int(np.searchsorted(self.cumulative_sizes, i, side="right"))
        local = i - (self.cumulative_sizes[k - 1] if k else 0)
        ds = self.datasets[k]
        ds.set_epoch(epoch)
        return ds[local]


@dataclass
class Split:
    """Store slots for training and validation, per store (same order as the store list)."""

    train: list[np.ndarray]
    val: list[np.ndarray]


def footprint_cells(xy: np.ndarray, yaw: np.ndarray, grid: BevGrid, cell_m: float = 0.5) -> list[np.ndarray]:
    """The ground each sample's map covers: for poses ``xy`` (N, 2) and ``yaw`` (N,), the sorted
    world cells (``cell_m`` squares, as int64 keys) whose centre lies in the grid's rectangle
    (forward ``[0, length_m]``, lateral ``[-width_m / 2, width_m / 2]``) placed at that pose.
    Computed by mapping each world cell centre near the rectangle into the ego frame."""
    half_diag = math.hypot(grid.length_m, grid.width_m / 2)
    out = []
    for (x0, y0), th in zip(np.asarray(xy, float), np.asarray(yaw, float)):
        ix = np.arange(math.floor((x0 - half_diag) / cell_m), math.ceil((x0 + half_diag) / cell_m) + 1)
        iy = np.arange(math.floor((y0 - half_diag) / cell_m), math.ceil((y0 + half_diag) / cell_m) + 1)
        gx, gy = np.meshgrid(ix, iy, indexing="ij")
        dx, dy = (gx + 0.5) * cell_m - x0, (gy + 0.5) * cell_m - y0
        fwd, lat = math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy
        inside = (fwd >= 0) & (fwd <= grid.length_m) & (np.abs(lat) <= grid.width_m / 2)
        out.append(np.sort(gx[inside].astype(np.int64) * (1 << 32) + gy[inside].astype(np.int64)))
    return out


def footprint_overlap(xy_a: np.ndarray, yaw_a: np.ndarray, xy_b: np.ndarray, yaw_b: np.ndarray, grid: BevGrid,
                      cell_m: float = 0.5) -> np.ndarray:
    """(Na,): for each sample of ``a``, the largest fraction of its footprint (see
    :func:`footprint_cells`) that one sample of ``b`` also covers; 0 where ``b`` is empty."""
    ca, cb = footprint_cells(xy_a, yaw_a, grid, cell_m), footprint_cells(xy_b, yaw_b, grid, cell_m)
    reach = 2 * math.hypot(grid.length_m, grid.width_m / 2)
    xy_a, xy_b = np.asarray(xy_a, float).reshape(-1, 2), np.asarray(xy_b, float).reshape(-1, 2)
    out = np.zeros(len(ca))
    for i, a in enumerate(ca):
        if not a.size:
            continue
        near = np.flatnonzero(np.hypot(*(xy_b - xy_a[i]).T) <= reach)
        for j in near:
            out[i] = max(out[i], np.intersect1d(a, cb[j], assume_unique=True).size / a.size)
    return out


def split_stores(stores: Sequence[Path], val_fraction: float, val_runs: Sequence[str] | None,
                 val_max_overlap: float = 1.0) -> Split:
    """Training / validation slots of every store (see the module docstring)."""
    train, val = [], []
    found: set[str] = set()
    dropped = 0
    for path in stores:
        store = DatasetStore.open(path)
        store.warn_if_unfinished("training")
        slots = store.complete_indices()
        run_index = np.asarray(store.array("meta/run_index")[:])[slots]
        frame_index = np.asarray(store.array("meta/frame_index")[:])[slots]
        is_val = np.zeros(slots.shape, dtype=bool)
        near_val = np.zeros(slots.shape, dtype=bool)
        poses = yaws = None
        for r, run in enumerate(store.run_names):
            in_run = np.flatnonzero(run_index == r)
            if val_runs is not None:
                if run in val_runs:
                    is_val[in_run] = True
                    found.add(run)
            elif val_fraction > 0 and in_run.size >= 2:
                order = in_run[np.argsort(frame_index[in_run], kind="stable")]
                k = min(in_run.size - 1, math.ceil(val_fraction * in_run.size))
                is_val[order[in_run.size - k:]] = True
                if val_max_overlap < 1.0:
                    if poses is None:
                        poses = np.asarray(store.array("meta/pose")[:])[slots, :2]
                        yaws = np.asarray(store.array("meta/yaw")[:])[slots]
                    t, v = order[: in_run.size - k], order[in_run.size - k:]
                    near_val[t] = footprint_overlap(poses[t], yaws[t], poses[v], yaws[v], store.grid) > val_max_overlap
        if near_val.any() and not (~is_val & ~near_val).any():
            raise InputError(
                f"{store.path}: every training sample shares more than {val_max_overlap:.0%} of its ground with a "
                f"validation sample (the runs are too short for train.val_fraction={val_fraction}); use longer runs, "
                "train.val_runs (whole runs held out), train.val_fraction=0 or train.val_max_overlap=1 (no gap)")
        dropped += int(near_val.sum())
        train.append(slots[~is_val & ~near_val])
        val.append(slots[is_val])
    if dropped:
        log.info("validation gap: %d training sample(s) dropped, each sharing more than %.0f %% of its ground with a "
                 "validation sample (train.val_max_overlap)", dropped, 100 * val_max_overlap)
    if val_runs is not None:
        missing = sorted(set(val_runs) - found)
        if missing:
            raise InputError(f"config train.val_runs: run(s) {missing} are in none of the stores {[str(p) for p in stores]}")
    return Split(train, val)
