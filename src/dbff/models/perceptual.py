"""Perceptual terms: an LPIPS-style distance on VGG16 features, and discriminator feature matching
(the alternative that needs no pretrained weights).

VGG16 is defined here (no torchvision) with its ``features`` layers at the indices of the published
torchvision file :data:`VGG16_FILE`, so that file's ``features.*`` keys load as they are (its
``classifier.*`` keys are not used). Nothing is downloaded: see :mod:`dbff.models.weights` for where the
file is looked for.

Both terms compare the masked prediction with the masked label and count only label-observed cells:
per feature layer the squared (VGG) or absolute (feature matching) difference is averaged with the
label mask, area-resampled to that layer's size, as weights.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dbff.models.weights import load_checked
from dbff.sections import PERCEPTUAL_LAYERS

VGG16_FILE = "vgg16-397923af.pth"
"""torchvision's published ImageNet VGG16 weights (the name torch.hub saves them under)."""
_VGG16_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")
VGG16_RELU = {"relu1_2": 3, "relu2_2": 8, "relu3_3": 15, "relu4_3": 22, "relu5_3": 29}
"""Index in ``features`` of each named ReLU (block_conv, 1-based as in the VGG paper)."""
DEFAULT_LAYERS = PERCEPTUAL_LAYERS
"""LPIPS's VGG layers without relu5_3 (see :data:`dbff.sections.PERCEPTUAL_LAYERS`)."""
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class VGG16Features(nn.Module):
    """VGG16's 13 conv layers (``features``, torchvision layout) returning the requested ReLU maps.

    Input: ``(B, 3, H, W)`` in [0, 1]; ImageNet normalisation is applied inside. The network is
    frozen (no parameter requires grad): it is a fixed feature extractor.
    """

    def __init__(self, layers: tuple[str, ...] = DEFAULT_LAYERS) -> None:
        super().__init__()
        unknown = [name for name in layers if name not in VGG16_RELU]
        if unknown or not layers:
            raise ValueError(f"VGG16 layers {unknown or list(layers)}: choose from {', '.join(VGG16_RELU)}")
        modules: list[nn.Module] = []
        in_ch = 3
        for item in _VGG16_CFG:
            if item == "M":
                modules.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                modules += [nn.Conv2d(in_ch, int(item), kernel_size=3, padding=1), nn.ReLU(inplace=False)]
                in_ch = int(item)
        self.features = nn.Sequential(*modules)
        self.layers = tuple(layers)
        self._taps = sorted(VGG16_RELU[name] for name in layers)
        # Not persistent: the state_dict holds exactly the published file's features.* keys.
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)

    def forward(self, x01: torch.Tensor) -> list[torch.Tensor]:
        """ReLU feature maps at :attr:`layers` (in network order) for ``x01`` (B, 3, H, W) in [0, 1]."""
        h = (x01 - self.mean.to(x01.dtype)) / self.std.to(x01.dtype)
        out = []
        last = self._taps[-1]
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in self._taps:
                out.append(h)
            if i == last:  # deeper layers are loaded (the file has them) but never run
                break
        return out


def load_vgg16(path: str | os.PathLike, layers: tuple[str, ...] = DEFAULT_LAYERS) -> VGG16Features:
    """A frozen :class:`VGG16Features` loaded from the published file at ``path`` (keys and shapes
    checked; its ``classifier.*`` keys are ignored)."""
    net = VGG16Features(layers)
    load_checked(net, Path(path), prefix="features.", strict=True)
    return net.eval()


class VGGPerceptual(nn.Module):
    """LPIPS-style distance with unit channel weights on :class:`VGG16Features`.

    Per layer: features are normalised to unit L2 norm over channels at each cell, the squared
    difference is summed over channels (so each cell's distance lies in [0, 4]), then averaged over
    cells with the mask as weights; the result is the mean over layers.
    """

    def __init__(self, net: VGG16Features) -> None:
        super().__init__()
        self.net = net

    def forward(self, pred01: torch.Tensor, target01: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Distance between ``pred01`` and ``target01`` (B, C, H, W) in [0, 1], C = 3 (RGB) or 1
        (height, replicated to 3 channels); ``mask`` (B, 1, H, W) weights the cells (1 = observed)."""
        if pred01.shape[1] == 1:
            pred01, target01 = pred01.expand(-1, 3, -1, -1), target01.expand(-1, 3, -1, -1)
        # One pass for prediction and target: half the kernel launches, same result.
        feats = self.net(torch.cat([pred01, target01], dim=0))
        terms = []
        for f in feats:
            fp, ft = _unit_channels(f).chunk(2, dim=0)
            d = (fp - ft.detach()).pow(2).sum(dim=1, keepdim=True)
            terms.append(masked_mean(d, mask))
        return torch.stack(terms).mean()


def feature_matching(fake: list[torch.Tensor], real: list[torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
    """Mean over discriminator layers of the masked mean absolute feature difference.

    ``fake`` are features of the masked prediction (gradients flow to the generator through them),
    ``real`` those of the masked label (treated as constants); ``mask`` (B, 1, H, W) is the union of
    the label masks. Each layer is divided by the mean magnitude of its real features so deep and
    shallow layers weigh the same.
    """
    terms = []
    for f, r in zip(fake, real, strict=True):
        r = r.detach()
        scale = masked_mean(r.abs().mean(dim=1, keepdim=True), mask).clamp_min(1e-6)
        terms.append(masked_mean((f - r).abs().mean(dim=1, keepdim=True), mask) / scale)
    return torch.stack(terms).mean()


def masked_mean(d: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``d`` (B, 1, h, w) weighted by ``mask`` (B, 1, H, W) area-resampled to (h, w); 0 when
    nothing is observed."""
    m = mask.float()  # float32 sums even under bf16 autocast
    if m.shape[-2:] != d.shape[-2:]:
        m = F.interpolate(m, size=d.shape[-2:], mode="area")
    return (d.float() * m).sum() / m.sum().clamp_min(1e-6)


def _unit_channels(f: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    return f / (f.pow(2).sum(dim=1, keepdim=True).sqrt() + eps)
