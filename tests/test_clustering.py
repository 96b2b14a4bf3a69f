"""Stage-wise clustering: noisy-cluster share by hand, ARI against scikit-learn, upsampling shapes,
the pipeline on maps whose answer is known, and `dbff cluster` end to end (slow)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from sklearn.metrics import adjusted_rand_score

from dbff.clustering import (
    ROWS,
    ClusterConfig,
    Method,
    Sample,
    adjusted_rand_index,
    cluster_samples,
    fit_kmeans,
    noisy_share,
    upsample_labels,
)
from dbff.models import create_model

from conftest import run_dbff


def test_noisy_share_hand_case():
    # Label row, 100 cells: cluster 0 has 50, 1 has 46, 2 has 4 (4 % < 5 %), 3 has none.
    label = torch.tensor([0] * 50 + [1] * 46 + [2] * 4)
    # Input row, 10 cells: 3 in 0, 2 in 1, 4 in 2, 1 in 3 -> 5 of 10 in the noisy clusters {2, 3}.
    inp = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])
    share, noisy = noisy_share(inp, label, k=4, threshold=0.05)
    assert noisy == [2, 3]
    assert share == pytest.approx(0.5)
    # At 3 % cluster 2 is not noisy any more; only cluster 3 (1 input cell) is.
    share, noisy = noisy_share(inp, label, k=4, threshold=0.03)
    assert noisy == [3] and share == pytest.approx(0.1)


@pytest.mark.parametrize("seed", range(4))
def test_ari_matches_sklearn(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 3000))
    a = rng.integers(0, int(rng.integers(1, 12)), n)
    b = np.where(rng.random(n) < 0.6, a * 7 + 255, rng.integers(0, 5, n))  # correlated, non-contiguous ids
    assert adjusted_rand_index(torch.from_numpy(a), torch.from_numpy(b)) == pytest.approx(
        adjusted_rand_score(a, b), abs=1e-10)


def test_ari_edge_cases():
    same = torch.tensor([3, 3, 1, 1, 2])
    assert adjusted_rand_index(same, same + 10) == pytest.approx(1.0)
    one = torch.zeros(6, dtype=torch.long)
    assert adjusted_rand_index(one, one) == adjusted_rand_score(one.numpy(), one.numpy()) == 1.0
    x = torch.tensor([0, 1, 0, 1, 2, 2])
    assert adjusted_rand_index(one, x) == pytest.approx(adjusted_rand_score(one.numpy(), x.numpy()))


@pytest.mark.parametrize("name", ["unet", "bayes-unet-e2"])
def test_upsample_covers_the_grid(name):
    H, W = 37, 90
    kwargs = {"proximal_px": 32} if name.startswith("bayes") else {}
    model = create_model(name, base_channels=4, **kwargs).eval()
    with torch.no_grad():
        feats = model.encode(torch.zeros(1, 6, H, W))
    for s, f in enumerate(feats):
        factor = 2 ** s
        lab = torch.arange(f.shape[-2] * f.shape[-1]).reshape(f.shape[-2:])
        up = upsample_labels(lab, factor, (H, W))
        assert up.shape == (H, W)
        r, c = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        assert torch.equal(up, lab[r // factor, c // factor])
    with pytest.raises(ValueError):
        upsample_labels(torch.zeros(4, 4, dtype=torch.long), 2, (9, 8))


def test_kmeans_assignment_is_nearest_centre():
    rng = np.random.default_rng(0)
    cells = rng.normal(size=(500, 3)) * [1.0, 10.0, 0.1] + [0.0, 5.0, -2.0]
    km = fit_kmeans(cells, k=4, seed=0, n_init=2)
    z = (cells - km.mean.numpy()) / km.std.numpy()
    d = ((z[:, None, :] - km.centres.numpy()[None]) ** 2).sum(-1)
    assert np.array_equal(km.assign(torch.from_numpy(cells).float()).numpy(), d.argmin(1))
    # The standardisation: per-channel z-score over the fitting cells.
    assert np.allclose(km.std.numpy(), cells.std(0, ddof=1), rtol=1e-5)


class PoolEncoder(torch.nn.Module):
    """A stand-in generator with a known encoder: stage s averages the six input channels over
    2**(s-1) cells; the 'prediction' is the input's four value channels."""

    name = "pool"
    config: dict = {}
    stage_channels = [6] * 5

    def encode(self, x):
        return [F.avg_pool2d(x, 2 ** s, ceil_mode=True) if s else x for s in range(5)]

    def forward(self, x):
        return x[:, :4]


