"""Downstream costmap (the paper's Table II): dense traversal cost from frozen stage-1 features.

Protocol (following the paper; cost labels from :mod:`dbff.costs`):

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
* **Evaluation** (:func:`evaluate_costmap`): dense evaluation labels = the MLP on the label map's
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
import math
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dbff.config import atomic_temp, atomic_write_text, to_dict, write_config
from dbff.costs import SPEED_BINS_MPS, labelled_slots, read_costs, require_costs, speed_bin, speed_bin_names
from dbff.errors import InputError
from dbff.markdown import md_table
from dbff.models import DISPLAY_NAMES
from dbff.settings import CostmapConfig  # noqa: F401  (the costmap config section)
from dbff.tensors import HEIGHT_SCALE_M, model_input

log = logging.getLogger(__name__)

SPEED_SCALE_MPS = 20.0
"""HDIF's speed normalisation: ``s = clamp(|v| / 20, 0, 1)``."""
N_FOURIER = 2
SPEED_FEATURES = 1 + 2 * N_FOURIER
COSTMAP_FILE = "costmap.pt"
CHECKPOINT_VERSION = 2
"""2: the MLP carries its feature standardisation (version 1 had none: identity)."""
RAW_ROW = "Raw (input)"
LABEL_ROW = "Label (future fusion)"
PAPER_TABLE2 = {
    "Raw (input)": (0.1238, 0.1537, 0.1674),
    "UNet/e2": (0.0974, 0.1236, 0.1227),
    "Bayes-UNet/e2": (0.0864, 0.0943, 0.0986),
}
"""Table II of Aich et al., "Deep Bayesian Future Fusion" (MAE by speed 0-4, 4-8, > 8 m/s)."""


def speed_features(speed_mps: torch.Tensor) -> torch.Tensor:
    """``(N,)`` speeds (m/s) -> ``(N, 5)``: ``s = clamp(|v| / 20, 0, 1)`` and ``sin / cos(2^k pi s)``, k = 0, 1."""
    s = (speed_mps.abs() / SPEED_SCALE_MPS).clamp(0.0, 1.0).unsqueeze(-1)
    k = (2.0 ** torch.arange(N_FOURIER, device=s.device, dtype=s.dtype)) * math.pi
    return torch.cat([s, torch.sin(s * k), torch.cos(s * k)], dim=-1)


