"""Building blocks shared by the generators: conv blocks, the 5-stage encoder, the UNet decoder,
stride padding and the registry's base class.

Conventions (see :mod:`dbff.dataset.tensors`): input ``(B, 6, H, W)``, output ``(B, 4, H, W)``, maps are
``(rows, cols)`` = ``(lateral, forward)``. Every generator has five encoder stages; stage ``k``
(1-based) works at ``1 / 2**(k - 1)`` of the input resolution, so the network stride is
:data:`STRIDE` = 16 and inputs are zero-padded on the bottom and right to a multiple of it (zero
is "not observed" in model units, mask channels 0) and the output is cropped back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dbff.errors import InputError

N_STAGES = 5
"""Encoder stages; stage 1 at full resolution, stage 5 at 1/16."""
STRIDE = 2 ** (N_STAGES - 1)
"""Network stride (px): padded inputs are a multiple of it."""


SCALE_CHANNELS = 4
"""Log-scale channels of the uncertainty head (r, g, b, h)."""
LOG_SCALE_INIT = math.log(0.05)
"""Added to the head's raw log-scale: an untrained head predicts b = 0.05 model units (2.5 colour
levels of 255 in RGB, 10 cm of height), about the size of a completed map's error."""
SCALE_HEADS = ("branch", "shared")
"""Layouts of the uncertainty head (``config["scale_head"]``): ``branch`` (the default) is a
:class:`ScaleHead` on detached features, so the estimate trains exactly as without the head;
``shared`` (checkpoints written before ``scale_head`` existed) adds the log-scales to the
decoder's 1x1 output conv, whose trunk the scale's loss then also trains."""
LOG_SCALE_RANGE = (-9.0, 3.0)
"""``log b`` is clamped here (b from 1e-4 to 20 model units): a cell the loss pushes to a zero
scale would otherwise make the likelihood unbounded."""


def stage_widths(base_channels: int) -> list[int]:
    """Channels per stage, doubling from ``base_channels``: 16 -> [16, 32, 64, 128, 256]."""
    if base_channels < 1:
        raise ValueError(f"base_channels must be >= 1, got {base_channels}")
    return [base_channels * 2**k for k in range(N_STAGES)]


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 8 groups (CPU batches are 1-4 maps, too few for BatchNorm statistics)."""
    groups = math.gcd(channels, 8)
    return nn.GroupNorm(groups, channels)


class ConvBlock(nn.Sequential):
    """Two (3x3 conv -> GroupNorm -> ReLU) layers, ``(B, c_in, H, W) -> (B, c_out, H, W)``."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            group_norm(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            group_norm(c_out),
            nn.ReLU(inplace=True),
        )


class Encoder(nn.Module):
    """Five-stage CNN encoder: stage 1 a :class:`ConvBlock` at full resolution, stages 2-5 a 2x2
    max-pool then a :class:`ConvBlock`. ``forward(x (B, c_in, H, W))`` with ``H, W`` multiples of
    :data:`STRIDE` returns the five stage features, stage ``k`` of shape
    ``(B, widths[k-1], H / 2**(k-1), W / 2**(k-1))``."""

    def __init__(self, c_in: int, widths: Sequence[int]) -> None:
        super().__init__()
        if len(widths) != N_STAGES:
            raise ValueError(f"Encoder needs {N_STAGES} widths, got {list(widths)}")
        self.widths = list(widths)
        chans = [c_in, *self.widths]
        self.stages = nn.ModuleList(ConvBlock(chans[k], chans[k + 1]) for k in range(N_STAGES))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for k, stage in enumerate(self.stages):
            if k > 0:
                x = F.max_pool2d(x, 2)
            x = stage(x)
            feats.append(x)
        return feats


