"""The one map convention: forward = +column, row 0 = the vehicle's far left, half-open cells."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dbff.errors import InputError
from dbff.geometry import EgoFrame, transform_points
from dbff.grid import BevGrid


def rasterise(grid: BevGrid, xy: np.ndarray) -> np.ndarray:
    row, col, inside = grid.cells(torch.from_numpy(xy[:, 0]), torch.from_numpy(xy[:, 1]))
    img = np.zeros(grid.shape, dtype=np.uint8)
    img[row[inside].numpy(), col[inside].numpy()] = 1
    return img


def test_default_grid_is_the_papers():
    g = BevGrid()
    assert g.shape == (1500, 1500)
    assert g.proximal_cols == 300
    assert g.y_left_m == 15.0


def test_hand_computed_cells():
    g = BevGrid()
    # 5 m ahead, 3 m to the left: column 5 / 0.02 = 250, row (15 - 3) / 0.02 = 600.
    row, col, inside = g.cells(torch.tensor([5.0]), torch.tensor([3.0]))
    assert (row.item(), col.item(), inside.item()) == (600, 250, True)
    # Directly ahead at 0.01 m sits in the first column, in the middle row (y = 0 -> row 750).
    row, col, inside = g.cells(torch.tensor([0.01]), torch.tensor([0.0]))
    assert (row.item(), col.item()) == (750, 0)


def test_asymmetric_fixture_and_its_mirrors_fail():
    """An 'L' drawn ahead-left of the vehicle: a long bar forward, a foot to the right."""
    g = BevGrid(length_m=1.0, width_m=1.0, res_m=0.1, proximal_m=0.2)
    # bar along +x at y = +0.25 (left), from x = 0.05 to 0.75; foot at x = 0.75 going right (-y).
    bar = np.array([[0.05 + 0.1 * i, 0.25] for i in range(8)])
    foot = np.array([[0.75, 0.15], [0.75, 0.05]])
    img = rasterise(g, np.concatenate([bar, foot]))
    expected = np.zeros((10, 10), dtype=np.uint8)
    expected[2, 0:8] = 1  # row 2 <- y in (0.2, 0.3]; columns 0..7 <- x in [0, 0.8)
    expected[3, 7] = 1  # y = 0.15 -> row 3
    expected[4, 7] = 1  # y = 0.05 -> row 4
    np.testing.assert_array_equal(img, expected)
    assert not np.array_equal(img, expected[::-1]), "a left-right mirrored map must fail"
    assert not np.array_equal(img, expected[:, ::-1]), "a forward-backward mirrored map must fail"
    assert not np.array_equal(img, expected.T), "a transposed map must fail"


def test_half_open_edges():
    g = BevGrid()
    # float64 inputs: a float32 0.06 is already 0.0599999986 and falls in column 2.
    x = torch.tensor([0.0, 0.06, 29.98, 30.0, -1e-12], dtype=torch.float64)
    y = torch.zeros(5)
    _, col, inside = g.cells(x, y)
    assert col[:3].tolist() == [0, 3, 1499]  # 0.06 m is the left edge of column 3
    assert inside.tolist() == [True, True, True, False, False]
    # rows: y = +15 is row 0 (inside), y = -15 is outside; y = 14.97 is in row 1.
    row, _, inside = g.cells(torch.full((3,), 1.0), torch.tensor([15.0, -15.0, 14.97], dtype=torch.float64))
    assert inside.tolist() == [True, False, True]
    assert row[0].item() == 0 and row[2].item() == 1


def test_nan_is_never_inside():
    g = BevGrid()
    _, _, inside = g.cells(torch.tensor([float("nan"), 1.0]), torch.tensor([0.0, float("inf")]))
    assert inside.tolist() == [False, False]


@settings(max_examples=200, deadline=None)
@given(st.floats(-2, 32, allow_nan=False), st.floats(-17, 17, allow_nan=False))
def test_cells_match_a_pure_python_reference(x, y):
    g = BevGrid()
    row, col, inside = g.cells(torch.tensor([x], dtype=torch.float64), torch.tensor([y], dtype=torch.float64))
    ref_col = math.floor(x * (1 / 0.02))
    ref_row = math.floor((15.0 - y) * (1 / 0.02))
    ref_inside = 0 <= ref_col < 1500 and 0 <= ref_row < 1500
    assert inside.item() == ref_inside
    if ref_inside:
        assert (row.item(), col.item()) == (ref_row, ref_col)


def test_ego_frame_removes_roll_and_pitch_and_keeps_heading():
    from scipy.spatial.transform import Rotation

    yaw = np.deg2rad(30.0)
    q = Rotation.from_euler("ZYX", [yaw, np.deg2rad(8.0), np.deg2rad(-5.0)]).as_quat()
    ego = EgoFrame.from_pose(np.array([10.0, 20.0, 3.0]), q)
    assert ego.yaw == pytest.approx(yaw)
    # A world point 2 m along the heading and 1 m up is (2, 0, 1) in the ego frame,
    # whatever the body's roll and pitch.
    p = np.array([[10.0 + 2 * np.cos(yaw), 20.0 + 2 * np.sin(yaw), 4.0]])
    np.testing.assert_allclose(transform_points(ego.T_ego_world(), p), [[2.0, 0.0, 1.0]], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs", [dict(res_m=0.0), dict(res_m=0.07), dict(proximal_m=40.0), dict(length_m=float("nan"))]
)
def test_bad_grid_is_a_clear_error(kwargs):
    with pytest.raises(ValueError, match="BevGrid"):
        BevGrid(**kwargs)


def test_cols_between():
    g = BevGrid()
    assert g.cols_between(0, 6) == slice(0, 300)
    assert g.cols_between(24, 30) == slice(1200, 1500)
    assert g.cols_between(20, 40) == slice(1000, 1500)
    assert issubclass(InputError, ValueError)
