"""Spinning (VLP-32C-like) and rosette (Livox Mid-70-like) LiDARs, by splatting into range images.

Spinning sweeps: the head turns clockwise (seen from above) once per ``sweep_s``; a frame stamped t
covers ``[t - sweep_s / 2, t + sweep_s / 2)`` and faces forward at t. Each terrain sample is first
placed in the sweep by its azimuth at t, then transformed into the sensor frame at its own firing
time (from the dense true pose table), so the motion distortion of a sweep is real; each point
carries its firing time offset ``dt_s`` and lies in the sensor frame at that instant.

Rosette: a frame's ``points_per_frame`` rays follow two counter-rotating prisms (a continuous
pattern across frames, so it never repeats); the terrain is splatted into an equidistant angular
grid (``bin_deg``) and each ray reads its cell. The frame uses the pose at its stamp (no ``dt_s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dbff.sources.sim.config import LivoxConfig, VelodyneConfig
from dbff.sources.sim.render import Samples, TerrainTensors, box_range, extent_points, interp_depth, splat, take, winners
from dbff.sources.sim.world import PUDDLES


@dataclass
class LidarFrame:
    xyz: torch.Tensor
    """``(P, 3)`` float32 sensor-frame points (m)."""
    dt_s: torch.Tensor | None
    """``(P,)`` float32 firing-time offsets (s), or None."""
    range_true: torch.Tensor
    """``(P,)`` float32 noise-free range (m), for tests."""


def lidar_levels(rings: tuple[float, ...], max_range_m: float) -> list[tuple[float, float, int]]:
    """Sampling annuli: stride 2, 4, 8... truth cells between the ring breaks."""
    breaks = [0.0, *rings, max_range_m + 1.0]
    return [(breaks[i], breaks[i + 1], 2 ** (i + 1)) for i in range(len(breaks) - 1)]


def render_sweep(tt: TerrainTensors, s: Samples, origin: np.ndarray, T_world_sensor: np.ndarray,
                 cfg: VelodyneConfig, gen: torch.Generator, noise: bool = True) -> LidarFrame:
    """One sweep. ``s``: samples relative to ``origin``; ``T_world_sensor``: ``(M, 4, 4)`` sensor
    poses at M evenly spaced firing times over the sweep (first to last firing)."""
    dev = tt.device
    elev = torch.tensor(np.radians(np.sort(np.asarray(cfg.elevations_deg))), dtype=torch.float32, device=dev)
    motion = _SweepMotion(T_world_sensor, origin, cfg.sweep_s, dev)
    sub, m, dc, rho_c = _candidates(s, motion, elev, cfg)
    valid, win, rng_img = _first_hits(sub, m, dc, rho_c, motion, elev, cfg.n_azimuth)
    return _returns(tt, sub, valid, win, rng_img, elev, cfg, gen, noise)


class _SweepMotion:
    """The sensor's motion over one sweep, to first order: positions at the ``M`` firing times and
    a constant angular velocity about the middle pose. ``R_m ~ R_mid exp([w] tau_m)``, so a point
    ``q`` seen at firing time ``m`` is ``R_m^T q ~ d - tau_m (w x d)`` with ``d = R_mid^T q``
    (``w tau < 0.02``)."""

    def __init__(self, T_world_sensor: np.ndarray, origin: np.ndarray, sweep_s: float, dev: torch.device) -> None:
        M = self.M = T_world_sensor.shape[0]
        self.mid = M // 2
        rel = T_world_sensor[0, :3, :3].T @ T_world_sensor[-1, :3, :3]
        self.w_vec = torch.as_tensor(_rotvec(rel) / sweep_s, dtype=torch.float32, device=dev)
        self.Rm = torch.as_tensor(T_world_sensor[self.mid, :3, :3], dtype=torch.float32, device=dev)
        self.ps = torch.as_tensor(T_world_sensor[:, :3, 3] - origin, dtype=torch.float32, device=dev)
        self.tau = torch.linspace(-sweep_s / 2, sweep_s / 2, M, device=dev)

    def to_sensor(self, q: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        d = (q - take(self.ps, m)) @ self.Rm
        return d - take(self.tau, m)[:, None] * torch.linalg.cross(self.w_vec.expand_as(d), d)


def _candidates(s: Samples, motion: _SweepMotion, elev: torch.Tensor, cfg: VelodyneConfig):
    """The samples a beam can hit, each placed in the sweep by its azimuth at the stamp (bin 0
    fires first, backwards): ``(samples, firing index, sensor-frame centre, its horizontal range)``."""
    d0 = (s.p - motion.ps[motion.mid]) @ motion.Rm
    rho0 = d0[:, 0] ** 2 + d0[:, 1] ** 2
    idx = torch.nonzero(rho0 < (cfg.max_range_m + 1.0) ** 2).squeeze(1)
    d0 = take(d0, idx)
    frac = torch.remainder(np.pi - torch.atan2(d0[:, 1], d0[:, 0]), 2 * np.pi) / (2 * np.pi)
    m = torch.round(frac * (motion.M - 1)).to(torch.int64).clamp_(0, motion.M - 1)
    sub = Samples(*(take(x, idx) for x in (s.p, s.zlo, s.zhi, s.half, s.cell)))
    dc = motion.to_sensor(sub.p, m)
    rho_c = torch.sqrt(dc[:, 0] ** 2 + dc[:, 1] ** 2).clamp(min=1e-3)
    e_c = torch.atan2(dc[:, 2], rho_c)
    # Cheap first-order bound of the box's elevation span; boxes that span no beam are dropped
    # before the exact corner computation (most far ground lies between the beams' rings).
    dz = torch.maximum(sub.zhi - sub.p[:, 2], sub.p[:, 2] - sub.zlo)
    span = 1.2 * (dz + sub.half * dc[:, 2].abs() / rho_c) / rho_c + 1e-4
    nb0 = torch.searchsorted(elev, e_c + span, right=True) - torch.searchsorted(elev, e_c - span)
    rng_c2 = (dc * dc).sum(1)
    ok = (nb0 > 0) & (rng_c2 > cfg.min_range_m ** 2) & (rng_c2 < cfg.max_range_m ** 2)
    keep = torch.nonzero(ok).squeeze(1)
    sub = Samples(*(take(x, keep) for x in (sub.p, sub.zlo, sub.zhi, sub.half, sub.cell)))
    return sub, take(m, keep), take(dc, keep), take(rho_c, keep)


def _first_hits(sub: Samples, m: torch.Tensor, dc: torch.Tensor, rho_c: torch.Tensor, motion: _SweepMotion,
                elev: torch.Tensor, n_az: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every sample box splatted into the (beam, azimuth) image, the nearest one winning per pixel;
    ``(valid, winner, range)`` per pixel in scan order (by firing, i.e. azimuth bin, then beam)."""
    n_beam = elev.shape[0]
    d_az = 2 * np.pi / n_az
    near, far = _extent_from(sub, take(motion.ps, m))
    dn, dfar = motion.to_sensor(near, m), motion.to_sensor(far, m)
    e_n = torch.atan2(dn[:, 2], torch.linalg.norm(dn[:, :2], dim=1))
    e_f = torch.atan2(dfar[:, 2], torch.linalg.norm(dfar[:, :2], dim=1))
    e_c = torch.atan2(dc[:, 2], rho_c)
    e_lo = torch.minimum(torch.minimum(e_n, e_f), e_c)
    e_hi = torch.maximum(torch.maximum(e_n, e_f), e_c)
    b_lo = torch.searchsorted(elev, e_lo)
    nb = (torch.searchsorted(elev, e_hi, right=True) - b_lo).clamp(min=0)
    pos = torch.remainder(np.pi - torch.atan2(dc[:, 1], dc[:, 0]), 2 * np.pi) / d_az - 0.5
    hw = sub.half / rho_c / d_az
    r_n, r_f = torch.linalg.norm(dn, dim=1), torch.linalg.norm(dfar, dim=1)
    a0, na = box_range(pos - hw, pos + hw, 64)
    # A beam crosses the box where its elevation lies between the near-low and far-high corners.
    depth = interp_depth(e_n, e_f, r_n, r_f, lambda u, v: elev.index_select(0, v))
    buf = splat(n_az, n_beam, a0, na, b_lo, nb, depth, wrap_u=True)
    valid, win, rng_img = winners(buf)
    return tuple(t.view(n_beam, n_az).T.reshape(-1) for t in (valid, win, rng_img))


