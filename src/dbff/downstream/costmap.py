"""Downstream costmap (the paper's Table II): dense traversal cost from frozen stage-1 features.

Protocol (following the paper; cost labels from :mod:`dbff.downstream.costs`):

* **Encoder.** One trained generator (the paper uses Bayes-UNet/e2's) is frozen; its
  :meth:`~dbff.models.BevModel.encode` stage-1 features (full resolution, ``C`` channels) describe
  every cell. Features are always computed on the same window (full maps, or a central band of
  ``rows`` lateral rows with every forward column), because the encoder's GroupNorm makes them
  depend on the whole window, not only the cell's neighbourhood.
* **Cost MLP** (:class:`CostMLP`): per cell, ``[features (C), speed features (5)] -> Linear ->
  BatchNorm -> ReLU -> Linear -> BatchNorm -> ReLU -> Linear -> sigmoid``: three linear layers,
  the last squashed so the cost stays in [0, 1] like the labels. Speed enters HDIF's way:
  ``s = clamp(|v| / 20 m/s, 0, 1)`` and its Fourier features ``sin / cos(2^k pi s)``, ``k = 0, 1``
  (periods of 40 and 20 m/s: smooth over the speeds driven, so the MLP cannot key on speed alone).
* **Training** (:func:`train_costmap`), once, on the sparse IMU labels: features of the *label*
  maps at the labelled cells (cells the label observed in both RGB and height, so the MLP sees
  real features), each at the speed at which that cell was driven over; features standardised
  with the fitted cells' statistics (stored in the MLP); mean squared error, AdamW with a little
  weight decay; the step is selected (early stopping) on a slice of the *training* cells (whole
  training runs when there are two or more, else the middle of the run's longest training
  stretch): with a narrow band of training speeds, BatchNorm stretches the speed direction and
  the MLP's cost at other speeds runs off towards 0 or 1 within a hundred steps (a one-run store).
  Held out: in each run, the cells driven over in the middle ``val_fraction`` of its labelled
  drive time (cells driven within one IMU window of it are dropped from training), so held-out
  costs come from IMU windows training never saw, at speeds between those trained on; or whole
  runs (``val_runs``).
* **Evaluation** (:func:`dbff.downstream.table2.evaluate_costmap`): dense evaluation labels = the MLP on the label map's
  features at the sample's speed, on the cells the label observed (RGB and height). Rows: Raw (the
  input map's features), and every model's predicted map (dense: masks 1, RGB clamped to [-1, 1])
  fed back through the frozen encoder. MAE per sample-speed stratum 0-4, 4-8, > 8 m/s, pooled
  over cells. Two checks that the protocol is not degenerate (the dense labels come from the same
  MLP as the rows): every row and the label at the *held-out sparse IMU labels* (at each cell's
  driven speed) next to a constant predictor (the training labels' mean); and on simulated stores
  every row against the MLP on the *true terrain* maps (truth known, label observed).

Outputs: ``train_costmap`` writes ``costmap.pt`` (MLP, the frozen generator's weights, the cost
recipe, the summary), ``config.yaml`` and ``train_summary.json``; ``evaluate_costmap`` writes
``table2.md``, ``table2.json`` and ``config.yaml``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dbff.config import atomic_temp, atomic_write_text, json_safe, to_dict, write_config
from dbff.dataset.tensors import model_input
from dbff.downstream.baselines import STATISTIC_OF_LOSS, Baselines, Statistic
from dbff.downstream.costnet import CostMLP, FrozenEncoder, fit_cost_mlp, mae_or_none, observed, predict_costs
from dbff.downstream.costs import labelled_slots, read_costs, require_costs
from dbff.downstream.sections import CostmapConfig
from dbff.errors import InputError

log = logging.getLogger(__name__)

COSTMAP_FILE = "costmap.pt"
CHECKPOINT_VERSION = 2
"""2: the MLP carries its feature standardisation (version 1 had none: identity)."""


@dataclass
class _Cells:
    """Sparse labelled cells gathered for the MLP."""

    feats: list[torch.Tensor] = field(default_factory=list)
    speed: list[np.ndarray] = field(default_factory=list)
    cost: list[np.ndarray] = field(default_factory=list)
    t_abs: list[np.ndarray] = field(default_factory=list)
    run_key: list[np.ndarray] = field(default_factory=list)
    cls: list[np.ndarray] = field(default_factory=list)
    """True terrain class per cell (-1 where the store has no truth)."""

    def cat(self) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.feats:
            raise InputError("costmap: no labelled cells that the label map observed; label the stores first")
        return (torch.cat(self.feats), np.concatenate(self.speed), np.concatenate(self.cost),
                np.concatenate(self.t_abs), np.concatenate(self.run_key))

    def classes(self) -> np.ndarray | None:
        """Every cell's true class, or None unless every store had truth."""
        c = np.concatenate(self.cls)
        return None if (c < 0).any() else c