class CostMLP(nn.Module):
    """Pixel-wise cost regressor: ``forward(features (N, C), speed (N,) m/s) -> cost (N,)`` in [0, 1].

    Features are standardised first, ``(f - feat_mean) / feat_std``, with statistics of the
    training cells (:meth:`standardise_with`; buffers, so they travel in the state dict): stage-1
    channels differ in scale by orders of magnitude (standard deviations 0.002-0.5 on the quality
    stores), and a new store's features must be scaled exactly as the training ones were."""

    def __init__(self, in_channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.hidden = hidden
        self.register_buffer("feat_mean", torch.zeros(in_channels))
        self.register_buffer("feat_std", torch.ones(in_channels))
        self.net = nn.Sequential(
            nn.Linear(in_channels + SPEED_FEATURES, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, 1),
        )

    @torch.no_grad()
    def standardise_with(self, feats: torch.Tensor) -> None:
        """Set the standardisation from training features ``(N, C)``. A channel's deviation is
        floored at a tenth of the median channel's: a (nearly) dead channel would otherwise turn
        tiny differences on other maps into huge inputs."""
        std = feats.std(0)
        floor = 0.1 * float(std.median()) if float(std.median()) > 0 else 1.0
        self.feat_mean.copy_(feats.mean(0))
        self.feat_std.copy_(std.clamp_min(floor))

    def forward(self, feats: torch.Tensor, speed_mps: torch.Tensor) -> torch.Tensor:
        f = (feats - self.feat_mean) / self.feat_std
        x = torch.cat([f, speed_features(speed_mps.to(feats.dtype))], dim=-1)
        return torch.sigmoid(self.net(x).squeeze(-1))

    @torch.no_grad()
    def cells(self, fmap: torch.Tensor, mask: torch.Tensor, speed_mps: torch.Tensor | float, chunk: int = 1 << 18) -> torch.Tensor:
        """Cost at the cells ``mask`` ``(H, W)`` of one feature map ``fmap`` ``(C, H, W)``, at one
        speed (float) or per-cell speeds ``(n,)``; returns ``(n,)`` in row-major cell order."""
        f = fmap[:, mask].T
        v = speed_mps if torch.is_tensor(speed_mps) else torch.full((f.shape[0],), float(speed_mps), device=f.device)
        out = [self(f[i:i + chunk], v[i:i + chunk].to(f.device)) for i in range(0, f.shape[0], chunk)]
        return torch.cat(out) if out else torch.zeros(0, device=f.device)


class FrozenEncoder:
    """Stage-1 features of a trained generator, frozen (eval mode, no gradients)."""

    def __init__(self, model: nn.Module, rows: int | None = None, bf16: bool = False) -> None:
        self.model = model.eval().requires_grad_(False)
        self.rows = rows
        self.bf16 = bf16
        """Run the encoder under bf16 autocast (features come back as fp32)."""
        self.channels = int(model.stage_channels[0])

    def band(self, H: int) -> slice:
        """The lateral rows features are computed on: all, or ``rows`` centred on the ego row."""
        if self.rows is None or self.rows >= H:
            return slice(0, H)
        r0 = (H - self.rows) // 2
        return slice(r0, r0 + self.rows)

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 6, H, W)`` model input (already cut to :meth:`band`) -> ``(B, C, H, W)``:
        exactly ``model.encode(x)[0]``, computed without the deeper stages (see :func:`_stage_one_only`)."""
        with _stage_one_only(self.model), _autocast(x.device, self.bf16):
            return self.model.encode(x)[0].float()


def _autocast(device: torch.device, bf16: bool):
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16)


@contextmanager
def _stage_one_only(model: nn.Module):
    """Run every :class:`~dbff.models.blocks.Encoder` inside ``model`` with its first stage only.

    ``encode`` then returns the stage-1 features alone, unchanged (stage 1 sees the same padded
    input, and the deeper stages never feed back into it), for a fifth of the cost: on a 400 x 1500
    map at base 16 the full ``encode`` of Bayes-UNet/e2 took 7.6 s here, most of it in stages 2-5."""
    from dbff.models.blocks import Encoder

    encoders = [m for m in model.modules() if isinstance(m, Encoder)]
    saved = [e.stages for e in encoders]
    try:
        for e in encoders:
            e.stages = nn.ModuleList(list(e.stages)[:1])
        yield
    finally:
        for e, stages in zip(encoders, saved):
            e.stages = stages


def prediction_input(y: torch.Tensor) -> torch.Tensor:
    """A dense predicted map ``(B, 4, H, W)`` (model units) as encoder input ``(B, 6, H, W)``:
    every cell observed (masks 1), RGB clamped to its [-1, 1] range."""
    ones = torch.ones_like(y[:, :1])
    return torch.cat([y[:, :3].clamp(-1.0, 1.0), y[:, 3:4], ones, ones], dim=1)


def truth_input(rgb01: torch.Tensor, height_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """True terrain (``rgb01`` (B, 3, H, W) in [0, 1], ``height_m`` (B, H, W), NaN outside the
    corridor) as encoder input ``(B, 6, H, W)`` and where it is known ``(B, H, W)``."""
    known = torch.isfinite(height_m)
    k = known.unsqueeze(1).to(rgb01.dtype)
    h = torch.nan_to_num(height_m, nan=0.0).unsqueeze(1) / HEIGHT_SCALE_M
    return torch.cat([(rgb01 * 2.0 - 1.0) * k, h * k, k, k], dim=1), known


def observed(layers) -> torch.Tensor:
    """``(H, W)`` bool: the map observed the cell in both RGB and height."""
    return layers.mask_stereo.bool() & layers.mask_lidar.bool()


@dataclass
class _Cells:
    """Sparse labelled cells gathered for the MLP."""

    feats: list[torch.Tensor] = field(default_factory=list)
    speed: list[np.ndarray] = field(default_factory=list)
    cost: list[np.ndarray] = field(default_factory=list)
    t_abs: list[np.ndarray] = field(default_factory=list)
    run_key: list[np.ndarray] = field(default_factory=list)

    def cat(self) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.feats:
            raise InputError("costmap: no labelled cells that the label map observed; label the stores first")
        return (torch.cat(self.feats), np.concatenate(self.speed), np.concatenate(self.cost),
                np.concatenate(self.t_abs), np.concatenate(self.run_key))


def _gather_cells(encoder: FrozenEncoder, stores: Sequence[Path], cfg: CostmapConfig, device: torch.device,
                  progress: bool) -> tuple[_Cells, list[str], dict[str, Any]]:
    """Label-map features at (up to ``cells_per_sample``) labelled, label-observed cells of each sample."""
    from rich.progress import track

    from dbff.data import BevPairDataset, spread_evenly
    from dbff.store import DatasetStore

    cells = _Cells()
    run_names: list[str] = []
    recipes = []
    rng = np.random.default_rng(cfg.seed)
    n_labelled = n_observed = 0
    for path in stores:
        store = DatasetStore.open(path)
        attrs = require_costs(store)
        recipes.append({"recipe": attrs["recipe"], "stats": attrs["stats"]})
        if _norm(attrs["stats"]) != _norm(recipes[0]["stats"]) or attrs["recipe"] != recipes[0]["recipe"]:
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
            lab = _cut(pair.label, band)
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
            cells.speed.append(c.speed.reshape(-1)[idx].astype(np.float32))
            cells.cost.append(c.cost.reshape(-1)[idx].astype(np.float32))
            cells.t_abs.append(float(meta["time"][slot]) + c.dt.reshape(-1)[idx].astype(np.float64))
            r = int(meta["run_index"][slot])
            cells.run_key.append(np.full(idx.size, len(run_names) + r, np.int64))
        run_names += [f"{Path(path).name}:{n}" for n in store.run_names]
    info = {"labelled_cells": n_labelled, "labelled_observed_cells": n_observed, **(recipes[0] if recipes else {})}
    return cells, run_names, info


def _norm(stats: dict[str, Any]) -> tuple:
    """The part of stored statistics that sets the costs (not where they came from)."""
    return stats.get("imu"), stats.get("shock")


def _cut(layers, band: slice):
    from dbff.data import BevLayers

    return BevLayers(layers.rgb[:, band], layers.height_m[band], layers.mask_stereo[band], layers.mask_lidar[band])


def _cell_splits(t_abs: np.ndarray, run_key: np.ndarray, run_names: list[str], cfg: CostmapConfig,
                 margin_s: float) -> tuple[np.ndarray, ...]:
    """Boolean masks over the gathered cells: training and held out (:func:`_split`), and the
    training cells' fit and selection parts (:func:`_select_split`); without a selection slice
    when it would leave almost nothing to fit."""
    train, held = _split(t_abs, run_key, run_names, cfg, margin_s=margin_s)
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


def _mae(pred: np.ndarray, y: np.ndarray) -> float | None:
    return float(np.abs(pred - y).mean()) if y.size else None


@torch.no_grad()
def _predict(mlp: CostMLP, X: torch.Tensor, V: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """The MLP in eval mode on ``(N, C)`` features at ``(N,)`` speeds, in chunks; ``(N,)`` on X's device."""
    was = mlp.training
    mlp.eval()
    out = [mlp(X[i:i + chunk], V[i:i + chunk]) for i in range(0, X.shape[0], chunk)]
    mlp.train(was)
    return torch.cat(out) if out else torch.zeros(0, device=X.device)