def _returns(tt: TerrainTensors, sub: Samples, valid: torch.Tensor, win: torch.Tensor, rng_img: torch.Tensor,
             elev: torch.Tensor, cfg: VelodyneConfig, gen: torch.Generator, noise: bool) -> LidarFrame:
    """The returned points: range noise, water dropouts, each at its beam's direction and firing time."""
    dev, n_az, n_beam = tt.device, cfg.n_azimuth, elev.shape[0]
    d_az = 2 * np.pi / n_az
    cells = torch.nonzero(valid).squeeze(1)
    w = take(win, cells)
    bins = torch.div(cells, n_beam, rounding_mode="floor")
    beams = cells % n_beam
    r_true = take(rng_img, cells)
    r = r_true + (cfg.noise_m * torch.randn(r_true.shape, generator=gen, device=dev) if noise else 0.0)
    keep = torch.ones_like(r, dtype=torch.bool)
    if noise:
        wet = take(tt.cls, take(sub.cell, w)) == PUDDLES
        keep = ~(wet & (torch.rand(r.shape, generator=gen, device=dev) < cfg.water_dropout))
    a = np.pi - (bins.to(torch.float32) + 0.5) * d_az
    e = take(elev, beams)
    dirs = torch.stack([torch.cos(e) * torch.cos(a), torch.cos(e) * torch.sin(a), torch.sin(e)], dim=1)
    dt = (-0.5 + (bins.to(torch.float32) + 0.5) / n_az) * cfg.sweep_s
    return LidarFrame((dirs * r[:, None])[keep], dt[keep], r_true[keep])


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _extent_from(s: Samples, eye: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`extent_points` with a per-sample eye position."""
    d = s.p[:, :2] - eye[:, :2]
    dist = torch.sqrt((d * d).sum(1)).clamp(min=1e-3)
    u = d / dist[:, None] * s.half[:, None]
    near = torch.cat([s.p[:, :2] - u, s.zlo[:, None]], dim=1)
    far = torch.cat([s.p[:, :2] + u, s.zhi[:, None]], dim=1)
    return near, far


def rosette_angles(cfg: LivoxConfig, frame_index: int, frame_s: float) -> np.ndarray:
    """``(N, 2)`` equidistant angular coordinates (rad; left, up) of one frame's rays."""
    n = cfg.points_per_frame
    tau = (frame_index * n + np.arange(n)) * (frame_s / n)
    # Two prisms at incommensurate rates: petals that never retrace.
    w1, w2 = 2 * np.pi * 173.7, 2 * np.pi * 127.9
    zc = 0.5 * (np.exp(1j * w1 * tau) + np.exp(-1j * w2 * tau))
    half = np.radians(cfg.fov_deg) / 2
    return np.stack([zc.real * half, zc.imag * half], axis=1)


def _angles(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Equidistant coordinates (a left, b up; rad) of sensor-frame directions (x forward)."""
    ryz = torch.linalg.norm(d[:, 1:], dim=1).clamp(min=1e-9)
    phi = torch.atan2(ryz, d[:, 0])
    return phi * d[:, 1] / ryz, phi * d[:, 2] / ryz


def render_rosette(tt: TerrainTensors, s: Samples, origin: np.ndarray, T_world_sensor: np.ndarray,
                   rays: np.ndarray, cfg: LivoxConfig, gen: torch.Generator, noise: bool = True) -> LidarFrame:
    """One rosette frame seen from ``T_world_sensor`` (4x4); ``rays`` from :func:`rosette_angles`."""
    dev = tt.device
    R = torch.as_tensor(T_world_sensor[:3, :3], dtype=torch.float32, device=dev)
    eye = torch.as_tensor(T_world_sensor[:3, 3] - origin, dtype=torch.float32, device=dev)
    near, far = extent_points(Samples(s.p - eye, s.zlo - eye[2], s.zhi - eye[2], s.half, s.cell),
                              torch.zeros(3, device=dev))
    dc = (s.p - eye) @ R
    dn, dfar = near @ R, far @ R
    rng_c = torch.linalg.norm(dc, dim=1)
    half_fov = np.radians(cfg.fov_deg) / 2
    front = (dc[:, 0] > 0.05) & (dn[:, 0] > 0.02) & (dfar[:, 0] > 0.02) & (rng_c > cfg.min_range_m) & (rng_c < cfg.max_range_m)
    sel = torch.nonzero(front).squeeze(1)
    ac, bc = _angles(dc[sel])
    an, bn = _angles(dn[sel])
    af, bf = _angles(dfar[sel])
    hw = s.half[sel] / rng_c[sel]
    inside = (ac.abs() < half_fov + 0.05) & (bc.abs() < half_fov + 0.05)
    sel, ac, bc, an, bn, af, bf, hw = (x[inside] for x in (sel, ac, bc, an, bn, af, bf, hw))
    step = np.radians(cfg.bin_deg)
    n = int(np.ceil(2 * half_fov / step)) + 1
    to_cell = lambda x: (x + half_fov) / step - 0.5  # noqa: E731
    a_lo = torch.minimum(torch.minimum(an, af), ac) - hw
    a_hi = torch.maximum(torch.maximum(an, af), ac) + hw
    b_lo = torch.minimum(torch.minimum(bn, bf), bc) - hw
    b_hi = torch.maximum(torch.maximum(bn, bf), bc) + hw
    u0, nu = box_range(to_cell(a_lo), to_cell(a_hi), 64)
    v0, nv = box_range(to_cell(b_lo), to_cell(b_hi), 64)
    r_n, r_f = take(torch.linalg.norm(dn, dim=1), sel), take(torch.linalg.norm(dfar, dim=1), sel)
    depth = interp_depth(to_cell(bn), to_cell(bf), r_n, r_f, lambda u, v: v)
    buf = splat(n, n, u0, nu, v0, nv, depth)
    valid, win, rng_img = winners(buf)
    ra = torch.as_tensor(rays, dtype=torch.float32, device=dev)
    cu = torch.floor((ra[:, 0] + half_fov) / step).to(torch.int64).clamp(0, n - 1)
    cv = torch.floor((ra[:, 1] + half_fov) / step).to(torch.int64).clamp(0, n - 1)
    cell = cv * n + cu
    hit = valid[cell]
    w = sel[win[cell[hit]]]
    r_true = rng_img[cell[hit]]
    r = r_true + (cfg.noise_m * torch.randn(r_true.shape, generator=gen, device=dev) if noise else 0.0)
    keep = torch.ones_like(r, dtype=torch.bool)
    if noise:
        wet = tt.cls[s.cell[w]] == PUDDLES
        keep = ~(wet & (torch.rand(r.shape, generator=gen, device=dev) < cfg.water_dropout))
    phi = torch.linalg.norm(ra[hit], dim=1)
    psi = torch.atan2(ra[hit, 1], ra[hit, 0])
    dirs = torch.stack([torch.cos(phi), torch.sin(phi) * torch.cos(psi), torch.sin(phi) * torch.sin(psi)], dim=1)
    return LidarFrame((dirs * r[:, None])[keep], None, r_true[keep])
