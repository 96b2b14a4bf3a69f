"""Model-facing tensors: how BEV layers become a network's input, target and loss mask, and back.

One convention for every model, loss and metric (maps are ``(rows, cols)`` = ``(lateral,
forward)``, see :mod:`dbff.grid`):

- input ``x``: ``(B, 6, H, W)`` = ``[r, g, b, h, mask_stereo, mask_lidar]``; RGB is mapped from
  [0, 1] to [-1, 1], height is ``height_m / HEIGHT_SCALE_M``, and cells the input did not observe
  are 0 in these normalised units (mid-grey, ego ground level) with their mask channel 0;
- output / target ``y``: ``(B, 4, H, W)`` = ``[r, g, b, h]`` in the same normalised units;
- loss mask ``m``: ``(B, 4, H, W)`` float, 1 where the label observed the cell (the label's stereo
  mask for RGB, its LiDAR mask for height): losses and metrics count only these cells.

Image metrics and the perceptual network need values in [0, 1]: RGB as is, height through the fixed
metre range :data:`HEIGHT_RANGE_M` relative to the ego pose (the same for every model and run, so
numbers compare across runs).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dbff.layers import BevLayers

IN_CHANNELS = 6
"""``r, g, b, h, mask_stereo, mask_lidar``."""
OUT_CHANNELS = 4
"""``r, g, b, h``."""
HEIGHT_SCALE_M = 2.0
"""Height normalisation: ``h = height_m / HEIGHT_SCALE_M``. Simulated and TartanDrive terrain lies
within about +/-3 m of the ego z over 30 m, so normalised heights stay within about +/-1.5."""
HEIGHT_RANGE_M = (-3.0, 3.0)
"""Metres (relative to the ego z) mapped to [0, 1] for SSIM, FID and the perceptual net; clipped."""


@dataclass
class ModelBatch:
    """A batch in model units: ``x`` (B, 6, H, W), ``y`` (B, 4, H, W) and ``mask`` (B, 4, H, W)."""

    x: torch.Tensor
    y: torch.Tensor
    mask: torch.Tensor


def model_input(layers: BevLayers) -> torch.Tensor:
    """``(B, 6, H, W)`` float32 network input from (batched) input layers; holes are 0."""
    rgb, h, ms, ml = _batched(layers)
    ms_f = ms.to(rgb.dtype).unsqueeze(1)
    ml_f = ml.to(rgb.dtype).unsqueeze(1)
    rgb_n = (rgb * 2.0 - 1.0) * ms_f
    h_n = (h.unsqueeze(1) / HEIGHT_SCALE_M) * ml_f
    return torch.cat([rgb_n, h_n, ms_f, ml_f], dim=1)


def model_target(layers: BevLayers) -> tuple[torch.Tensor, torch.Tensor]:
    """``(y, mask)``: (B, 4, H, W) normalised label and its float observation mask (see module doc)."""
    rgb, h, ms, ml = _batched(layers)
    ms_f = ms.to(rgb.dtype).unsqueeze(1)
    ml_f = ml.to(rgb.dtype).unsqueeze(1)
    y = torch.cat([(rgb * 2.0 - 1.0) * ms_f, (h.unsqueeze(1) / HEIGHT_SCALE_M) * ml_f], dim=1)
    mask = torch.cat([ms_f.expand(-1, 3, -1, -1), ml_f], dim=1)
    return y, mask


def model_batch(inp: BevLayers, label: BevLayers) -> ModelBatch:
    """Input and label layers -> :class:`ModelBatch`."""
    y, mask = model_target(label)
    return ModelBatch(x=model_input(inp), y=y, mask=mask)


def to_rgb(y: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` RGB in [0, 1] from model units (clamped)."""
    return ((y[:, :3] + 1.0) * 0.5).clamp(0.0, 1.0)


def to_height_m(y: torch.Tensor) -> torch.Tensor:
    """``(B, H, W)`` height in metres relative to the ego z from model units."""
    return y[:, 3] * HEIGHT_SCALE_M


def height_unit(height_m: torch.Tensor) -> torch.Tensor:
    """Height in metres -> [0, 1] through :data:`HEIGHT_RANGE_M` (clipped)."""
    lo, hi = HEIGHT_RANGE_M
    return ((height_m - lo) / (hi - lo)).clamp(0.0, 1.0)


def image_units(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rgb01 (B, 3, H, W), height01 (B, 1, H, W))`` from model units, both in [0, 1]."""
    return to_rgb(y), height_unit(to_height_m(y)).unsqueeze(1)


def _batched(layers: BevLayers) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    rgb, h, ms, ml = layers.rgb, layers.height_m, layers.mask_stereo, layers.mask_lidar
    if rgb.dim() == 3:  # one unbatched map
        rgb, h, ms, ml = rgb.unsqueeze(0), h.unsqueeze(0), ms.unsqueeze(0), ml.unsqueeze(0)
    if rgb.dim() != 4 or rgb.shape[1] != 3 or h.shape != rgb.shape[:1] + rgb.shape[2:]:
        raise ValueError(f"layers: expected rgb (B, 3, H, W) and height (B, H, W), got {tuple(rgb.shape)} and {tuple(h.shape)}")
    return rgb.float(), h.float(), ms.bool(), ml.bool()
