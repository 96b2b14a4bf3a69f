"""Forward stereo camera (MultiSense S21-like): coloured depth points from a splatted z-buffer.

The image is rendered at full size / ``decimation`` (default 512 x 272, fx 238.8 px). The depth of
each pixel is the winning terrain sample's depth; then the stereo matcher's failure modes are
applied: depth noise ``sigma_z = z^2 sigma_d / (f b)`` with the *full-size* focal length (sub-pixel
matching happens on the full image), flying pixels across depth edges, random dropouts, dropouts on
texture-less or dark patches (water, smooth mud, shadowed foliage) and a range cut. Points are
returned in the camera's optical frame (z forward, x right, y down), row-major pixel order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dbff.sources.sim.config import StereoConfig
from dbff.sources.sim.render import TerrainTensors, box_range, extent_points, interp_depth, sample_terrain, splat, take, winners


@dataclass
class Camera:
    """Pinhole intrinsics at the rendered size."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    f_full: float
    """Full-size focal length (px), for the disparity noise model."""

    @staticmethod
    def from_config(cfg: StereoConfig) -> Camera:
        d = cfg.decimation
        # Pixel centres: full-size pixel i spans [i - 0.5, i + 0.5]; decimated pixel centres map as
        # (c + 0.5) / d - 0.5.
        return Camera(cfg.full_width_px // d, cfg.full_height_px // d, cfg.fx_px / d, cfg.fx_px / d,
                      (cfg.cx_px + 0.5) / d - 0.5, (cfg.cy_px + 0.5) / d - 0.5, cfg.fx_px)

    def hfov_rad(self) -> float:
        return 2 * float(np.arctan(max(self.cx + 0.5, self.width - self.cx - 0.5) / self.fx))


@dataclass
class StereoFrame:
    xyz: torch.Tensor
    """``(P, 3)`` float32 optical-frame points (m)."""
    rgb_u8: torch.Tensor
    """``(P, 3)`` uint8."""
    depth_true: torch.Tensor
    """``(H, W)`` float32 noise-free z-buffer depth (m), 0 where empty (for tests and figures)."""
    pix: torch.Tensor
    """``(P,)`` int64 flat pixel index of each point."""


def stereo_levels(cfg: StereoConfig) -> list[tuple[float, float, int]]:
    """Sampling annuli: stride 1, 2, 4, 8 cells between the ``sample_rings_m`` breaks."""
    breaks = [0.0, *cfg.sample_rings_m, cfg.max_range_m * 1.05]
    return [(breaks[i], breaks[i + 1], 2 ** i) for i in range(len(breaks) - 1)]


