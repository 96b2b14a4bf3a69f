"""Exact resume: the RNG states and step a checkpoint carries, the callback that writes them, and the
checks that a run folder can continue with this config and data."""

from __future__ import annotations

import logging
import os
import random
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from dbff.config import atomic_temp, to_dict
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.inference.checkpoints import CKPT_KEY, read_checkpoint
from dbff.sections import TrainConfig

if TYPE_CHECKING:
    from dbff.training.module import DbffModule

log = logging.getLogger(__name__)

LAST_CKPT = "last.ckpt"
"""The checkpoint a run folder resumes from (refreshed at every checkpoint)."""


def rng_state() -> dict[str, Any]:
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


def set_rng_state(state: dict[str, Any]) -> None:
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


def resume_step(last: Path, resume: bool, cfg: TrainConfig, grid: BevGrid, stores: Sequence[Path]) -> int:
    """The step to start from: 0 without ``last``; its step when resuming a run of the same
    configuration on the same stores (checked); an error when ``last`` exists without ``resume``."""
    if not last.exists():
        return 0
    if not resume:
        raise FileExistsError(f"{last} exists: pass --resume to continue it, or choose another --out")
    step = check_resumable(last, cfg, grid, stores)
    if step < cfg.max_steps:
        log.info("resuming %s at step %d", last, step)
    return step


ADDED_LATER = {("train", "val_max_overlap"): 1.0, ("train", "measurement_dropout"): 0.0,
               ("train", "measurement_keep"): [0.0, 1.0], ("train", "input_cut_m"): None}
"""Settings added after checkpoints were first written, and the value that reproduces what the
older code did (no validation gap): a checkpoint without the key resumes under that value."""


def check_resumable(path: Path, cfg: TrainConfig, grid: BevGrid, stores: Sequence[Path] = ()) -> int:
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
        ids = hp.get("data_ids")
        if ids is not None:
            from dbff.dataset.store import DatasetStore

            by_path = dict(zip(trained_on, ids))
            for p in stores:
                if by_path.get(str(Path(p).resolve())) != DatasetStore.open(p).identity:
                    raise InputError(f"{path}: cannot resume: {p} is another store than the one this run trained on "
                                     "(regenerated at the same path); use another --out")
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
