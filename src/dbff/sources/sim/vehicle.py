"""The drive: speed profile along the trail, four-corner quarter-car suspension, IMU, shocks, wheel
speeds, true poses and drifted odometry.

Everything runs at ``sim_hz`` (1 kHz by default). The body is four independent quarter cars (one
per corner, linear, exact zero-order-hold discretisation) driven by the ground height under each
tyre, averaged over the contact patch; heave, pitch and roll are the plane through the four sprung
corners. Outputs are anti-alias filtered and decimated (``scipy.signal.resample_poly``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg, signal
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from dbff.sources.sim.config import DriftConfig, VehicleConfig
from dbff.sources.sim.world import Terrain, TrailPath

G = 9.81


@dataclass
class Drive:
    """The simulated drive at ``sim_hz``: true vehicle poses and proprioception."""

    t: np.ndarray
    """``(K,)`` s."""
    xyz: np.ndarray
    """``(K, 3)`` vehicle-frame origin in the world (m)."""
    rot: Rotation
    """``K`` vehicle orientations (world from vehicle)."""
    speed: np.ndarray
    """``(K,)`` m/s."""
    s: np.ndarray
    """``(K,)`` distance along the trail (m)."""
    imu: np.ndarray
    """``(Ki, 7)`` t wx wy wz ax ay az at ``imu_hz`` (rad/s, m/s^2, vehicle frame)."""
    shock: np.ndarray
    """``(Ks, 5)`` t FL FR RL RR shock compression (m, relative to static ride height)."""
    wheel_speed: np.ndarray
    """``(Kw, 5)`` t FL FR RL RR (m/s)."""

    def T_world_vehicle(self, times: np.ndarray) -> np.ndarray:
        """``(M, 4, 4)`` true poses at the nearest sim step of each time (s)."""
        k = self.index(times)
        T = np.zeros((k.shape[0], 4, 4))
        T[:, :3, :3] = self.rot[k].as_matrix()
        T[:, :3, 3] = self.xyz[k]
        T[:, 3, 3] = 1.0
        return T

    def index(self, times: np.ndarray) -> np.ndarray:
        """Nearest sim step of each time (s), clipped to the drive."""
        dt = self.t[1] - self.t[0]
        return np.clip(np.rint((np.asarray(times) - self.t[0]) / dt).astype(np.int64), 0, len(self.t) - 1)


def speed_profile(cfg: VehicleConfig, trail: TrailPath, length_m: float, dt: float, stops_m: list[float] | None = None,
                  caps=None) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and distance (m) at each sim step: rest, accelerate, slow for curves and for
    ``caps(s_grid)`` (the ground, :func:`~dbff.sources.sim.route.ground_speed_caps`), stop at
    ``stops_m`` (default: ``stop_at_m``)."""
    ds = 0.05
    s_grid = np.arange(0.0, length_m + 5.0, ds)
    kappa = np.abs(trail.curvature(trail.x_of_s(s_grid)))
    v_lim = np.minimum(cfg.v_max_mps, np.sqrt(cfg.a_lat_max_mps2 / np.maximum(kappa, 1e-6)))
    if caps is not None:
        v_lim = np.minimum(v_lim, caps(s_grid))
    if stops_m is None:
        stops_m = [cfg.stop_at_m] if 0 <= cfg.stop_at_m < length_m else []
    for stop in stops_m:
        v_lim[np.abs(s_grid - stop) < ds] = 0.0
    # Backward pass: braking-feasible limit.
    for i in range(len(s_grid) - 2, -1, -1):
        v_lim[i] = min(v_lim[i], np.sqrt(v_lim[i + 1] ** 2 + 2 * cfg.a_brake_mps2 * ds))
    v_list, s_list = [], []
    s, v, t = 0.0, 0.0, 0.0
    pending = sorted(stops_m)
    hold = cfg.rest_s
    creep = 0.3  # m/s: the planned profile reaches 0 only at the stop point itself
    while s < length_m:
        if hold > 0:
            v = 0.0
            hold -= dt
        else:
            target = float(np.interp(s, s_grid, v_lim))
            v = min(v + cfg.a_accel_mps2 * dt, max(target, creep))
            if pending and s >= pending[0]:
                pending.pop(0)
                hold, v = cfg.stop_s, 0.0
        s += v * dt
        t += dt
        v_list.append(v)
        s_list.append(s)
    v_arr = np.array(v_list)
    # Smooth the speed (0.15 s) so the creep-to-stop step is a physical deceleration, then
    # re-integrate distance from the smoothed speed.
    v_arr = np.maximum(gaussian_filter1d(v_arr, 0.15 / dt, mode="nearest"), 0.0)
    v_arr[: int(cfg.rest_s / dt)] = 0.0
    s_arr = np.concatenate([[0.0], np.cumsum(v_arr[:-1] * dt)])
    return v_arr, s_arr