@dataclass
class FitLog:
    """What :func:`_fit` did."""

    loss: list = field(default_factory=list)
    """``(step, training-batch MSE)`` every ``eval_every`` steps."""
    select_mae: list = field(default_factory=list)
    """``(step, MAE on the selection slice)`` (empty without one)."""
    best_step: int = -1
    """The step whose weights were kept (the last step without a selection slice)."""
    steps_run: int = 0


def _fit(mlp: CostMLP, opt: torch.optim.Optimizer, X: torch.Tensor, V: torch.Tensor, Y: torch.Tensor,
         cfg: CostmapConfig, gen: torch.Generator,
         select: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> FitLog:
    """Adam on the mean squared error over random batches of cells. With a ``select`` slice
    ``(X, V, Y)``, its MAE (eval mode) is measured every ``cfg.eval_every`` steps, the best
    step's weights are restored at the end and training stops after ``cfg.patience``
    evaluations without improvement (early stopping)."""
    import copy

    n = X.shape[0]
    fl = FitLog()
    best, best_state, stale = math.inf, None, 0
    mlp.train()
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(0, n, (min(cfg.batch_cells, n),), generator=gen).to(X.device)
        loss = torch.mean((mlp(X[idx], V[idx]) - Y[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        fl.steps_run = step
        if step % cfg.eval_every and step != cfg.steps:
            continue
        fl.loss.append((step, float(loss.detach())))
        if select is None:
            continue
        mae = float((_predict(mlp, select[0], select[1]) - select[2]).abs().mean())
        fl.select_mae.append((step, mae))
        if mae < best:
            best, best_state, stale, fl.best_step = mae, copy.deepcopy(mlp.state_dict()), 0, step
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    if best_state is not None:
        mlp.load_state_dict(best_state)
    else:
        fl.best_step = fl.steps_run
    mlp.eval()
    return fl


def fit_cost_mlp(X: torch.Tensor, V: np.ndarray, Y: np.ndarray, fit: np.ndarray, select: np.ndarray,
                 cfg: CostmapConfig, device: torch.device) -> tuple[CostMLP, FitLog, float]:
    """Train a :class:`CostMLP` on the ``fit`` cells of gathered ``(N, C)`` features, speeds
    ``V`` (m/s) and costs ``Y``, selecting the step on the ``select`` cells (none: the last
    step); features standardised with the fit cells' statistics. Returns (MLP in eval mode,
    log, seconds of training)."""
    torch.manual_seed(cfg.seed)
    mlp = CostMLP(X.shape[1], cfg.hidden).to(device)
    mlp.standardise_with(X[torch.from_numpy(fit)].to(device))
    opt = torch.optim.AdamW(mlp.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def part(m: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mt = torch.from_numpy(m)
        return X[mt].to(device), torch.from_numpy(V[m]).to(device), torch.from_numpy(Y[m]).to(device)

    gen = torch.Generator().manual_seed(cfg.seed)
    threads = torch.get_num_threads()
    if device.type == "cpu":
        # Matmuls this small gain nothing from threads; on shared cores two threads ran 15x slower
        # than one (1.4 vs 21.6 steps/s, measured).
        torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        fl = _fit(mlp, opt, *part(fit), cfg, gen, part(select) if select.any() else None)
    finally:
        torch.set_num_threads(threads)
    return mlp, fl, time.perf_counter() - t0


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
    cfg = cfg or CostmapConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stores = [Path(p) for p in stores]
    if not stores:
        raise InputError("costmap train: give at least one labelled dataset store")
    dev = torch.device(device)
    t_start = time.perf_counter()
    loaded = _generator(encoder_ckpt, dev)
    from dbff.hardware import resolve_precision

    precision = resolve_precision(cfg.precision, dev)
    log.info("precision of the frozen encoder: %s", precision.describe())
    encoder = FrozenEncoder(loaded.model, cfg.rows, bf16=precision.bf16)
    cells, run_names, info = _gather_cells(encoder, stores, cfg, dev, progress)
    X, V, Y, T, R = cells.cat()
    train, held, fit, select = _cell_splits(T, R, run_names, cfg, margin_s=float(info["recipe"]["window_s"]))
    t_feat = time.perf_counter() - t_start

    mlp, fl, t_train = fit_cost_mlp(X, V, Y, fit, select, cfg, dev)
    mean_cost = float(Y[train].mean())
    summary: dict[str, Any] = {
        "encoder_checkpoint": loaded.source, "encoder_model": loaded.name, "encoder_step": loaded.step,
        "feature_channels": encoder.channels, "stores": [str(p) for p in stores], "runs": run_names,
        "cells_train": int(train.sum()), "cells_fit": int(fit.sum()), "cells_select": int(select.sum()),
        "cells_held_out": int(held.sum()), "train_mean_cost": mean_cost,
        "labelled_cells": info["labelled_cells"], "labelled_observed_cells": info["labelled_observed_cells"],
        "selected_step": fl.best_step, "steps_run": fl.steps_run, "select_mae_log": fl.select_mae,
        "final_train_mse": fl.loss[-1][1], "loss_log": fl.loss,
        "seconds_features": t_feat, "seconds_train": t_train, "steps_per_s": fl.steps_run / max(t_train, 1e-9),
    }
    for name, m in (("fit", fit), ("select", select), ("held_out", held)):
        if m.any():
            mt = torch.from_numpy(m)
            pred = _predict(mlp, X[mt].to(dev), torch.from_numpy(V[m]).to(dev)).cpu().numpy()
            summary[f"{name}_mae_mlp"] = _mae(pred, Y[m])
            # The constant predictor gets every training cell's mean (fit and select).
            summary[f"{name}_mae_constant_mean"] = _mae(np.full(Y[m].shape, mean_cost), Y[m])
    path = out / COSTMAP_FILE
    _save_atomic({
        "format": "dbff-costmap", "version": CHECKPOINT_VERSION,
        "mlp": {"state_dict": mlp.state_dict(), "in_channels": encoder.channels, "hidden": cfg.hidden},
        "encoder": {"name": loaded.name, "config": loaded.model.config, "state_dict": loaded.model.state_dict(),
                    "rows": cfg.rows, "source": loaded.source, "grid": loaded.grid},
        "cost_recipe": info["recipe"], "cost_stats": info["stats"], "config": to_dict(cfg), "summary": summary,
    }, path)
    write_config({"costmap": {**to_dict(cfg), "precision": precision.value}}, out / "config.yaml", extra={
        "precision": precision.describe(),
        "command": "dbff costmap train", "encoder": loaded.source, "stores": [str(p) for p in stores],
        "device": device, "dbff_version": __import__("dbff").__version__})
    atomic_write_text(out / "train_summary.json", json.dumps(_plain(summary), indent=1))
    log.info("costmap: %d training cells, held-out MAE %s (constant mean %s), %.1f s features + %.1f s training",
             summary["cells_train"], _fmt(summary.get("held_out_mae_mlp")),
             _fmt(summary.get("held_out_mae_constant_mean")), t_feat, t_train)
    return path


@dataclass
class _Generator:
    model: nn.Module
    name: str
    step: int
    source: str
    grid: dict[str, Any]


def _generator(src: str | Path | nn.Module, device: torch.device) -> _Generator:
    """A generator from a ``dbff train`` checkpoint, or a model given directly (tests, notebooks)."""
    if isinstance(src, nn.Module):
        return _Generator(src.to(device).eval(), getattr(src, "name", type(src).__name__), 0,
                          f"<{getattr(src, 'name', 'model')} given in memory>", {})
    from dbff.checkpoints import load_checkpoint

    lm = load_checkpoint(src, map_location=device)
    return _Generator(lm.model, lm.name, lm.step, str(src), lm.grid)


@dataclass
class Costmap:
    """A trained costmap: frozen encoder, MLP and where they came from."""

    encoder: FrozenEncoder
    mlp: CostMLP
    info: dict[str, Any]
    """The checkpoint without weights (recipe, stats, config, summary)."""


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
    return Costmap(FrozenEncoder(model, enc.get("rows")), mlp, info)


# ------------------------------------------------------------------------------------- evaluation


class _Acc:
    """Sums of absolute errors per (table, row, speed stratum): pooled MAE over cells."""

    def __init__(self) -> None:
        self.sum: dict[tuple[str, str, int], float] = {}
        self.cells: dict[tuple[str, str, int], int] = {}
        self.samples: dict[tuple[str, str, int], set] = {}

    def add(self, table: str, row: str, bins: np.ndarray | int, err: np.ndarray, sample: Any) -> None:
        bins = np.broadcast_to(np.asarray(bins), err.shape)
        for b in np.unique(bins[bins >= 0]):
            e = err[bins == b]
            key = (table, row, int(b))
            self.sum[key] = self.sum.get(key, 0.0) + float(e.sum(dtype=np.float64))
            self.cells[key] = self.cells.get(key, 0) + int(e.size)
            self.samples.setdefault(key, set()).add(sample)

    def table(self, table: str, rows: Sequence[str]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for row in rows:
            entry = {}
            for b, name in enumerate(speed_bin_names()):
                key = (table, row, b)
                n = self.cells.get(key, 0)
                entry[name] = {"mae": self.sum[key] / n if n else None, "cells": n, "samples": len(self.samples.get(key, ()))}
            tot = sum(self.cells.get((table, row, b), 0) for b in range(len(SPEED_BINS_MPS)))
            s = sum(self.sum.get((table, row, b), 0.0) for b in range(len(SPEED_BINS_MPS)))
            entry["all"] = {"mae": s / tot if tot else None, "cells": tot}
            if any(v["cells"] for v in entry.values()):
                out[row] = entry
        return out


@dataclass
class CostmapResult:
    """Table II and its checks (each ``{row: {stratum: {"mae", "cells", "samples"}}}``)."""

    table2: dict[str, dict[str, Any]]
    """Against the dense evaluation labels (MLP on label-map features), by sample speed."""
    vs_truth: dict[str, dict[str, Any]]
    """Against the MLP on the true terrain maps (simulated stores), by sample speed."""
    sparse: dict[str, dict[str, Any]]
    """Against the sparse IMU cost labels, by driven speed; includes the constant-mean predictor."""
    info: dict[str, Any]


def evaluate_costmap(
    costmap_ckpt: str | Path,
    model_ckpts: Sequence[str | Path | nn.Module],
    stores: Sequence[str | Path],
    out: str | Path,
    max_samples: int | None = None,
    device: str = "cpu",
    precision: str = "auto",
    progress: bool = True,
) -> CostmapResult:
    """Table II on held-out ``stores`` for the Raw row and each of ``model_ckpts``; writes
    ``out/table2.md``, ``out/table2.json`` and ``out/config.yaml`` (see the module docstring).
    ``max_samples``: at most this many samples per store, evenly spread. ``precision``: of the
    encoder and the generators (resolved for ``device``)."""
    from rich.progress import track

    from dbff.data import BevPairDataset, spread_evenly
    from dbff.hardware import resolve_precision
    from dbff.store import DatasetStore

    out = Path(out)
    dev = torch.device(device)
    resolved = resolve_precision(precision, dev)
    cm = load_costmap(costmap_ckpt, dev)
    out.mkdir(parents=True, exist_ok=True)
    cm.encoder.bf16 = resolved.bf16
    ctx = _Scoring(cm.encoder, cm.mlp, _generators(model_ckpts, dev), dev, resolved.bf16,
                   float(cm.info["summary"]["train_mean_cost"]))
    acc = _Acc()
    t0 = time.perf_counter()
    n_samples = 0
    for path in [Path(p) for p in stores]:
        store = DatasetStore.open(path)
        slots, has_costs = _eval_slots(path, store, cm, costmap_ckpt)
        ds = BevPairDataset(path, indices=spread_evenly(slots, max_samples), with_truth=store.with_truth)
        for k in track(range(len(ds)), description=f"costmap eval {path.name}", disable=not progress):
            slot = int(ds.slots[k])
            n_samples += _score_sample(ctx, ds[k], store if has_costs else None, slot, (str(path), slot), acc)
    if n_samples == 0:
        raise InputError(f"costmap evaluate: no sample with label-observed cells in {[str(p) for p in stores]}")
    seconds = time.perf_counter() - t0
    info = {
        "costmap": str(costmap_ckpt), "encoder": cm.info["encoder"]["source"], "encoder_model": cm.info["encoder"]["name"],
        "models": {n: src for n, _, src in ctx.models}, "stores": [str(p) for p in stores], "samples": n_samples,
        "rows_window": cm.encoder.rows, "speed_bins_mps": [list(b) for b in SPEED_BINS_MPS], "seconds": seconds,
        "seconds_per_sample": seconds / n_samples, "train_summary": {k: v for k, v in cm.info["summary"].items() if k != "loss_log"},
        "paper_table2": PAPER_TABLE2, "cost_recipe": cm.info["cost_recipe"],
    }
    result = CostmapResult(
        table2=acc.table("table2", ctx.rows),
        vs_truth=acc.table("vs_truth", [LABEL_ROW, *ctx.rows]),
        sparse=acc.table("sparse", [LABEL_ROW, *ctx.rows, "constant mean"]),
        info=info,
    )
    atomic_write_text(out / "table2.json", json.dumps(_plain(to_json(result)), indent=1))
    atomic_write_text(out / "table2.md", render_markdown(result))
    write_config({"costmap": str(costmap_ckpt), "models": [src for _, _, src in ctx.models], "stores": [str(p) for p in stores],
                  "max_samples": max_samples, "device": device, "precision": resolved.describe()}, out / "config.yaml",
                 extra={"command": "dbff costmap evaluate", "dbff_version": __import__("dbff").__version__})
    return result


@dataclass
class _Scoring:
    """What scoring one sample needs: the frozen encoder and cost MLP, the generators (row name,
    model, source), the device and whether to run them under bf16 autocast."""

    enc: FrozenEncoder
    mlp: CostMLP
    models: list[tuple[str, nn.Module, str]]
    dev: torch.device
    bf16: bool
    mean_cost: float
    """The training labels' mean cost: the constant predictor of the sparse check."""

    @property
    def rows(self) -> list[str]:
        return [RAW_ROW, *[n for n, _, _ in self.models]]


def _generators(model_ckpts: Sequence[str | Path | nn.Module], dev: torch.device) -> list[tuple[str, nn.Module, str]]:
    """(row name, generator in eval mode, source) per checkpoint; a repeated name gets its folder."""
    models: list[tuple[str, nn.Module, str]] = []
    for ck in model_ckpts:
        lm = _generator(ck, dev)
        name = DISPLAY_NAMES.get(lm.name, lm.name)
        if any(n == name for n, _, _ in models):
            name = f"{name} ({Path(str(ck)).parent.name})"
        models.append((name, lm.model.eval(), f"{lm.source} (step {lm.step})"))
    return models


def _eval_slots(path: Path, store, cm: Costmap, costmap_ckpt: str | Path) -> tuple[list[int], bool]:
    """The slots of ``store`` to score and whether it has cost labels (which must come from the
    costmap's recipe and statistics; a store the costmap trained on is named in a warning)."""
    if not _has_costs(store):
        log.warning("%s: no cost labels; the sparse-label check is skipped for it", path)
        return store.complete_indices(), False
    attrs = require_costs(store)
    if attrs["recipe"] != cm.info["cost_recipe"] or _norm(attrs["stats"]) != _norm(cm.info["cost_stats"]):
        raise InputError(f"{path}: its cost labels use another recipe or statistics than {costmap_ckpt}; "
                         f"label it with `dbff costmap label {path} --stats-from <training store>`")
    overlap = set(cm.info["summary"]["runs"]) & {f"{path.name}:{n}" for n in store.run_names}
    if overlap:
        log.warning("%s: runs %s were used to train the costmap: its sparse MAE is not held out", path, sorted(overlap))
    return labelled_slots(store), True


def _score_sample(ctx: _Scoring, pair, store, slot: int, sample: tuple[str, int], acc: _Acc) -> int:
    """One sample's errors into ``acc``: every row against the MLP on the label map (Table II), on
    simulated stores against the MLP on the true terrain, and with cost labels (``store`` given)
    against them. Returns 1 if scored, 0 when the label observed nothing in the band."""
    enc, mlp, dev = ctx.enc, ctx.mlp, ctx.dev
    band = enc.band(pair.label.rgb.shape[-2])
    lab, inp = _cut(pair.label, band), _cut(pair.input, band)
    speed = float(pair.meta.speed)
    speed_bin_ = int(speed_bin(np.array([speed]))[0])
    seen = observed(lab).to(dev)  # label-observed cells: where Table II is scored
    if not seen.any():
        return 0
    x_in = model_input(inp).to(dev)
    feats = {LABEL_ROW: enc(model_input(lab).to(dev))[0], RAW_ROW: enc(x_in)[0]}
    with torch.no_grad():
        for name, model, _ in ctx.models:
            # On the same window as the features (a band is a strip, what the models train on).
            with _autocast(dev, ctx.bf16):
                pred = model(x_in).float()
            feats[name] = enc(prediction_input(pred))[0]
    dense = {r: mlp.cells(f, seen, speed).cpu().numpy() for r, f in feats.items()}
    for r in ctx.rows:
        acc.add("table2", r, speed_bin_, np.abs(dense[r] - dense[LABEL_ROW]), sample)
    if pair.truth is not None:
        xt, known = truth_input(pair.truth.rgb[:, band].unsqueeze(0), pair.truth.height_m[band].unsqueeze(0))
        seen_known = seen & known[0].to(dev)
        if seen_known.any():
            cost_truth = mlp.cells(enc(xt.to(dev))[0], seen_known, speed).cpu().numpy()
            for r in [LABEL_ROW, *ctx.rows]:
                acc.add("vs_truth", r, speed_bin_, np.abs(mlp.cells(feats[r], seen_known, speed).cpu().numpy() - cost_truth),
                        sample)
    if store is not None:
        c = read_costs(store, slot, rows=band)
        labelled = torch.from_numpy(np.isfinite(c.cost)).to(dev) & seen
        if labelled.any():
            cells = labelled.cpu().numpy()
            cost, cell_speed = c.cost[cells].astype(np.float64), c.speed[cells]
            bins = speed_bin(cell_speed)
            speed_t = torch.from_numpy(cell_speed).to(dev)
            for r in [LABEL_ROW, *ctx.rows]:
                acc.add("sparse", r, bins, np.abs(mlp.cells(feats[r], labelled, speed_t).cpu().numpy() - cost), sample)
            acc.add("sparse", "constant mean", bins, np.abs(ctx.mean_cost - cost), sample)
    return 1


def _has_costs(store) -> bool:
    from dbff.costs import cost_attrs

    return cost_attrs(store) is not None


def to_json(result: CostmapResult) -> dict[str, Any]:
    """The result as plain JSON data."""
    return {"table2": result.table2, "vs_truth": result.vs_truth, "sparse": result.sparse, "info": result.info}


def _fmt(v: float | None, digits: int = 4) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _cells(entry: dict[str, Any], bins: Sequence[str]) -> list[str]:
    return [f"{_fmt(entry[b]['mae'])} ({entry[b]['samples']})" if entry[b]["mae"] is not None else "–" for b in bins]


def render_markdown(result: CostmapResult) -> str:
    """Table II and its two checks as Markdown."""
    bins = speed_bin_names()
    info = result.info
    parts = [
        "# Table II: downstream costmap MAE by speed",
        "",
        f"Frozen stage-1 features of {info['encoder_model']} ({info['encoder']}); cost MLP {info['costmap']}. "
        f"{info['samples']} samples of {', '.join(Path(s).name for s in info['stores'])}; cells the label observed "
        "(RGB and height); MAE pooled over cells, (n) = samples per stratum of the sample's speed (m/s). "
        "Dense evaluation labels: the MLP on the label map's features at the sample's speed.",
        "",
        md_table(["input features", *[f"{b} m/s" for b in bins], *[f"paper {b}" for b in bins]],
            [[r, *_cells(e, bins), *[_fmt(v) for v in PAPER_TABLE2.get(r, (None,) * 3)]] for r, e in result.table2.items()]),
    ]
    if result.vs_truth:
        parts += ["", "## Against the true terrain (simulated runs)", "",
                  "The same MLP on the true terrain maps at the sample's speed, where the truth is known and the label observed.", "",
                  md_table(["features", *[f"{b} m/s" for b in bins], "all"],
                      [[r, *_cells(e, bins), _fmt(e["all"]["mae"])] for r, e in result.vs_truth.items()])]
    if result.sparse:
        ts = info["train_summary"]
        parts += ["", "## Against the sparse IMU cost labels", "",
                  "Each row's MLP cost at the labelled cells (at the speed each was driven over) vs the IMU cost; "
                  f"constant mean = the training labels' mean ({ts['train_mean_cost']:.4f}). Strata by driven speed; "
                  "(n) = samples.", "",
                  md_table(["features", *[f"{b} m/s" for b in bins], "all (cells)"],
                      [[r, *_cells(e, bins), f"{_fmt(e['all']['mae'])} ({e['all']['cells']})"] for r, e in result.sparse.items()])]
    ts = info["train_summary"]
    if ts.get("held_out_mae_mlp") is not None:
        parts += ["", f"Training split (held-out cells of the training runs): MLP MAE {_fmt(ts['held_out_mae_mlp'])}, "
                      f"constant mean {_fmt(ts['held_out_mae_constant_mean'])} over {ts['cells_held_out']} cells."]
    return "\n".join(parts) + "\n"


def print_tables(result: CostmapResult, console=None) -> None:
    """Table II (and its checks) on the console."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    bins = speed_bin_names()
    for title, table, paper in (("Table II (vs dense labels)", result.table2, True), ("vs true terrain", result.vs_truth, False),
                                ("vs sparse IMU labels", result.sparse, False)):
        if not table:
            continue
        t = Table(title=title)
        t.add_column("features")
        for b in bins:
            t.add_column(f"{b} m/s", justify="right")
        if paper:
            for b in bins:
                t.add_column(f"paper {b}", justify="right")
        for r, e in table.items():
            extra = [_fmt(v) for v in PAPER_TABLE2.get(r, (None,) * 3)] if paper else []
            t.add_row(r, *_cells(e, bins), *extra)
        console.print(t)


__all__ = [
    "CostMLP", "Costmap", "CostmapConfig", "CostmapResult", "FrozenEncoder", "evaluate_costmap",
    "load_costmap", "prediction_input", "print_tables", "render_markdown", "speed_features", "train_costmap",
    "truth_input",
]
