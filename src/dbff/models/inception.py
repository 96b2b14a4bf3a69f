"""The FID feature extractor: InceptionV3 in the layout of the published FID weights, without torchvision.

FID is only comparable across papers when the features come from the TensorFlow 2015-12-05
InceptionV3 graph that the original FID code used. pytorch-fid ported it as
``pt_inception-2015-12-05-6726825d.pth`` (torch-fidelity ships the same weights as
``weights-inception-2015-12-05-6726825d.pth``); both files use the key layout of torchvision's
``Inception3`` without the auxiliary head, with 1008 classes, e.g. ``Conv2d_1a_3x3.conv.weight`` or
``Mixed_7c.branch_pool.bn.running_var``. :class:`FidInceptionV3` defines the same modules under
the same names, plus the graph's differences from torchvision's network (average pools that do
not count the padding; max pool in the last block's pool branch), so either file loads as is.

Features (``num_features`` = 2048) are the final average pool: images ``(B, 3, H, W)`` in [0, 1]
are resized bilinearly to 299 x 299 and mapped to [-1, 1], as pytorch-fid does.

Weights are looked up by :func:`dbff.models.weights.find_weights` (an explicit path, else the torch hub
cache); nothing is downloaded. Without them :func:`fid_extractor` falls back to the same
architecture with a seeded random initialisation (He-normal convolutions, identity batch norms):
its FIDs rank predictions against the same real set but are not comparable with published FIDs.
It is used without complaint only when chosen (``weights="random"``); found by default, it comes
with a loud warning. Every table names the extractor it used (:attr:`FidExtractor.name`).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dbff.errors import InputError
from dbff.models.weights import describe_search, find_or_fetch, find_weights, load_checked

log = logging.getLogger(__name__)

WEIGHT_FILES = ("pt_inception-2015-12-05-6726825d.pth", "weights-inception-2015-12-05-6726825d.pth")
"""Standard names of the published FID Inception weights (pytorch-fid, torch-fidelity)."""
RANDOM = "random"
"""``weights=`` value that chooses the randomly initialised fallback."""
INPUT_SIZE = 299
NUM_FEATURES = 2048
NUM_CLASSES = 1008
"""The 2015 graph's classifier has 1008 outputs; kept only so the published file loads whole."""
BN_EPS = 1e-3


