"""Masked MAE and its splits, masked SSIM, FID tiles and FidSet, and the FID InceptionV3 module,
each against an independent reference (slow numpy loops, scikit-image, scipy's sqrtm, a
hand-written table of the published weight file's keys)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.linalg
import torch
from skimage.metrics import structural_similarity

from dbff.dataset.tensors import HEIGHT_RANGE_M, HEIGHT_SCALE_M
from dbff.errors import InputError
from dbff.evaluation.metrics import (
    FILL,
    SSIM_BORDER,
    FidSet,
    MeanAccumulator,
    Scored,
    TileSpec,
    cut_tiles,
    image01,
    ssim_map,
    ssim_scored,
    tile_origins,
    update_mae,
    update_ssim,
)
from dbff.models.inception import WEIGHT_FILES, FidInceptionV3, fid_extractor, random_init_

torch.set_num_threads(2)


def _random_case(seed=0, B=2, H=18, W=30, col0=3, res_m=1.0):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(B, 4, H, W, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some RGB outside [-1, 1]
    target = torch.rand(B, 4, H, W, generator=g, dtype=torch.float64) * 2 - 1
    masks = [torch.rand(B, H, W, generator=g) < p for p in (0.7, 0.6, 0.5, 0.4)]
    dist = (torch.arange(W, dtype=torch.float64) + col0 + 0.5) * res_m  # a window starting at column col0
    return pred, target, Scored(masks[0], masks[1], masks[2], masks[3], dist)


def _slow_mae(pred, target, scored, bins):
    """Cell by cell, the obvious way."""
    p, t = pred.numpy(), target.numpy()
    sums: dict = {}
    B, _, H, W = p.shape
    for b in range(B):
        for i in range(H):
            for j in range(W):
                d = float(scored.dist_m[j])
                for mod, tm, im in (("rgb", scored.target_rgb, scored.input_rgb), ("height", scored.target_height, scored.input_height)):
                    if not tm[b, i, j]:
                        continue
                    if mod == "rgb":
                        e = np.mean([abs(min(max((p[b, c, i, j] + 1) / 2, 0), 1) - min(max((t[b, c, i, j] + 1) / 2, 0), 1))
                                     for c in range(3)])
                    else:
                        e = abs(p[b, 3, i, j] - t[b, 3, i, j]) * HEIGHT_SCALE_M
                    groups = ["all", "input_observed" if im[b, i, j] else "input_unobserved"]
                    for k, (lo, hi) in enumerate(bins):
                        if lo <= d < hi or (k == len(bins) - 1 and d == hi):
                            groups.append(f"{lo:g}-{hi:g}m")
                    for gname in groups:
                        s = sums.setdefault((mod, gname), [0.0, 0])
                        s[0] += e
                        s[1] += 1
    return {k: v[0] / v[1] for k, v in sums.items()}


def test_mae_and_splits_match_a_cell_by_cell_reference():
    bins = ((0.0, 6.0), (6.0, 20.0), (20.0, 30.0))
    pred, target, scored = _random_case()
    acc: dict[str, MeanAccumulator] = {}
    update_mae(acc, pred, target, scored, bins)
    ref = _slow_mae(pred, target, scored, bins)
    for (mod, name), value in ref.items():
        assert acc[mod].means()[name] == pytest.approx(value, rel=1e-9), (mod, name)
    # Columns beyond 30 m (col0 = 3, 30 columns of 1 m) fall in no bin; every scored cell is in one split.
    for mod in ("rgb", "height"):
        c = acc[mod].counts
        assert c["input_observed"] + c["input_unobserved"] == c["all"]
        assert c["0-6m"] + c["6-20m"] + c["20-30m"] < c["all"]


def test_mae_pools_cells_over_updates():
    pred, target, scored = _random_case(seed=1, B=2)
    one: dict[str, MeanAccumulator] = {}
    update_mae(one, pred, target, scored)
    two: dict[str, MeanAccumulator] = {}
    for b in range(2):
        s = Scored(*(m[b:b + 1] for m in (scored.target_rgb, scored.target_height, scored.input_rgb, scored.input_height)), scored.dist_m)
        update_mae(two, pred[b:b + 1], target[b:b + 1], s)
    assert two["rgb"].means()["all"] == pytest.approx(one["rgb"].means()["all"], rel=1e-12)
    assert two["height"].counts == one["height"].counts


def _skimage_ssim(a, b, **kw):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, **kw)


@pytest.mark.parametrize("channels", [1, 3])
def test_ssim_matches_scikit_image_on_unmasked_images(channels):
    rng = np.random.default_rng(channels)
    a = rng.random((channels, 40, 52))
    b = np.clip(a + 0.25 * rng.standard_normal(a.shape), 0, 1)
    ref = _skimage_ssim(a, b, channel_axis=0) if channels == 3 else _skimage_ssim(a[0], b[0])
    m = ssim_map(torch.from_numpy(a)[None], torch.from_numpy(b)[None])
    scored = ssim_scored(torch.ones(1, 40, 52, dtype=torch.bool))
    assert float(m[scored].mean()) == pytest.approx(ref, abs=1e-10)


def test_masked_ssim_fills_unobserved_cells_identically_in_both_images():
    pred, target, scored = _random_case(seed=2, B=1, H=30, W=34)
    acc = MeanAccumulator()
    update_ssim(acc, pred, target, scored)
    for mod, mask in (("rgb", scored.target_rgb[0].numpy()), ("height", scored.target_height[0].numpy())):
        a, b = image01(pred, mod)[0].numpy(), image01(target, mod)[0].numpy()
        a, b = np.where(mask, a, FILL), np.where(mask, b, FILL)
        if mod == "rgb":
            _, full = _skimage_ssim(a, b, channel_axis=0, full=True)
            full = full.mean(axis=0)
        else:
            _, full = _skimage_ssim(a[0], b[0], full=True)
        inner = np.zeros_like(mask)
        inner[SSIM_BORDER:-SSIM_BORDER, SSIM_BORDER:-SSIM_BORDER] = True
        assert acc.means()[mod] == pytest.approx(full[mask & inner].mean(), abs=1e-9)


def test_height_image_uses_the_fixed_metre_range():
    y = torch.zeros(1, 4, 1, 3)
    lo, hi = HEIGHT_RANGE_M
    y[0, 3, 0] = torch.tensor([lo, 0.0, hi + 5.0]) / HEIGHT_SCALE_M
    assert image01(y, "height")[0, 0, 0].tolist() == pytest.approx([0.0, 0.5, 1.0])


def test_a_prediction_equal_on_observed_cells_scores_mae_0_and_ssim_1():
    _, target, scored = _random_case(seed=3, B=1, H=30, W=30)
    pred = target.clone()
    hole = ~(scored.target_rgb | scored.target_height)
    pred[:, :, hole[0]] = 0.9  # anything where the label saw nothing
    mae: dict[str, MeanAccumulator] = {}
    update_mae(mae, pred, target, scored)
    ssim = MeanAccumulator()
    update_ssim(ssim, pred, target, scored)
    assert mae["rgb"].means()["all"] == 0.0 and mae["height"].means()["all"] == 0.0
    assert ssim.means()["rgb"] == pytest.approx(1.0, abs=1e-6) and ssim.means()["height"] == pytest.approx(1.0, abs=1e-6)


def test_tiles_cover_the_map_and_keep_mostly_observed_ones():
    assert tile_origins(1500, 256) == [0, 249, 498, 746, 995, 1244]
    for size, tile in ((1500, 256), (300, 128), (256, 256), (100, 256), (257, 256)):
        starts = tile_origins(size, tile)
        side = min(tile, size)
        covered = np.zeros(size, bool)
        for s in starts:
            covered[s:s + side] = True
        assert covered.all() and starts[-1] + side == size
    observed = torch.zeros(1, 20, 30, dtype=torch.bool)
    observed[0, :10, :10] = True  # the top-left 10 x 10 tile is observed, the rest not
    assert TileSpec(10, 0.5).select(observed) == [(0, 0, 0, 10)]
    img = torch.rand(1, 1, 20, 30)
    tiles = cut_tiles(img, observed, [(0, 0, 5, 10)])
    assert tiles.shape == (1, 3, 10, 10)
    assert torch.equal(tiles[0, 0, :, :5], img[0, 0, :10, 5:10]) and (tiles[0, :, :, 5:] == FILL).all()


@pytest.fixture(scope="module")
def small_net():
    # Native input size (no 299 resize) keeps the tests quick; the architecture is the real one.
    return random_init_(FidInceptionV3(resize_to=None), seed=1)


def _frechet(f1: np.ndarray, f2: np.ndarray) -> float:
    mu1, mu2 = f1.mean(0), f2.mean(0)
    s1, s2 = np.cov(f1, rowvar=False), np.cov(f2, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


@pytest.mark.parametrize("n1, n2, d", [(6, 9, 40), (50, 40, 8), (3, 3, 3)])
def test_frechet_distance_matches_the_matrix_square_root(n1, n2, d):
    """Both branches (nuclear norm of A B^T with fewer samples than dimensions, eigenvalues of
    S1 S2 with more) against scipy's sqrtm of the covariance product."""
    from dbff.evaluation.metrics import frechet_distance

    g = np.random.default_rng(n1 + d)
    f1 = g.normal(size=(n1, d)) * g.uniform(0.1, 2.0, d)
    f2 = g.normal(size=(n2, d)) + 0.3
    got = frechet_distance(torch.from_numpy(f1), torch.from_numpy(f2))
    assert got == pytest.approx(_frechet(f1, f2), rel=1e-6, abs=1e-9)
    assert frechet_distance(torch.from_numpy(f1), torch.from_numpy(f1)) == pytest.approx(0.0, abs=1e-9)


