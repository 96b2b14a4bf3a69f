"""Withholding the distal measurement: a model input with its far observations thinned or cut.

A Bayes filter with a dense measurement should ignore its prior, so "zeroing the prediction
changes nothing" says nothing until the measurement is withheld. Two doses, on the model input
``x`` (B, 6, H, W) (:mod:`dbff.dataset.tensors`), each modality on its own:

* ``keep = f``: every observed cell at a forward distance of at least ``from_m`` (the proximal
  split) stays observed with probability ``f`` (drawn per cell and modality), else becomes a hole;
* ``cut_m = d``: every cell at a forward distance beyond ``d`` becomes a hole.

A hole is what the input has where nothing was seen: 0 in model units with its mask channel 0.
Used at evaluation (``evaluate.distal_keep``, ``evaluate.cut_m``; ``dbff ablate --distal-keep
--cut-m``), where every method of a sample sees the same withheld input, and in training
(``train.measurement_dropout``: measurement dropout, so a filter must learn to predict;
``train.input_cut_m``: a model that sees only the near field).
"""

from __future__ import annotations

import torch


def withhold(x: torch.Tensor, col_dist_m: torch.Tensor, from_m: float, keep: float = 1.0,
             cut_m: float | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
    """``x`` with its distal observations thinned to a kept fraction ``keep`` and everything beyond
    ``cut_m`` removed (see the module doc); ``col_dist_m`` (W,) is each column's forward distance
    (m). ``keep`` may be a tensor (B,) for one fraction per sample. Returns a new tensor."""
    b, _, h, w = x.shape
    dist = col_dist_m.to(x.device, torch.float32).view(1, 1, w)
    drop = torch.zeros(b, 2, h, w, dtype=torch.bool, device=x.device)
    keep_t = torch.as_tensor(keep, dtype=torch.float32).to(x.device).reshape(-1, 1, 1, 1).expand(b, 1, 1, 1)
    if bool((keep_t < 1.0).any()):
        u = torch.rand(b, 2, h, w, generator=generator, device="cpu").to(x.device)
        drop |= (dist.unsqueeze(1) >= from_m) & (u >= keep_t)
    if cut_m is not None:
        drop |= (dist > cut_m).unsqueeze(1).expand(b, 2, h, w)
    if not bool(drop.any()):
        return x
    out = x.clone()
    rgb, lidar = drop[:, 0:1], drop[:, 1:2]
    out[:, 0:3] = out[:, 0:3].masked_fill(rgb, 0.0)
    out[:, 4:5] = out[:, 4:5].masked_fill(rgb, 0.0)
    out[:, 3:4] = out[:, 3:4].masked_fill(lidar, 0.0)
    out[:, 5:6] = out[:, 5:6].masked_fill(lidar, 0.0)
    return out


def observed_fraction(x: torch.Tensor, col_dist_m: torch.Tensor, from_m: float, to_m: float = float("inf")) -> dict[str, float]:
    """The fraction of cells at or beyond ``from_m`` (and before ``to_m``) the input observed, per
    modality: where on the dose curve a grid and its sensors lie (the paper's 2 cm far field against 8 cm)."""
    d = col_dist_m.to(x.device)
    far = ((d >= from_m) & (d < to_m)).view(1, -1)
    n = float(far.sum()) * x.shape[0] * x.shape[2]
    return {"rgb": float((x[:, 4] > 0.5)[..., far[0]].sum()) / max(n, 1.0),
            "height": float((x[:, 5] > 0.5)[..., far[0]].sum()) / max(n, 1.0)}