class Decoder(nn.Module):
    """UNet decoder: from the stage-5 feature up to full resolution. At each level ``k = 4..1`` a
    2x2 transposed conv upsamples to ``widths[k-1]`` channels, the stage-``k`` skip is concatenated
    and a :class:`ConvBlock` mixes them; a 1x1 conv gives the 4 output channels (linear: RGB in
    [-1, 1] and height in units of ``HEIGHT_SCALE_M`` are regression targets, clamped only when
    converted to images).

    ``skip_channels``: channels of the five encoder features (the stage-5 one is the decoder's
    input); ``widths``: the decoder's own channels per level (the UNet widths for every model)."""

    def __init__(self, skip_channels: Sequence[int], widths: Sequence[int], c_out: int = 4,
                 with_features: bool = False) -> None:
        super().__init__()
        self.with_features = with_features
        """Whether :meth:`forward` also returns the last level's features (for a :class:`ScaleHead`)."""
        if len(skip_channels) != N_STAGES or len(widths) != N_STAGES:
            raise ValueError(f"Decoder needs {N_STAGES} skip channels and widths")
        self.ups = nn.ModuleList()
        self.blocks = nn.ModuleList()
        c_prev = skip_channels[-1]
        for k in reversed(range(N_STAGES - 1)):
            self.ups.append(nn.ConvTranspose2d(c_prev, widths[k], 2, stride=2))
            self.blocks.append(ConvBlock(widths[k] + skip_channels[k], widths[k]))
            c_prev = widths[k]
        self.head = nn.Conv2d(c_prev, c_out, 1)
        self.feature_channels = c_prev
        """Channels of the last level's features (``widths[0]``)."""

    def forward(self, feats: Sequence[torch.Tensor]) -> torch.Tensor:
        """The head's ``c_out`` channels, followed by the last level's :attr:`feature_channels`
        features with ``with_features``."""
        x = feats[-1]
        for i, (up, block) in enumerate(zip(self.ups, self.blocks)):
            skip = feats[N_STAGES - 2 - i]
            x = block(torch.cat([up(x), skip], dim=1))
        y = self.head(x)
        return torch.cat([y, x.to(y.dtype)], dim=1) if self.with_features else y