def render_stereo(tt: TerrainTensors, T_world_cam: np.ndarray, cfg: StereoConfig, gen: torch.Generator,
                  noise: bool = True) -> StereoFrame:
    """One stereo frame seen from ``T_world_cam`` (optical frame, 4x4 float64)."""
    cam = Camera.from_config(cfg)
    dev = tt.device
    origin = T_world_cam[:3, 3]
    R = torch.as_tensor(T_world_cam[:3, :3], dtype=torch.float32, device=dev)
    fwd = T_world_cam[:3, 2]
    heading = fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-9)
    s = sample_terrain(tt, origin, stereo_levels(cfg), heading, cam.hfov_rad() / 2 + np.radians(12))
    H, W = cam.height, cam.width
    eye = torch.zeros(3, device=dev)
    near, far = extent_points(s, eye)
    pc, pn, pf = s.p @ R, near @ R, far @ R  # world-relative -> optical: R^T p, row vectors
    z = pc[:, 2]
    ok = (z > 0.3) & (pn[:, 2] > 0.05) & (pf[:, 2] > 0.05) & (z < cfg.max_range_m * 1.1)
    s_idx = torch.nonzero(ok).squeeze(1)
    pc, pn, pf, z, half = (take(x, s_idx) for x in (pc, pn, pf, z, s.half))
    uc = cam.fx * pc[:, 0] / z + cam.cx
    vc = cam.fy * pc[:, 1] / z + cam.cy
    vn = cam.fy * pn[:, 1] / pn[:, 2] + cam.cy
    vf = cam.fy * pf[:, 1] / pf[:, 2] + cam.cy
    hu = half * cam.fx / z
    v_lo = torch.minimum(torch.minimum(vn, vf), vc)
    v_hi = torch.maximum(torch.maximum(vn, vf), vc)
    vis = (uc + hu > -0.5) & (uc - hu < W - 0.5) & (v_hi > -0.5) & (v_lo < H - 0.5)
    sel = torch.nonzero(vis).squeeze(1)
    uc, hu, v_lo, v_hi, vn, vf, zn, zf = (take(x, sel) for x in (uc, hu, v_lo, v_hi, vn, vf, pn[:, 2], pf[:, 2]))
    u0, nu = box_range(uc - hu, uc + hu, 48)
    v0, nv = box_range(v_lo, v_hi, 200)
    # Depth runs from the near-low to the far-high corner; 1/z is affine in image rows.
    buf = splat(W, H, u0, nu, v0, nv, interp_depth(vn, vf, zn, zf, lambda u, v: v, inverse=True))
    valid, win, depth = winners(buf)
    cell = take(take(s.cell, s_idx), sel)
    depth = depth.view(H, W)
    rgb = take(tt.rgb, take(cell, win)).view(H, W, 3)
    valid = valid.view(H, W)
    depth_obs = depth.clone()
    keep = valid.clone()
    if noise:
        depth_obs, keep = _matcher_effects(depth, rgb, valid, cam, cfg, gen)
    keep &= (depth_obs > 0.3) & (depth_obs < cfg.max_range_m)
    pix = torch.nonzero(keep.view(-1)).squeeze(1)
    zz = take(depth_obs.view(-1), pix)
    vv = torch.div(pix, W, rounding_mode="floor").to(torch.float32)
    uu = (pix % W).to(torch.float32)
    xyz = torch.stack([(uu - cam.cx) / cam.fx * zz, (vv - cam.cy) / cam.fy * zz, zz], dim=1)
    return StereoFrame(xyz, take(rgb.view(-1, 3), pix), depth, pix)


def _matcher_effects(depth: torch.Tensor, rgb: torch.Tensor, valid: torch.Tensor, cam: Camera,
                     cfg: StereoConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy depth and the mask of pixels the matcher returns."""
    dev = depth.device
    H, W = depth.shape
    rnd = lambda *shape: torch.rand(shape, generator=gen, device=dev)  # noqa: E731
    out = depth.clone()
    # Flying pixels: next to a depth jump the matcher returns a depth in between.
    pad = F.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    vpad = F.pad(valid[None, None].float(), (1, 1, 1, 1))[0, 0] > 0
    best = torch.zeros_like(depth)
    best_jump = torch.zeros_like(depth)
    for di, dj in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[di:di + H, dj:dj + W]
        nb_ok = vpad[di:di + H, dj:dj + W]
        jump = torch.where(nb_ok & valid, (nb - depth).abs(), torch.zeros_like(depth))
        better = jump > best_jump
        best = torch.where(better, nb, best)
        best_jump = torch.where(better, jump, best_jump)
    edge = valid & (best_jump > cfg.edge_jump_m) & (rnd(H, W) < cfg.flying_prob)
    alpha = 0.1 + 0.8 * rnd(H, W)
    out = torch.where(edge, depth + alpha * (best - depth), out)
    # Disparity noise, with the full-size focal length.
    sigma = depth * depth * (cfg.sigma_disparity_px / (cam.f_full * cfg.baseline_m))
    out = out + sigma * torch.randn((H, W), generator=gen, device=dev)
    # Texture-less and dark patches fail to match.
    grey = rgb.to(torch.float32).mean(-1) * valid
    m = F.avg_pool2d(grey[None, None], 5, 1, 2, count_include_pad=False)[0, 0]
    m2 = F.avg_pool2d((grey * grey)[None, None], 5, 1, 2, count_include_pad=False)[0, 0]
    std = torch.sqrt((m2 - m * m).clamp(min=0))
    weak = (std < cfg.texture_min) | (m < cfg.dark_level)
    drop = (weak & (rnd(H, W) < cfg.texture_dropout)) | (rnd(H, W) < cfg.dropout)
    return out, valid & ~drop