def _gather_cells(encoder: FrozenEncoder, stores: Sequence[Path], cfg: CostmapConfig, device: torch.device,
                  progress: bool) -> tuple[_Cells, list[str], dict[str, Any]]:
    """Label-map features at (up to ``cells_per_sample``) labelled, label-observed cells of each sample."""
    from rich.progress import track

    from dbff.dataset.store import DatasetStore
    from dbff.dataset.torch_dataset import BevPairDataset, spread_evenly

    cells = _Cells()
    run_names: list[str] = []
    recipes = []
    rng = np.random.default_rng(cfg.seed)
    n_labelled = n_observed = 0
    for path in stores:
        store = DatasetStore.open(path)
        attrs = require_costs(store)
        recipes.append({"recipe": attrs["recipe"], "stats": attrs["stats"]})
        if cost_norm(attrs["stats"]) != cost_norm(recipes[0]["stats"]) or attrs["recipe"] != recipes[0]["recipe"]:
            raise InputError(f"{path}: its cost labels use another recipe or statistics than {stores[0]}; "
                             f"label it with `dbff costmap label {path} --stats-from {stores[0]}`")
        slots = spread_evenly(labelled_slots(store), cfg.max_samples)
        ds = BevPairDataset(path, indices=slots)
        meta = store.read_meta()
        for k in track(range(len(ds)), description=f"costmap features {Path(path).name}", disable=not progress):
            pair = ds[k]
            slot = int(ds.slots[k])
            band = encoder.band(pair.label.rgb.shape[-2])
            c = read_costs(store, slot, rows=band)
            lab = cut_band(pair.label, band)
            keep = np.isfinite(c.cost) & observed(lab).numpy()
            n_labelled += int(np.isfinite(c.cost).sum())
            n_observed += int(keep.sum())
            idx = np.flatnonzero(keep)
            if idx.size == 0:
                continue
            if idx.size > cfg.cells_per_sample:
                idx = np.sort(rng.choice(idx, cfg.cells_per_sample, replace=False))
            f = encoder(model_input(lab).to(device))[0]
            f = f.reshape(f.shape[0], -1)[:, torch.as_tensor(idx, device=device)].T.float().cpu()
            cells.feats.append(f)
            cells.speed.append(c.speed_mps.reshape(-1)[idx].astype(np.float32))
            cells.cost.append(c.cost.reshape(-1)[idx].astype(np.float32))
            cells.t_abs.append(float(meta["time"][slot]) + c.dt_s.reshape(-1)[idx].astype(np.float64))
            r = int(meta["run_index"][slot])
            cells.run_key.append(np.full(idx.size, len(run_names) + r, np.int64))
            cells.cls.append(store.read_layers("truth", slot, rows=band)["cls"].reshape(-1)[idx].astype(np.int64)
                             if store.with_truth else np.full(idx.size, -1, np.int64))
        run_names += [f"{Path(path).name}:{n}" for n in store.run_names]
    info = {"labelled_cells": n_labelled, "labelled_observed_cells": n_observed, **(recipes[0] if recipes else {})}
    return cells, run_names, info


def cost_norm(stats: dict[str, Any]) -> tuple:
    """The part of stored statistics that sets the costs (not where they came from)."""
    return stats.get("imu"), stats.get("shock")


def cut_band(layers, band: slice):
    from dbff.layers import BevLayers

    return BevLayers(layers.rgb[:, band], layers.height_m[band], layers.mask_stereo[band], layers.mask_lidar[band])


