"""The model-facing tensor convention: hand-computed cells and round trips."""

import torch

from dbff.dataset.tensors import HEIGHT_RANGE_M, HEIGHT_SCALE_M, height_unit, model_batch, model_input, model_target, to_height_m, to_rgb
from dbff.layers import BevLayers


def _layers() -> BevLayers:
    rgb = torch.zeros(3, 2, 3)
    rgb[:, 0, 0] = torch.tensor([1.0, 0.5, 0.0])
    rgb[:, 1, 2] = 0.25  # unobserved by stereo: must not leak into the input
    h = torch.zeros(2, 3)
    h[0, 1] = 1.0
    h[1, 1] = -7.0  # unobserved by LiDAR
    ms = torch.zeros(2, 3, dtype=torch.bool)
    ms[0, 0] = True
    ml = torch.zeros(2, 3, dtype=torch.bool)
    ml[0, 1] = True
    return BevLayers(rgb=rgb, height_m=h, mask_stereo=ms, mask_lidar=ml)


def test_model_input_hand_computed_cells():
    x = model_input(_layers())
    assert x.shape == (1, 6, 2, 3)
    assert torch.allclose(x[0, :3, 0, 0], torch.tensor([1.0, 0.0, -1.0]))
    assert torch.all(x[0, :3, 1, 2] == 0)  # a hole is 0 in normalised units
    assert x[0, 3, 0, 1] == 1.0 / HEIGHT_SCALE_M
    assert x[0, 3, 1, 1] == 0
    assert x[0, 4].sum() == 1 and x[0, 4, 0, 0] == 1
    assert x[0, 5].sum() == 1 and x[0, 5, 0, 1] == 1


def test_target_mask_and_round_trip():
    lab = _layers()
    y, m = model_target(lab)
    assert y.shape == m.shape == (1, 4, 2, 3)
    assert torch.equal(m[0, 0].bool(), lab.mask_stereo) and torch.equal(m[0, 2].bool(), lab.mask_stereo)
    assert torch.equal(m[0, 3].bool(), lab.mask_lidar)
    assert torch.allclose(to_rgb(y)[0][:, lab.mask_stereo], lab.rgb[:, lab.mask_stereo])
    assert torch.allclose(to_height_m(y)[0][lab.mask_lidar], lab.height_m[lab.mask_lidar])
    b = model_batch(lab, lab)
    assert torch.equal(b.x[:, :4] * b.mask, b.y)


def test_height_unit_range():
    lo, hi = HEIGHT_RANGE_M
    v = height_unit(torch.tensor([lo - 1, lo, (lo + hi) / 2, hi, hi + 5]))
    assert torch.allclose(v, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))
