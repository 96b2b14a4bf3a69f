"""The Lightning side of training: the DataModule (stream sampler, validation loader) and the module
(generator + GAN loss, manual optimisation G then D, validation L1)."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

import dbff
from dbff.config import to_dict
from dbff.dataset.store import DatasetStore
from dbff.dataset.tensors import ModelBatch, image_units, model_batch
from dbff.dataset.torch_dataset import BevPairDataset, collate_pairs
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.inference.checkpoints import CKPT_KEY
from dbff.models import BevModel, create_model, proximal_px_for
from dbff.sections import TrainConfig
from dbff.training.losses import GanLoss, masked_l1_sums
from dbff.training.resume import rng_state, set_rng_state
from dbff.training.sampler import EpochConcatDataset, StreamSampler, split_stores
from dbff.workers import start_method

log = logging.getLogger(__name__)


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
            # Workers start from a fork server, never forked from this process (its torch, Lightning
            # and zarr threads may hold locks a forked child would wait on forever).
            multiprocessing_context=start_method() if w > 0 else None,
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
    """``BevPair`` items -> :class:`ModelBatch` (model units, see :mod:`dbff.dataset.tensors`)."""
    pair = collate_pairs(items)
    return model_batch(pair.input, pair.label)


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
            "data_ids": [DatasetStore.open(p).identity for p in stores],
        })
        self._val_sums: dict[str, list[torch.Tensor]] = {}
        self._t_last, self._step_last = time.perf_counter(), self.step
        withholds = cfg.measurement_dropout > 0 or cfg.input_cut_m is not None
        if withholds and cfg.crop is not None and cfg.crop[0] != "strip":
            raise InputError(f"config train.crop={list(cfg.crop)}: withholding the measurement needs the forward "
                             "distance of every column; use [strip, rows] or null")
        self._col_dist_m = torch.from_numpy(grid.col_distance_m()).float() if withholds else None

    def _input(self, x: torch.Tensor, training: bool) -> torch.Tensor:
        """The network input: ``x`` with the measurement withheld as ``train.input_cut_m`` and (in
        training) ``train.measurement_dropout`` say (:mod:`dbff.dataset.withhold`). Its random draws
        come from a generator of their own, seeded by the seed and the step, so they leave the
        training's random stream (and an exact resume) alone."""
        if self._col_dist_m is None:
            return x
        from dbff.dataset.withhold import withhold

        cfg = self.cfg
        keep: torch.Tensor | float = 1.0
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.step)
        if training and cfg.measurement_dropout > 0:
            lo, hi = cfg.measurement_keep
            picked = torch.rand(x.shape[0], generator=gen) < cfg.measurement_dropout
            keep = torch.where(picked, lo + (hi - lo) * torch.rand(x.shape[0], generator=gen), torch.ones(x.shape[0]))
        return withhold(x, self._col_dist_m[: x.shape[-1]], self.grid.proximal_m, keep, cfg.input_cut_m, gen)

    def configure_optimizers(self):
        opt_g = torch.optim.Adam(self.model.parameters(), lr=self.cfg.lr_g, betas=self.cfg.betas)
        opt_d = torch.optim.Adam(self.loss.discriminator.parameters(), lr=self.cfg.lr_d, betas=self.cfg.betas)
        return [opt_g, opt_d]

    def training_step(self, batch: ModelBatch, batch_idx: int) -> None:
        opt_g, opt_d = self.optimizers()
        step = self.step
        if self._col_dist_m is not None:
            batch = dataclasses.replace(batch, x=self._input(batch.x, training=True))
        pred, log_b = self.model.forward_with_scale(batch.x)
        g_loss, logs = self.loss.generator_loss(pred, batch, step, log_b)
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
            shown = [k for k in ("g/loss", "g/rec", "g/nll", "g/adv", "g/perp", "d/loss") if f"train/{k}" in logs]
            parts = "  ".join(f"{k} {logs[f'train/{k}']:.4g}" for k in shown)
            log.info("step %d/%d  %s  %.2f samples/s", self.step, self.cfg.max_steps, parts, rate)

    # ---------------------------------------------------------------------------- validation

    def on_validation_epoch_start(self) -> None:
        # Every rank starts with all sums (even a rank with no validation batch joins the reduce).
        zero = torch.zeros((), dtype=torch.float64, device=self.device)
        self._val_sums = {name: [zero, zero] for name in ("rgb", "height", "all")}

    def validation_step(self, batch: ModelBatch, batch_idx: int) -> None:
        pred = self.model(self._input(batch.x, training=False))
        for name, ch in (("rgb", slice(0, 3)), ("height", slice(3, 4)), ("all", slice(0, 4))):
            err, cnt = masked_l1_sums(pred[:, ch], batch.y[:, ch], batch.mask[:, ch], torch.float64)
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
        checkpoint[CKPT_KEY] = {"step": self.step, "rng": rng_state()}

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
            set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None
        self._t_last, self._step_last = time.perf_counter(), self.step
