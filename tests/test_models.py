"""Generators: registry, shapes on odd sizes, gradients, parameter-count bars, late fusion, and the
Bayes-UNet/e2 pieces against slow obvious references (attention formula, locality, causality of
the prediction step, strip / full-map equivalence)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dbff.errors import InputError
from dbff.models import create_model, model_names, proximal_px_for
from dbff.models.bayes import LocalCrossAttention, column_encoding
from dbff.models.unet import HEIGHT_CHANNELS, RGB_CHANNELS


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: a second thread only adds waiting on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SMALL_KW = {"bayes-unet-e2": {"proximal_px": 64}}
"""Per-model arguments for the small test inputs (the default split, 304 px, needs wider maps)."""


def _small(name: str, **kw) -> torch.nn.Module:
    torch.manual_seed(0)
    return create_model(name, base_channels=4, **{**SMALL_KW.get(name, {}), **kw})


def test_registry_names_and_errors():
    assert model_names() == ["unet", "unet-e2", "bayes-unet-e2"]
    with pytest.raises(InputError, match="unet, unet-e2, bayes-unet-e2"):
        create_model("resnet")
    with pytest.raises(InputError, match="base_channels"):
        create_model("unet", widht=3)


@pytest.mark.parametrize("name", model_names())
def test_model_shapes_and_gradients(name):
    """Odd sizes: output matches the input's H, W; encode's stages match stage_channels and
    ceil(H / 2^k); a loss reaches every parameter; config rebuilds the same architecture."""
    model = _small(name)
    x = torch.randn(1, 6, 50, 180)  # neither a multiple of the stride
    y = model(x)
    assert y.shape == (1, 4, 50, 180)
    feats = model.encode(x)
    assert len(feats) == 5 == len(model.stage_channels)
    for k, (f, c) in enumerate(zip(feats, model.stage_channels)):
        assert f.shape == (1, c, math.ceil(50 / 2**k), math.ceil(180 / 2**k)), k
    y.square().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []
    rebuilt = create_model(model.name, **model.config)
    rebuilt.load_state_dict(model.state_dict())  # same keys and shapes
    assert rebuilt.parameter_count() == model.parameter_count()


@pytest.mark.parametrize("name", model_names())
def test_bf16_autocast_runs(name):
    model = _small(name).eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        y = model(torch.randn(1, 6, 40, 150))
    assert y.shape == (1, 4, 40, 150) and torch.isfinite(y.float()).all()


def test_parameter_count_bars():
    """Defaults (base 16): UNet/e2 within 15 % of UNet, Bayes-UNet/e2 within 15 % of UNet/e2."""
    n = {name: create_model(name).parameter_count() for name in model_names()}
    assert abs(n["unet-e2"] / n["unet"] - 1) <= 0.15, n
    assert abs(n["bayes-unet-e2"] / n["unet-e2"] - 1) <= 0.15, n


def test_e2_halves_are_late_fusion():
    """The RGB half never sees height and vice versa (their features stay apart until the decoder)."""
    model = _small("unet-e2").eval()
    x = torch.randn(1, 6, 32, 48)
    x2 = x.clone()
    x2[:, list(HEIGHT_CHANNELS)] += 1.0
    with torch.no_grad():
        a, b = model.encode(x), model.encode(x2)
    for fa, fb in zip(a, b):
        c = fa.shape[1] // 2
        torch.testing.assert_close(fa[:, :c], fb[:, :c])  # RGB half unchanged
        assert not torch.allclose(fa[:, c:], fb[:, c:])
    assert set(RGB_CHANNELS) | set(HEIGHT_CHANNELS) == set(range(6))


def test_proximal_split_snaps_to_stride():
    assert proximal_px_for(300) == 304 and proximal_px_for(60) == 64 and proximal_px_for(64) == 64
    assert create_model("bayes-unet-e2", proximal_px=300).config["proximal_px"] == 304
    assert create_model("bayes-unet-e2").config["proximal_px"] == 304
    model = _small("bayes-unet-e2")
    with pytest.raises(InputError, match="proximal_px=64"):
        model(torch.zeros(1, 6, 32, 64))


def test_column_encoding_formula():
    enc = column_encoding(torch.tensor([0, 3, 17]), 8)
    for i, c in enumerate([0, 3, 17]):
        for m in range(4):
            f = 10000.0 ** (-m / 4)
            assert enc[i, m].item() == pytest.approx(math.sin(c * f), abs=1e-6)
            assert enc[i, 4 + m].item() == pytest.approx(math.cos(c * f), abs=1e-6)


def _reference_attention(att: LocalCrossAttention, psi, theta, q_col0, k_col0):
    """Explicit loops over queries: softmax(q . k / sqrt(d)) theta over the lateral window."""
    b, d, hl, lq = psi.shape
    lk = theta.shape[-1]
    r = att.window_rows // 2
    wq, bq, wk = att.q_proj.weight, att.q_proj.bias, att.k_proj.weight
    out = torch.zeros_like(psi)
    for bi in range(b):
        for i in range(hl):
            for c in range(lq):
                q = wq @ (psi[bi, :, i, c] + column_encoding(torch.tensor([q_col0 + c]), d)[0]) + bq
                scores, values = [], []
                for j in range(max(0, i - r), min(hl, i + r + 1)):
                    for c2 in range(lk):
                        pe = column_encoding(torch.tensor([k_col0 + c2]), d)[0] + att.lateral[j - i + r]
                        k = wk @ (theta[bi, :, j, c2] + pe)
                        scores.append(torch.dot(q, k) / math.sqrt(d))
                        values.append(theta[bi, :, j, c2])
                w = torch.softmax(torch.stack(scores), dim=0)
                out[bi, :, i, c] = (w[:, None] * torch.stack(values)).sum(0)
    return out


def test_local_attention_matches_reference_and_is_local():
    torch.manual_seed(1)
    att = LocalCrossAttention(8, window_rows=3)
    psi, theta = torch.randn(2, 8, 6, 4), torch.randn(2, 8, 6, 5)
    with torch.no_grad():
        got = att(psi, theta, 2, 2)
        want = _reference_attention(att, psi, theta, 2, 2)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        # Keys outside a query's window (rows |j - i| > 1) do not affect it.
        theta2 = theta.clone()
        theta2[:, :, 4:] += 5.0
        got2 = att(psi, theta2, 2, 2)
    torch.testing.assert_close(got2[:, :, :3], got[:, :, :3])
    assert not torch.allclose(got2[:, :, 3], got[:, :, 3])


def test_attention_span_same_on_strip_and_full_map():
    """Interior rows of a strip (window inside the strip) see exactly the full map's keys."""
    torch.manual_seed(2)
    att = LocalCrossAttention(16, window_rows=5)
    psi, theta = torch.randn(1, 16, 24, 7), torch.randn(1, 16, 24, 9)
    with torch.no_grad():
        full = att(psi, theta, 3, 3)
        strip = att(psi[:, :, 6:16], theta[:, :, 6:16], 3, 3)  # rows 6..15
    torch.testing.assert_close(strip[:, :, 2:8], full[:, :, 8:14], rtol=1e-5, atol=1e-6)


