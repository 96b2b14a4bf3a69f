"""Withholding the distal measurement (dbff.dataset.withhold) and its uses: evaluation, ablation
and training see the input with its far cells thinned or cut, every method the same cells."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dbff.dataset.withhold import observed_fraction, withhold
from dbff.grid import BevGrid


def _input(b=2, h=40, w=50, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, 6, h, w, generator=g)
    x[:, 4] = (torch.rand(b, h, w, generator=g) < 0.7).float()
    x[:, 5] = (torch.rand(b, h, w, generator=g) < 0.5).float()
    x[:, 0:3] *= x[:, 4:5]
    x[:, 3:4] *= x[:, 5:6]
    return x


def test_cut_and_full_keep_by_hand():
    x = _input()
    dist = (torch.arange(50) + 0.5) * 0.1  # 0.05 ... 4.95 m
    same = withhold(x, dist, from_m=1.0, keep=1.0)
    assert same is x  # nothing withheld: the same tensor
    cut = withhold(x, dist, from_m=1.0, cut_m=2.0)
    beyond = dist > 2.0
    assert torch.equal(cut[..., ~beyond], x[..., ~beyond])
    assert not cut[..., beyond].any()  # values and masks 0: holes
    none = withhold(x, dist, from_m=1.0, keep=0.0)
    distal = dist >= 1.0
    assert torch.equal(none[..., ~distal], x[..., ~distal]) and not none[..., distal].any()


def test_thinning_keeps_the_fraction_per_modality_and_each_dropped_cell_is_a_hole():
    x = _input(b=4, h=200, w=200, seed=1)
    dist = (torch.arange(200) + 0.5) * 0.1
    y = withhold(x, dist, from_m=6.0, keep=0.3, generator=torch.Generator().manual_seed(3))
    far = dist >= 6.0
    for mask_ch, value_chs in ((4, slice(0, 3)), (5, slice(3, 4))):
        before, after = x[:, mask_ch][..., far] > 0.5, y[:, mask_ch][..., far] > 0.5
        assert not (after & ~before).any()  # never adds an observation
        frac = after.sum().item() / before.sum().item()
        assert frac == pytest.approx(0.3, abs=0.01)
        dropped = before & ~after
        vals = y[:, value_chs][..., far]
        assert not vals[dropped.unsqueeze(1).expand_as(vals)].any()
        kept = before & after
        assert torch.equal(vals[kept.unsqueeze(1).expand_as(vals)],
                           x[:, value_chs][..., far][kept.unsqueeze(1).expand_as(vals)])
    # Independent per modality: cells where both were observed lose them in different places.
    both = (x[:, 4][..., far] > 0.5) & (x[:, 5][..., far] > 0.5)
    rgb_kept, lidar_kept = (y[:, 4][..., far] > 0.5)[both], (y[:, 5][..., far] > 0.5)[both]
    assert (rgb_kept != lidar_kept).float().mean() == pytest.approx(2 * 0.3 * 0.7, abs=0.02)
    # One fraction per sample.
    per = withhold(x, dist, 6.0, keep=torch.tensor([1.0, 0.0, 1.0, 0.0]), generator=torch.Generator().manual_seed(0))
    assert torch.equal(per[0], x[0]) and not per[1][..., far].any()
    fr = observed_fraction(x, dist, 6.0)
    assert fr["rgb"] == pytest.approx(0.7, abs=0.01) and fr["height"] == pytest.approx(0.5, abs=0.01)


def test_every_method_of_a_sample_sees_the_same_withheld_input(tiny_store):
    from dbff.evaluation.scoring import Method, score_methods
    from dbff.sections import EvalConfig

    seen: dict[str, list[torch.Tensor]] = {"a": [], "b": []}

    def recorder(name):
        def predict(x):
            seen[name].append(x.clone())
            return x[:, :4].clone()
        return predict

    cfg = EvalConfig(max_samples=2, fid=False, fills=["nn"], distal_keep=0.25, cut_m=10.0)
    res = score_methods([Method("a", recorder("a")), Method("b", recorder("b"))], [tiny_store], cfg, progress=False)
    assert "kept with probability 0.25" in res.withheld and "no cell beyond 10 m" in res.withheld
    grid = BevGrid(length_m=12.0, width_m=12.0, res_m=0.04, proximal_m=2.4)
    dist = torch.from_numpy(grid.col_distance_m()).float()
    full = score_methods([Method("a", recorder("a"))], [tiny_store], EvalConfig(max_samples=2, fid=False, fills=["nn"]),
                         progress=False)
    assert full.withheld == ""
    for xa, xb, x0 in zip(seen["a"][:2], seen["b"], seen["a"][2:]):
        assert torch.equal(xa, xb)  # the same draw for both methods
        assert not xa[..., dist > 10.0].any()
        near = dist < 2.4
        assert torch.equal(xa[..., near], x0[..., near])  # the proximal region untouched
        mid = (dist >= 2.4) & (dist <= 10.0)
        kept = (xa[:, 4][..., mid] > 0.5).sum() / max(1, (x0[:, 4][..., mid] > 0.5).sum())
        assert 0.15 < float(kept) < 0.35
    # Scored on the withheld input: fewer input-observed cells.
    rows, rows_full = res.tables["label"].rows, full.tables["label"].rows
    cells = lambda r: np.asarray(r["a"]["per_sample"]["rgb_mae"]["input_observed"])[:, 1].sum()  # noqa: E731
    assert cells(rows) < 0.6 * cells(rows_full)


def test_training_withholds_with_its_own_generator_and_only_when_asked():
    from dbff.sections import TrainConfig
    from dbff.training.module import DbffModule

    grid = BevGrid(length_m=4.0, width_m=2.0, res_m=0.1, proximal_m=1.0)
    x = _input(b=3, h=20, w=40)
    plain = DbffModule(TrainConfig(model="unet", model_kwargs={"base_channels": 4}, crop=None), grid)
    assert plain._input(x, training=True) is x
    cfg = TrainConfig(model="unet", model_kwargs={"base_channels": 4}, crop=None, measurement_dropout=1.0,
                      measurement_keep=(0.0, 0.0), input_cut_m=3.0)
    m = DbffModule(cfg, grid)
    state = torch.random.get_rng_state()
    y = m._input(x, training=True)
    assert torch.equal(torch.random.get_rng_state(), state)  # the training's own stream is untouched
    dist = torch.from_numpy(grid.col_distance_m()).float()
    assert not y[..., dist >= 1.0].any() and torch.equal(y[..., dist < 1.0], x[..., dist < 1.0])
    v = m._input(x, training=False)  # validation: the cut, not the dropout
    assert not v[..., dist > 3.0].any() and torch.equal(v[..., dist <= 3.0], x[..., dist <= 3.0])
    with pytest.raises(Exception, match="measurement_dropout / measurement_keep"):
        TrainConfig(measurement_dropout=1.5)
    with pytest.raises(Exception, match="withholding the measurement needs"):
        DbffModule(TrainConfig(model="unet", crop=("crop", 8, 8), measurement_dropout=0.5), grid)


def test_ablate_draws_a_dose_on_the_command_line(tiny_ckpt, tiny_store, tmp_path):
    import json

    from conftest import run_dbff

    res = run_dbff("ablate", tiny_ckpt, "--data", tiny_store, "--out", tmp_path / "a", "--max-samples", 2,
                   "--distal-keep", 0.1, "--cut-m", 8, "--set", "evaluate.fid=false")
    assert res.returncode == 0, res.stderr[-2000:]
    md = (tmp_path / "a" / "ablation.md").read_text()
    assert "kept with probability 0.1" in md and "no cell beyond 8 m" in md
    assert json.loads((tmp_path / "a" / "ablation.json").read_text())["withheld"].startswith("each observed cell")
    bad = run_dbff("ablate", tiny_ckpt, "--data", tiny_store, "--out", tmp_path / "b", "--distal-keep", 1.5)
    assert bad.returncode == 2 and "evaluate.distal_keep" in bad.stderr


def test_observed_fraction_of_a_band_by_hand():
    # Columns at 1, 3, 5, 7 m; colour observed in the first three, height in the last two, both rows.
    x = torch.zeros(1, 6, 2, 4)
    x[:, 4, :, :3] = 1.0
    x[:, 5, :, 2:] = 1.0
    dist = torch.tensor([1.0, 3.0, 5.0, 7.0])
    assert observed_fraction(x, dist, 2.0) == {"rgb": pytest.approx(2 / 3), "height": pytest.approx(2 / 3)}
    assert observed_fraction(x, dist, 2.0, 6.0) == {"rgb": 1.0, "height": 0.5}  # the columns at 3 and 5 m
    assert observed_fraction(x, dist, 6.0, 8.0) == {"rgb": 0.0, "height": 1.0}
