"""The uncertainty head: what it predicts, what its loss trains, and the calibration measures
against hand-computed cases and known distributions."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from conftest import run_dbff
from dbff.dataset.tensors import ModelBatch
from dbff.models import create_model, proximal_px_for


@pytest.mark.parametrize("name", ["unet", "unet-e2", "bayes-unet-e2"])
def test_the_head_adds_a_scale_and_leaves_the_estimate_alone(name):
    kw = {"proximal_px": proximal_px_for(24)} if name.startswith("bayes") else {}
    torch.manual_seed(0)
    plain = create_model(name, base_channels=4, **kw).eval()
    torch.manual_seed(0)
    head = create_model(name, base_channels=4, uncertainty=True, **kw).eval()
    assert plain.forward_with_scale(torch.zeros(1, 6, 32, 96))[1] is None
    x = torch.zeros(1, 6, 40, 100)
    x[:, 4:, :, :30] = 1.0
    y, log_b = head.forward_with_scale(x)
    assert y.shape == log_b.shape == (1, 4, 40, 100) and log_b.dtype == torch.float32
    assert torch.equal(head(x), y)  # forward is the estimate alone
    # The head's branch is the only difference, and the same seed starts every other layer alike.
    c_in = plain.decoder.head.in_channels + 6  # last decoder features + the network input
    want_extra = (c_in * 9 + 1) * 16 + (16 * 9 + 1) * 16 + (16 + 1) * 4
    assert head.parameter_count() - plain.parameter_count() == want_extra
    ps, hs = plain.state_dict(), head.state_dict()
    assert sorted(set(hs) - set(ps)) == sorted(f"scale_head.{k}" for k in head.scale_head.state_dict())
    assert all(torch.equal(ps[k], hs[k]) for k in ps)
    assert torch.equal(plain(x), y)
    # The old layout: 4 more output channels in the last conv.
    torch.manual_seed(0)
    shared = create_model(name, base_channels=4, uncertainty=True, scale_head="shared", **kw).eval()
    last = shared.decoder.head
    assert shared.parameter_count() - plain.parameter_count() == 4 * (last.in_channels + 1)
    assert shared.forward_with_scale(x)[1].shape == (1, 4, 40, 100)


def test_the_nll_trains_the_scale_and_leaves_the_mean_to_l1():
    from dbff.sections import LossConfig
    from dbff.training.losses import GanLoss, laplace_nll

    # Hand-computed: |2 - 0.5| / e^0 + 0 = 1.5 and |1 - 1| / e^1 + 1 = 1, mean 1.25 (third entry masked).
    got = laplace_nll(torch.tensor([0.5, 1.0, 9.0]), torch.tensor([0.0, 1.0, 0.0]), torch.tensor([2.0, 1.0, 0.0]),
                      torch.tensor([1.0, 1.0, 0.0]))
    assert float(got) == pytest.approx(1.25)
    # The scale's gradient vanishes at b = |error| (the Laplace MLE of one cell).
    log_b = torch.tensor([math.log(0.3)], requires_grad=True)
    laplace_nll(torch.tensor([0.0]), log_b, torch.tensor([0.3]), torch.tensor([1.0])).backward()
    assert abs(float(log_b.grad)) < 1e-6
    # With the head, the estimate's gradient is exactly the L1 term's.
    g = torch.Generator().manual_seed(0)
    y = torch.randn(2, 4, 16, 16, generator=g)
    mask = (torch.rand(2, 4, 16, 16, generator=g) > 0.3).float()
    batch = ModelBatch(x=torch.zeros(2, 6, 16, 16), y=y, mask=mask)
    loss = GanLoss(LossConfig(perceptual="none", warmup_steps=10))
    grads = []
    for with_head in (False, True):
        pred = torch.randn(2, 4, 16, 16, generator=torch.Generator().manual_seed(1), requires_grad=True)
        lb = torch.randn(2, 4, 16, 16, generator=torch.Generator().manual_seed(2), requires_grad=True) if with_head else None
        total, logs = loss.generator_loss(pred, batch, step=0, log_b=lb)
        total.backward()
        grads.append(pred.grad.clone())
        assert ("g/nll" in logs) == with_head
    assert torch.equal(grads[0], grads[1])


def test_coverage_of_laplace_errors_is_the_level():
    from dbff.evaluation.uncertainty import coverage

    rng = np.random.default_rng(0)
    b = rng.uniform(0.01, 2.0, 400_000)
    err = np.abs(rng.laplace(0.0, b))
    cov = coverage(err, b)
    assert cov == pytest.approx({"50": 0.5, "80": 0.8, "95": 0.95}, abs=0.005)
    assert coverage(err, 0.5 * b)["80"] < 0.7  # overconfident scales cover less


def test_fit_scale_is_the_laplace_maximum_likelihood_factor():
    from scipy.optimize import minimize_scalar

    from dbff.evaluation.uncertainty import coverage, fit_scale

    rng = np.random.default_rng(1)
    per_sample = []
    for _ in range(4):
        b = rng.uniform(0.02, 1.0, 50_000)
        per_sample.append((np.abs(rng.laplace(0.0, 2.5 * b)), b))  # scales 2.5x too small
    e = np.concatenate([x for x, _ in per_sample])
    b = np.concatenate([y for _, y in per_sample])

    def nll(s):  # Laplace negative log-likelihood of the errors under scales s * b, up to a constant
        return float(np.sum(np.log(s * b) + e / (s * b)))

    s = fit_scale(per_sample)
    assert s == pytest.approx(minimize_scalar(nll, bounds=(0.1, 10.0), method="bounded").x, rel=1e-4)
    assert s == pytest.approx(2.5, rel=0.01)
    assert coverage(e, b)["80"] < 0.5 and coverage(e, s * b)["80"] == pytest.approx(0.8, abs=0.01)


def test_fit_scale_at_a_level_is_the_split_conformal_factor():
    import math

    from dbff.evaluation.uncertainty import coverage, fit_scale

    # Hand-computed: ratios |e| / b = 1, 2, 3, 4; at 50 % the ceil(5 * 0.5) = 3rd smallest, over
    # the 50 % half-width's ln 2.
    e, b = np.array([2.0, 0.5, 6.0, 12.0]), np.array([0.5, 0.5, 3.0, 4.0])
    assert fit_scale([(e, b)], 0.5) == pytest.approx(3.0 / math.log(2.0))
    # Errors heavier-tailed than a Laplace (Student t, 3 dof): the likelihood factor misses 80 %,
    # the factor aimed at 80 % on one half of the cells covers 80 % of the other half.
    rng = np.random.default_rng(2)
    b = rng.uniform(0.02, 1.0, 200_000)
    err = np.abs(rng.standard_t(3, b.size)) * 0.7 * b
    fit, held = [(err[::2], b[::2])], (err[1::2], b[1::2])
    ml, conf = fit_scale(fit), fit_scale(fit, 0.8)
    assert abs(coverage(held[0], ml * held[1])["80"] - 0.8) > 0.02
    assert coverage(held[0], conf * held[1])["80"] == pytest.approx(0.8, abs=0.005)
    assert coverage(fit[0][0], conf * fit[0][1])["80"] >= 0.8
    with pytest.raises(ValueError, match="level"):
        fit_scale(fit, 1.0)


def test_sparsification_against_a_hand_computed_case():
    from dbff.evaluation.uncertainty import ause, sparsification

    err = np.array([4.0, 1.0, 3.0, 2.0])
    # Remove by key descending: key ranks cells 1, 0, 3, 2 -> remaining MAEs after 0, 1, 2, 3 removals.
    key = np.array([0.9, 1.0, 0.1, 0.5])
    assert sparsification(err, key, np.array([0.0, 0.25, 0.5, 0.75])) == pytest.approx([2.5, 3.0, 2.5, 3.0])
    assert sparsification(err, err, np.array([0.0, 0.25, 0.5, 0.75])) == pytest.approx([2.5, 2.0, 1.5, 1.0])
    rng = np.random.default_rng(0)
    e = np.abs(rng.laplace(0.0, rng.uniform(0.1, 1.0, 100_000)))
    assert ause(e, e)["ause"] == pytest.approx(0.0, abs=1e-12)
    assert ause(e, rng.random(e.size))["ause_ratio"] == pytest.approx(1.0, abs=0.05)


def test_calibrate_and_predict_with_a_trained_head(tiny_train_preset, tiny_store, tiny_ckpt, tmp_path):
    out = tmp_path / "unc"
    res = run_dbff("train", "--model", "unet", "--data", tiny_store, "--out", out, "--preset", tiny_train_preset,
                   "--set", "model.uncertainty=true")
    assert res.returncode == 0, res.stderr
    ckpt = out / "last.ckpt"
    # Trained by `dbff train` with the same seed, the head model's estimate layers are the plain
    # model's, bit for bit: the scale's loss never reached them.
    from dbff.inference.checkpoints import load_checkpoint

    head_model, plain_model = load_checkpoint(ckpt).model, load_checkpoint(tiny_ckpt).model
    hs, ps = head_model.state_dict(), plain_model.state_dict()
    assert set(hs) - set(ps) and all(k.startswith("scale_head.") for k in set(hs) - set(ps))
    assert all(torch.equal(hs[k], ps[k]) for k in ps)
    assert not torch.equal(ps["decoder.head.weight"], create_model("unet", base_channels=4).decoder.head.weight)
    # A checkpoint written before the layouts existed (no ``scale_head`` in its config) is the shared one.
    raw = torch.load(ckpt, weights_only=True)
    del raw["hyper_parameters"]["model_config"]["scale_head"]
    shared = create_model("unet", base_channels=4, uncertainty=True, scale_head="shared")
    raw["state_dict"] = {**{k: v for k, v in raw["state_dict"].items() if not k.startswith("model.")},
                         **{f"model.{k}": v for k, v in shared.state_dict().items()}}
    torch.save(raw, tmp_path / "old.ckpt")
    old = load_checkpoint(tmp_path / "old.ckpt").model
    assert old.config["scale_head"] == "shared" and not hasattr(old, "scale_head")
    assert torch.equal(old.decoder.head.weight, shared.decoder.head.weight)
    cal = run_dbff("calibrate", ckpt, "--data", tiny_store, "--out", tmp_path / "cal", "--max-samples", 3)
    assert cal.returncode == 0, cal.stderr
    data = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    for m in ("rgb", "height"):
        r = data[m]
        assert r["samples"] == 3 and r["cells"] > 1000 and 0 <= r["coverage"]["50"] <= r["coverage"]["95"] <= 1
        assert r["coverage_ci"]["80"][0] <= r["coverage"]["80"] <= r["coverage_ci"]["80"][1]
    assert (tmp_path / "cal" / "sparsification.png").stat().st_size > 5000
    from dbff.dataset.torch_dataset import BevPairDataset
    from dbff.inference.predict import Completer

    done = Completer.from_checkpoint(ckpt, precision="32")(BevPairDataset(tiny_store)[0].input)
    assert done.uncertainty is not None and done.uncertainty.shape == (4, *done.height_m.shape)
    assert bool((done.uncertainty > 0).all())
    pred = run_dbff("predict", ckpt, "--data", tiny_store, "--out", tmp_path / "pred", "--max-samples", 1, "--panels", 1)
    assert pred.returncode == 0, pred.stderr
    (npz,) = (tmp_path / "pred" / "maps").glob("*.npz")
    assert np.load(npz)["uncertainty"].shape == (4, *done.height_m.shape)
    assert len(list((tmp_path / "pred").glob("uncertainty_*.png"))) == 1
    plain = run_dbff("calibrate", tiny_store.parent / "missing.ckpt", "--data", tiny_store)
    assert plain.returncode == 2 and "missing.ckpt" in plain.stderr

    # A factor fitted on other maps (here a copy of the store), kept for predict / stream.
    same = run_dbff("calibrate", ckpt, "--data", tiny_store, "--fit-on", tiny_store, "--out", tmp_path / "x")
    assert same.returncode == 2 and "both fits the factors and is scored" in same.stderr
    other = tmp_path / "other.zarr"
    shutil.copytree(tiny_store, other)
    fit = run_dbff("calibrate", ckpt, "--data", tiny_store, "--fit-on", other, "--out", tmp_path / "fit", "--max-samples", 3)
    assert fit.returncode == 0, fit.stderr
    data = json.loads((tmp_path / "fit" / "calibration.json").read_text())
    for m in ("rgb", "height"):
        r, k = data["recalibrated"][m], data["scale"][m]
        assert k > 0 and r["cells"] == data[m]["cells"]
        assert r["mean_b"] == pytest.approx(k * data[m]["mean_b"], rel=1e-5)
    assert "b x" in (tmp_path / "fit" / "calibration.md").read_text()
    # Aimed at 80 % (split conformal) on other cells of the same maps: the 80 % interval covers 80 %.
    lvl = run_dbff("calibrate", ckpt, "--data", tiny_store, "--fit-on", other, "--fit-level", 0.8, "--out",
                   tmp_path / "lvl", "--max-samples", 3)
    assert lvl.returncode == 0, lvl.stderr
    conf = json.loads((tmp_path / "lvl" / "calibration.json").read_text())
    assert conf["fit_level"] == 0.8 and "split conformal at 80 %" in (tmp_path / "lvl" / "calibration.md").read_text()
    for m in ("rgb", "height"):
        assert conf["recalibrated"][m]["coverage"]["80"] == pytest.approx(0.8, abs=0.03)
    nofit = run_dbff("calibrate", ckpt, "--data", tiny_store, "--fit-level", 0.8, "--out", tmp_path / "y")
    assert nofit.returncode == 2 and "--fit-level needs --fit-on" in nofit.stderr
    scaled = Completer.from_checkpoint(ckpt, precision="32").load_calibration(tmp_path / "fit" / "calibration.json")
    again = scaled(BevPairDataset(tiny_store)[0].input)
    want = torch.tensor([data["scale"]["rgb"]] * 3 + [data["scale"]["height"]]).view(4, 1, 1)
    assert torch.allclose(again.uncertainty, done.uncertainty * want, rtol=1e-5)
    assert torch.equal(again.height_m, done.height_m)
    bad = run_dbff("predict", ckpt, "--data", tiny_store, "--out", tmp_path / "pred2", "--calibration",
                   tmp_path / "cal" / "calibration.json")
    assert bad.returncode == 2 and "calibration.json" in bad.stderr and "scale" in bad.stderr