class FrozenBatchNorm(nn.Module):
    """Inference-only batch norm: ``weight``, ``bias``, ``running_mean``, ``running_var`` (C,).

    No ``num_batches_tracked`` buffer: the 2018 pytorch-fid file predates it, and statistics are
    never updated here."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, BN_EPS)


class ConvBn(nn.Module):
    """Convolution without bias, batch norm, ReLU (``.conv`` / ``.bn``, as in the published file)."""

    def __init__(self, cin: int, cout: int, kernel: int | tuple[int, int], stride: int = 1,
                 padding: int | tuple[int, int] = 0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
        self.bn = FrozenBatchNorm(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


def _avg_pool_3x3(x: torch.Tensor) -> torch.Tensor:
    # TensorFlow's average pool leaves the zero padding out of the mean.
    return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)


class MixedA(nn.Module):
    """35 x 35 block: 1x1, 5x5, double 3x3 and pooled branches; 224 + ``pool_ch`` channels out."""

    def __init__(self, cin: int, pool_ch: int) -> None:
        super().__init__()
        self.branch1x1 = ConvBn(cin, 64, 1)
        self.branch5x5_1 = ConvBn(cin, 48, 1)
        self.branch5x5_2 = ConvBn(48, 64, 5, padding=2)
        self.branch3x3dbl_1 = ConvBn(cin, 64, 1)
        self.branch3x3dbl_2 = ConvBn(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = ConvBn(96, 96, 3, padding=1)
        self.branch_pool = ConvBn(cin, pool_ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b5 = self.branch5x5_2(self.branch5x5_1(x))
        b3 = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        return torch.cat([self.branch1x1(x), b5, b3, self.branch_pool(_avg_pool_3x3(x))], 1)


class ReduceB(nn.Module):
    """35 -> 17 reduction: strided 3x3, strided double 3x3 and max pool; 480 + ``cin`` channels."""

    def __init__(self, cin: int) -> None:
        super().__init__()
        self.branch3x3 = ConvBn(cin, 384, 3, stride=2)
        self.branch3x3dbl_1 = ConvBn(cin, 64, 1)
        self.branch3x3dbl_2 = ConvBn(64, 96, 3, padding=1)
        self.branch3x3dbl_3 = ConvBn(96, 96, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b3 = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        return torch.cat([self.branch3x3(x), b3, F.max_pool2d(x, 3, stride=2)], 1)


class MixedC(nn.Module):
    """17 x 17 block with factorised 7x7 convolutions (``c7`` inner channels); 768 channels out."""

    def __init__(self, cin: int, c7: int) -> None:
        super().__init__()
        self.branch1x1 = ConvBn(cin, 192, 1)
        self.branch7x7_1 = ConvBn(cin, c7, 1)
        self.branch7x7_2 = ConvBn(c7, c7, (1, 7), padding=(0, 3))
        self.branch7x7_3 = ConvBn(c7, 192, (7, 1), padding=(3, 0))
        self.branch7x7dbl_1 = ConvBn(cin, c7, 1)
        self.branch7x7dbl_2 = ConvBn(c7, c7, (7, 1), padding=(3, 0))
        self.branch7x7dbl_3 = ConvBn(c7, c7, (1, 7), padding=(0, 3))
        self.branch7x7dbl_4 = ConvBn(c7, c7, (7, 1), padding=(3, 0))
        self.branch7x7dbl_5 = ConvBn(c7, 192, (1, 7), padding=(0, 3))
        self.branch_pool = ConvBn(cin, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b7 = self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x)))
        d = x
        for conv in (self.branch7x7dbl_1, self.branch7x7dbl_2, self.branch7x7dbl_3, self.branch7x7dbl_4, self.branch7x7dbl_5):
            d = conv(d)
        return torch.cat([self.branch1x1(x), b7, d, self.branch_pool(_avg_pool_3x3(x))], 1)


class ReduceD(nn.Module):
    """17 -> 8 reduction: 3x3 and 7x7-then-3x3 strided branches and max pool; 512 + ``cin``."""

    def __init__(self, cin: int) -> None:
        super().__init__()
        self.branch3x3_1 = ConvBn(cin, 192, 1)
        self.branch3x3_2 = ConvBn(192, 320, 3, stride=2)
        self.branch7x7x3_1 = ConvBn(cin, 192, 1)
        self.branch7x7x3_2 = ConvBn(192, 192, (1, 7), padding=(0, 3))
        self.branch7x7x3_3 = ConvBn(192, 192, (7, 1), padding=(3, 0))
        self.branch7x7x3_4 = ConvBn(192, 192, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b3 = self.branch3x3_2(self.branch3x3_1(x))
        b7 = self.branch7x7x3_4(self.branch7x7x3_3(self.branch7x7x3_2(self.branch7x7x3_1(x))))
        return torch.cat([b3, b7, F.max_pool2d(x, 3, stride=2)], 1)


class MixedE(nn.Module):
    """8 x 8 block with split 1x3 / 3x1 outputs; 2048 channels out. ``max_pool``: the 2015
    graph's last block pools its pool branch with a max instead of an average."""

    def __init__(self, cin: int, max_pool: bool) -> None:
        super().__init__()
        self.max_pool = max_pool
        self.branch1x1 = ConvBn(cin, 320, 1)
        self.branch3x3_1 = ConvBn(cin, 384, 1)
        self.branch3x3_2a = ConvBn(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3_2b = ConvBn(384, 384, (3, 1), padding=(1, 0))
        self.branch3x3dbl_1 = ConvBn(cin, 448, 1)
        self.branch3x3dbl_2 = ConvBn(448, 384, 3, padding=1)
        self.branch3x3dbl_3a = ConvBn(384, 384, (1, 3), padding=(0, 1))
        self.branch3x3dbl_3b = ConvBn(384, 384, (3, 1), padding=(1, 0))
        self.branch_pool = ConvBn(cin, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.branch3x3_1(x)
        b3 = torch.cat([self.branch3x3_2a(s), self.branch3x3_2b(s)], 1)
        d = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
        bd = torch.cat([self.branch3x3dbl_3a(d), self.branch3x3dbl_3b(d)], 1)
        pooled = F.max_pool2d(x, 3, stride=1, padding=1) if self.max_pool else _avg_pool_3x3(x)
        return torch.cat([self.branch1x1(x), b3, bd, self.branch_pool(pooled)], 1)


class FidInceptionV3(nn.Module):
    """InceptionV3 pool features for FID: ``(B, 3, H, W)`` in [0, 1] -> ``(B, 2048)``.

    ``resize_to``: side the input is resized to (bilinear, as pytorch-fid; 299 for published
    FIDs); ``None`` keeps the input size (at least 75 x 75), for quick tests. Always in eval mode,
    without gradients. The unused classifier ``fc`` (1008 classes) is there so the published
    state_dict loads whole.
    """

    num_features = NUM_FEATURES
    """Width of the pool features (2048)."""

    def __init__(self, resize_to: int | None = INPUT_SIZE) -> None:
        super().__init__()
        self.resize_to = resize_to
        self.Conv2d_1a_3x3 = ConvBn(3, 32, 3, stride=2)
        self.Conv2d_2a_3x3 = ConvBn(32, 32, 3)
        self.Conv2d_2b_3x3 = ConvBn(32, 64, 3, padding=1)
        self.Conv2d_3b_1x1 = ConvBn(64, 80, 1)
        self.Conv2d_4a_3x3 = ConvBn(80, 192, 3)
        self.Mixed_5b = MixedA(192, 32)
        self.Mixed_5c = MixedA(256, 64)
        self.Mixed_5d = MixedA(288, 64)
        self.Mixed_6a = ReduceB(288)
        self.Mixed_6b = MixedC(768, 128)
        self.Mixed_6c = MixedC(768, 160)
        self.Mixed_6d = MixedC(768, 160)
        self.Mixed_6e = MixedC(768, 192)
        self.Mixed_7a = ReduceD(768)
        self.Mixed_7b = MixedE(1280, max_pool=False)
        self.Mixed_7c = MixedE(2048, max_pool=True)
        self.fc = nn.Linear(NUM_FEATURES, NUM_CLASSES)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> FidInceptionV3:
        # A frozen extractor: Lightning or a parent's .train() must not change it (no dropout or
        # running statistics anyway, but keep .training honest).
        return super().train(False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"FidInceptionV3: expected images (B, 3, H, W), got {tuple(images.shape)}")
        x = images.to(self.fc.weight.dtype)
        if self.resize_to is not None:
            x = F.interpolate(x, size=(self.resize_to, self.resize_to), mode="bilinear", align_corners=False)
        x = 2.0 * x - 1.0
        x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
        x = F.max_pool2d(x, 3, stride=2)
        x = self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(x))
        x = F.max_pool2d(x, 3, stride=2)
        for block in (self.Mixed_5b, self.Mixed_5c, self.Mixed_5d, self.Mixed_6a, self.Mixed_6b, self.Mixed_6c,
                      self.Mixed_6d, self.Mixed_6e, self.Mixed_7a, self.Mixed_7b, self.Mixed_7c):
            x = block(x)
        return x.mean(dim=(2, 3))


def random_init_(net: FidInceptionV3, seed: int = 0) -> FidInceptionV3:
    """Seeded stand-in weights: He-normal convolutions (variance kept through ~50 ReLU layers, so
    pool features neither vanish nor explode), identity batch norms, small classifier."""
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("conv.weight"):
                fan_in = p.shape[1] * p.shape[2] * p.shape[3]
                p.copy_(torch.randn(p.shape, generator=gen) * math.sqrt(2.0 / fan_in))
            elif name == "fc.weight":
                p.copy_(torch.randn(p.shape, generator=gen) * 0.01)
            elif name.endswith("bn.weight"):
                p.fill_(1.0)
            else:  # bn.bias, fc.bias
                p.zero_()
        for name, b in net.named_buffers():
            b.fill_(1.0 if name.endswith("running_var") else 0.0)
    return net


@dataclass
class FidExtractor:
    """The FID feature network and what it is, for table headers."""

    net: FidInceptionV3
    name: str
    """E.g. ``"InceptionV3 pool3 (2048), pt_inception-2015-12-05-6726825d.pth"``."""
    path: Path | None
    """The weight file loaded, ``None`` for the random fallback."""
    pretrained: bool


def _drop_batch_counter(key: str) -> str | None:
    # Files saved by torch >= 0.4.1 carry bn.num_batches_tracked; inference does not need it.
    return None if key.endswith("num_batches_tracked") else key


def fid_extractor(weights: str | os.PathLike | None = None, *, seed: int = 0,
                  resize_to: int | None = INPUT_SIZE) -> FidExtractor:
    """The FID extractor: the published weights, or the seeded random fallback.

    ``weights``: a file or a folder holding one of :data:`WEIGHT_FILES` (must exist); ``"random"``
    for the fallback; ``None`` to look in the torch hub cache, falling back with a warning.
    """
    net = FidInceptionV3(resize_to=resize_to)
    size = f"{resize_to} px" if resize_to is not None else "native size"
    if weights is not None and str(weights) == RANDOM:
        random_init_(net, seed)
        return FidExtractor(net, f"InceptionV3 pool3 (2048, {size}), RANDOM init seed {seed} (not the published "
                                 "weights: FIDs rank methods here but do not compare with published FIDs)", None, False)
    path = _locate(weights)
    if path is None:
        log.warning(
            "FID: the published Inception weights were not found (%s). Using a RANDOMLY INITIALISED InceptionV3 "
            "(seed %d): FIDs are NOT comparable with published FIDs. Pass --fid-weights PATH, or "
            "--fid-weights random to choose the fallback knowingly.",
            " or ".join(describe_search(f) for f in WEIGHT_FILES), seed,
        )
        random_init_(net, seed)
        return FidExtractor(net, f"InceptionV3 pool3 (2048, {size}), RANDOM init seed {seed} (published weights not "
                                 "found: FIDs rank methods here but do not compare with published FIDs)", None, False)
    load_checked(net, path, key_map=_drop_batch_counter)
    return FidExtractor(net, f"InceptionV3 pool3 (2048, {size}), {path.name}", path, True)


def _locate(weights: str | os.PathLike | None) -> Path | None:
    if weights is not None:
        explicit = Path(weights).expanduser()
        if explicit.is_dir():
            for name in WEIGHT_FILES:
                if (explicit / name).is_file():
                    return explicit / name
            raise InputError(f"FID weights folder {explicit}: holds none of {', '.join(WEIGHT_FILES)}")
        return find_weights(WEIGHT_FILES[0], explicit)
    for name in WEIGHT_FILES:
        found = find_weights(name)
        if found is not None:
            return found
    return find_or_fetch(WEIGHT_FILES[1])  # torch-fidelity's copy: its whole sha256 is published
