"""Range profile against hand-computed numbers on a tiny grid."""

import numpy as np
import pytest

from dbff.grid import BevGrid
from dbff.viz.profile import paper_problem_summary, range_profile


def layers(mask_s, mask_l, height, rgb_value):
    H, W = mask_s.shape
    return {
        "rgb_u8": np.full((3, H, W), rgb_value, np.uint8),
        "height_m": np.asarray(height, np.float32),
        "mask_stereo": mask_s,
        "mask_lidar": mask_l,
    }


def test_hand_computed_profile():
    grid = BevGrid(length_m=4.0, width_m=2.0, res_m=1.0, proximal_m=1.0)  # 2 rows x 4 cols, 1 m bins
    ms = np.array([[1, 1, 0, 0], [1, 0, 0, 1]], bool)
    ml = np.array([[1, 0, 0, 0], [0, 0, 1, 1]], bool)
    h_in = np.array([[0.5, 0, 0, 0], [0, 0, 2.0, 1.0]])
    truth = {"rgb_u8": np.full((3, 2, 4), 100, np.uint8), "height_m": np.zeros((2, 4), np.float32)}
    s = {"input": layers(ms, ml, h_in, 151), "label": layers(np.ones((2, 4), bool), ml, h_in * 0, 100), "truth": truth}
    prof = range_profile([s, s], grid, bin_m=1.0)
    # A cell with unknown truth (NaN) is not scored, and does not poison its bin.
    truth_nan = {**truth, "height_m": truth["height_m"].copy()}
    truth_nan["height_m"][1, 2] = np.nan
    s_nan = {**s, "truth": truth_nan}
    assert np.isnan(range_profile([s_nan], grid).mae("input", "height")[2])
    assert range_profile([s_nan], grid).mae("input", "height")[0] == pytest.approx(0.5)
    np.testing.assert_allclose(prof.observed_fraction("input", "stereo"), [1.0, 0.5, 0.0, 0.5])
    np.testing.assert_allclose(prof.observed_fraction("input", "lidar"), [0.5, 0.0, 0.5, 0.5])
    np.testing.assert_allclose(prof.observed_fraction("input", "any"), [1.0, 0.5, 0.5, 0.5])
    mae_h = prof.mae("input", "height")
    assert mae_h[0] == pytest.approx(0.5) and np.isnan(mae_h[1]) and mae_h[2] == pytest.approx(2.0)
    np.testing.assert_allclose(prof.mae("input", "rgb")[[0, 1, 3]], 51 / 255)
    np.testing.assert_allclose(prof.mae("label", "rgb"), 0.0)
    summary = paper_problem_summary(prof, BevGrid(length_m=4.0, width_m=2.0, res_m=1.0, proximal_m=1.0))
    # "first 6 m" covers the whole 4 m grid here; "far" = the last 6 m also covers it all.
    assert summary["input_obs_stereo_0_6m"] == pytest.approx(0.5)
    assert prof.n_samples == 2
