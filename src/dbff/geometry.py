"""Poses, rigid transforms and trajectory interpolation (linear position + slerp rotation).

Conventions: quaternions are ``(qx, qy, qz, qw)`` (scipy's and ROS's order); a pose ``T_a_b`` maps
coordinates in frame ``b`` to frame ``a`` (``p_a = T_a_b @ p_b``). The vehicle frame is x forward,
y left, z up. The ego frame used by the maps is yaw-only (see :mod:`dbff.grid`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dbff.errors import InputError

if TYPE_CHECKING:  # scipy loads on first use: configs are checked without it
    from scipy.spatial.transform import Rotation


def make_T(rot: Rotation | np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Homogeneous 4x4 transform(s) from a rotation and a translation (m); batched if given many."""
    mat = rot.as_matrix() if hasattr(rot, "as_matrix") else np.asarray(rot, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    batch = mat.shape[:-2]
    T = np.zeros(batch + (4, 4), dtype=np.float64)
    T[..., :3, :3] = mat
    T[..., :3, 3] = trans
    T[..., 3, 3] = 1.0
    return T


def T_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform(s) from position(s) (m) and quaternion(s) ``(qx, qy, qz, qw)``."""
    from scipy.spatial.transform import Rotation

    return make_T(Rotation.from_quat(np.asarray(quat_xyzw, dtype=np.float64)), xyz)


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``(..., 4, 4)``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one 4x4 transform to ``(P, 3)`` points; returns float64 ``(P, 3)``."""
    pts = np.asarray(points, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def yaw_of(quat_xyzw: np.ndarray) -> np.ndarray:
    """Heading (rad) of the body x axis projected onto the horizontal plane."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(np.asarray(quat_xyzw, dtype=np.float64)).as_matrix()
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


@dataclass(frozen=True)
class EgoFrame:
    """The gravity-aligned, yaw-only ego frame of one pose (origin at the pose position)."""

    xyz: np.ndarray
    """Origin in the world frame (m), shape ``(3,)``."""
    yaw: float
    """Heading (rad), counter-clockwise from world +x."""

    @staticmethod
    def from_pose(xyz: np.ndarray, quat_xyzw: np.ndarray) -> EgoFrame:
        """Ego frame of a full 6-DoF pose: keep position and yaw, drop roll and pitch."""
        return EgoFrame(np.asarray(xyz, dtype=np.float64).reshape(3), float(yaw_of(quat_xyzw)))

    def T_world_ego(self) -> np.ndarray:
        """4x4 transform from ego to world coordinates."""
        from scipy.spatial.transform import Rotation

        return make_T(Rotation.from_euler("z", self.yaw), self.xyz)

    def T_ego_world(self) -> np.ndarray:
        """4x4 transform from world to ego coordinates."""
        return invert_T(self.T_world_ego())


class Trajectory:
    """Time-stamped 6-DoF poses ``T_world_vehicle`` with interpolation that refuses to bridge gaps.

    ``t``: ``(N,)`` seconds, strictly increasing; ``xyz``: ``(N, 3)`` m; ``quat_xyzw``: ``(N, 4)``.
    """

    def __init__(
        self,
        t: np.ndarray,
        xyz: np.ndarray,
        quat_xyzw: np.ndarray,
        *,
        max_gap_s: float = 0.5,
        name: str = "poses",
    ) -> None:
        t = np.asarray(t, dtype=np.float64)
        xyz = np.asarray(xyz, dtype=np.float64)
        quat = np.asarray(quat_xyzw, dtype=np.float64)
        if t.ndim != 1 or xyz.shape != (t.shape[0], 3) or quat.shape != (t.shape[0], 4):
            raise InputError(
                f"{name}: expected t (N,), xyz (N, 3) and quat_xyzw (N, 4); got shapes "
                f"{t.shape}, {xyz.shape}, {quat.shape}"
            )
        if t.shape[0] < 2:
            raise InputError(f"{name}: need at least 2 poses to interpolate, got {t.shape[0]}")
        if not (np.isfinite(t).all() and np.isfinite(xyz).all() and np.isfinite(quat).all()):
            bad = int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(xyz).all(1) & np.isfinite(quat).all(1)))[0])
            raise InputError(f"{name}: pose {bad} (t={t[bad]}) has a NaN or inf value")
        norms = np.linalg.norm(quat, axis=1)
        if (np.abs(norms - 1.0) > 1e-3).any():
            bad = int(np.flatnonzero(np.abs(norms - 1.0) > 1e-3)[0])
            raise InputError(
                f"{name}: quaternion {bad} (t={t[bad]}) has norm {norms[bad]:.4f}, expected 1 "
                "(order must be qx, qy, qz, qw)"
            )
        dt = np.diff(t)
        if (dt <= 0).any():
            bad = int(np.flatnonzero(dt <= 0)[0])
            raise InputError(
                f"{name}: timestamps must be strictly increasing; t[{bad}]={float(t[bad])!r} is "
                f"followed by t[{bad + 1}]={float(t[bad + 1])!r}"
            )
        self.name = name
        self.t = t
        self.xyz = xyz
        self.quat_xyzw = quat / norms[:, None]
        self.max_gap_s = float(max_gap_s)
        from scipy.spatial.transform import Rotation, Slerp

        self._rot = Rotation.from_quat(self.quat_xyzw)
        self._slerp = Slerp(self.t, self._rot)

    def __len__(self) -> int:
        return self.t.shape[0]

    @staticmethod
    def from_array(arr: np.ndarray, *, max_gap_s: float = 0.5, name: str = "poses") -> Trajectory:
        """From an ``(N, 8)`` array of rows ``t x y z qx qy qz qw``."""
        arr = np.asarray(arr, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 8:
            raise InputError(f"{name}: expected an (N, 8) array of t x y z qx qy qz qw, got shape {arr.shape}")
        return Trajectory(arr[:, 0], arr[:, 1:4], arr[:, 4:8], max_gap_s=max_gap_s, name=name)

    def to_array(self) -> np.ndarray:
        """``(N, 8)`` rows ``t x y z qx qy qz qw``."""
        return np.concatenate([self.t[:, None], self.xyz, self.quat_xyzw], axis=1)

    def covers(self, times: np.ndarray) -> np.ndarray:
        """Boolean mask: which query times (s) can be interpolated (inside the span, no long gap)."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        idx = np.clip(np.searchsorted(self.t, times, side="right"), 1, len(self.t) - 1)
        gap = self.t[idx] - self.t[idx - 1]
        on_pose = (self.t[idx] == times) | (self.t[idx - 1] == times)
        return inside & ((gap <= self.max_gap_s + 1e-9) | on_pose)

    def _check(self, times: np.ndarray) -> None:
        ok = self.covers(times)
        if not ok.all():
            bad = float(np.atleast_1d(times)[np.flatnonzero(~ok)[0]])
            if bad < self.t[0] or bad > self.t[-1]:
                raise InputError(
                    f"{self.name}: time {bad:.6f} s lies outside the trajectory "
                    f"[{self.t[0]:.6f}, {self.t[-1]:.6f}] s"
                )
            i = int(np.searchsorted(self.t, bad, side="right"))
            raise InputError(
                f"{self.name}: time {bad:.6f} s falls in a gap of {self.t[i] - self.t[i - 1]:.3f} s "
                f"between poses {i - 1} and {i}, longer than max_gap_s={self.max_gap_s}"
            )

    def interpolate(self, times: np.ndarray) -> tuple[Rotation, np.ndarray]:
        """Rotations and positions (m) at the query times (s); raises :class:`InputError` if a
        time is outside the trajectory or inside a gap longer than ``max_gap_s``."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        self._check(times)
        idx = np.clip(np.searchsorted(self.t, times, side="right"), 1, len(self.t) - 1)
        t0, t1 = self.t[idx - 1], self.t[idx]
        w = ((times - t0) / (t1 - t0))[:, None]
        xyz = (1.0 - w) * self.xyz[idx - 1] + w * self.xyz[idx]
        return self._slerp(times), xyz

    def T_world_vehicle(self, times: np.ndarray) -> np.ndarray:
        """``(M, 4, 4)`` vehicle-to-world transforms at the query times (s)."""
        rot, xyz = self.interpolate(times)
        return make_T(rot, xyz)

    def ego_frame(self, time: float) -> EgoFrame:
        """The yaw-only ego frame at one time (s)."""
        rot, xyz = self.interpolate(np.array([time]))
        return EgoFrame.from_pose(xyz[0], rot.as_quat()[0])

    def arc_length(self) -> np.ndarray:
        """Cumulative distance travelled (m) at each pose, ``(N,)``, starting at 0."""
        steps = np.linalg.norm(np.diff(self.xyz, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def speed(self, times: np.ndarray | None = None) -> np.ndarray:
        """Speed (m/s) from finite differences of positions, at the pose times or query times."""
        v = np.gradient(self.xyz, self.t, axis=0)
        s = np.linalg.norm(v, axis=1)
        if times is None:
            return s
        return np.interp(np.asarray(times, dtype=np.float64), self.t, s)


def time_at_arc(t: np.ndarray, arc: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Earliest time (s) at which the cumulative distance ``arc`` (m, non-decreasing, sampled at
    times ``t``) reaches each ``s_m``, interpolated linearly within a segment; ``t[0]`` at or
    before the start and NaN past the end."""
    s_m = np.asarray(s_m, dtype=np.float64)
    i = np.searchsorted(arc, s_m, side="left")
    out = np.full(s_m.shape, np.nan)
    ok = i < len(arc)
    i0 = np.clip(i - 1, 0, len(arc) - 1)
    i1 = np.clip(i, 0, len(arc) - 1)
    seg = arc[i1] - arc[i0]
    frac = np.where(seg > 0, (s_m - arc[i0]) / np.where(seg > 0, seg, 1.0), 1.0)
    at = t[i0] + frac * (t[i1] - t[i0])
    out[ok] = np.where(i[ok] == 0, t[0], at[ok])
    return out
