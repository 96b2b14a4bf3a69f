"""Ablations of a trained model, each against the same removal done another way by hand."""

from __future__ import annotations

import pytest
import torch

from dbff.errors import InputError
from dbff.evaluation.ablation import ablated, ablations_for
from dbff.models import create_model
from dbff.models.blocks import fill_prior, pad_to_stride

SHAPE = (1, 6, 40, 200)


def _bayes():
    torch.manual_seed(0)
    return create_model("bayes-unet-e2", base_channels=4, latent_dim=8, proximal_px=64).eval()


def _input():
    g = torch.Generator().manual_seed(1)
    obs = (torch.rand(SHAPE[0], 2, *SHAPE[2:], generator=g) < 0.5).float()
    y = torch.rand(SHAPE[0], 4, *SHAPE[2:], generator=g) * 2 - 1
    return torch.cat([y[:, :3] * obs[:, :1], y[:, 3:] * obs[:, 1:], obs], dim=1)


@torch.no_grad()
def test_each_bayes_ablation_equals_the_removal_done_by_hand():
    model, x = _bayes(), _input()
    intact = model(x)
    assert ablations_for(model) == ["prior-only", "no-fill-prior", "psi=0", "psi=mean", "chi=0", "distal-latent=0",
                                     "distal-skips=0"]

    def by_hand(patch) -> torch.Tensor:
        """The forward with one latent replaced, by overriding the submodule's forward itself."""
        module, fn = patch
        original = module.forward
        module.forward = lambda *a, **k: fn(original(*a, **k))
        try:
            return model(x)
        finally:
            del module.forward

    for name, patch in (("psi=0", (model.prediction, torch.zeros_like)),
                        ("psi=mean", (model.prediction, lambda o: o.mean(dim=(-2, -1), keepdim=True).expand_as(o))),
                        ("chi=0", (model.update, torch.zeros_like)),
                        ("distal-latent=0", (model.fuse, torch.zeros_like))):
        with ablated(model, name):
            got = model(x)
        assert torch.equal(got, by_hand(patch)), name
        assert not torch.allclose(got, intact), name

    # Distal skips: run the parts of the forward by hand and zero them.
    xin, prior = model._prepare(x)
    skips, latent5, _ = model._run(xin)
    cut = [s.clone() for s in skips]
    for k, s in enumerate(cut):
        s[..., model.proximal_px // 2**k:] = 0
    want = (model.decoder([*cut, latent5]) + prior)[..., :SHAPE[2], :SHAPE[3]]
    with ablated(model, "distal-skips=0"):
        assert torch.allclose(model(x), want, atol=1e-6)
    assert torch.equal(model(x), intact)  # every hook is gone


@torch.no_grad()
def test_prior_ablations_against_the_prior_and_a_model_built_without_it():
    model, x = _bayes(), _input()
    with ablated(model, "prior-only"):
        got = model(x)
    xp = pad_to_stride(x)
    assert torch.equal(got, fill_prior(xp, model._fill_regions(xp.shape[-1]))[..., :SHAPE[2], :SHAPE[3]])
    bare = create_model("bayes-unet-e2", **{**model.config, "fill_prior": False}).eval()
    bare.load_state_dict(model.state_dict())
    with ablated(model, "no-fill-prior"):
        assert torch.equal(model(x), bare(x))
    assert model.config["fill_prior"] is True


def test_unknown_ablation_lists_the_ones_that_apply():
    unet = create_model("unet", base_channels=4)
    assert ablations_for(unet) == ["prior-only", "no-fill-prior"]
    with pytest.raises(InputError, match=r"ablation 'psi=0' does not apply to unet; it has: prior-only, no-fill-prior"):
        with ablated(unet, "psi=0"):
            pass


def test_ablate_scores_every_part_on_a_store_and_pairs_it_with_the_intact_model(tiny_store, tmp_path):
    """A random Bayes-UNet/e2 as a checkpoint, on the tiny store: one row per ablation, each the
    same score as the removal run as its own predictor, and its paired change."""
    from dbff.dataset.store import DatasetStore
    from dbff.evaluation.ablation import ablate
    from dbff.evaluation.scoring import Method, score_methods
    from dbff.inference.checkpoints import CKPT_KEY
    from dbff.sections import EvalConfig

    grid = DatasetStore.open(tiny_store).grid
    torch.manual_seed(0)
    model = create_model("bayes-unet-e2", base_channels=4, latent_dim=8, proximal_px=64).eval()
    ckpt = tmp_path / "bayes.ckpt"
    torch.save({CKPT_KEY: {"step": 0}, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": {"model": model.name, "model_config": model.config, "train": {}, "grid": grid.to_dict()}},
               ckpt)
    cfg = EvalConfig(max_samples=3, precision="32")
    data = ablate(ckpt, [tiny_store], tmp_path / "ab", cfg, progress=False)
    label = data["tables"]["label"]
    assert list(label["mae"]) == ["intact", *ablations_for(model)] and label["samples"] == 3
    assert set(data["tables"]) == {"label", "truth"}

    def prior(x):
        xp = pad_to_stride(x)
        return fill_prior(xp, model._fill_regions(xp.shape[-1]))[..., :x.shape[-2], :x.shape[-1]]

    ref = score_methods([Method("prior", prior)], [tiny_store], cfg, progress=False).tables["label"].rows["prior"]
    assert label["mae"]["prior-only"]["rgb"]["all"] == pytest.approx(ref["rgb_mae"], rel=1e-9)
    assert label["mae"]["prior-only"]["height"]["all"] == pytest.approx(ref["height_mae_m"], rel=1e-9)
    for name in ablations_for(model):
        iv = label["vs_intact"][name]["RGB MAE"]
        assert iv["value"] == pytest.approx(label["mae"][name]["rgb"]["all"] - label["mae"]["intact"]["rgb"]["all"], abs=1e-12)
        assert iv["low"] <= iv["value"] <= iv["high"] and iv["n_samples"] == 3
    md = (tmp_path / "ab" / "ablation.md").read_text()
    assert "| psi=0 |" in md and "ablation - intact" in md and (tmp_path / "ab" / "config.yaml").is_file()


@torch.no_grad()
def test_no_blend_is_the_prediction_without_the_confidence_blend():
    torch.manual_seed(0)
    model = create_model("unet", base_channels=4, input_blend=True).eval()
    x = _input()
    assert ablations_for(model) == ["prior-only", "no-fill-prior", "no-blend"]
    xin, prior = model._prepare(x)
    want = (model._forward_padded(xin)[:, :4] + prior)[..., :SHAPE[2], :SHAPE[3]]  # the head's 4 outputs + prior
    intact = model(x)
    with ablated(model, "no-blend"):
        assert torch.equal(model(x), want)
    assert not torch.allclose(intact, want)
    assert torch.equal(model(x), intact) and model.config["input_blend"] is True


def test_a_part_matters_only_where_removing_it_costs_at_least_one_percent():
    """Hand-built ablation data on an intact RGB MAE of 0.1 (two samples of 100 cells): +0.0005
    (0.5 %) with a tight interval is not marked, +0.002 (2 %) is, and +0.002 with an interval
    reaching 0 is not."""
    from dbff.evaluation.ablation import MIN_EFFECT, render_markdown

    assert MIN_EFFECT == 0.01
    groups = {"all": 0.1}
    iv = lambda v, lo, hi: {"RGB MAE": {"value": v, "low": lo, "high": hi}}  # noqa: E731
    data = {"model": "bayes-unet-e2", "checkpoint": "c.ckpt", "stores": ["s.zarr"], "samples": {"s.zarr": 2},
            "precision": "32",
            "tables": {"label": {"samples": 2,
                                 "mae": {n: {"rgb": groups, "height": groups} for n in ("intact", "tiny", "real", "unsure")},
                                 "vs_intact": {"tiny": iv(0.0005, 0.0004, 0.0006), "real": iv(0.002, 0.0015, 0.0025),
                                               "unsure": iv(0.002, -0.0001, 0.004)}}},
            "per_sample": {"label": {"intact": {"rgb_mae": {"all": [[9.0, 100], [11.0, 100]]}}}}}
    rows = {line.split("|")[1].strip(): line for line in render_markdown(data).splitlines() if line.startswith("| ")}
    assert "(matters)" not in rows["tiny"] and "(matters)" in rows["real"] and "(matters)" not in rows["unsure"]


# Every option the benchmarks train (benchmarks/quality.py's variants and the uncertainty models).
_GRID = [
    (name, opts)
    for name in ("unet", "unet-e2", "bayes-unet-e2")
    for opts in ({}, {"input_blend": True}, {"fill_prior": False}, {"input_blend": True, "uncertainty": True},
                 {"input_blend": True, "uncertainty": True, "scale_head": "shared"})
] + [
    ("bayes-unet-e2", {"input_blend": True, "update": "residual", "distal_skip_dropout": 0.5}),
    ("bayes-unet-e2", {"input_blend": True, "update": "residual", "distal_skip_dropout": 0.5, "distal_skip_gate": True}),
]


@pytest.mark.parametrize("name, opts", _GRID, ids=[f"{n}-{'-'.join(f'{k}={v}' for k, v in o.items()) or 'plain'}"
                                                    for n, o in _GRID])
@torch.no_grad()
def test_every_ablation_runs_on_every_trained_configuration(name, opts):
    """Each ablation that applies runs, changes nothing once it is undone, and ``prior-only`` is
    exactly the hole fill of the input (the fill's own cells, the input's cells where it observed)."""
    torch.manual_seed(0)
    kw = {"latent_dim": 8, "proximal_px": 64} if name == "bayes-unet-e2" else {}
    model = create_model(name, base_channels=4, **kw, **opts).eval()
    x = _input()
    intact = model(x)
    for abl in ablations_for(model):
        with ablated(model, abl):
            y = model(x)
        assert y.shape == intact.shape and torch.isfinite(y).all(), abl
        if abl == "prior-only":
            xp = pad_to_stride(x)
            want = fill_prior(xp, model._fill_regions(xp.shape[-1]))[..., :SHAPE[2], :SHAPE[3]]
            torch.testing.assert_close(y, want, rtol=0, atol=1e-6)
            seen = x[:, 5:6] > 0.5  # the prior keeps the input's observed heights
            torch.testing.assert_close(y[:, 3:4][seen], x[:, 3:4][seen], rtol=0, atol=1e-6)
        assert torch.equal(model(x), intact), abl
    assert ("prior-only" in ablations_for(model)) == model.config.get("fill_prior", True)