def test_prediction_depends_only_on_proximal_columns():
    model = _small("bayes-unet-e2").eval()
    x = torch.randn(1, 6, 40, 200)
    x2 = x.clone()
    x2[..., 64:] = torch.randn_like(x2[..., 64:])
    with torch.no_grad():
        a, b = model.latents(x), model.latents(x2)
    assert a.col0 == 4 and a.psi.shape[-1] == math.ceil(200 / 16) - 4
    torch.testing.assert_close(a.psi, b.psi)
    assert not torch.allclose(a.theta, b.theta)
    # ... and the proximal input does drive it.
    x3 = x.clone()
    x3[..., :64] += 1.0
    with torch.no_grad():
        assert not torch.allclose(model.latents(x3).psi, a.psi)


PAPER_SHAPES = [(name, (256, 1500), "strip") for name in model_names()] + [("bayes-unet-e2", (1500, 1500), "full-map")]
"""Every model on a training strip; the full map for Bayes-UNet/e2, whose split at the proximal
columns is the only shape logic beyond the padding to the stride that all models share."""


@pytest.mark.slow
@pytest.mark.parametrize("name, shape", [p[:2] for p in PAPER_SHAPES], ids=[f"{n}-{i}" for n, _, i in PAPER_SHAPES])
def test_paper_grid_shapes(name, shape):
    """Default models on a 2 cm training strip and on the full 30 m x 30 m map, in the precision
    dbff picks for this CPU (bf16 where it is native; emulated bf16 would take minutes here)."""
    from dbff.hardware import resolve_precision

    model = create_model(name).eval()
    bf16 = resolve_precision("auto", "cpu").bf16
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        y = model(torch.randn(1, 6, *shape))
    assert y.shape == (1, 4, *shape) and torch.isfinite(y.float()).all()


