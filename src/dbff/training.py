"""Training with Lightning: generator + GAN loss, manual optimisation (G then D), exact resume.

``train(cfg, stores, out_dir)`` trains one model of :mod:`dbff.models` on one or more dataset
stores and writes into ``out_dir``: ``config.yaml`` (the effective config), ``last.ckpt`` and
``step-NNNNNN.ckpt`` every ``ckpt_every_steps``, TensorBoard logs under ``tb/``.
:func:`dbff.checkpoints.load_checkpoint` gives the generator back in eval mode, without
Lightning. The same call runs on the CPU, one GPU or DDP over several (``devices``,
``num_nodes``); ``batch_size`` is the global batch, each device gets ``batch_size / world_size``.

Data order, and why a resumed run is exact
    A *step* is one generator update (and one discriminator update once the loss's adversarial
    terms are active). The training samples form one endless stream: stream position ``p`` is
    sample ``perm_e[p % n]`` of epoch ``e = p // n``, where ``perm_e`` is a permutation seeded by
    ``(seed, e)`` only. Step ``s`` trains on positions ``[s * B, (s + 1) * B)`` (``B`` the global
    batch), and rank ``r`` of ``W`` takes the ``r``-th slice of ``B / W`` of them, so the global
    batch of a step is the same on any number of devices. The sampler yields ``(epoch, index)``
    keys and the dataset sets that epoch before reading (:meth:`BevPairDataset.set_epoch`: crop
    offsets are deterministic in ``(seed, epoch, index)``), so an epoch boundary inside a batch and
    any number of DataLoader workers are fine. A checkpoint stores the step count; the resumed
    sampler starts at that step's position (mid-epoch). It also stores the torch / CUDA / numpy /
    Python RNG states, restored when training restarts; the DataLoaders draw their worker seeds
    from their own generators, so iterating them consumes no global randomness. Optimiser and
    discriminator states (spectral-norm vectors included) are part of the checkpoint. With
    ``deterministic`` on the CPU, a resumed run ends with bit-identical weights
    (``tests/test_training.py``).

Validation split
    ``val_runs`` names whole runs held out for validation (across all stores); otherwise
    ``val_fraction`` of every run's samples, the *last* ones in time, so validation pairs form a
    contiguous block rather than random neighbours of training pairs (neighbouring pairs share
    most of their points). Even so, the last training maps before that block cover much of the
    same ground as the first validation maps (92-97 % of the footprint for adjacent samples), so
    training samples whose ground footprint (the grid's rectangle placed at the sample's pose)
    shares more than ``val_max_overlap`` of itself with any validation sample of the same run are
    dropped from training (:func:`footprint_overlap`). Whole validation runs are not checked: runs
    of different logs have unrelated frames. Validation reads the same window shape as training, at the offsets of
    epoch 0 (fixed), and reports the masked L1 (:func:`masked_l1`) of RGB, height and both.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from torch.utils.data import ConcatDataset, DataLoader, Sampler

import dbff

# Checkpoint loading lives in dbff.checkpoints (no Lightning); re-exported here, its old home.
from dbff.checkpoints import (
    CKPT_KEY,
    LoadedModel,  # noqa: F401
    grid_mismatch,  # noqa: F401
    load_checkpoint,  # noqa: F401
    read_checkpoint,
)
from dbff.config import atomic_temp, to_dict, write_config
from dbff.data import BevPairDataset, collate_pairs
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.losses import GanLoss
from dbff.models import BevModel, create_model, proximal_px_for
from dbff.settings import TrainConfig  # noqa: F401  (the training config section)
from dbff.store import DatasetStore
from dbff.tensors import ModelBatch, image_units, model_batch

log = logging.getLogger(__name__)

LAST_CKPT = "last.ckpt"


# ------------------------------------------------------------------------------------- metrics


def masked_l1(pred: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum |pred - y| * mask, sum mask)`` over all cells and channels (float64 scalars), so
    batches and devices combine into one exact mean; see :mod:`dbff.tensors` for the units."""
    err = ((pred.float() - y.float()).abs() * mask).sum(dtype=torch.float64)
    return err, mask.sum(dtype=torch.float64)


# ---------------------------------------------------------------------------------------- data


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