def _reference_fid(f1: np.ndarray, f2: np.ndarray) -> float:
    """scipy's matrix square root for small feature sizes; torchmetrics' own FID formula
    (eigenvalues of the 2048 x 2048 covariance product, seconds rather than a minute) for the
    published width."""
    if f1.shape[1] <= 256:
        return _frechet(f1, f2)
    from torchmetrics.image.fid import _compute_fid

    x, y = torch.from_numpy(f1), torch.from_numpy(f2)
    return float(_compute_fid(x.mean(0), torch.cov(x.T), y.mean(0), torch.cov(y.T)))


class FirstFeatures(torch.nn.Module):
    """The first ``k`` of the module's pool features: a 2048 x 2048 eigen-decomposition takes
    minutes on a loaded 2-core machine, 64 x 64 none (the full size runs in the slow test)."""

    def __init__(self, net, k):
        super().__init__()
        self.net, self.num_features = net, k

    def forward(self, x):
        return self.net(x)[:, :self.num_features]


@pytest.mark.parametrize("k", [64, pytest.param(2048, marks=pytest.mark.slow)])
def test_fidset_matches_the_frechet_formula_on_the_same_features(small_net, k):
    small_net = small_net if k == 2048 else FirstFeatures(small_net, k)
    g = torch.Generator().manual_seed(0)
    real = torch.rand(5, 3, 75, 75, generator=g)
    fakes = {"close": (real[:4] + 0.05 * torch.randn(4, 3, 75, 75, generator=g)).clamp(0, 1),
             "far": torch.rand(4, 3, 75, 75, generator=g) ** 3, "same": real}
    fs = FidSet(small_net, list(fakes), batch=4)
    fs.update_real(real[:3])
    fs.update_real(real[3:])  # several updates pool
    for name, imgs in fakes.items():
        fs.update_fake(name, imgs)
    got = fs.compute()
    with torch.no_grad():
        fr = small_net(real).double().numpy()
        ref = {n: _reference_fid(fr, small_net(fakes[n]).double().numpy()) for n in ("close", "far")}
    for n in ref:
        assert got[n] == pytest.approx(ref[n], rel=1e-3, abs=1e-6)
    assert got["close"] < got["far"]
    assert abs(got["same"]) < 1e-4 * float(np.trace(np.cov(fr, rowvar=False)))


