"""GAN losses: masked L1, the UNet discriminator, adversarial terms against the BCE formula, the
warm-up, masking before D and the perceptual net, and the choice of perceptual net."""

from __future__ import annotations

import logging
import math

import pytest
import torch
from torch import nn
from torch.nn.utils import parametrize

from dbff.config import from_dict
from dbff.dataset.tensors import ModelBatch
from dbff.errors import InputError
from dbff.models.discriminator import DiscriminatorOutput, UNetDiscriminator
from dbff.models.perceptual import VGG16_FILE, VGGPerceptual, feature_matching
from dbff.training.losses import GanLoss, LossConfig, cutmix_box, masked_l1
from test_weights import write_published_vgg16

torch.set_num_threads(2)


@pytest.fixture
def torch_home(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    return tmp_path / "torch_home"


def _batch(B=2, H=12, W=19, seed=0) -> ModelBatch:
    gen = torch.Generator().manual_seed(seed)
    ms = (torch.rand(B, 1, H, W, generator=gen) > 0.4).float()
    ml = (torch.rand(B, 1, H, W, generator=gen) > 0.5).float()
    mask = torch.cat([ms, ms, ms, ml], dim=1)
    y = (torch.rand(B, 4, H, W, generator=gen) * 2 - 1) * mask
    return ModelBatch(x=torch.zeros(B, 6, H, W), y=y, mask=mask)


def _bce1(logit):  # -log sigmoid(l), written out
    return -torch.log(1.0 / (1.0 + torch.exp(-logit.double())))


def _bce0(logit):  # -log (1 - sigmoid(l))
    return -torch.log(1.0 - 1.0 / (1.0 + torch.exp(-logit.double())))


# -- reconstruction ---------------------------------------------------------------------------


def test_masked_l1_hand_computed_and_blind_to_unobserved_cells():
    # One sample, 1 x 3 map. RGB observed at cells 0 and 2, height at cell 1 only.
    y = torch.zeros(1, 4, 1, 3)
    pred = torch.tensor([[[[1.0, 9.0, -1.0]], [[0.5, 9.0, 0.0]], [[0.0, 9.0, 2.0]], [[9.0, -0.5, 9.0]]]])
    pred.requires_grad_(True)
    mask = torch.tensor([[[[1.0, 0, 1]], [[1, 0, 1]], [[1, 0, 1]], [[0, 1.0, 0]]]])
    batch = ModelBatch(x=torch.zeros(1, 6, 1, 3), y=y, mask=mask)
    loss_fn = GanLoss(LossConfig(perceptual="none", warmup_steps=10, d_base_channels=4))
    loss, logs = loss_fn.generator_loss(pred, batch, step=0)
    rgb = (1 + 0.5 + 0 + 1 + 0 + 2) / 6  # observed RGB entries: |1|, |.5|, |0|, |-1|, |0|, |2|
    h = 0.5
    assert logs["g/rec_rgb"] == pytest.approx(rgb)
    assert logs["g/rec_h"] == pytest.approx(h)
    assert loss.item() == pytest.approx((rgb + h) / 2)
    loss.backward()
    assert torch.all(pred.grad[mask == 0] == 0)
    assert masked_l1(pred, y, torch.zeros_like(mask)).item() == 0.0  # nothing observed: 0, not NaN


# -- discriminator ----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(2, 17, 31), (1, 5, 3), (1, 33, 16)])
def test_discriminator_shapes_any_size(shape):
    B, H, W = shape
    d = UNetDiscriminator(in_channels=6, base_channels=4)
    img, pix = d(torch.randn(B, 6, H, W))
    assert img.shape == (B,) and pix.shape == (B, 1, H, W)
    out = d.forward_features(torch.randn(B, 6, H, W))
    sizes = [tuple(f.shape[-2:]) for f in out.features]
    down = [(-(-H // 2**k), -(-W // 2**k)) for k in range(d.depth + 1)]
    assert sizes == down + down[-2::-1]


def test_spectral_norm_on_every_conv_and_linear():
    d = UNetDiscriminator(in_channels=6, base_channels=4)
    layers = [m for m in d.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    assert len(layers) == 1 + 3 * 4 + 1 + 3 * 4 + 1
    for m in layers:
        assert parametrize.is_parametrized(m, "weight")
        assert [type(p).__name__ for p in m.parametrizations.weight] == ["_SpectralNorm"]


# -- adversarial terms against the formula ----------------------------------------------------


class FixedD(nn.Module):
    """Returns fixed logits and records what it was shown."""

    def __init__(self, img, pix):
        super().__init__()
        self.img, self.pix, self.seen = img, pix, []

    def forward_features(self, y):
        self.seen.append(y.detach().clone())
        return DiscriminatorOutput(self.img, self.pix, [y])

    def forward(self, y):
        out = self.forward_features(y)
        return out.image_logit, out.pixel_logit


def test_discriminator_and_generator_loss_match_bce_formula():
    batch = _batch(B=2, H=4, W=5)
    union = torch.maximum(batch.mask[:, 0:1], batch.mask[:, 3:4])
    gen = torch.Generator().manual_seed(1)
    img = torch.randn(4, generator=gen) * 2
    pix = torch.randn(4, 1, 4, 5, generator=gen) * 2
    loss_fn = GanLoss(LossConfig(perceptual="none", warmup_steps=0, l_adv=0.3, l_rec=2.0, d_base_channels=4))
    loss_fn.discriminator = FixedD(img, pix)  # real first, then fake (one batch)
    pred = torch.rand(2, 4, 4, 5)
    d_loss, logs = loss_fn.discriminator_loss(pred, batch, step=0)

    def pix_mean(v, w):
        return (v * w).sum() / w.sum()

    expect_d = 0.5 * (
        _bce1(img[:2]).mean() + _bce0(img[2:]).mean() + pix_mean(_bce1(pix[:2]), union) + pix_mean(_bce0(pix[2:]), union)
    )
    assert d_loss.item() == pytest.approx(expect_d.item(), rel=1e-5)
    assert logs["d/loss"] == pytest.approx(expect_d.item(), rel=1e-5)

    loss_fn.discriminator = FixedD(img[2:], pix[2:])
    g_loss, logs = loss_fn.generator_loss(pred, batch, step=0)
    rec = 0.5 * (masked_l1(pred[:, :3], batch.y[:, :3], batch.mask[:, :3]) + masked_l1(pred[:, 3:], batch.y[:, 3:], batch.mask[:, 3:]))
    adv = 0.5 * (_bce1(img[2:]).mean() + pix_mean(_bce1(pix[2:]), union))
    assert logs["g/adv"] == pytest.approx(adv.item(), rel=1e-5)
    assert g_loss.item() == pytest.approx(2.0 * rec.item() + 0.3 * adv.item(), rel=1e-5)


def test_warmup_switches_adversarial_terms_on_at_the_step():
    batch = _batch()
    loss_fn = GanLoss(LossConfig(perceptual="feature-matching", warmup_steps=3, d_base_channels=4))
    pred = torch.rand_like(batch.y)
    assert [loss_fn.adversarial_active(s) for s in (0, 2, 3, 10)] == [False, False, True, True]
    d_loss, d_logs = loss_fn.discriminator_loss(pred, batch, step=2)
    assert d_loss is None and d_logs == {}
    loss, logs = loss_fn.generator_loss(pred, batch, step=2)
    assert "g/adv" not in logs and "g/perp" not in logs and loss.item() == pytest.approx(logs["g/rec"])
    loss, logs = loss_fn.generator_loss(pred, batch, step=3)
    assert "g/adv" in logs and "g/perp" in logs and loss.item() > logs["g/rec"]
    d_loss, _ = loss_fn.discriminator_loss(pred, batch, step=3)
    assert d_loss is not None and math.isfinite(d_loss.item())


def test_generator_step_leaves_no_gradient_on_discriminator():
    batch = _batch()
    loss_fn = GanLoss(LossConfig(perceptual="feature-matching", warmup_steps=0, d_base_channels=4))
    pred = torch.rand_like(batch.y, requires_grad=True)
    loss, _ = loss_fn.generator_loss(pred, batch, step=0)
    loss.backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    assert all(p.grad is None and p.requires_grad for p in loss_fn.discriminator.parameters())


# -- masking ----------------------------------------------------------------------------------


def test_prediction_differing_only_in_unobserved_cells():
    batch = _batch(seed=3)
    noise = torch.randn_like(batch.y) * 5
    pred = (batch.y + noise * (1 - batch.mask)).requires_grad_(True)  # wrong only in label holes
    loss_fn = GanLoss(LossConfig(perceptual="feature-matching", warmup_steps=0, d_base_channels=4))
    real_d = loss_fn.discriminator
    spy_g = loss_fn.discriminator = FixedD(torch.zeros(4), torch.zeros(4, 1, *batch.y.shape[-2:]))
    _, logs = loss_fn.generator_loss(pred, batch, step=0)
    assert logs["g/rec"] == 0.0
    spy_d = loss_fn.discriminator = FixedD(torch.zeros(4), torch.zeros(4, 1, *batch.y.shape[-2:]))
    loss_fn.discriminator_loss(pred, batch, step=0)
    shown_fake, shown_real = spy_g.seen[0].chunk(2)  # generator step: prediction and label (feature matching)
    real_in, fake_in = spy_d.seen[0].chunk(2)  # discriminator step: one batch, real first
    assert torch.equal(shown_fake, shown_real) and torch.equal(shown_fake, real_in) and torch.equal(fake_in, real_in)
    assert shown_fake.shape[1] == 6  # masked r, g, b, h + stereo and LiDAR label masks
    # With the real discriminator: no term of the generator loss reaches the holes.
    loss_fn.discriminator = real_d
    loss, logs = loss_fn.generator_loss(pred, batch, step=0)
    loss.backward()
    assert logs["g/perp"] == pytest.approx(0.0, abs=1e-6)
    assert torch.all(pred.grad[batch.mask == 0] == 0)


# -- perceptual terms -------------------------------------------------------------------------


def test_lpips_style_distance_hand_computed():
    identity = lambda x: [x]  # noqa: E731 - features = the image itself
    p = torch.tensor([[[[3.0, 1.0]], [[4.0, 0.0]], [[0.0, 0.0]]]])  # cells: (3,4,0)/5 and (1,0,0)
    t = torch.tensor([[[[0.0, 0.0]], [[5.0, 0.0]], [[0.0, 2.0]]]])  # cells: (0,1,0) and (0,0,1)
    mask = torch.tensor([[[[1.0, 1.0]]]])
    d0 = (0.6 - 0) ** 2 + (0.8 - 1) ** 2
    d1 = 1.0 + 1.0
    assert VGGPerceptual(identity)(p, t, mask).item() == pytest.approx((d0 + d1) / 2, rel=1e-6)
    assert VGGPerceptual(identity)(p, t, torch.tensor([[[[1.0, 0.0]]]])).item() == pytest.approx(d0, rel=1e-6)


def test_feature_matching_hand_computed():
    real = [torch.tensor([[[[2.0, -2.0]]]])]
    fake = [torch.tensor([[[[1.0, 0.0]]]])]
    mask = torch.ones(1, 1, 1, 2)
    # mean |f - r| = (1 + 2) / 2, divided by mean |r| = 2
    assert feature_matching(fake, real, mask).item() == pytest.approx(0.75)


def test_auto_without_weights_falls_back_loudly(torch_home, caplog):
    with caplog.at_level(logging.WARNING, logger="dbff.training.losses"):
        loss_fn = GanLoss(LossConfig(perceptual="auto", d_base_channels=4))
    assert loss_fn.perceptual_kind == "feature-matching"
    assert "no VGG16 weights found" in loss_fn.describe()["perceptual"]
    text = caplog.text
    assert VGG16_FILE in text and str(torch_home / "hub" / "checkpoints") in text


def test_vgg16_chosen_without_weights_is_an_error(torch_home, tmp_path):
    with pytest.raises(InputError, match=VGG16_FILE):
        GanLoss(LossConfig(perceptual="vgg16"))
    with pytest.raises(InputError, match="missing.pth"):
        GanLoss(LossConfig(perceptual="auto", perceptual_weights=str(tmp_path / "missing.pth")))


def test_auto_uses_vgg16_from_torch_home(torch_home):
    path = torch_home / "hub" / "checkpoints" / VGG16_FILE
    write_published_vgg16(path)
    loss_fn = GanLoss(LossConfig(perceptual="auto", warmup_steps=0, d_base_channels=4))
    assert loss_fn.perceptual_kind == "vgg16"
    assert loss_fn.describe()["perceptual"].startswith(f"vgg16 ({path}")
    # The frozen VGG is not training state, but follows .to().
    assert not any(k.startswith("_vgg") for k in loss_fn.state_dict())
    assert all(not k.startswith("_vgg") for k, _ in loss_fn.named_parameters())
    loss_fn.to(torch.float64)
    assert next(loss_fn._vgg.parameters()).dtype == torch.float64
    loss_fn.to(torch.float32)

    batch = _batch(B=1, H=16, W=20, seed=5)
    pred = (batch.y + torch.randn_like(batch.y) * (1 - batch.mask)).requires_grad_(True)
    loss, logs = loss_fn.generator_loss(pred, batch, step=0)
    assert logs["g/perp_rgb"] == pytest.approx(0.0, abs=1e-6) and logs["g/perp_h"] == pytest.approx(0.0, abs=1e-6)
    loss.backward()
    assert torch.all(pred.grad[batch.mask == 0] == 0)
    other = (batch.y + 0.3 * torch.randn_like(batch.y)).requires_grad_(True)
    _, logs = loss_fn.generator_loss(other, batch, step=0)
    assert logs["g/perp_rgb"] > 0 and logs["g/perp_h"] > 0


# -- CutMix and config ------------------------------------------------------------------------


def test_cutmix_box_and_determinism():
    box = cutmix_box(3, (20, 30), torch.Generator().manual_seed(4))
    assert box.shape == (3, 1, 20, 30) and set(box.unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(box, cutmix_box(3, (20, 30), torch.Generator().manual_seed(4)))
    batch = _batch()
    pred = torch.rand_like(batch.y)
    loss_fn = GanLoss(LossConfig(perceptual="none", warmup_steps=0, cutmix=True, cutmix_prob=1.0, d_base_channels=4))
    a, logs = loss_fn.discriminator_loss(pred, batch, step=7)
    assert "d/cutmix" in logs and "d/cutmix_cons" in logs and a.item() > logs["d/cutmix"] > 0
    loss_fn.cfg.cutmix_prob = 0.0
    _, logs = loss_fn.discriminator_loss(pred, batch, step=7)
    assert "d/cutmix" not in logs


def test_cutmix_terms_match_formula():
    batch = _batch(B=2, H=6, W=7, seed=2)
    union = torch.maximum(batch.mask[:, 0:1], batch.mask[:, 3:4])
    gen = torch.Generator().manual_seed(8)
    img, pix = torch.randn(6, generator=gen), torch.randn(6, 1, 6, 7, generator=gen)
    loss_fn = GanLoss(LossConfig(perceptual="none", warmup_steps=0, cutmix=True, cutmix_prob=1.0, d_base_channels=4))
    spy = loss_fn.discriminator = FixedD(img, pix)  # real, fake, mix in one batch
    pred = torch.rand_like(batch.y)
    loss, logs = loss_fn.discriminator_loss(pred, batch, step=11)
    draw = torch.Generator().manual_seed(0x5EED + 11)
    torch.rand((), generator=draw)  # the draw that decided to mix
    box = cutmix_box(2, (6, 7), draw)
    real_in, fake_in, mix_in = spy.seen[0].chunk(3)
    assert torch.equal(mix_in, box * real_in + (1 - box) * fake_in)

    def wmean(v):
        return (v * union).sum() / union.sum()

    base = 0.5 * (_bce1(img[:2]).mean() + _bce0(img[2:4]).mean() + wmean(_bce1(pix[:2])) + wmean(_bce0(pix[2:4])))
    pix_target = box * _bce1(pix[4:]) + (1 - box) * _bce0(pix[4:])
    cons = wmean((pix[4:] - (box * pix[:2] + (1 - box) * pix[2:4])) ** 2)
    expect = base + 0.5 * (_bce0(img[4:]).mean() + wmean(pix_target)) + cons
    assert loss.item() == pytest.approx(expect.item(), rel=1e-5)
    assert logs["d/cutmix_cons"] == pytest.approx(cons.item(), rel=1e-5)


def test_loss_config_from_dict_checks_values():
    cfg = from_dict(LossConfig, {"perceptual": "feature-matching", "l_adv": 0.05}, "loss")
    assert cfg.perceptual == "feature-matching" and cfg.l_adv == 0.05
    with pytest.raises(InputError, match="loss.perceptual"):
        from_dict(LossConfig, {"perceptual": "alexnet"}, "loss")
    with pytest.raises(InputError, match="warmup_steps"):
        from_dict(LossConfig, {"warmup_steps": -1}, "loss")