def _quarter_car(cfg: VehicleConfig, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete (ZOH) state-space of one corner: state [ys, vs, yu, vu], input road height (m)."""
    ms, mu, ks, cs, kt = cfg.sprung_mass_kg, cfg.unsprung_mass_kg, cfg.spring_n_per_m, cfg.damper_ns_per_m, cfg.tyre_n_per_m
    A = np.array([
        [0, 1, 0, 0],
        [-ks / ms, -cs / ms, ks / ms, cs / ms],
        [0, 0, 0, 1],
        [ks / mu, cs / mu, -(ks + kt) / mu, -cs / mu],
    ])
    B = np.array([0, 0, 0, kt / mu])
    Ad = linalg.expm(A * dt)
    Bd = np.linalg.solve(A, (Ad - np.eye(4)) @ B)
    return A, B, Ad, Bd


def simulate_drive(cfg: VehicleConfig, trail: TrailPath, terrain: Terrain, length_m: float,
                   rng: np.random.Generator, stops_m: list[float] | None = None) -> Drive:
    """Drive ``length_m`` along ``trail`` (the trail, or a :class:`~dbff.sources.sim.route.RoutePath`)
    over ``terrain``, the tyres on its ground; returns true motion and proprioception. With
    ``route: roam`` the speed also respects the ground under the tyres."""
    from dbff.sources.sim.route import ground_speed_caps

    dt = 1.0 / cfg.sim_hz
    caps = (lambda sg: ground_speed_caps(cfg, terrain, trail, sg)) if cfg.route == "roam" else None
    v, s = speed_profile(cfg, trail, length_m, dt, stops_m, caps)
    K = v.shape[0]
    t = np.arange(K) * dt
    x = trail.x_of_s(s)
    y = trail.y(x)
    yaw = trail.heading(x)
    kappa = trail.curvature(x)
    # Corners: FL FR RL RR in the vehicle frame (x forward, y left).
    L, W = cfg.wheelbase_m, cfg.track_m
    corners = np.array([[L / 2, W / 2], [L / 2, -W / 2], [-L / 2, W / 2], [-L / 2, -W / 2]])
    c, sn = np.cos(yaw), np.sin(yaw)
    road = _road(cfg, terrain, corners, x, y, c, sn)
    A, B, Ad, Bd = _quarter_car(cfg, dt)
    state = np.zeros((K, 4, 4))  # time, corner, [ys vs yu vu]
    xk = np.tile(road[0][:, None], (1, 4)) * np.array([1.0, 0.0, 1.0, 0.0])
    AdT = Ad.T
    for k in range(K):
        state[k] = xk
        xk = xk @ AdT + road[k][:, None] * Bd[None, :]
    ys, yu = state[..., 0], state[..., 2]
    acc_s = state @ A[1]  # sprung acceleration (m/s^2), (K, 4); the input enters only yu''
    heave = ys.mean(1)
    heave_acc = acc_s.mean(1)
    front, rear = ys[:, :2].mean(1), ys[:, 2:].mean(1)
    left, right = ys[:, [0, 2]].mean(1), ys[:, [1, 3]].mean(1)
    pitch = np.arctan2(rear - front, L)   # positive: nose down (rotation about +y)
    roll = np.arctan2(left - right, W)    # positive: left side up (rotation about +x)
    rot = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))
    xyz = np.stack([x, y, heave], axis=1)
    # Specific force in the vehicle frame: R^T (a_world + g); the horizontal acceleration comes from
    # the path (tangential dv/dt, centripetal v^2 kappa), the vertical from the suspension.
    dv = np.gradient(v, dt)
    a_t, a_n = dv, v * v * kappa
    a_world = np.stack([a_t * c - a_n * sn, a_t * sn + a_n * c, heave_acc + G], axis=1)
    f_body = rot.inv().apply(a_world)
    omega = np.zeros((K, 3))
    omega[:-1] = (rot[:-1].inv() * rot[1:]).as_rotvec() / dt
    omega[-1] = omega[-2]
    imu_raw = np.concatenate([omega, f_body], axis=1)
    imu = _decimate(t, imu_raw, cfg.sim_hz, cfg.imu_hz)
    imu[:, 1:4] += rng.normal(0, cfg.gyro_noise_rps, imu[:, 1:4].shape)
    imu[:, 4:7] += rng.normal(0, cfg.accel_noise_mps2, imu[:, 4:7].shape)
    shock = _decimate(t, yu - ys, cfg.sim_hz, cfg.shock_hz)
    shock[:, 1:] += rng.normal(0, cfg.shock_noise_m, shock[:, 1:].shape)
    wheel = v[:, None] * (1.0 - kappa[:, None] * corners[None, :, 1])
    wheel_speed = _decimate(t, wheel, cfg.sim_hz, cfg.wheel_hz)
    wheel_speed[:, 1:] = np.maximum(wheel_speed[:, 1:] + rng.normal(0, 0.02, wheel_speed[:, 1:].shape) * (wheel_speed[:, 1:] > 0.05), 0.0)
    return Drive(t, xyz, rot, v, s, imu, shock, wheel_speed)


def _road(cfg: VehicleConfig, terrain: Terrain, corners: np.ndarray, x: np.ndarray, y: np.ndarray, c: np.ndarray,
          sn: np.ndarray) -> np.ndarray:
    """``(K, 4)`` ground height under each tyre, averaged over its contact patch."""
    patch = np.linspace(-cfg.tyre_patch_m / 2, cfg.tyre_patch_m / 2, 5)
    road = np.zeros((x.shape[0], 4))
    for ci, (cx, cy) in enumerate(corners):
        acc = 0.0
        for p in patch:
            wx = x + c * (cx + p) - sn * cy
            wy = y + sn * (cx + p) + c * cy
            acc = acc + terrain.ground_at(wx, wy)
        road[:, ci] = acc / len(patch)
    return road


def _decimate(t: np.ndarray, x: np.ndarray, fs_in: int, fs_out: int) -> np.ndarray:
    """Anti-alias filter and resample ``x`` (K, C) from ``fs_in`` to ``fs_out`` Hz; rows ``t, x...``."""
    from math import gcd

    g = gcd(int(fs_in), int(fs_out))
    up, down = int(fs_out) // g, int(fs_in) // g
    y = signal.resample_poly(x, up, down, axis=0, padtype="line")
    ty = t[0] + np.arange(y.shape[0]) / fs_out
    keep = ty <= t[-1] + 1e-9
    return np.concatenate([ty[keep, None], y[keep]], axis=1)


def pose_array(drive: Drive, times: np.ndarray) -> np.ndarray:
    """``(N, 8)`` rows t x y z qx qy qz qw of the true poses at ``times`` (s)."""
    k = drive.index(times)
    return np.concatenate([np.asarray(times)[:, None], drive.xyz[k], drive.rot[k].as_quat()], axis=1)


def drift_poses(true_poses: np.ndarray, cfg: DriftConfig, rng: np.random.Generator) -> np.ndarray:
    """Odometry estimate: integrate the true increments with heading, tilt, scale and position
    random walks that grow with distance travelled (none while standing still)."""
    if not cfg.enabled:
        return true_poses.copy()
    t, xyz, quat = true_poses[:, 0], true_poses[:, 1:4], true_poses[:, 4:8]
    n = t.shape[0]
    step = np.diff(xyz, axis=0)
    dist = np.linalg.norm(step, axis=1)
    sq = np.sqrt(dist)[:, None]
    scale = 1.0 + rng.normal(0, cfg.scale_sigma)
    dyaw = np.concatenate([[0.0], np.cumsum(rng.standard_normal(n - 1) * sq[:, 0] * cfg.yaw_rw_rad_per_sqrt_m)])
    dtilt = np.concatenate([np.zeros((1, 2)), np.cumsum(rng.standard_normal((n - 1, 2)) * sq * cfg.tilt_rw_rad_per_sqrt_m, axis=0)])
    noise_xy = rng.standard_normal((n - 1, 2)) * sq * cfg.xy_rw_m_per_sqrt_m
    noise_z = rng.standard_normal(n - 1) * sq[:, 0] * cfg.z_rw_m_per_sqrt_m
    est = np.empty_like(xyz)
    est[0] = xyz[0]
    cy, sy = np.cos(dyaw[1:]), np.sin(dyaw[1:])
    inc = step * scale
    inc_xy = np.stack([cy * inc[:, 0] - sy * inc[:, 1], sy * inc[:, 0] + cy * inc[:, 1]], axis=1) + noise_xy
    est[1:, :2] = xyz[0, :2] + np.cumsum(inc_xy, axis=0)
    est[1:, 2] = xyz[0, 2] + np.cumsum(inc[:, 2] + noise_z)
    err = Rotation.from_euler("ZYX", np.stack([dyaw, dtilt[:, 0], dtilt[:, 1]], axis=1))
    q = (err * Rotation.from_quat(quat)).as_quat()
    return np.concatenate([t[:, None], est, q], axis=1)
