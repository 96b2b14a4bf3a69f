"""The generator's and the discriminator's losses: masked L1, UNet-discriminator adversarial terms
and a perceptual term, with an L1-only warm-up.

All terms count only label-observed cells (:mod:`dbff.dataset.tensors`: ``batch.mask``). The prediction is
multiplied by the label mask before the discriminator and the perceptual net, exactly as the label
is (its holes are already 0), so both sides show the same holes and "has holes" says nothing about
real or fake.

Terms (``u`` = union of the label's stereo and LiDAR masks, per cell):

- reconstruction: ``L_rec = (L1_rgb + L1_h) / 2``, each the mean absolute error over its observed
  entries (RGB over the 3 channels where the stereo label observed, height where the LiDAR label
  did), so height weighs as much as colour although it is one channel of four;
- adversarial (Schonfeld et al.): ``D = (BCE_img(real, 1) + BCE_img(fake, 0) + BCE_pix(real, 1) +
  BCE_pix(fake, 0)) / 2`` and ``L_adv = (BCE_img(fake, 1) + BCE_pix(fake, 1)) / 2`` where the pixel
  terms average over cells with ``u = 1``;
- perceptual: VGG16 LPIPS-style distance (:class:`dbff.models.perceptual.VGGPerceptual`) on RGB plus the
  same on height mapped to [0, 1] (:func:`dbff.dataset.tensors.height_unit`) replicated to 3 channels; or
  discriminator feature matching (:func:`dbff.models.perceptual.feature_matching`);
- uncertainty (models with ``uncertainty``): the Laplace negative log-likelihood of the label
  under the predicted scale, ``L_nll = (NLL_rgb + NLL_h) / 2`` with ``NLL = mean(|y - mu| / b +
  log b)`` over the same entries, added with weight ``l_rec``. The mean ``mu`` is detached in it,
  so the output ``mu`` gets its gradient from the L1 term above alone and the scale is fitted to
  the error, whose minimiser is ``b = E|y - mu|`` per cell. (The scale is computed by the same
  network, so the NLL's gradient still reaches the shared features ``mu`` is computed from.)
  Training both through the full likelihood would weigh each cell's L1 by ``1 / b``: cells the
  model is unsure of would count less, which changes the mean it learns;
- ``G = l_rec (L_rec + L_nll) + l_adv L_adv + l_perp L_perp``; before ``warmup_steps`` only the ``l_rec`` terms
  (the perceptual term too waits: feature matching needs a trained discriminator, and one rule for
  every perceptual choice keeps runs comparable).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from dbff.dataset.tensors import OUT_CHANNELS, ModelBatch, image_units
from dbff.errors import InputError
from dbff.models.discriminator import UNetDiscriminator
from dbff.models.perceptual import VGG16_FILE, VGGPerceptual, feature_matching, load_vgg16, masked_mean
from dbff.models.weights import describe_search, find_or_fetch
from dbff.sections import LossConfig

log = logging.getLogger(__name__)


def masked_l1_sums(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                   dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum |pred - target| * mask, sum mask)`` as ``dtype`` scalars, so batches and devices
    combine into one exact mean (validation sums them in float64); units: :mod:`dbff.dataset.tensors`."""
    m = mask.to(dtype)  # never bf16 sums: a bf16 count of a million cells is off by a few per mille
    return ((pred.to(dtype) - target.to(dtype)).abs() * m).sum(), m.sum()


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean ``|pred - target|`` over entries with ``mask = 1`` (0 when none is observed)."""
    err, count = masked_l1_sums(pred, target, mask)
    return err / count.clamp_min(1.0)


def laplace_nll(mean: torch.Tensor, log_b: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``|target - mean| / b + log b`` (the Laplace negative log-likelihood less
    ``log 2``) over entries with ``mask = 1``, in float32; ``mean`` as given (detach it to train
    the scale alone)."""
    m = mask.float()
    nll = (target.float() - mean.float()).abs() * torch.exp(-log_b.float()) + log_b.float()
    return (nll * m).sum() / m.sum().clamp_min(1.0)