def test_fidset_with_too_few_tiles_is_nan(small_net, caplog):
    fs = FidSet(small_net, ["a"])
    fs.update_real(torch.rand(1, 3, 80, 80))
    fs.update_fake("a", torch.rand(1, 3, 80, 80))
    with caplog.at_level(logging.WARNING):
        assert np.isnan(fs.compute()["a"])
    assert "at least 2" in caplog.text


# --- the published file's layout, written out from InceptionV3's definition (torchvision's
# Inception3 without the aux head, 1008 classes). Each entry: conv name -> (out, in, kh, kw).

def _mixed_a(cin, pool):
    return {"branch1x1": (64, cin, 1, 1), "branch5x5_1": (48, cin, 1, 1), "branch5x5_2": (64, 48, 5, 5),
            "branch3x3dbl_1": (64, cin, 1, 1), "branch3x3dbl_2": (96, 64, 3, 3), "branch3x3dbl_3": (96, 96, 3, 3),
            "branch_pool": (pool, cin, 1, 1)}


def _mixed_c(c7):
    return {"branch1x1": (192, 768, 1, 1), "branch7x7_1": (c7, 768, 1, 1), "branch7x7_2": (c7, c7, 1, 7),
            "branch7x7_3": (192, c7, 7, 1), "branch7x7dbl_1": (c7, 768, 1, 1), "branch7x7dbl_2": (c7, c7, 7, 1),
            "branch7x7dbl_3": (c7, c7, 1, 7), "branch7x7dbl_4": (c7, c7, 7, 1), "branch7x7dbl_5": (192, c7, 1, 7),
            "branch_pool": (192, 768, 1, 1)}


