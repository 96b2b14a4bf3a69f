"""The costmap maths: speed features, the pixel cost MLP, the frozen stage-1 encoder and the fit
with early stopping. :mod:`dbff.downstream.costmap` runs them over stores."""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from dbff.dataset.tensors import HEIGHT_SCALE_M
from dbff.downstream.sections import CostmapConfig

SPEED_SCALE_MPS = 20.0
"""HDIF's speed normalisation: ``s = clamp(|v| / 20, 0, 1)``."""


N_FOURIER = 2


SPEED_FEATURES = 1 + 2 * N_FOURIER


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
        with _stage_one_only(self.model), autocast_bf16(x.device, self.bf16):
            return self.model.encode(x)[0].float()


def autocast_bf16(device: torch.device, bf16: bool):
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


def mae_or_none(pred: np.ndarray, y: np.ndarray) -> float | None:
    return float(np.abs(pred - y).mean()) if y.size else None


@torch.no_grad()
def predict_costs(mlp: CostMLP, X: torch.Tensor, V: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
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
    """``(step, training-batch loss)`` every ``eval_every`` steps."""
    select_mae: list = field(default_factory=list)
    """``(step, MAE on the selection slice)`` (empty without one)."""
    best_step: int = -1
    """The step whose weights were kept (the last step without a selection slice)."""
    steps_run: int = 0


def _fit(mlp: CostMLP, opt: torch.optim.Optimizer, X: torch.Tensor, V: torch.Tensor, Y: torch.Tensor,
         cfg: CostmapConfig, gen: torch.Generator,
         select: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> FitLog:
    """AdamW on ``cfg.loss`` (L1 or squared error) over random batches of cells. With a ``select`` slice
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
        err = mlp(X[idx], V[idx]) - Y[idx]
        loss = err.abs().mean() if cfg.loss == "l1" else (err * err).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        fl.steps_run = step
        if step % cfg.eval_every and step != cfg.steps:
            continue
        fl.loss.append((step, float(loss.detach())))
        if select is None:
            continue
        mae = float((predict_costs(mlp, select[0], select[1]) - select[2]).abs().mean())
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
