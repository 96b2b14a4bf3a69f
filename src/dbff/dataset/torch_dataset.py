"""Reading a dataset store for training: :class:`BevPairDataset` (full maps, strips or crops).

Maps are ``(rows, cols)`` = ``(lateral, forward)`` (see :mod:`dbff.grid`). A *strip* keeps the full
forward extent (all 30 m, every column) and a band of ``width_rows`` lateral rows; a *crop* is an
``h x w`` window. Window offsets are random but reproducible: they depend only on
``(seed, epoch, index)``, so an epoch replays exactly after a resume, whatever the worker count.

Only complete samples are read. The zarr store is opened lazily, once per process (keyed by the
process id): a store opened before a DataLoader forks its workers must not be reused in them.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from dbff.dataset.location import store_path as store_path_of
from dbff.dataset.store import DatasetStore
from dbff.errors import InputError
from dbff.layers import BevLayers, TruthLayers

Crop = None | tuple[str, int] | tuple[str, int, int]
"""``None`` (full map), ``("strip", width_rows)`` or ``("crop", h, w)``."""


@dataclass
class PairMeta:
    """Where a sample comes from and which window was read (tensors, batched by collation)."""

    slot: torch.Tensor
    """Sample index in the store."""
    run_index: torch.Tensor
    frame_index: torch.Tensor
    time_s: torch.Tensor
    pose: torch.Tensor
    """``(7,)`` x y z qx qy qz qw, estimated."""
    yaw: torch.Tensor
    speed: torch.Tensor
    row0: torch.Tensor
    """First row (lateral) of the window in the full map."""
    col0: torch.Tensor
    """First column (forward) of the window."""


@dataclass
class BevPair:
    """One training item: input and label maps (same window), truth if asked for, metadata."""

    input: BevLayers
    label: BevLayers
    meta: PairMeta
    truth: TruthLayers | None = None


def spread_evenly(items: Sequence, k: int | None) -> list:
    """At most ``k`` of ``items``, evenly spread, first and last included (all when ``k`` is None)."""
    if k is None or len(items) <= k:
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, k)).astype(int))
    return [items[i] for i in idx]


def collate_pairs(items: Sequence[BevPair]) -> BevPair:
    """Stack :class:`BevPair` items into one batched :class:`BevPair` (for ``DataLoader``)."""

    def stack(objs: list):
        first = objs[0]
        if first is None:
            return None
        if dataclasses.is_dataclass(first):
            return type(first)(**{f.name: stack([getattr(o, f.name) for o in objs]) for f in dataclasses.fields(first)})
        return torch.stack(objs)

    return stack(list(items))


class BevPairDataset(Dataset):
    """(input, label) pairs from a store written by :func:`dbff.fusion.generate.generate`.

    ``crop``: None, ``("strip", width_rows)`` or ``("crop", h, w)``; ``indices``: store slots to
    use (e.g. a split; default all); ``runs``: keep only samples of these run names;
    ``with_truth``: also return truth layers (the store must have them); ``seed``: window offsets.
    """

    def __init__(
        self,
        store_path: str | Path,
        crop: Crop = None,
        indices: Sequence[int] | None = None,
        runs: Sequence[str] | None = None,
        with_truth: bool = False,
        seed: int = 0,
    ) -> None:
        self.store_path = store_path_of(store_path)  # a local Path or an fsspec URL
        store = DatasetStore.open(self.store_path)
        H, W = store.grid.shape
        self.full_shape = (H, W)
        self.window = _window_shape(crop, H, W)
        self.crop = crop
        if with_truth and not store.with_truth:
            raise InputError(f"{self.store_path}: with_truth=True but the store has no truth layers")
        self.with_truth = with_truth
        self.seed = int(seed)
        self.epoch = 0
        slots = store.complete_indices()
        if indices is not None:
            wanted = np.asarray(list(indices), dtype=np.int64)
            bad = wanted[(wanted < 0) | (wanted >= store.n)]
            if bad.size:
                raise InputError(f"{self.store_path}: indices {bad[:5].tolist()} out of range [0, {store.n})")
            slots = wanted[np.isin(wanted, slots)]
        if runs is not None:
            unknown = sorted(set(runs) - set(store.run_names))
            if unknown:
                raise InputError(f"{self.store_path}: unknown run(s) {unknown}; store has {store.run_names}")
            keep = [store.run_names.index(r) for r in runs]
            run_index = np.asarray(store.group["meta/run_index"][:])
            slots = slots[np.isin(run_index[slots], keep)]
        store.check_chunks(slots)  # a damaged sample is named now, not read as zeros later
        self.slots = slots
        # The metadata of every used sample, read once (seven tiny arrays: reading them per item cost
        # more than a strip's map layers).
        self._meta = {k: np.asarray(v)[slots] for k, v in store.read_meta().items()}
        self._store: DatasetStore | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return int(self.slots.shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Draw new window offsets for ``epoch``. Call it before iterating a DataLoader: workers
        get a copy of the dataset when an epoch's iteration starts (with
        ``persistent_workers=True`` they keep the copy of the first epoch, so the offsets would not
        change)."""
        self.epoch = int(epoch)

    def _open(self) -> DatasetStore:
        if self._store is None or self._pid != os.getpid():
            self._store = DatasetStore.open(self.store_path)
            self._pid = os.getpid()
        return self._store

    def window_of(self, i: int) -> tuple[int, int]:
        """``(row0, col0)`` of item ``i``'s window; deterministic in ``(seed, epoch, i)``."""
        H, W = self.full_shape
        h, w = self.window
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        row0 = int(rng.integers(0, H - h + 1))
        col0 = int(rng.integers(0, W - w + 1))
        return row0, col0

    def __getitem__(self, i: int) -> BevPair:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range [0, {len(self)})")
        store = self._open()
        slot = int(self.slots[i])
        row0, col0 = self.window_of(i)
        h, w = self.window
        rows, cols = slice(row0, row0 + h), slice(col0, col0 + w)
        got = store.read_sections(("input", "label", "truth") if self.with_truth else ("input", "label"), slot, rows, cols)
        inp = BevLayers.from_arrays(got["input"])
        lab = BevLayers.from_arrays(got["label"])
        truth = TruthLayers.from_arrays(got["truth"]) if self.with_truth else None
        m = {k: v[i] for k, v in self._meta.items()}
        meta = PairMeta(
            slot=torch.tensor(slot),
            run_index=torch.tensor(int(m["run_index"])),
            frame_index=torch.tensor(int(m["frame_index"])),
            time_s=torch.tensor(float(m["time"]), dtype=torch.float64),
            pose=torch.from_numpy(np.asarray(m["pose"], dtype=np.float64)),
            yaw=torch.tensor(float(m["yaw"]), dtype=torch.float64),
            speed=torch.tensor(float(m["speed"]), dtype=torch.float32),
            row0=torch.tensor(row0),
            col0=torch.tensor(col0),
        )
        return BevPair(inp, lab, meta, truth)

    def __getstate__(self) -> dict:
        # Never ship an open store to another process (spawned workers pickle the dataset).
        state = dict(self.__dict__)
        state["_store"] = None
        state["_pid"] = None
        return state


def _window_shape(crop: Crop, H: int, W: int) -> tuple[int, int]:
    if crop is None:
        return H, W
    if not isinstance(crop, (tuple, list)) or not crop:
        raise InputError(f"crop: expected None, ('strip', width_rows) or ('crop', h, w), got {crop!r}")
    kind = crop[0]
    if kind == "strip" and len(crop) == 2:
        h, w = int(crop[1]), W
    elif kind == "crop" and len(crop) == 3:
        h, w = int(crop[1]), int(crop[2])
    else:
        raise InputError(f"crop: expected None, ('strip', width_rows) or ('crop', h, w), got {crop!r}")
    if not (0 < h <= H and 0 < w <= W):
        raise InputError(f"crop {tuple(crop)!r}: window {h} x {w} does not fit the {H} x {W} map")
    return h, w