def _cell_splits(t_abs: np.ndarray, run_key: np.ndarray, run_names: list[str], cfg: CostmapConfig,
                 margin_s: float) -> tuple[np.ndarray, ...]:
    """Boolean masks over the gathered cells: training and held out (:func:`_split`), and the
    training cells' fit and selection parts (:func:`_select_split`); without a selection slice
    when it would leave almost nothing to fit."""
    train, held = _split(t_abs, run_key, run_names, cfg, margin_s=margin_s)
    if not train.any():
        raise InputError(f"costmap: no training cells left after holding out {cfg.val_fraction:.0%} of each run's drive "
                         f"time and {margin_s:g} s around it; label longer drives, lower costmap.val_fraction or set "
                         "costmap.val_runs")
    fit, select = _select_split(t_abs, run_key, train, cfg.select_fraction, margin_s=margin_s)
    if select.any() and fit.sum() < cfg.batch_cells // 4:
        # A short single drive: the slice and its margins would leave almost nothing to fit.
        log.warning("costmap: only %d cells would remain to fit after carving a selection slice; "
                    "training without one (the last step is kept)", int(fit.sum()))
        fit, select = train.copy(), np.zeros(train.shape, bool)
    if fit.sum() < cfg.batch_cells // 4:
        raise InputError(f"costmap: only {int(fit.sum())} training cells to fit on; label more samples or lower "
                         "costmap.val_fraction / costmap.select_fraction")
    return train, held, fit, select


