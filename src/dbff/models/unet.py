"""UNet (early fusion) and UNet/e2 (late fusion, two encoder halves), the paper's baselines.

Both share :class:`~dbff.models.blocks.Encoder` (five stages, GroupNorm, max-pool downsampling)
and :class:`~dbff.models.blocks.Decoder` (transposed-conv upsampling, skip concatenation); the
decoder has the UNet widths in both, only its skip inputs differ.
"""

from __future__ import annotations

import math

import torch

from dbff.models.blocks import BevModel, Encoder, stage_widths

RGB_CHANNELS = (0, 1, 2, 4)
"""Input channels of the RGB half: ``r, g, b, mask_stereo`` (see :mod:`dbff.dataset.tensors`)."""
HEIGHT_CHANNELS = (3, 5)
"""Input channels of the height half: ``h, mask_lidar``."""


class UNet(BevModel):
    """Early fusion: all six input channels (RGB, height, both masks) stacked into one encoder.

    Widths ``base_channels * [1, 2, 4, 8, 16]`` (16 -> 16..256); about 1.94 M parameters at 16.
    """

    name = "unet"

    def __init__(self, base_channels: int = 16, fill_prior: bool = True, input_blend: bool = False,
                 uncertainty: bool = False, scale_head: str = "branch") -> None:
        widths = stage_widths(base_channels)
        super().__init__({"base_channels": base_channels, "fill_prior": fill_prior, "input_blend": input_blend,
                          "uncertainty": uncertainty, "scale_head": scale_head}, widths)
        self.encoder = Encoder(self.in_channels, widths)
        self.decoder = self._make_decoder(widths, widths)

    def _encode_padded(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.encoder(x)

    def _forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


def half_widths(base_channels: int) -> list[int]:
    """Widths of each UNet/e2 encoder half: the UNet widths divided by sqrt(2), rounded to a
    multiple of 4 (at least 4) so GroupNorm has whole groups; 16 -> [12, 24, 44, 92, 180].

    Why sqrt(2): a conv layer's parameters scale with width squared, so two halves of width
    ``w / sqrt(2)`` hold about the parameters of one encoder of width ``w``; the decoder keeps the
    UNet widths and only its skip inputs grow (to ``2 * w / sqrt(2)``), which leaves UNet/e2 about
    7 % above UNet at 16 (the bar is 15 %)."""
    return [max(4, 4 * round(w / (4 * math.sqrt(2)))) for w in stage_widths(base_channels)]


class E2Encoder(torch.nn.Module):
    """The two UNet/e2 encoder halves: one over ``r, g, b, mask_stereo``, one over
    ``h, mask_lidar``; each stage's output is the channel concatenation ``[rgb half, height half]``
    (``2 * half_widths`` channels). Input ``(B, 6, H, W)`` padded to the stride."""

    def __init__(self, base_channels: int) -> None:
        super().__init__()
        widths = half_widths(base_channels)
        self.rgb = Encoder(len(RGB_CHANNELS), widths)
        self.height = Encoder(len(HEIGHT_CHANNELS), widths)
        self.out_channels = [2 * c for c in widths]
        self.register_buffer("_rgb_idx", torch.tensor(RGB_CHANNELS), persistent=False)
        self.register_buffer("_height_idx", torch.tensor(HEIGHT_CHANNELS), persistent=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f_rgb = self.rgb(x.index_select(1, self._rgb_idx))
        f_h = self.height(x.index_select(1, self._height_idx))
        return [torch.cat([a, b], dim=1) for a, b in zip(f_rgb, f_h)]


class UNetE2(BevModel):
    """Late fusion (the paper's UNet/e2): the encoder is split into an RGB half (RGB + stereo mask)
    and a height half (height + LiDAR mask) that never see each other's input; they are merged in
    the decoder, whose skip at every stage (and whose stage-5 input) is the concatenation of both
    halves' features. Half widths: :func:`half_widths` (UNet width / sqrt(2), so the parameter
    count stays within 15 % of UNet's: about 2.08 M vs 1.94 M at ``base_channels=16``); decoder
    widths are UNet's."""

    name = "unet-e2"

    def __init__(self, base_channels: int = 16, fill_prior: bool = True, input_blend: bool = False,
                 uncertainty: bool = False, scale_head: str = "branch") -> None:
        encoder = E2Encoder(base_channels)
        super().__init__({"base_channels": base_channels, "fill_prior": fill_prior, "input_blend": input_blend,
                          "uncertainty": uncertainty, "scale_head": scale_head}, encoder.out_channels)
        self.encoder = encoder
        self.decoder = self._make_decoder(self.stage_channels, stage_widths(base_channels))

    def _encode_padded(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.encoder(x)

    def _forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))