def _slow_fill(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Per-cell reference of the pull-push prior: the mean of the observed cells of the smallest
    aligned 2^k block holding the cell that has any."""
    H, W = m.shape
    out = np.zeros_like(v)
    for r in range(H):
        for c in range(W):
            if m[r, c]:
                out[r, c] = v[r, c]
                continue
            k = 1
            while True:
                s = 2**k
                r0, c0 = (r // s) * s, (c // s) * s
                blk = m[r0:r0 + s, c0:c0 + s]
                if blk.any():
                    out[r, c] = v[r0:r0 + s, c0:c0 + s][blk].mean()
                    break
                if s >= max(H, W):
                    break
                k += 1
    return out


def test_pull_push_fill_matches_a_per_cell_reference():
    from dbff.models.blocks import pull_push_fill

    rng = np.random.default_rng(0)
    for H, W, p in ((7, 13, 0.1), (16, 16, 0.02), (5, 9, 0.5)):
        v = rng.normal(size=(H, W))
        m = rng.random((H, W)) < p
        m[0, 0] = True
        got = pull_push_fill(torch.from_numpy(v)[None, None], torch.from_numpy(m)[None, None].float())[0, 0].double()
        assert np.allclose(got.numpy(), _slow_fill(v, m), atol=1e-6)
    empty = pull_push_fill(torch.ones(1, 2, 4, 4), torch.zeros(1, 1, 4, 4))
    assert torch.equal(empty, torch.zeros_like(empty))


@pytest.mark.parametrize("name", ["unet", "bayes-unet-e2"])
def test_fill_prior_is_the_untrained_floor(name):
    """With the network's contribution zeroed, the model returns exactly the prior: observed cells
    keep their input values."""
    kw = {"base_channels": 4} | ({"proximal_px": 32} if name == "bayes-unet-e2" else {})
    model = create_model(name, **kw)
    last = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    x = torch.zeros(1, 6, 20, 80)
    x[:, 4, ::3, ::5] = 1
    x[:, :3, ::3, ::5] = 0.5
    x[:, 5, 1::4, ::7] = 1
    x[:, 3, 1::4, ::7] = -0.25
    with torch.no_grad():
        y = model(x)
    assert torch.allclose(y[:, :3][x[:, 4:5].expand(-1, 3, -1, -1) > 0], torch.tensor(0.5))
    assert torch.allclose(y[:, 3][x[:, 5] > 0], torch.tensor(-0.25))


# ----------------------------------------------------------------- options of issue 11 (default off)


def _sparse_input(shape=(2, 6, 40, 200), seed=3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = (torch.rand(shape[0], 2, *shape[2:], generator=g) < 0.3).float()
    y = torch.rand(shape[0], 4, *shape[2:], generator=g) * 2 - 1
    return torch.cat([y[:, :3] * obs[:, :1], y[:, 3:] * obs[:, 1:], obs], dim=1)


@pytest.mark.parametrize("name", model_names())
def test_input_blend_against_a_hand_computed_head(name):
    """With the head's weights zeroed, the output is the head's bias ``b`` in the holes and
    ``c * input + (1 - c) * b`` where the input saw the cell, ``c = sigmoid(bias of the confidence)``."""
    model = _small(name, fill_prior=False, input_blend=True).eval()
    head = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)][-1]
    assert head.out_channels == 6 and model.head_channels == 6
    b = torch.tensor([0.1, -0.2, 0.3, -0.4])
    conf_logit = torch.tensor([math.log(0.25 / 0.75), math.log(0.8 / 0.2)])  # c = 0.25 (RGB), 0.8 (height)
    torch.nn.init.zeros_(head.weight)
    with torch.no_grad():
        head.bias.copy_(torch.cat([b, conf_logit]))
    x = _sparse_input()
    with torch.no_grad():
        y = model(x)
    assert y.shape == (2, 4, 40, 200)
    want = b.view(1, 4, 1, 1).expand(2, 4, 40, 200).clone()
    for ch, seen, c in ((0, 4, 0.25), (1, 4, 0.25), (2, 4, 0.25), (3, 5, 0.8)):
        m = x[:, seen] > 0.5
        want[:, ch][m] = c * x[:, ch][m] + (1 - c) * b[ch]
    torch.testing.assert_close(y, want, atol=1e-6, rtol=0)


def test_input_blend_adds_two_head_channels_and_nothing_else():
    plain, blended = _small("unet"), _small("unet", input_blend=True)
    assert plain.head_channels == 4 and blended.head_channels == 6
    head = [n for n, m in plain.named_modules() if isinstance(m, torch.nn.Conv2d)][-1]
    a, b = plain.state_dict(), blended.state_dict()
    assert set(a) == set(b)
    differ = {k: (tuple(a[k].shape), tuple(b[k].shape)) for k in a if a[k].shape != b[k].shape}
    assert differ == {f"{head}.weight": ((4, *a[f"{head}.weight"].shape[1:]), (6, *a[f"{head}.weight"].shape[1:])),
                      f"{head}.bias": ((4,), (6,))}


def test_residual_update_passes_the_prediction_through():
    """``update="residual"``: chi = psi + gain * attention. A gain of 0 gives chi = psi exactly; a
    gain of 1 gives psi plus the attention output."""
    model = _small("bayes-unet-e2", update="residual", latent_dim=8).eval()
    x = _sparse_input()
    torch.nn.init.zeros_(model.gain.weight)
    captured = {}
    model.update.register_forward_hook(lambda m, i, out: captured.__setitem__("att", out))
    for bias, gain in ((-60.0, 0.0), (60.0, 1.0)):
        torch.nn.init.constant_(model.gain.bias, bias)
        with torch.no_grad():
            lat = model.latents(x)
        torch.testing.assert_close(lat.chi, lat.psi + gain * captured["att"], atol=1e-6, rtol=0)
    assert model.fuse.in_channels == 8  # fuse(chi), not fuse([psi, chi])
    assert _small("bayes-unet-e2", latent_dim=8).fuse.in_channels == 16
    with pytest.raises(InputError, match="update 'kalman' is not one of"):
        _small("bayes-unet-e2", update="kalman")


def test_distal_skip_dropout_drops_whole_samples_in_training_only():
    """In training, a dropped sample's forward equals the forward with its distal skips zeroed (the
    ablation, itself checked against a removal by hand in test_ablation); a kept sample's equals
    the intact forward; in eval the option changes nothing. (GroupNorm: no mode-dependent layers.)"""
    from dbff.evaluation.ablation import ablated

    x = _sparse_input(shape=(1, 6, 40, 200))
    ref = _small("bayes-unet-e2").eval()
    drop = _small("bayes-unet-e2", distal_skip_dropout=0.5)
    drop.load_state_dict(ref.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(drop.eval()(x), ref(x), atol=0, rtol=0)
        with ablated(ref, "distal-skips=0"):
            zeroed = ref(x)
        intact = ref(x)
        drop.train()
        outcomes = set()
        for seed in range(12):
            torch.manual_seed(seed)
            keep = bool(torch.rand(1) >= 0.5)  # the draw the forward makes first
            torch.manual_seed(seed)
            torch.testing.assert_close(drop(x), intact if keep else zeroed, atol=1e-5, rtol=0)
            outcomes.add(keep)
        assert outcomes == {True, False}
    with pytest.raises(InputError, match="distal_skip_dropout must lie in"):
        _small("bayes-unet-e2", distal_skip_dropout=1.0)


@torch.no_grad()
def test_distal_skip_gate_against_a_gate_computed_by_hand():
    """``distal_skip_gate``: the decoder's distal skips are the encoder's times the sigmoid of a 1x1
    conv of the fused latent upsampled bilinearly to each skip (computed here in the other order:
    upsample first, then the conv). Gates forced open give the ungated model's forward; forced
    shut, the forward with the distal skips zeroed."""
    from dbff.evaluation.ablation import ablated

    x = _sparse_input()
    model = _small("bayes-unet-e2", distal_skip_gate=True, latent_dim=8).eval()
    for g in model.skip_gates:  # a gate that varies across the map
        torch.nn.init.normal_(g.bias, std=0.5)
    seen = {}
    model.fuse.register_forward_hook(lambda m, i, out: seen.__setitem__("distal", out))
    model.decoder.register_forward_pre_hook(lambda m, args: seen.__setitem__("skips", [f.clone() for f in args[0][:-1]]))
    xin, _ = model._prepare(x)
    f_d = model.encoder(xin[..., model.proximal_px:])
    model(x)
    for k, (gate, got) in enumerate(zip(model.skip_gates, seen["skips"])):
        p = model.proximal_px // 2**k
        up = torch.nn.functional.interpolate(seen["distal"], size=f_d[k].shape[-2:], mode="bilinear", align_corners=False)
        want = f_d[k] * torch.sigmoid(torch.nn.functional.conv2d(up, gate.weight, gate.bias))
        torch.testing.assert_close(got[..., p:], want, atol=1e-5, rtol=1e-5)
        assert got[..., p:].std() > 0
    plain = _small("bayes-unet-e2", latent_dim=8).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("skip_gates.")})
    for bias, want in ((60.0, plain(x)), (-60.0, None)):
        for g in model.skip_gates:
            torch.nn.init.zeros_(g.weight)
            torch.nn.init.constant_(g.bias, bias)
        if want is None:
            with ablated(model, "distal-skips=0"):
                want = model(x)
        torch.testing.assert_close(model(x), want, atol=1e-5, rtol=1e-5)
    assert "skip_gates.0.weight" not in plain.state_dict()  # off by default: old checkpoints load