def _two_class_sample(slot: int, H: int = 32, W: int = 64, hole: bool = True) -> Sample:
    """Two terrain classes (left / right half of the columns, distinct colours and heights); the
    input lacks a 16 x 32 block (a quarter of the map) that the label observed."""
    cls = torch.zeros(H, W, dtype=torch.long)
    cls[:, W // 2:] = 1
    colour = torch.tensor([[0.8, -0.2, -0.6, 0.5], [-0.7, 0.4, 0.1, -0.5]])[cls].permute(2, 0, 1)
    cls[:2] = 255  # unknown class (outside a simulated corridor): not scored
    x_lab = torch.cat([colour, torch.ones(2, H, W)])[None]
    x_in = x_lab.clone()
    if hole:
        x_in[..., :16, 16:48] = 0.0
    return Sample(slot=slot, x={"input": x_in, "label": x_lab}, cls=cls)


def test_pipeline_noisy_share_and_ari_on_a_known_case():
    samples = [_two_class_sample(0), _two_class_sample(1)]
    raw = Method("raw-channels", lambda x: [x], 1)
    # Four kinds of cell over the three rows: class 0, class 1, input holes (masks 0) and the
    # reconstruction's copy of the holes (zeros with masks 1): k = 4 gives one cluster each.
    cfg = ClusterConfig(k=4, fit_cells=4000, n_init=4)
    res = cluster_samples(PoolEncoder(), samples, cfg, baselines=[raw])
    assert res.grid_shape == (32, 64) and res.slots == [0, 1]
    for st in res.stages:
        # The hole block is a quarter of the map and aligned to 16 cells, so every stage sees it.
        assert st.noisy_share_input == pytest.approx(0.25), st.stage
        assert st.noisy_share_reconstruction == pytest.approx(0.25), st.stage
        assert len(st.noisy_clusters) == 2
    # ARI as reported equals scikit-learn's on the same (upsampled, known-class) cells.
    for method in ("trained", "raw-channels"):
        for row in ROWS:
            pred = torch.cat([res.upsampled(method, row, i, 1).reshape(-1) for i in range(2)]).numpy()
            truth = torch.cat([s.cls.reshape(-1) for s in samples]).numpy()
            known = truth != 255
            assert res.ari_stage1[method][row] == pytest.approx(adjusted_rand_score(truth[known], pred[known]), abs=1e-4)
    stage3 = res.stages[2]
    pred = torch.cat([res.upsampled("trained", "input", i, 3).reshape(-1) for i in range(2)]).numpy()
    truth = torch.cat([s.cls.reshape(-1) for s in samples]).numpy()
    assert stage3.ari["input"] == pytest.approx(adjusted_rand_score(truth[truth != 255], pred[truth != 255]), abs=1e-4)
    # The label row is two clean classes: k-means recovers them exactly.
    assert res.ari_stage1["raw-channels"]["label"] == pytest.approx(1.0)


def test_pipeline_is_seeded_and_the_feature_cache_changes_nothing():
    samples = [_two_class_sample(0)]
    cfg = ClusterConfig(k=3, fit_cells=500, n_init=1, seed=5)
    a = cluster_samples(PoolEncoder(), samples, cfg)
    b = cluster_samples(PoolEncoder(), samples, dataclasses.replace(cfg, cache_mb=0))  # encoded twice
    for row in ROWS:
        for st in range(5):
            assert torch.equal(a.labels["trained"][row][0][st], b.labels["trained"][row][0][st])


@pytest.mark.slow
def test_cluster_command_end_to_end(tmp_path, tiny_store):
    train = tmp_path / "train"
    res = run_dbff("train", "--data", tiny_store, "--model", "unet", "--out", train, "--accelerator", "cpu",
                   "--set", "model.base_channels=4", "--set", "train.max_steps=2", "--set", "train.batch_size=1",
                   "--set", "train.crop=[strip, 32]", "--set", "train.num_workers=0", "--set", "train.val_every_steps=0",
                   "--set", "train.val_max_batches=1", "--set", "loss.perceptual=none")
    assert res.returncode == 0, res.stderr
    out = tmp_path / "cluster"
    res = run_dbff("cluster", train / "last.ckpt", "--data", tiny_store, "--out", out, "--k", "5", "--samples", "1",
                   "--fit-cells", "3000")
    assert res.returncode == 0, res.stderr
    data = json.loads((out / "clusters.json").read_text())
    assert [s["stage"] for s in data["stages"]] == [1, 2, 3, 4, 5]
    assert set(data["ari_stage1"]) == {"trained", "random-init", "raw-channels"}
    assert all(-1.0 <= v <= 1.0 for m in data["ari_stage1"].values() for v in m.values())
    for s in data["stages"]:
        assert 0.0 <= s["noisy_share_input"] <= 1.0
        assert sum(s["fractions"]["label"]) == pytest.approx(1.0, abs=1e-3)
    assert (out / "clusters.png").stat().st_size > 10_000
    assert "Stage-1 clusters" in (out / "clusters.md").read_text()
    assert (out / "config.yaml").is_file()
    # A bad k is a one-line error.
    res = run_dbff("cluster", train / "last.ckpt", "--data", tiny_store, "--out", out, "--k", "1")
    assert res.returncode == 2 and "cluster.k" in res.stderr
