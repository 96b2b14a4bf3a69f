"""UNet discriminator (Schonfeld et al., CVPR 2020): an encoder that judges the whole map and a
decoder with skips that judges every cell.

What it sees is chosen by :class:`dbff.training.losses.GanLoss`: the label-masked map (``[r, g, b, h]`` in
model units, 0 where the label has a hole) followed by the label's two mask channels, for the real
label and the masked prediction alike, so holes look the same on both sides and carry no real/fake
signal. This module only needs ``in_channels``.

Every conv and linear layer carries spectral norm (``torch.nn.utils.parametrizations``); there is no
normalisation layer, so real and fake may share a batch without leaking statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

_SLOPE = 0.2


@dataclass
class DiscriminatorOutput:
    """``image_logit`` (B,), ``pixel_logit`` (B, 1, H, W) and the intermediate feature maps (encoder
    stages at full, 1/2, ... 1/2^depth resolution, then decoder stages back up to full; each cropped
    to the input's size / 2^k rounded up), used by feature matching."""

    image_logit: torch.Tensor
    pixel_logit: torch.Tensor
    features: list[torch.Tensor]


def _conv(cin: int, cout: int, k: int) -> nn.Conv2d:
    return spectral_norm(nn.Conv2d(cin, cout, kernel_size=k, padding=k // 2))


class _Down(nn.Module):
    """Residual block that halves the resolution (BigGAN-style D block, average pooling).

    The pooling sits between the two convs (BigGAN pools after both): the second conv then runs on
    a quarter of the cells, which halves the block's cost at 2 cm; the 1x1 shortcut commutes with
    the pooling, so it runs after it."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv(cin, cout, 3)
        self.conv2 = _conv(cout, cout, 3)
        self.skip = _conv(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.avg_pool2d(self.conv1(F.leaky_relu(x, _SLOPE)), 2)
        return self.conv2(F.leaky_relu(h, _SLOPE)) + self.skip(F.avg_pool2d(x, 2))


class _Up(nn.Module):
    """Nearest upsampling by 2, concatenation with the encoder skip, two convs (residual)."""

    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv(cin + cskip, cout, 3)
        self.conv2 = _conv(cout, cout, 3)
        self.skip = _conv(cin + cskip, cout, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = torch.cat([F.interpolate(x, scale_factor=2.0, mode="nearest"), skip], dim=1)
        h = self.conv2(F.leaky_relu(self.conv1(F.leaky_relu(x, _SLOPE)), _SLOPE))
        return h + self.skip(x)


class UNetDiscriminator(nn.Module):
    """``forward(y)`` -> ``(image_logit (B,), pixel_logit (B, 1, H, W))`` for ``y`` (B, C, H, W) of
    any H, W (zero-padded to the stride ``2**depth`` inside, logits cropped back).

    Widths: ``base_channels * (1, 2, 4, 8, 8, ...)`` per stage; ``depth`` downsamplings.
    """

    def __init__(self, in_channels: int = 4, base_channels: int = 8, depth: int = 4) -> None:
        super().__init__()
        if depth < 1 or base_channels < 1 or in_channels < 1:
            raise ValueError("UNetDiscriminator: in_channels, base_channels and depth must be >= 1, "
                             f"got {in_channels}, {base_channels}, {depth}")
        self.in_channels = in_channels
        self.base_channels = base_channels
        self.depth = depth
        self.stride = 2**depth
        widths = [base_channels * min(2**i, 8) for i in range(depth + 1)]
        self.widths = widths
        self.stem = _conv(in_channels, widths[0], 3)
        self.down = nn.ModuleList(_Down(widths[i], widths[i + 1]) for i in range(depth))
        self.image_head = spectral_norm(nn.Linear(widths[-1], 1))
        self.up = nn.ModuleList(_Up(widths[i + 1], widths[i], widths[i]) for i in reversed(range(depth)))
        self.pixel_head = _conv(widths[0], 1, 1)

    def forward(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(image_logit (B,), pixel_logit (B, 1, H, W))``."""
        out = self.forward_features(y)
        return out.image_logit, out.pixel_logit

    def forward_features(self, y: torch.Tensor) -> DiscriminatorOutput:
        """Both logits and the intermediate features (see :class:`DiscriminatorOutput`)."""
        if y.dim() != 4 or y.shape[1] != self.in_channels:
            raise ValueError(f"UNetDiscriminator: expected (B, {self.in_channels}, H, W), got {tuple(y.shape)}")
        H, W = y.shape[-2:]
        s = self.stride
        x = F.pad(y, (0, (-W) % s, 0, (-H) % s))  # zeros: the padding looks like a label hole
        h = self.stem(x)
        skips = [h]
        for block in self.down:
            h = block(h)
            skips.append(h)
        image_logit = self.image_head(F.leaky_relu(h, _SLOPE).mean(dim=(2, 3))).squeeze(1)
        decoded = []
        for block, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            h = block(h, skip)
            decoded.append(h)
        pixel_logit = self.pixel_head(F.leaky_relu(h, _SLOPE))[..., :H, :W]
        feats = [_crop(f, H, W, x.shape[-1] // f.shape[-1]) for f in skips + decoded]
        return DiscriminatorOutput(image_logit=image_logit, pixel_logit=pixel_logit, features=feats)


def _crop(f: torch.Tensor, H: int, W: int, factor: int) -> torch.Tensor:
    """``f`` at 1/``factor`` of the padded input, cropped to the unpadded input's footprint."""
    return f[..., : -(-H // factor), : -(-W // factor)]
