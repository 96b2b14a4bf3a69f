"""Stage-wise clustering: noisy-cluster share by hand, ARI against scikit-learn, the per-channel
standardisation by hand, upsampling shapes, the lateral band, the random-encoder baselines, the
pipeline on maps whose answer is known (scored cells included), and `dbff cluster` end to end (slow)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from sklearn.metrics import adjusted_rand_score

from conftest import run_dbff
from dbff.dataset.torch_dataset import BevPair
from dbff.downstream.cluster_store import _cut_pair, band_rows
from dbff.downstream.clustering import RANDOM, ROWS, FeatureSource, Sample, baseline_methods, cluster_samples
from dbff.downstream.kmeans import adjusted_rand_index, fit_kmeans, noisy_share, observed_cells, upsample_labels
from dbff.downstream.sections import ClusterConfig
from dbff.layers import BevLayers, TruthLayers
from dbff.models import create_model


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
    # No pair of cells to agree on is no score at all (scikit-learn says 1.0 for it).
    empty = torch.zeros(0, dtype=torch.long)
    assert math.isnan(adjusted_rand_index(empty, empty)) and math.isnan(adjusted_rand_index(one[:1], one[:1]))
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


def test_standardisation_by_hand_and_why():
    # Channel 0: loud unimodal noise (sd 100); channel 1: two tight groups at -1 and +1 (sd 0.1).
    rng = np.random.default_rng(1)
    group = rng.integers(0, 2, 400)
    cells = np.stack([rng.normal(0.0, 100.0, 400), (group * 2 - 1) + rng.normal(0.0, 0.1, 400)], 1)
    km = fit_kmeans(cells, k=2, seed=0, n_init=4)
    mean = cells.sum(0) / len(cells)
    sd = np.sqrt(((cells - mean) ** 2).sum(0) / (len(cells) - 1))
    assert np.allclose(km.mean.numpy(), mean, rtol=1e-5) and np.allclose(km.std.numpy(), sd, rtol=1e-5)
    # Standardised, the two groups are the clusters; unscaled, k-means splits the loud channel instead.
    lab = km.assign(torch.from_numpy(cells).float()).numpy()
    assert adjusted_rand_score(group, lab) == pytest.approx(1.0)
    raw = fit_kmeans(cells, k=2, seed=0, n_init=4, standardise=False)
    assert abs(adjusted_rand_score(group, raw.assign(torch.from_numpy(cells).float()).numpy())) < 0.1
    # A constant channel keeps unit scale (no division by zero).
    flat = fit_kmeans(np.c_[cells, np.full(400, 3.0)], k=2, seed=0)
    assert flat.std[2] == 1.0 and flat.mean[2] == pytest.approx(3.0)


def test_band_rows_and_cut():
    assert band_rows(10, None) == slice(0, 10) and band_rows(10, 12) == slice(0, 10)
    assert band_rows(10, 4) == slice(3, 7) and band_rows(1500, 400) == slice(550, 950)
    H, W = 10, 6
    ramp = torch.arange(H, dtype=torch.float32)[:, None].expand(H, W)
    layers = BevLayers(rgb=ramp.expand(3, H, W).clone(), height_m=ramp.clone(), mask_stereo=ramp > 4,
                       mask_lidar=ramp > 2)
    truth = TruthLayers(rgb=ramp.expand(3, H, W).clone(), height_m=ramp.clone(), cls=ramp.long())
    cut = _cut_pair(BevPair(layers, layers, None, truth), band_rows(H, 4))
    assert cut.input.rgb.shape == (3, 4, W) and cut.label.mask_lidar.shape == (4, W) and cut.truth.cls.shape == (4, W)
    assert torch.equal(cut.truth.cls[:, 0], torch.tensor([3, 4, 5, 6])) and torch.equal(cut.input.height_m, ramp[3:7])
    assert torch.equal(cut.input.mask_stereo[:, 0], torch.tensor([False, False, True, True]))


def test_observed_cells_needs_rgb_and_height():
    x = torch.zeros(1, 6, 2, 2)
    x[0, 4] = torch.tensor([[1.0, 1.0], [0.0, 0.0]])  # stereo
    x[0, 5] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # LiDAR
    assert torch.equal(observed_cells(x), torch.tensor([[True, False], [False, False]]))


def test_random_encoders_are_seeded_stage_one():
    model = create_model("unet", base_channels=4).eval()
    methods = baseline_methods(model, seed=7, n_random=2)
    assert [m.name for m in methods] == [f"{RANDOM}/7", f"{RANDOM}/8", "raw-channels"]
    x = torch.randn(1, 6, 16, 40)
    with torch.no_grad():
        for m, s in zip(methods, (7, 8)):
            torch.manual_seed(s)
            ref = create_model("unet", base_channels=4).eval().encode(x)[0]
            (f,) = m.features(x)
            assert torch.allclose(f, ref, atol=1e-6)
        assert not torch.allclose(methods[0].features(x)[0], methods[1].features(x)[0])
    assert torch.equal(methods[2].features(x)[0], x)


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
    raw = FeatureSource("raw-channels", lambda x: [x], 1)
    # Four kinds of cell over the three rows: class 0, class 1, input holes (masks 0) and the
    # reconstruction's copy of the holes (zeros with masks 1): k = 4 gives one cluster each.
    cfg = ClusterConfig(k=4, fit_cells=4000, n_init=4, kmeans_seeds=1)
    res = cluster_samples(PoolEncoder(), samples, cfg, baselines=[raw])
    assert res.grid_shape == (32, 64) and res.slots == [0, 1]
    for st in res.stages:
        # The hole block is a quarter of the map and aligned to 16 cells, so every stage sees it.
        assert st.noisy_share_input == pytest.approx(0.25), st.stage
        assert st.noisy_share_reconstruction == pytest.approx(0.25), st.stage
        assert len(st.noisy_clusters) == 2
    # ARI as reported equals scikit-learn's on the same (upsampled) cells: of known class and, for
    # ari_stage1, observed by the row's map (the input's hole block is left out of the input row).
    truth = torch.cat([s.cls.reshape(-1) for s in samples]).numpy()
    known = truth != 255
    hole = np.zeros((32, 64), bool)
    hole[:16, 16:48] = True
    seen = {"input": np.tile(~hole.reshape(-1), 2), "label": np.ones(known.size, bool),
            "reconstruction": np.ones(known.size, bool)}
    for method in ("trained", "raw-channels"):
        for row in ROWS:
            pred = torch.cat([res.upsampled(method, row, i, 1).reshape(-1) for i in range(2)]).numpy()
            cells = known & seen[row]
            assert res.ari_stage1[method][row] == pytest.approx(adjusted_rand_score(truth[cells], pred[cells]), abs=1e-4)
            assert res.ari_stage1_known[method][row] == pytest.approx(adjusted_rand_score(truth[known], pred[known]),
                                                                      abs=1e-4)
            assert res.ari_cells["observed"][row] == cells.sum() and res.ari_cells["known"][row] == known.sum()
    stage3 = res.stages[2]
    pred = torch.cat([res.upsampled("trained", "input", i, 3).reshape(-1) for i in range(2)]).numpy()
    cells = known & seen["input"]
    assert stage3.ari["input"] == pytest.approx(adjusted_rand_score(truth[cells], pred[cells]), abs=1e-4)
    # Two clean classes where observed: k-means recovers them exactly; over every known cell the
    # input row's hole cluster costs agreement.
    assert res.ari_stage1["raw-channels"]["label"] == pytest.approx(1.0)
    assert res.ari_stage1["raw-channels"]["input"] == pytest.approx(1.0)
    assert res.ari_stage1_known["raw-channels"]["input"] < 0.9
    # One common cell set for every row and method: known class, observed by input and label.
    common = known & seen["input"]
    assert all(res.ari_cells["common"][row] == common.sum() for row in ROWS)
    n = 32 * 64
    for method in ("trained", "raw-channels"):
        for row in ROWS:
            pred = torch.cat([res.upsampled(method, row, i, 1).reshape(-1) for i in range(2)]).numpy()
            assert res.ari_stage1_common[method][row] == pytest.approx(
                adjusted_rand_score(truth[common], pred[common]), abs=1e-4)
            per = [adjusted_rand_score(truth[i * n:(i + 1) * n][common[i * n:(i + 1) * n]],
                                       pred[i * n:(i + 1) * n][common[i * n:(i + 1) * n]]) for i in range(2)]
            assert res.ari_common_per_sample[method][row] == pytest.approx(per, abs=1e-4)
    d = res.ari_common_vs["input"]["raw-channels"]
    want = np.mean(res.ari_common_per_sample["trained"]["input"]) - np.mean(res.ari_common_per_sample["raw-channels"]["input"])
    assert d["value"] == pytest.approx(want, abs=1e-4) and d["ci"][0] <= d["value"] <= d["ci"][1] and d["n_samples"] == 2


def test_ari_is_the_mean_over_kmeans_seeds_and_random_encoders():
    samples = [_two_class_sample(0)]
    noise = [FeatureSource(f"{RANDOM}/{s}", lambda x, s=s: [x + torch.randn(x.shape, generator=torch.Generator().manual_seed(s))],
                    1) for s in range(3)]
    res = cluster_samples(PoolEncoder(), samples, ClusterConfig(k=3, fit_cells=1000, n_init=1, kmeans_seeds=2),
                          baselines=noise)
    assert set(res.ari_stage1) == {"trained", RANDOM} and set(res.ari_stage1_known) == {"trained", RANDOM}
    truth = samples[0].cls.reshape(-1).numpy()
    known = truth != 255
    for kind, table in (("observed", res.ari_stage1), ("known", res.ari_stage1_known)):
        per_km = res.ari_kmeans_seeds[kind]
        assert set(per_km) == {"trained", *(m.name for m in noise)} and all(len(v) == 2 for v in per_km.values())
        per_encoder = res.ari_random_seeds[kind]
        assert len(per_encoder) == 3
        for row in ROWS:
            assert table["trained"][row] == pytest.approx(np.mean([v[row] for v in per_km["trained"]]), abs=1e-4)
            for enc, m in zip(per_encoder, noise):
                assert enc[row] == pytest.approx(np.mean([v[row] for v in per_km[m.name]]), abs=1e-4)
            assert table[RANDOM][row] == pytest.approx(np.mean([v[row] for v in per_encoder]), abs=1e-4)
    # The first k-means seed is the one behind the cluster maps.
    pred = res.upsampled("trained", "label", 0, 1).reshape(-1).numpy()
    assert res.ari_kmeans_seeds["known"]["trained"][0]["label"] == pytest.approx(
        adjusted_rand_score(truth[known], pred[known]), abs=1e-4)


def test_pipeline_is_seeded_and_the_feature_cache_changes_nothing():
    samples = [_two_class_sample(0)]
    cfg = ClusterConfig(k=3, fit_cells=500, n_init=1, seed=5)
    a = cluster_samples(PoolEncoder(), samples, cfg)
    b = cluster_samples(PoolEncoder(), samples, dataclasses.replace(cfg, cache_mb=0))  # encoded twice
    for row in ROWS:
        for st in range(5):
            assert torch.equal(a.labels["trained"][row][0][st], b.labels["trained"][row][0][st])


@pytest.mark.slow
def test_cluster_command_end_to_end(tmp_path, tiny_store, tiny_ckpt):
    out = tmp_path / "cluster"
    res = run_dbff("cluster", tiny_ckpt, "--data", tiny_store, "--out", out, "--k", "5", "--samples", "1",
                   "--fit-cells", "3000")
    assert res.returncode == 0, res.stderr
    data = json.loads((out / "clusters.json").read_text())
    assert [s["stage"] for s in data["stages"]] == [1, 2, 3, 4, 5]
    assert set(data["ari_stage1"]) == set(data["ari_stage1_known"]) == {"trained", "random-init", "raw-channels"}
    assert all(-1.0 <= v <= 1.0 for m in data["ari_stage1"].values() for v in m.values())
    assert len(data["ari_random_seeds"]["observed"]) == data["config"]["random_seeds"] == 3
    assert len(data["ari_kmeans_seeds"]["observed"]["trained"]) == data["config"]["kmeans_seeds"] == 3
    assert 0 < data["ari_cells"]["observed"]["input"] < data["ari_cells"]["known"]["input"]
    for s in data["stages"]:
        assert 0.0 <= s["noisy_share_input"] <= 1.0
        assert sum(s["fractions"]["label"]) == pytest.approx(1.0, abs=1e-3)
    assert (out / "clusters.png").stat().st_size > 10_000
    assert "Stage-1 clusters" in (out / "clusters.md").read_text()
    assert (out / "config.yaml").is_file()
    # A bad k is a one-line error.
    res = run_dbff("cluster", tiny_ckpt, "--data", tiny_store, "--out", out, "--k", "1")
    assert res.returncode == 2 and "cluster.k" in res.stderr
