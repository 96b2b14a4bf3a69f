"""Trained checkpoints without the trainer: what ``dbff train`` writes, read back for inference.

Predict, evaluate, the costmap and the clustering load generators from here, so they do not import
Lightning (only :mod:`dbff.training.loop` does). A checkpoint is a Lightning checkpoint file read with
``torch.load(weights_only=True)``: ``state_dict`` (the generator under ``model.``),
``hyper_parameters`` (``model``, ``model_config``, ``train`` sections, ``grid``, ``data``) and
dbff's own ``CKPT_KEY`` entry (the step and the RNG states for an exact resume).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dbff.errors import InputError
from dbff.models import BevModel, create_model

CKPT_KEY = "dbff"
"""Checkpoint entry holding dbff's own state (step, RNG states); its presence marks a dbff checkpoint."""




@dataclass
class LoadedModel:
    """A trained generator (eval mode, on ``map_location``) and where it came from."""

    model: BevModel
    name: str
    config: dict[str, Any]
    """The training config sections (``model`` / ``loss`` / ``train``) of the run."""
    step: int
    parameter_count: int
    grid: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The training stores' grid (:class:`dbff.grid.BevGrid` fields)."""


def grid_mismatch(trained: dict[str, Any], grid: dict[str, Any]) -> str | None:
    """What differs between a checkpoint's training grid and a store's (None: nothing). A model
    runs on any grid, but a different cell size shows it a world at another scale."""
    diffs = [f"{k} {trained[k]} -> {v}" for k, v in grid.items() if k in trained and trained[k] != v]
    if not diffs:
        return None
    scale = " (another cell size: the model sees the world at another scale)" if any(d.startswith("res_m") for d in diffs) else ""
    return f"trained on another grid: {', '.join(diffs)}{scale}"


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw dictionary of a ``dbff train`` checkpoint (weights only, no pickled code), after
    checking it is one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged or foreign file
        raise InputError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or CKPT_KEY not in ckpt or "hyper_parameters" not in ckpt:
        raise InputError(f"{path}: not a dbff checkpoint (written by `dbff train`)")
    return ckpt


def model_config(config: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's ``model_config`` for today's constructors: an uncertainty head written before
    the ``scale_head`` layouts existed is the ``shared`` one."""
    config = dict(config)
    if config.get("uncertainty") and "scale_head" not in config:
        config["scale_head"] = "shared"
    return config


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> LoadedModel:
    """The generator of a ``dbff train`` checkpoint, in eval mode (no loss or discriminator needed)."""
    ckpt = read_checkpoint(Path(path), map_location)
    hp = ckpt["hyper_parameters"]
    model = create_model(hp["model"], **model_config(hp["model_config"]))
    prefix = "model."
    state = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise InputError(f"{path}: weights do not fit {hp['model']} {hp['model_config']}: {exc}") from exc
    model.to(map_location).eval()
    return LoadedModel(model=model, name=hp["model"], config=hp["train"], step=int(ckpt[CKPT_KEY]["step"]),
                       parameter_count=model.parameter_count(), grid=hp["grid"])