def _mixed_e(cin):
    return {"branch1x1": (320, cin, 1, 1), "branch3x3_1": (384, cin, 1, 1), "branch3x3_2a": (384, 384, 1, 3),
            "branch3x3_2b": (384, 384, 3, 1), "branch3x3dbl_1": (448, cin, 1, 1), "branch3x3dbl_2": (384, 448, 3, 3),
            "branch3x3dbl_3a": (384, 384, 1, 3), "branch3x3dbl_3b": (384, 384, 3, 1), "branch_pool": (192, cin, 1, 1)}


PUBLISHED_CONVS = {
    "Conv2d_1a_3x3": (32, 3, 3, 3), "Conv2d_2a_3x3": (32, 32, 3, 3), "Conv2d_2b_3x3": (64, 32, 3, 3),
    "Conv2d_3b_1x1": (80, 64, 1, 1), "Conv2d_4a_3x3": (192, 80, 3, 3),
    **{f"Mixed_5b.{k}": v for k, v in _mixed_a(192, 32).items()},
    **{f"Mixed_5c.{k}": v for k, v in _mixed_a(256, 64).items()},
    **{f"Mixed_5d.{k}": v for k, v in _mixed_a(288, 64).items()},
    "Mixed_6a.branch3x3": (384, 288, 3, 3), "Mixed_6a.branch3x3dbl_1": (64, 288, 1, 1),
    "Mixed_6a.branch3x3dbl_2": (96, 64, 3, 3), "Mixed_6a.branch3x3dbl_3": (96, 96, 3, 3),
    **{f"Mixed_6b.{k}": v for k, v in _mixed_c(128).items()},
    **{f"Mixed_6c.{k}": v for k, v in _mixed_c(160).items()},
    **{f"Mixed_6d.{k}": v for k, v in _mixed_c(160).items()},
    **{f"Mixed_6e.{k}": v for k, v in _mixed_c(192).items()},
    "Mixed_7a.branch3x3_1": (192, 768, 1, 1), "Mixed_7a.branch3x3_2": (320, 192, 3, 3),
    "Mixed_7a.branch7x7x3_1": (192, 768, 1, 1), "Mixed_7a.branch7x7x3_2": (192, 192, 1, 7),
    "Mixed_7a.branch7x7x3_3": (192, 192, 7, 1), "Mixed_7a.branch7x7x3_4": (192, 192, 3, 3),
    **{f"Mixed_7b.{k}": v for k, v in _mixed_e(1280).items()},
    **{f"Mixed_7c.{k}": v for k, v in _mixed_e(2048).items()},
}


def published_layout() -> dict[str, tuple[int, ...]]:
    """Every key of pt_inception-2015-12-05-6726825d.pth (without num_batches_tracked) and its shape."""
    out: dict[str, tuple[int, ...]] = {}
    for name, shape in PUBLISHED_CONVS.items():
        out[f"{name}.conv.weight"] = shape
        for p in ("weight", "bias", "running_mean", "running_var"):
            out[f"{name}.bn.{p}"] = (shape[0],)
    out["fc.weight"] = (1008, 2048)
    out["fc.bias"] = (1008,)
    return out


def test_module_state_dict_matches_the_published_layout():
    layout = published_layout()
    assert len(PUBLISHED_CONVS) == 94 and len(layout) == 472
    sd = FidInceptionV3().state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == layout
    tops = {k.split(".")[0] for k in layout}
    assert len(tops) == 17  # 5 stem convolutions, 11 mixed blocks, fc


def _write_weights(path, with_counter=False, seed=0, bad_key=None):
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, shape in published_layout().items():
        t = torch.randn(shape, generator=g) * 0.01
        if k.endswith("running_var"):
            t = t.abs() + 1.0
        sd[k] = t
        if with_counter and k.endswith("bn.running_var"):
            sd[k.replace("running_var", "num_batches_tracked")] = torch.tensor(0)
    if bad_key is not None:
        sd[bad_key] = torch.zeros(3)
    torch.save(sd, path)
    return sd