def bce_logits(logit: torch.Tensor, target: float | torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross-entropy of ``logit`` towards ``target``, averaged (with ``weight`` as weights)."""
    if not isinstance(target, torch.Tensor):
        target = torch.full_like(logit, float(target))
    per = F.binary_cross_entropy_with_logits(logit.float(), target.float(), reduction="none")
    if weight is None:
        return per.mean()
    w = weight.to(per.dtype).expand_as(per)
    return (per * w).sum() / w.sum().clamp_min(1.0)


class GanLoss(nn.Module):
    """Owns the discriminator, the perceptual net and the warm-up; returns ``(loss, logs)``.

    The training loop calls :meth:`generator_loss` then :meth:`discriminator_loss` (with the
    prediction detached) and steps the generator's and ``self.discriminator``'s optimisers. The
    generator step leaves no gradient on the discriminator's weights.

    The VGG16 net is kept outside the module tree (moved along by ``.to()``, but not in
    ``state_dict``/``parameters``): the published weights are not training state, so checkpoints
    stay small and load whether or not the file exists where they are loaded.
    """

    def __init__(self, cfg: LossConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or LossConfig()
        self._vgg: VGGPerceptual | None = None
        self.perceptual_kind, self._perceptual_desc = self._choose_perceptual(cfg)  # first: fails fast
        self.discriminator = UNetDiscriminator(
            in_channels=OUT_CHANNELS + (2 if cfg.d_sees_mask else 0), base_channels=cfg.d_base_channels
        )

    def _choose_perceptual(self, cfg: LossConfig) -> tuple[str, str]:
        if cfg.perceptual == "none":
            return "none", "none"
        if cfg.perceptual == "feature-matching":
            return "feature-matching", "discriminator feature matching (chosen)"
        where = "loss.perceptual_weights"
        try:
            path = find_or_fetch(VGG16_FILE, cfg.perceptual_weights)
        except InputError as exc:
            raise InputError(f"config {where}: {exc}") from exc
        if path is None:
            searched = describe_search(VGG16_FILE)
            if cfg.perceptual == "vgg16":
                raise InputError(
                    f"config loss.perceptual=vgg16: VGG16 weights not found (looked for {searched}); "
                    f"set {where}=PATH or choose loss.perceptual=feature-matching"
                )
            log.warning(
                "!!! PERCEPTUAL NET: no VGG16 weights found (looked for %s); the perceptual term falls back "
                "to discriminator feature matching. Put the published file there or set %s=PATH to use VGG16.",
                searched, where,
            )
            return "feature-matching", f"discriminator feature matching (no VGG16 weights found: {searched})"
        object.__setattr__(self, "_vgg", VGGPerceptual(load_vgg16(path, tuple(cfg.perceptual_layers))))
        return "vgg16", f"vgg16 ({path}; {', '.join(cfg.perceptual_layers)}, LPIPS-style L2 of unit-normalised features)"

    def _apply(self, fn, recurse: bool = True):  # noqa: ANN001 - torch's private signature
        # The VGG net is deliberately not a submodule (see the class doc) but must follow .to()/.half().
        super()._apply(fn, recurse)
        if self._vgg is not None:
            self._vgg._apply(fn)
        return self

    def adversarial_active(self, step: int) -> bool:
        """Whether ``step`` (the generator's optimiser step, from 0) is past the L1-only warm-up."""
        return step >= self.cfg.warmup_steps

    def describe(self) -> dict[str, object]:
        """What this loss uses, for configs and tables (names the perceptual net actually used)."""
        cfg = self.cfg
        sees = "label-masked r, g, b, h" + (" + the label's stereo and LiDAR masks" if cfg.d_sees_mask else "")
        d = self.discriminator
        return {
            "perceptual": self._perceptual_desc,
            "discriminator": f"UNet discriminator (Schonfeld et al.), widths {d.widths}, spectral norm; sees {sees}",
            "l_rec": cfg.l_rec,
            "l_adv": cfg.l_adv,
            "l_perp": cfg.l_perp,
            "warmup_steps": cfg.warmup_steps,
            "cutmix": cfg.cutmix,
        }

    def d_input(self, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """What the discriminator sees: ``y`` (B, 4, H, W) masked by ``mask`` (B, 4, H, W), then the
        stereo and LiDAR mask channels when ``d_sees_mask``."""
        parts = [y * mask.to(y.dtype)]
        if self.cfg.d_sees_mask:
            parts += [mask[:, 0:1].to(y.dtype), mask[:, 3:4].to(y.dtype)]
        return torch.cat(parts, dim=1)

    def generator_loss(self, pred: torch.Tensor, batch: ModelBatch, step: int,
                       log_b: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Generator loss for ``pred`` (B, 4, H, W) in model units (and the uncertainty head's
        ``log_b``, same shape) and its logs (floats)."""
        cfg, y, mask = self.cfg, batch.y, batch.mask
        rec_rgb = masked_l1(pred[:, :3], y[:, :3], mask[:, :3])
        rec_h = masked_l1(pred[:, 3:], y[:, 3:], mask[:, 3:])
        rec = 0.5 * (rec_rgb + rec_h)
        loss = cfg.l_rec * rec
        logs = {"g/rec": rec, "g/rec_rgb": rec_rgb, "g/rec_h": rec_h}
        if log_b is not None:
            mu = pred.detach()
            nll_rgb = laplace_nll(mu[:, :3], log_b[:, :3], y[:, :3], mask[:, :3])
            nll_h = laplace_nll(mu[:, 3:], log_b[:, 3:], y[:, 3:], mask[:, 3:])
            nll = 0.5 * (nll_rgb + nll_h)
            loss = loss + cfg.l_rec * nll
            logs.update({"g/nll": nll, "g/nll_rgb": nll_rgb, "g/nll_h": nll_h})
        if self.adversarial_active(step):
            need_d = cfg.l_adv > 0 or (self.perceptual_kind == "feature-matching" and cfg.l_perp > 0)
            if need_d:
                union = _union(mask)
                matching = self.perceptual_kind == "feature-matching" and cfg.l_perp > 0
                d_in = self.d_input(pred, mask)
                if matching:  # one forward for both: spectral norm's power step must not differ between them
                    d_in = torch.cat([d_in, self.d_input(y, mask)], dim=0)
                with _frozen(self.discriminator):
                    out = self.discriminator.forward_features(d_in)
                B = pred.shape[0]
                if cfg.l_adv > 0:
                    adv = 0.5 * (bce_logits(out.image_logit[:B], 1.0) + bce_logits(out.pixel_logit[:B], 1.0, union))
                    loss = loss + cfg.l_adv * adv
                    logs["g/adv"] = adv
                if matching:
                    fake = [f[:B] for f in out.features]
                    real = [f[B:] for f in out.features]
                    perp = feature_matching(fake, real, union)
                    loss = loss + cfg.l_perp * perp
                    logs["g/perp"] = perp
            if self._vgg is not None and cfg.l_perp > 0:
                rgb_p, h_p = image_units(pred * mask.to(pred.dtype))
                rgb_t, h_t = image_units(y * mask.to(y.dtype))
                perp_rgb = self._vgg(rgb_p, rgb_t, mask[:, 0:1])
                perp_h = self._vgg(h_p, h_t, mask[:, 3:4])
                perp = perp_rgb + perp_h
                loss = loss + cfg.l_perp * perp
                logs.update({"g/perp": perp, "g/perp_rgb": perp_rgb, "g/perp_h": perp_h})
        logs["g/loss"] = loss
        return loss, _floats(logs)

    def discriminator_loss(
        self, pred: torch.Tensor, batch: ModelBatch, step: int
    ) -> tuple[torch.Tensor | None, dict[str, float]]:
        """Discriminator loss (``None`` during the warm-up) for the detached ``pred`` and its logs."""
        if not self.adversarial_active(step):
            return None, {}
        y, mask = batch.y, batch.mask
        B = y.shape[0]
        union = _union(mask)
        real_in, fake_in = self.d_input(y, mask), self.d_input(pred.detach(), mask)
        shown = [real_in, fake_in]
        box = None
        if self.cfg.cutmix:
            gen = torch.Generator().manual_seed(0x5EED + int(step))  # same draw on resume and on every rank
            if torch.rand((), generator=gen).item() < self.cfg.cutmix_prob:
                box = cutmix_box(B, y.shape[-2:], gen).to(device=y.device, dtype=real_in.dtype)
                shown.append(box * real_in + (1.0 - box) * fake_in)
        # One forward for everything: every part sees the same spectral-norm power step.
        img, pix = self.discriminator(torch.cat(shown, dim=0))
        img_r, img_f, pix_r, pix_f = img[:B], img[B : 2 * B], pix[:B], pix[B : 2 * B]
        loss = 0.5 * (
            bce_logits(img_r, 1.0) + bce_logits(img_f, 0.0) + bce_logits(pix_r, 1.0, union) + bce_logits(pix_f, 0.0, union)
        )
        logs = {
            "d/img_real": img_r.mean(), "d/img_fake": img_f.mean(),
            "d/pix_real": masked_mean(pix_r, union), "d/pix_fake": masked_mean(pix_f, union),
        }
        if box is not None:
            # Schonfeld et al.: the mix is fake for the image head, the box is the pixel head's target,
            # and the pixel logits of the mix should be the mix of the pixel logits.
            img_m, pix_m = img[2 * B :], pix[2 * B :]
            cons = masked_mean((pix_m - (box * pix_r + (1.0 - box) * pix_f)).pow(2), union)
            mix_loss = 0.5 * (bce_logits(img_m, 0.0) + bce_logits(pix_m, box, union)) + cons
            loss = loss + mix_loss
            logs["d/cutmix"] = mix_loss
            logs["d/cutmix_cons"] = cons
        logs["d/loss"] = loss
        return loss, _floats(logs)


def cutmix_box(batch: int, size: tuple[int, int] | torch.Size, gen: torch.Generator) -> torch.Tensor:
    """``(B, 1, H, W)`` CutMix masks: 0 inside one random box per sample (the fake part), 1 outside;
    the box's area share is uniform in [0, 1] (Yun et al.)."""
    H, W = int(size[0]), int(size[1])
    out = torch.ones(batch, 1, H, W)
    for b in range(batch):
        lam, cy, cx = torch.rand(3, generator=gen).tolist()
        side = (1.0 - lam) ** 0.5
        bh, bw = round(side * H), round(side * W)
        y0, x0 = int(cy * H) - bh // 2, int(cx * W) - bw // 2
        out[b, :, max(y0, 0) : max(y0 + bh, 0), max(x0, 0) : max(x0 + bw, 0)] = 0.0
    return out


def _union(mask: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)``: 1 where the label observed RGB or height."""
    return torch.maximum(mask[:, 0:1], mask[:, 3:4])


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Record no gradient for ``module``'s parameters (inputs still get theirs)."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags, strict=True):
            p.requires_grad_(flag)


def _floats(logs: dict[str, torch.Tensor]) -> dict[str, float]:
    """Tensors -> floats with one device sync."""
    values = torch.stack([v.detach().float().reshape(()) for v in logs.values()]).tolist()
    return dict(zip(logs, values, strict=True))