def _save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` through a temporary file in the same folder, renamed into place."""
    fd, tmp = atomic_temp(path, suffix=".pt")
    try:
        with open(fd, "wb") as f:
            torch.save(obj, f)
        Path(tmp).replace(path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _split(t_abs: np.ndarray, run_key: np.ndarray, run_names: list[str], cfg: CostmapConfig,
           margin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(train, held_out)`` over the gathered cells (see :class:`CostmapConfig`)."""
    if cfg.val_runs is not None:
        names = np.array([n.split(":", 1)[1] for n in run_names])
        unknown = sorted(set(cfg.val_runs) - set(names))
        if unknown:
            raise InputError(f"config costmap.val_runs: run(s) {unknown} are in none of the stores")
        is_val = np.isin(names[run_key], cfg.val_runs)
        return ~is_val, is_val
    train = np.zeros(t_abs.shape, bool)
    held = np.zeros(t_abs.shape, bool)
    for r in np.unique(run_key):
        m = run_key == r
        if cfg.val_fraction == 0:
            train |= m
            continue
        # The middle of each run's labelled drive time: its speeds lie between the training
        # speeds (a held-out tail of a drive that accelerates would be faster than anything
        # trained on); cells within one IMU window of it are dropped from training.
        t0, t1 = t_abs[m].min(), t_abs[m].max()
        mid, half = (t0 + t1) / 2, cfg.val_fraction * (t1 - t0) / 2
        d = np.abs(t_abs - mid)
        held |= m & (d <= half)
        train |= m & (d > half + margin_s)
    return train, held


def _select_split(t_abs: np.ndarray, run_key: np.ndarray, train: np.ndarray, fraction: float,
                  margin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(fit, select)`` over the gathered cells, both inside ``train``: carved from the
    training cells only, so the held-out cells never choose anything.

    With two or more training runs, whole runs select (the last ``fraction`` of them, at least
    one): IMU costs are correlated over a window's length of ground (12 m at 12 m/s), so a few
    seconds of the same drive would be a small, noisy and leaky selection set. With one run, the
    held-out rule itself: the cells driven in the middle ``fraction`` of its longest stretch of
    training drive time (stretches are split by gaps longer than ``margin_s``, like the
    held-out block) select, and cells within ``margin_s`` (one IMU window) of them are dropped."""
    if fraction == 0:
        return train.copy(), np.zeros(train.shape, bool)
    runs = np.unique(run_key[train])
    if runs.size >= 2:
        chosen = runs[-max(1, int(round(fraction * runs.size))):]
        select = train & np.isin(run_key, chosen)
        return train & ~select, select
    m = train & (run_key == runs[0])
    t = np.sort(t_abs[m])
    cuts = np.flatnonzero(np.diff(t) > margin_s)
    starts, ends = t[np.r_[0, cuts + 1]], t[np.r_[cuts, t.size - 1]]
    k = int(np.argmax(ends - starts))
    mid, half = (starts[k] + ends[k]) / 2, fraction * (ends[k] - starts[k]) / 2
    d = np.abs(t_abs - mid)
    return m & (d > half + margin_s), m & (d <= half)


def train_costmap(
    encoder_ckpt: str | Path | nn.Module,
    stores: Sequence[str | Path],
    out: str | Path,
    cfg: CostmapConfig | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> Path:
    """Train the cost MLP on the frozen stage-1 features of ``encoder_ckpt``'s generator (a
    ``dbff train`` checkpoint, or a :class:`~dbff.models.BevModel`) over the labelled training
    ``stores``; returns ``out/costmap.pt`` (see the module docstring)."""
    from dbff.hardware import resolve_precision

    cfg, stores, out, dev = cfg or CostmapConfig(), [Path(p) for p in stores], Path(out), torch.device(device)
    if not stores:
        raise InputError("costmap train: give at least one labelled dataset store")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    loaded = load_generator(encoder_ckpt, dev)
    precision = resolve_precision(cfg.precision, dev)
    log.info("precision of the frozen encoder: %s", precision.describe())
    encoder = FrozenEncoder(loaded.model, cfg.rows, bf16=precision.bf16)
    cells, run_names, info = _gather_cells(encoder, stores, cfg, dev, progress)
    X, V, Y, T, R = cells.cat()
    train, held, fit, select = _cell_splits(T, R, run_names, cfg, margin_s=float(info["recipe"]["window_s"]))
    t_feat = time.perf_counter() - t_start

    mlp, fl, t_train = fit_cost_mlp(X, V, Y, fit, select, cfg, dev)
    baselines, classes = _fit_baselines(cells, V, Y, train, STATISTIC_OF_LOSS[cfg.loss])
    summary: dict[str, Any] = {
        "encoder_checkpoint": loaded.source, "encoder_model": loaded.name, "encoder_step": loaded.step,
        "feature_channels": encoder.channels, "stores": [str(p) for p in stores], "runs": run_names,
        "cells_train": int(train.sum()), "cells_fit": int(fit.sum()), "cells_select": int(select.sum()),
        "cells_held_out": int(held.sum()), "train_mean_cost": float(Y[train].mean()),
        "labelled_cells": info["labelled_cells"], "labelled_observed_cells": info["labelled_observed_cells"],
        "selected_step": fl.best_step, "steps_run": fl.steps_run, "select_mae_log": fl.select_mae,
        "final_train_loss": fl.loss[-1][1], "loss_log": fl.loss,
        "seconds_features": t_feat, "seconds_train": t_train, "steps_per_s": fl.steps_run / max(t_train, 1e-9),
    }
    summary.update(_split_maes(mlp, X, V, Y, {"fit": fit, "select": select, "held_out": held}, baselines, classes, dev))
    path = out / COSTMAP_FILE
    _save_atomic({
        "format": "dbff-costmap", "version": CHECKPOINT_VERSION,
        "mlp": {"state_dict": mlp.state_dict(), "in_channels": encoder.channels, "hidden": cfg.hidden},
        "encoder": {"name": loaded.name, "config": loaded.model.config, "state_dict": loaded.model.state_dict(),
                    "rows": cfg.rows, "source": loaded.source, "grid": loaded.grid},
        "cost_recipe": info["recipe"], "cost_stats": info["stats"], "config": to_dict(cfg), "summary": summary,
        "baselines": baselines.to_dict(),
    }, path)
    write_config({"costmap": {**to_dict(cfg), "precision": precision.value}}, out / "config.yaml", extra={
        "precision": precision.describe(),
        "command": "dbff costmap train", "encoder": loaded.source, "stores": [str(p) for p in stores],
        "device": device, "dbff_version": __import__("dbff").__version__})
    atomic_write_text(out / "train_summary.json", json.dumps(json_safe(summary), indent=1))
    log.info("costmap: %d training cells, held-out MAE %s (constant %s, speed only %s), %.1f s features + %.1f s training",
             summary["cells_train"], fmt_value(summary.get("held_out_mae_mlp")),
             fmt_value(summary.get("held_out_mae_constant")), fmt_value(summary.get("held_out_mae_speed_only")),
             t_feat, t_train)
    return path


def _fit_baselines(cells: _Cells, V: np.ndarray, Y: np.ndarray, train: np.ndarray,
                   statistic: Statistic) -> tuple[Baselines, np.ndarray | None]:
    """The map-free predictors on the training cells, and every cell's true class (None without truth)."""
    classes = cells.classes()
    return Baselines.fit(V[train], Y[train], None if classes is None else classes[train], statistic), classes


def _split_maes(mlp: CostMLP, X: torch.Tensor, V: np.ndarray, Y: np.ndarray, splits: dict[str, np.ndarray],
                baselines: Baselines, classes: np.ndarray | None, dev: torch.device) -> dict[str, float | None]:
    """On each split, the MAE of the MLP and of the map-free predictors fitted on the training
    cells (:mod:`dbff.downstream.baselines`)."""
    out: dict[str, float | None] = {}
    for name, m in splits.items():
        if m.any():
            pred = predict_costs(mlp, X[torch.from_numpy(m)].to(dev), torch.from_numpy(V[m]).to(dev)).cpu().numpy()
            out[f"{name}_mae_mlp"] = mae_or_none(pred, Y[m])
            out[f"{name}_mae_constant"] = mae_or_none(np.full(Y[m].shape, baselines.constant), Y[m])
            out[f"{name}_mae_speed_only"] = mae_or_none(baselines.speed_only(V[m]), Y[m])
            if classes is not None:
                out[f"{name}_mae_class_oracle"] = mae_or_none(baselines.class_oracle(V[m], classes[m]), Y[m])
    return out


@dataclass
class Generator:
    model: nn.Module
    name: str
    step: int
    source: str
    grid: dict[str, Any]


def load_generator(src: str | Path | nn.Module, device: torch.device) -> Generator:
    """A generator from a ``dbff train`` checkpoint, or a model given directly (tests, notebooks)."""
    if isinstance(src, nn.Module):
        return Generator(src.to(device).eval(), getattr(src, "name", type(src).__name__), 0,
                          f"<{getattr(src, 'name', 'model')} given in memory>", {})
    from dbff.inference.checkpoints import load_checkpoint

    lm = load_checkpoint(src, map_location=device)
    return Generator(lm.model, lm.name, lm.step, str(src), lm.grid)


@dataclass
class Costmap:
    """A trained costmap: frozen encoder, MLP and where they came from."""

    encoder: FrozenEncoder
    mlp: CostMLP
    info: dict[str, Any]
    """The checkpoint without weights (recipe, stats, config, summary)."""
    baselines: Baselines | None = None
    """The map-free predictors fitted on the same training cells (None in costmaps written before them)."""


def load_costmap(path: str | Path, device: str | torch.device = "cpu") -> Costmap:
    """Load ``costmap.pt`` (written by :func:`train_costmap`) onto ``device``."""
    from dbff.models import create_model

    path = Path(path)
    if path.is_dir():
        path = path / COSTMAP_FILE
    if not path.is_file():
        raise InputError(f"{path}: costmap checkpoint not found (written by `dbff costmap train`)")
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises several types for damaged files
        raise InputError(f"{path}: not a readable torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ck, dict) or ck.get("format") != "dbff-costmap":
        raise InputError(f"{path}: not a dbff costmap checkpoint (written by `dbff costmap train`)")
    enc = ck["encoder"]
    model = create_model(enc["name"], **enc["config"])
    model.load_state_dict(enc["state_dict"])
    model.to(device)
    mlp = CostMLP(ck["mlp"]["in_channels"], ck["mlp"]["hidden"])
    state = dict(ck["mlp"]["state_dict"])
    if ck.get("version", 1) == 1:
        # Version 1 fed features unscaled: identity standardisation.
        state.setdefault("feat_mean", mlp.feat_mean)
        state.setdefault("feat_std", mlp.feat_std)
    mlp.load_state_dict(state)
    mlp.to(device).eval()
    info = {k: v for k, v in ck.items() if k not in ("mlp",)}
    info["encoder"] = {k: v for k, v in enc.items() if k != "state_dict"}
    baselines = Baselines.from_dict(ck["baselines"]) if "baselines" in ck else None
    return Costmap(FrozenEncoder(model, enc.get("rows")), mlp, info, baselines)


# ------------------------------------------------------------------------------------- formatting


def fmt_value(v: float | None, digits: int = 4) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