@pytest.mark.parametrize("with_counter", [False, True])
def test_a_file_with_the_published_keys_loads(tmp_path, with_counter):
    path = tmp_path / WEIGHT_FILES[0]
    sd = _write_weights(path, with_counter=with_counter)
    fx = fid_extractor(path)
    assert fx.pretrained and fx.path == path and WEIGHT_FILES[0] in fx.name
    got = fx.net.state_dict()
    for k in ("Conv2d_1a_3x3.conv.weight", "Mixed_7c.branch_pool.bn.running_var", "fc.bias"):
        assert torch.equal(got[k], sd[k])
    # torch-fidelity's name in a folder, and the torch hub cache, are found too.
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    path.rename(tmp_path / "hub" / "checkpoints" / WEIGHT_FILES[1])
    assert fid_extractor(tmp_path / "hub" / "checkpoints").path.name == WEIGHT_FILES[1]


def test_hub_cache_is_searched_and_bad_files_name_themselves(tmp_path, monkeypatch):
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    _write_weights(hub / WEIGHT_FILES[0], bad_key="Mixed_5b.branch1x1.conv.weight")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(InputError, match=WEIGHT_FILES[0]):
        fid_extractor()
    with pytest.raises(InputError, match="not found"):
        fid_extractor(tmp_path / "nothing.pth")


def test_missing_weights_fall_back_loudly_and_random_is_seeded(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    with caplog.at_level(logging.WARNING):
        fx = fid_extractor(resize_to=None)
    assert not fx.pretrained and "RANDOM" in fx.name and "RANDOMLY INITIALISED" in caplog.text
    chosen = fid_extractor("random", resize_to=None)
    assert "RANDOM" in chosen.name
    a, b = fx.net.state_dict(), chosen.net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # same seed, same weights
    x = torch.rand(2, 3, 80, 80)
    with torch.no_grad():
        f = chosen.net(x)
    assert f.shape == (2, 2048) and torch.isfinite(f).all() and f.std() > 0


def _kid_by_loops(x: np.ndarray, y: np.ndarray) -> float:
    """The unbiased MMD^2 under (x.y/d + 1)^3, one pair at a time."""
    d = x.shape[1]

    def k(a, b):
        return (float(a @ b) / d + 1) ** 3

    m, n = len(x), len(y)
    sxx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    syy = sum(k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    sxy = sum(k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return sxx + syy - 2 * sxy


def test_kid_against_torchmetrics_and_a_loop_over_pairs():
    from torchmetrics.image.kid import poly_mmd

    from dbff.evaluation.metrics import kernel_inception_distance

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(12, 40)), rng.normal(0.3, 1.2, size=(12, 40))
    got = kernel_inception_distance(torch.from_numpy(x), torch.from_numpy(y))
    assert got == pytest.approx(float(poly_mmd(torch.from_numpy(x), torch.from_numpy(y))), rel=1e-10)
    z = rng.normal(0.3, 1.2, size=(7, 40))  # unequal set sizes: torchmetrics assumes equal ones
    assert kernel_inception_distance(torch.from_numpy(x), torch.from_numpy(z)) == pytest.approx(_kid_by_loops(x, z), rel=1e-10)
    # Unbiased: two draws of one distribution average to about 0 (FID from this few is far above 0).
    same = [kernel_inception_distance(torch.from_numpy(rng.normal(size=(10, 40))), torch.from_numpy(rng.normal(size=(10, 40))))
            for _ in range(60)]
    assert abs(np.mean(same)) < 3 * np.std(same) / np.sqrt(len(same))
    assert np.isnan(kernel_inception_distance(torch.from_numpy(x[:1]), torch.from_numpy(y)))


def test_a_fid_from_fewer_tiles_than_dimensions_is_marked():
    from dbff.evaluation.scoring import TableRows
    from dbff.evaluation.table1 import RANK_DEFICIENT, fid_note, main_rows

    row = {"parameters": None, "rgb_mae": 0.1, "rgb_fid": 12.5, "rgb_kid": 0.01, "rgb_ssim": 0.5, "height_mae_m": 0.05,
           "height_fid": 3.25, "height_kid": -0.002, "height_ssim": 0.6}
    few = TableRows("label", 3, {"rgb": 24, "height": 3000}, feature_dim=2048, rows={"m": row})
    cells = main_rows(few)[0]
    assert cells[3] == "12.5000" + RANK_DEFICIENT and cells[7] == "3.2500" and cells[4] == "0.0100"
    assert "24 rgb tiles, fewer than its 2048 feature dimensions" in fid_note(few)
    enough = TableRows("label", 3, {"rgb": 2048, "height": 3000}, feature_dim=2048, rows={"m": row})
    assert RANK_DEFICIENT not in "".join(main_rows(enough)[0]) and fid_note(enough) is None