class ScaleHead(nn.Module):
    """The uncertainty head's own branch: ``(B, c_in, H, W)`` -> ``(B, 4, H, W)`` raw log-scales,
    two 3x3 conv + ReLU layers of ``width`` channels and a 1x1 conv initialised to zero (so an
    untrained head predicts ``LOG_SCALE_INIT`` everywhere). :class:`BevModel` feeds it the
    decoder's last features and the network input, both detached: no gradient of its loss reaches
    the layers the estimate is computed by."""

    def __init__(self, c_in: int, width: int = 16) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c_in, width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(width, SCALE_CHANNELS, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


def pad_to_stride(x: torch.Tensor, stride: int = STRIDE) -> torch.Tensor:
    """Zero-pad ``(B, C, H, W)`` on the bottom and right to multiples of ``stride`` (zero = not
    observed in model units, so padding looks like unobserved terrain beyond the map)."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % stride, (-w) % stride
    if ph == 0 and pw == 0:
        return x
    return F.pad(x, (0, pw, 0, ph))


def pull_push_fill(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """Fill the unobserved cells of ``values`` (B, C, H, W) from the observed ones (``observed``
    (B, 1, H, W), 1 where observed): observed cells keep their value, a hole takes the mean of the
    observed cells in the smallest 2^k x 2^k block around it that has any (a pull-push pyramid:
    masked means pooled coarse, then pushed back fine). All zeros where nothing is observed.
    Computed in float32 (outside autocast), no parameters, same device as the input."""
    with torch.autocast(device_type=values.device.type, enabled=False):
        w = observed.float()
        s = values.float() * w
        pyramid = [(s, w)]
        while max(s.shape[-2:]) > 1:
            # The same window and divisor for sums and weights, so their ratio is the masked mean.
            s, w = F.avg_pool2d(s, 2, ceil_mode=True), F.avg_pool2d(w, 2, ceil_mode=True)
            pyramid.append((s, w))
        est = None
        for s, w in reversed(pyramid):
            mean = s / w.clamp_min(1e-12)
            if est is not None:
                up = est.repeat_interleave(2, dim=-2).repeat_interleave(2, dim=-1)[..., : s.shape[-2], : s.shape[-1]]
                mean = torch.where(w > 0, mean, up)
            est = mean
        return est


def fill_prior(x: torch.Tensor, regions: Sequence[tuple[int, int]]) -> torch.Tensor:
    """``(B, 4, H, W)`` hole-filled RGB + height of the model input ``x`` (B, 6, H, W): RGB from
    the stereo mask, height from the LiDAR mask, each column range of ``regions`` filled on its own
    (so a region's prior never uses another region's cells)."""
    parts = []
    for c0, c1 in regions:
        xr = x[..., c0:c1]
        parts.append(torch.cat([pull_push_fill(xr[:, :3], xr[:, 4:5]), pull_push_fill(xr[:, 3:4], xr[:, 5:6])], dim=1))
    return torch.cat(parts, dim=-1)


def blend_input(pred: torch.Tensor, x: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """``conf * input + (1 - conf) * pred`` where the input observed the cell (RGB by the stereo
    mask, height by the LiDAR mask), ``pred`` elsewhere: ``pred`` (B, 4, H, W), ``x`` the model
    input (B, 6, H, W), ``conf`` (B, 2, H, W) in [0, 1] (RGB, height)."""
    seen_rgb, seen_h = x[:, 4:5] > 0.5, x[:, 5:6] > 0.5
    rgb = torch.where(seen_rgb, conf[:, :1] * x[:, :3] + (1 - conf[:, :1]) * pred[:, :3], pred[:, :3])
    h = torch.where(seen_h, conf[:, 1:] * x[:, 3:4] + (1 - conf[:, 1:]) * pred[:, 3:4], pred[:, 3:4])
    return torch.cat([rgb, h], dim=1)


def crop_stage_features(feats: Sequence[torch.Tensor], h: int, w: int) -> list[torch.Tensor]:
    """Crop padded stage features to the input's size: stage ``k`` to
    ``(ceil(h / 2**(k-1)), ceil(w / 2**(k-1)))``."""
    out = []
    for k, f in enumerate(feats):
        s = 2**k
        out.append(f[..., : -(-h // s), : -(-w // s)])
    return out


class BevModel(nn.Module):
    """Base class of every registered generator.

    Attributes: ``name`` (registry name), ``config`` (keyword arguments such that
    ``create_model(name, **config)`` rebuilds the same architecture), ``stage_channels`` (channels
    of the five :meth:`encode` features). Subclasses implement :meth:`_forward_padded` and
    :meth:`_encode_padded` on inputs already padded to :data:`STRIDE`.

    ``config["fill_prior"]`` (default True in every registered model): the network works on the
    residual over a parameter-free hole fill of its input (:func:`fill_prior`): the input's holes
    take the filled values (the mask channels still say which cells were observed) and the output
    is ``prior + network(filled input)``. A nearest-neighbour fill is already a strong completion
    of sparse far-field maps (it is a Table I baseline), so the network need not relearn it and
    spends its capacity on what the fill gets wrong (noise, texture, structure).

    ``config["input_blend"]`` (default False): the decoder also predicts a confidence per cell for
    RGB and for height (two more head channels, sigmoid), and at the cells the input observed the
    output is ``c * input + (1 - c) * prediction``: the network can keep what the input saw where
    that is already right (near the vehicle) and correct it where it is noisy (far out); holes
    take the prediction alone.
    """

    name: str = ""
    in_channels: int = 6
    out_channels: int = 4

    @property
    def head_channels(self) -> int:
        """Channels of the decoder's head: the 4 outputs, plus 2 confidences with ``input_blend``,
        plus 4 log-scales with a ``shared`` uncertainty head."""
        shared = self.has_uncertainty and not self._scale_branch
        return self.out_channels + (2 if self._head_blend else 0) + (SCALE_CHANNELS if shared else 0)

    def __init__(self, config: dict[str, Any], stage_channels: Sequence[int]) -> None:
        super().__init__()
        self.config = dict(config)
        self.stage_channels = list(stage_channels)
        # The head's layout is fixed at construction (an ablation may clear config flags later).
        self._head_blend = bool(self.config.get("input_blend", False))
        self.has_uncertainty = bool(self.config.get("uncertainty", False))
        """Whether the head also predicts a Laplace scale per cell and channel (:meth:`forward_with_scale`)."""
        layout = self.config.get("scale_head", "branch")
        if layout not in SCALE_HEADS:
            raise InputError(f"{self.name}: model.scale_head must be one of {list(SCALE_HEADS)}, got {layout!r}")
        self._scale_branch = self.has_uncertainty and layout == "branch"

    def _make_decoder(self, skip_channels: Sequence[int], widths: Sequence[int]) -> Decoder:
        """The model's :class:`Decoder` and, with a ``branch`` uncertainty head, its
        :class:`ScaleHead` (``self.scale_head``). The branch is initialised under a forked RNG, so
        every other layer starts from the weights the same seed gives the model without the head;
        with its detached inputs, the estimate then trains identically too."""
        decoder = Decoder(skip_channels, widths, self.head_channels, with_features=self._scale_branch)
        if self._scale_branch:
            with torch.random.fork_rng(devices=[]):
                self.scale_head = ScaleHead(decoder.feature_channels + self.in_channels)
        return decoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 6, H, W)`` model input -> ``(B, 4, H, W)`` prediction, for any ``H, W``."""
        return self.forward_with_scale(x)[0]

    def forward_with_scale(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The prediction and, with ``uncertainty``, ``log b`` ``(B, 4, H, W)`` float32: the log of
        each cell's Laplace scale in model units (None without the head). ``log b`` is the head's
        output plus :data:`LOG_SCALE_INIT`, clamped to :data:`LOG_SCALE_RANGE`; with the default
        ``branch`` layout the head is a :class:`ScaleHead` on the detached decoder features and
        network input (see :data:`SCALE_HEADS`)."""
        self._check_input(x)
        h, w = x.shape[-2:]
        xin, prior = self._prepare(x)
        y = self._forward_padded(xin)
        n, nh = self.out_channels, self.head_channels
        y, extra, feats = y[:, :n], y[:, n:nh], y[:, nh:]
        conf = log_b = raw = None
        if self._head_blend:  # confidences follow the 4 outputs
            conf, extra = torch.sigmoid(extra[:, :2].float()), extra[:, 2:]
        if self._scale_branch and feats.shape[1]:  # (``prior-only`` replaces the network: no features, no scale)
            raw = self.scale_head(torch.cat([feats.detach(), xin.detach().to(feats.dtype)], dim=1))
        elif self.has_uncertainty and not self._scale_branch:
            raw = extra[:, :SCALE_CHANNELS]
        if raw is not None:
            log_b = (raw.float() + LOG_SCALE_INIT).clamp(*LOG_SCALE_RANGE)[..., :h, :w]
        if prior is not None:
            y = y + prior.to(y.dtype)
        if conf is not None and self.config.get("input_blend", False):  # (the ``no-blend`` ablation clears it)
            y = blend_input(y.float(), pad_to_stride(x).float(), conf)
        return y[..., :h, :w], log_b

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The five encoder stage features of ``x`` (B, 6, H, W): stage ``k`` is
        ``(B, stage_channels[k-1], ceil(H / 2**(k-1)), ceil(W / 2**(k-1)))``."""
        self._check_input(x)
        h, w = x.shape[-2:]
        return crop_stage_features(self._encode_padded(self._prepare(x)[0]), h, w)

    def _prepare(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The padded network input and the hole-fill prior (None without ``fill_prior``)."""
        xp = pad_to_stride(x)
        if not self.config.get("fill_prior", False):
            return xp, None
        prior = fill_prior(xp, self._fill_regions(xp.shape[-1]))
        return torch.cat([prior.to(xp.dtype), xp[:, 4:]], dim=1), prior

    def _fill_regions(self, width: int) -> list[tuple[int, int]]:
        """Column ranges filled independently by the prior (one: the whole map)."""
        return [(0, width)]

    def parameter_count(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def _check_input(self, x: torch.Tensor) -> None:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"{self.name}: expected input (B, {self.in_channels}, H, W) "
                f"(see dbff.dataset.tensors.model_input), got {tuple(x.shape)}"
            )

    def _forward_padded(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _encode_padded(self, x: torch.Tensor) -> list[torch.Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"name={self.name!r}, config={self.config}"