class DbffDataModule(L.LightningDataModule):
    """Training stream and fixed validation set over one or more stores (see the module docstring)."""

    def __init__(self, stores: Sequence[Path], cfg: TrainConfig, start_step: int = 0) -> None:
        super().__init__()
        self.stores = [Path(p) for p in stores]
        self.cfg = cfg
        self.start_step = start_step
        self.split = split_stores(self.stores, cfg.val_fraction, cfg.val_runs, cfg.val_max_overlap)
        self.train_set = self._dataset(self.split.train)
        self.val_set = self._dataset(self.split.val) if sum(len(v) for v in self.split.val) else None

    def _dataset(self, slots: list[np.ndarray]) -> EpochConcatDataset:
        parts = []
        for k, (path, idx) in enumerate(zip(self.stores, slots)):
            if len(idx):
                seed = int(np.random.SeedSequence([self.cfg.seed, k]).generate_state(1)[0])
                parts.append(BevPairDataset(path, crop=self.cfg.crop, indices=idx, seed=seed))
        if not parts:
            raise InputError(f"{', '.join(map(str, self.stores))}: no complete samples for training")
        return EpochConcatDataset(parts)

    def _world(self) -> tuple[int, int]:
        if self.trainer is None:
            return 0, 1
        return self.trainer.global_rank, self.trainer.world_size

    def _loader(self, dataset, sampler, batch: int) -> DataLoader:
        w = self.cfg.num_workers
        return DataLoader(
            dataset, batch_size=batch, sampler=sampler, num_workers=w, collate_fn=collate_batch,
            persistent_workers=w > 0,
            # Worker seeds come from this generator, not the global RNG (whose state a resume restores).
            generator=torch.Generator().manual_seed(self.cfg.seed),
        )

    def train_dataloader(self) -> DataLoader:
        rank, world = self._world()
        sampler = StreamSampler(len(self.train_set), self.cfg.batch_size, self.cfg.seed, rank, world, self.start_step)
        return self._loader(self.train_set, sampler, sampler.per_rank)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            return []
        rank, world = self._world()
        keys = [(0, i) for i in range(rank, len(self.val_set), world)]
        return self._loader(self.val_set, keys, max(1, self.cfg.batch_size // world))


def collate_batch(items) -> ModelBatch:
    """``BevPair`` items -> :class:`ModelBatch` (model units, see :mod:`dbff.tensors`)."""
    pair = collate_pairs(items)
    return model_batch(pair.input, pair.label)


# -------------------------------------------------------------------------------------- module


def build_model(cfg: TrainConfig, grid: BevGrid) -> BevModel:
    """``create_model(cfg.model, **cfg.model_kwargs)``; a model with a proximal split
    (``proximal_px`` in its config) gets the grid's proximal columns (snapped to the stride)
    unless the config sets it, and must train on strips or full maps (the split is at fixed
    columns from the ego vehicle)."""
    model = create_model(cfg.model, **cfg.model_kwargs)
    if "proximal_px" in model.config:
        if cfg.crop is not None and cfg.crop[0] != "strip":
            raise InputError(f"config train.crop={list(cfg.crop)}: {cfg.model} needs the full forward extent; "
                             f"use [strip, rows] or null")
        want = proximal_px_for(grid.proximal_cols)
        if "proximal_px" not in cfg.model_kwargs and model.config["proximal_px"] != want:
            model = create_model(cfg.model, **{**cfg.model_kwargs, "proximal_px": want})
    return model


class DbffModule(L.LightningModule):
    """Generator + :class:`GanLoss`; each step updates G, then D once the adversarial terms are on.

    ``step`` counts completed steps (across resumes); the loss's warm-up is scheduled on it.
    """

    def __init__(self, cfg: TrainConfig, grid: BevGrid, stores: Sequence[str | Path] = ()) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.cfg = cfg
        self.grid = grid
        self.model: BevModel = build_model(cfg, grid)
        self.loss = GanLoss(cfg.loss)
        self.step = 0
        self._rng_to_restore: dict[str, Any] | None = None
        self.save_hyperparameters({
            "model": self.model.name,
            "model_config": to_dict(self.model.config),
            "parameter_count": self.model.parameter_count(),
            "train": cfg.sections(),
            "grid": to_dict(grid),
            "loss": self.loss.describe(),
            "dbff_version": dbff.__version__,
            "data": [str(Path(p).resolve()) for p in stores],
        })
        self._val_sums: dict[str, list[torch.Tensor]] = {}
        self._t_last, self._step_last = time.perf_counter(), self.step

    def configure_optimizers(self):
        opt_g = torch.optim.Adam(self.model.parameters(), lr=self.cfg.lr_g, betas=self.cfg.betas)
        opt_d = torch.optim.Adam(self.loss.discriminator.parameters(), lr=self.cfg.lr_d, betas=self.cfg.betas)
        return [opt_g, opt_d]

    def training_step(self, batch: ModelBatch, batch_idx: int) -> None:
        opt_g, opt_d = self.optimizers()
        step = self.step
        pred = self.model(batch.x)
        g_loss, logs = self.loss.generator_loss(pred, batch, step)
        opt_g.zero_grad(set_to_none=True)
        self.manual_backward(g_loss)
        opt_g.step()
        if self.loss.adversarial_active(step):
            d_loss, d_logs = self.loss.discriminator_loss(pred.detach(), batch, step)
            if d_loss is not None:
                # G's backward also left gradients on D's parameters; D's step must not see them.
                opt_d.zero_grad(set_to_none=True)
                self.manual_backward(d_loss)
                opt_d.step()
            logs = {**logs, **d_logs}
        self.step = step + 1
        if self.step % self.cfg.log_every_steps == 0 or self.step == self.cfg.max_steps:
            logs = {f"train/{k}": v for k, v in logs.items()}
            self._scalars(logs)
            self._console_line(logs, batch.x.shape[0])
        if self.step >= self.cfg.max_steps:
            self.trainer.should_stop = True

    def _scalars(self, values: dict[str, float]) -> None:
        """Rank 0's values to TensorBoard at x = ``step`` (Lightning's own step counts both
        optimisers' steps, and its logging cadence is not ours)."""
        writer = getattr(self.logger, "experiment", None)
        if self.trainer.is_global_zero and writer is not None and hasattr(writer, "add_scalar"):
            for k, v in values.items():
                writer.add_scalar(k, v, self.step)

    def _console_line(self, logs: dict[str, float], per_device_batch: int) -> None:
        now = time.perf_counter()
        n = self.step - self._step_last
        rate = n * per_device_batch * self.trainer.world_size / max(now - self._t_last, 1e-9)
        self._t_last, self._step_last = now, self.step
        if self.trainer.is_global_zero:
            shown = [k for k in ("g/loss", "g/rec", "g/adv", "g/perp", "d/loss") if f"train/{k}" in logs]
            parts = "  ".join(f"{k} {logs[f'train/{k}']:.4g}" for k in shown)
            log.info("step %d/%d  %s  %.2f samples/s", self.step, self.cfg.max_steps, parts, rate)

    # ---------------------------------------------------------------------------- validation

    def on_validation_epoch_start(self) -> None:
        # Every rank starts with all sums (even a rank with no validation batch joins the reduce).
        zero = torch.zeros((), dtype=torch.float64, device=self.device)
        self._val_sums = {name: [zero, zero] for name in ("rgb", "height", "all")}

    def validation_step(self, batch: ModelBatch, batch_idx: int) -> None:
        pred = self.model(batch.x)
        for name, ch in (("rgb", slice(0, 3)), ("height", slice(3, 4)), ("all", slice(0, 4))):
            err, cnt = masked_l1(pred[:, ch], batch.y[:, ch], batch.mask[:, ch])
            acc = self._val_sums[name]
            self._val_sums[name] = [acc[0] + err, acc[1] + cnt]
        if batch_idx == 0 and self.trainer.is_global_zero:
            self._log_images(batch, pred)

    def on_validation_epoch_end(self) -> None:
        means = {}
        for name, (err, cnt) in self._val_sums.items():
            # Sum over devices first, so the mean weighs every observed cell equally.
            both = self.trainer.strategy.reduce(torch.stack([err, cnt]), reduce_op="sum")
            means[name] = float(both[0] / both[1].clamp_min(1.0))
        self._scalars({f"val/l1_{k}": v for k, v in means.items()})
        if self.trainer.is_global_zero:
            log.info("step %d  validation masked L1  %s", self.step, "  ".join(f"{k} {v:.4f}" for k, v in means.items()))

    def _log_images(self, batch: ModelBatch, pred: torch.Tensor) -> None:
        """Input / prediction / label of the first validation sample, RGB and height (TensorBoard)."""
        writer = getattr(self.logger, "experiment", None)
        if writer is None or not hasattr(writer, "add_image"):
            return
        rows = []
        for y in (batch.x[:1, :4].float(), pred[:1].float(), batch.y[:1].float()):
            rgb, h = image_units(y)
            rows.append(torch.cat([rgb[0], h[0].expand(3, -1, -1)], dim=1))
        writer.add_image("val/input_prediction_label", torch.cat(rows, dim=2).clamp(0, 1).cpu(), self.step)

    # ------------------------------------------------------------------------- checkpointing

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[CKPT_KEY] = {"step": self.step, "rng": _rng_state()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get(CKPT_KEY)
        if state is None:
            raise InputError("checkpoint: not a dbff checkpoint (no 'dbff' entry)")
        self.step = int(state["step"])
        self._rng_to_restore = state["rng"]

    def on_train_start(self) -> None:
        # After Lightning's own set-up (which may draw random numbers), so the stream of random
        # numbers continues exactly where the checkpoint left it.
        if self._rng_to_restore is not None:
            _set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None
        self._t_last, self._step_last = time.perf_counter(), self.step


def _rng_state() -> dict[str, Any]:
    """Global RNG states as tensors and plain lists (safe for ``torch.load(weights_only=True)``)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, py_state, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached": float(cached)},
        "python": {"version": version, "state": list(py_state), "gauss_next": gauss_next},
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


class StepCheckpoint(Callback):
    """``step-NNNNNN.ckpt`` every ``every`` steps and at the end, ``last.ckpt`` a copy of the newest."""

    def __init__(self, out_dir: Path, every: int, max_steps: int) -> None:
        self.out_dir, self.every, self.max_steps = Path(out_dir), every, max_steps

    def on_train_batch_end(self, trainer, pl_module: DbffModule, outputs, batch, batch_idx) -> None:
        step = pl_module.step
        if step % self.every == 0 or step >= self.max_steps:
            self.save(trainer, step)

    def save(self, trainer: L.Trainer, step: int) -> Path:
        path = self.out_dir / f"step-{step:06d}.ckpt"
        # Written under a temporary name and renamed, so a kill or a full disk mid-write never
        # leaves a truncated step-*.ckpt or last.ckpt that looks complete. Every rank must call
        # save_checkpoint (it synchronises); rank 0 writes.
        tmp = self.out_dir / f".{path.name}.partial"
        try:
            trainer.save_checkpoint(tmp, weights_only=False)
            if trainer.is_global_zero:
                os.replace(tmp, path)
                fd, tmp_last = atomic_temp(self.out_dir / LAST_CKPT)
                os.close(fd)
                try:
                    shutil.copyfile(path, tmp_last)
                    os.replace(tmp_last, self.out_dir / LAST_CKPT)
                finally:
                    Path(tmp_last).unlink(missing_ok=True)
        finally:
            if trainer.is_global_zero:
                tmp.unlink(missing_ok=True)
        trainer.strategy.barrier("dbff_ckpt")
        return path


# ------------------------------------------------------------------------------------ train


def _quiet_lightning() -> None:
    """Route Lightning's own log lines through dbff's handlers (once, not twice) and keep its
    start-up chatter (accelerator summary, tips) for ``--verbose``."""
    import warnings

    for name in ("lightning.pytorch", "lightning.fabric"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
        lg.setLevel(logging.INFO if log.isEnabledFor(logging.DEBUG) else logging.WARNING)
    # Lightning 2.6's own use of a torch pytree API that torch deprecates; nothing for users to do.
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")


def train(
    cfg: TrainConfig,
    stores: Sequence[str | Path],
    out_dir: str | Path,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    resume: bool = False,
    callbacks: Sequence[Callback] = (),
) -> Path:
    """Train ``cfg.model`` on ``stores``; returns the path of ``out_dir/last.ckpt``.

    ``resume``: continue from ``out_dir/last.ckpt`` when it exists (else start afresh); without it
    an existing ``last.ckpt`` is an error rather than being overwritten. ``devices`` per node,
    ``accelerator``: ``cpu``, ``gpu``, ``auto``. DDP (gloo on CPUs, NCCL on GPUs) whenever the
    world (``devices * num_nodes``) has more than one process. ``callbacks``: extra Lightning
    callbacks (they see the :class:`DbffModule`).
    """
    from dbff.hardware import accelerator_device, resolve_precision

    _quiet_lightning()
    stores = [Path(p) for p in stores]
    if not stores:
        raise InputError("train: no dataset store given (--data)")
    if devices < 1 or num_nodes < 1:
        raise InputError(f"train: --devices and --num-nodes must be >= 1, got {devices} and {num_nodes}")
    if num_nodes > 1:
        _check_multinode(num_nodes)
    precision = resolve_precision(cfg.precision, accelerator_device(accelerator))
    cfg = dataclasses.replace(cfg, precision=precision.value)
    log.info("precision: %s", precision.describe())
    grid = _common_grid(stores)
    out_dir = Path(out_dir)
    last = out_dir / LAST_CKPT
    start_step = _resume_step(last, resume, cfg, grid, stores)
    if start_step >= cfg.max_steps:
        log.info("%s is at step %d >= train.max_steps=%d: nothing to do", last, start_step, cfg.max_steps)
        return last

    L.seed_everything(cfg.seed, workers=False, verbose=False)
    module = DbffModule(cfg, grid, stores)
    data = DbffDataModule(stores, cfg, start_step=start_step)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = _trainer(cfg, out_dir, data, devices, num_nodes, accelerator, callbacks)
    if trainer.is_global_zero:
        write_config(cfg.sections(), out_dir / "config.yaml", extra={
            "dbff_version": dbff.__version__, "precision": precision.describe(),
            "data": [str(p) for p in stores], "grid": to_dict(grid),
            "world_size": trainer.world_size, "per_device_batch": cfg.batch_size // trainer.world_size,
            "model_config": to_dict(module.model.config), "parameter_count": module.model.parameter_count(),
            "loss_describe": module.loss.describe(),
        })
    if cfg.batch_size % trainer.world_size:
        raise InputError(f"config train.batch_size={cfg.batch_size} does not divide by the world size {trainer.world_size}")
    log.info("training %s (%d parameters) on %d samples (%d for validation), %d steps of %d, world size %d",
             cfg.model, module.model.parameter_count(), len(data.train_set),
             len(data.val_set) if data.val_set is not None else 0, cfg.max_steps, cfg.batch_size, trainer.world_size)
    if num_nodes > 1:
        log.info("waiting for all %d nodes at %s:%s (this is node %s)", num_nodes, os.environ.get("MASTER_ADDR"),
                 os.environ.get("MASTER_PORT", "default port"), os.environ.get("NODE_RANK", "from the cluster"))
    _fit(trainer, module, data, last if last.exists() else None)  # exists only when resuming (checked above)
    return last


def _resume_step(last: Path, resume: bool, cfg: TrainConfig, grid: BevGrid, stores: Sequence[Path]) -> int:
    """The step to start from: 0 without ``last``; its step when resuming a run of the same
    configuration on the same stores (checked); an error when ``last`` exists without ``resume``."""
    if not last.exists():
        return 0
    if not resume:
        raise FileExistsError(f"{last} exists: pass --resume to continue it, or choose another --out")
    step = _check_resumable(last, cfg, grid, stores)
    if step < cfg.max_steps:
        log.info("resuming %s at step %d", last, step)
    return step


def _trainer(cfg: TrainConfig, out_dir: Path, data: DbffDataModule, devices: int, num_nodes: int, accelerator: str,
             callbacks: Sequence[Callback]) -> L.Trainer:
    """The Lightning trainer: step-counted validation and checkpoints, DDP over more than one process."""
    from lightning.pytorch.loggers import TensorBoardLogger
    from lightning.pytorch.strategies import DDPStrategy

    multi = devices * num_nodes > 1
    return L.Trainer(
        accelerator=accelerator,
        devices=devices,
        num_nodes=num_nodes,
        # D's parameters get no gradient during the warm-up and G's none in D's backward.
        strategy=DDPStrategy(find_unused_parameters=True) if multi else "auto",
        precision=cfg.precision,
        max_epochs=-1,  # the stream is endless; the module stops at cfg.max_steps
        max_steps=-1,
        # In steps (an endless stream has no epochs to count in); 0: only at the end.
        val_check_interval=cfg.val_every_steps or cfg.max_steps + 1,
        check_val_every_n_epoch=None,
        limit_val_batches=0 if data.val_set is None else cfg.val_max_batches if cfg.val_max_batches is not None else 1.0,
        num_sanity_val_steps=0,
        use_distributed_sampler=False,  # StreamSampler shards by rank itself
        deterministic=cfg.deterministic,
        logger=TensorBoardLogger(str(out_dir), name="tb", version="", default_hp_metric=False),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[StepCheckpoint(out_dir, cfg.ckpt_every_steps, cfg.max_steps), *callbacks],
        default_root_dir=str(out_dir),
    )


def _fit(trainer: L.Trainer, module: DbffModule, data: DbffDataModule, ckpt_path: Path | None) -> None:
    """``trainer.fit``; an interruption (Ctrl+C) is raised as KeyboardInterrupt."""
    try:
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None)
    except SystemExit:
        # Lightning turns Ctrl+C into a graceful shutdown and exit(1), ignoring SIGINT from then
        # on; report it as an interruption (the command line prints how to resume, exit 130).
        if trainer.interrupted:
            import signal

            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt from None
        raise
    if trainer.interrupted:
        raise KeyboardInterrupt


_CLUSTER_ENV = ("SLURM_JOB_ID", "TORCHELASTIC_RUN_ID", "LSB_JOBID", "OMPI_COMM_WORLD_SIZE", "KUBERNETES_SERVICE_HOST")


def _check_multinode(num_nodes: int) -> None:
    """Without a cluster launcher, a multi-node run needs ``MASTER_ADDR`` and ``NODE_RANK`` on each
    machine; without them every process would wait for nodes that never come."""
    if any(os.environ.get(k) for k in _CLUSTER_ENV):
        return
    missing = [k for k in ("MASTER_ADDR", "NODE_RANK") if not os.environ.get(k)]
    if missing:
        raise InputError(
            f"--num-nodes {num_nodes}: set {' and '.join(missing)} (and MASTER_PORT) on each machine, "
            "e.g. MASTER_ADDR=head NODE_RANK=0 on the first, or launch with SLURM / torchrun; "
            "on one machine use --devices instead")


def _common_grid(stores: Sequence[Path]) -> BevGrid:
    grids = [DatasetStore.open(p).grid for p in stores]
    for p, g in zip(stores[1:], grids[1:]):
        if g != grids[0]:
            raise InputError(f"{p}: grid {g} differs from {stores[0]}'s {grids[0]}; train on stores of one grid")
    return grids[0]


ADDED_LATER = {("train", "val_max_overlap"): 1.0}
"""Settings added after checkpoints were first written, and the value that reproduces what the
older code did (no validation gap): a checkpoint without the key resumes under that value."""


def _check_resumable(path: Path, cfg: TrainConfig, grid: BevGrid, stores: Sequence[Path] = ()) -> int:
    """The step of checkpoint ``path`` after checking it was written by the same configuration on
    the same stores (all but ``max_steps``, the logging / checkpoint / validation cadence and the
    precision may differ; a changed precision is logged)."""
    ckpt = read_checkpoint(path)
    hp = ckpt["hyper_parameters"]
    free = {"max_steps", "val_every_steps", "val_max_batches", "ckpt_every_steps", "log_every_steps", "num_workers",
            "precision"}
    before = hp["train"]["train"].get("precision")
    if before is not None and before != cfg.precision:
        log.warning("%s was trained in precision %s; it continues in %s", path, before, cfg.precision)
    trained_on = hp.get("data")
    if trained_on is not None and stores:
        now = [str(Path(p).resolve()) for p in stores]
        if sorted(trained_on) != sorted(now):
            raise InputError(f"{path}: cannot resume on other data (trained on {trained_on}, now {now}); "
                             "use the same --data or another --out")
    old, new = hp["train"], cfg.sections()
    if cfg.val_runs is not None:
        free.add("val_max_overlap")  # whole validation runs: the gap does not change the split
    diffs = []
    for section in ("model", "loss", "train"):
        for k in sorted(set(old[section]) | set(new[section])):
            if section == "train" and k in free:
                continue
            before = old[section].get(k, ADDED_LATER.get((section, k)))
            if _plain(before) != _plain(new[section].get(k)):
                diffs.append(f"{section}.{k}: {old[section].get(k)!r} -> {new[section].get(k)!r}")
    if hp["grid"] != to_dict(grid):
        diffs.append(f"grid: {hp['grid']} -> {to_dict(grid)}")
    if diffs:
        raise InputError(f"{path}: cannot resume with a different configuration ({'; '.join(diffs)})")
    return int(ckpt[CKPT_KEY]["step"])


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v
