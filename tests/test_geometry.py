"""Trajectory interpolation (linear + slerp) against hand-computed cases, and its refusals."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbff.errors import InputError
from dbff.geometry import Trajectory, invert_T, make_T, transform_points


def traj(max_gap_s=2.0, **kw):
    t = np.array([0.0, 1.0, 2.0])
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 2.0, 0]])
    q = Rotation.from_euler("z", np.array([[0.0], [90.0], [90.0]]), degrees=True).as_quat()
    return Trajectory(t, xyz, q, max_gap_s=max_gap_s, **kw)


def test_interpolation_midpoints():
    tr = traj()
    rot, xyz = tr.interpolate(np.array([0.5, 1.5, 2.0]))
    np.testing.assert_allclose(xyz, [[0.5, 0, 0], [1.0, 1.0, 0], [1.0, 2.0, 0]])
    np.testing.assert_allclose(rot.as_euler("zyx", degrees=True)[:, 0], [45.0, 90.0, 90.0], atol=1e-9)


def test_outside_and_gap_refused_with_names():
    tr = traj(max_gap_s=0.5, name="super_odom/odometry.npy")
    with pytest.raises(InputError, match=r"super_odom/odometry.npy.*outside"):
        tr.interpolate(np.array([2.5]))
    with pytest.raises(InputError, match="gap"):
        tr.interpolate(np.array([0.5]))
    assert traj(max_gap_s=0.5).covers(np.array([0.0, 0.5, 3.0])).tolist() == [True, False, False]


def test_non_monotonic_and_malformed_poses_refused():
    q = np.tile([0, 0, 0, 1.0], (3, 1))
    with pytest.raises(InputError, match=r"strictly increasing; t\[1\]=1\.0 is followed by t\[2\]=0\.5"):
        Trajectory(np.array([0.0, 1.0, 0.5]), np.zeros((3, 3)), q)
    with pytest.raises(InputError, match=r"\(N, 8\)"):
        Trajectory.from_array(np.zeros((4, 7)))
    with pytest.raises(InputError, match="norm"):
        Trajectory(np.array([0.0, 1.0]), np.zeros((2, 3)), np.array([[0, 0, 0, 2.0], [0, 0, 0, 1.0]]))
    with pytest.raises(InputError, match="NaN"):
        Trajectory(np.array([0.0, np.nan]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))


def test_transforms_round_trip():
    rng = np.random.default_rng(0)
    T = make_T(Rotation.from_rotvec(rng.normal(size=3)), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert_T(T), transform_points(T, p)), p, atol=1e-12)


def test_arc_length_and_speed():
    tr = traj()
    np.testing.assert_allclose(tr.arc_length(), [0.0, 1.0, 3.0])
    assert tr.speed(np.array([1.0]))[0] == pytest.approx(np.linalg.norm([0.5, 1.0]))


def test_time_at_arc_against_a_segment_scan():
    """The earliest time the distance reaches s: found by walking the segments one by one (stops
    included: a flat segment is passed at its end), t[0] before the start, NaN past the end."""
    from dbff.geometry import time_at_arc

    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.05, 0.2, 40))
    steps = rng.uniform(0, 1, 39) * (rng.uniform(0, 1, 39) > 0.2)  # some stops
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    s = np.concatenate([rng.uniform(-1, arc[-1] + 1, 200), arc[[0, 5, 17, -1]]])

    def slow(q: float) -> float:
        if q <= arc[0]:
            return t[0]
        for k in range(1, len(arc)):
            if arc[k] >= q:
                return t[k - 1] + (q - arc[k - 1]) / (arc[k] - arc[k - 1]) * (t[k] - t[k - 1])
        return np.nan

    np.testing.assert_allclose(time_at_arc(t, arc, s), [slow(q) for q in s], rtol=0, atol=1e-12)
