"""Z-buffer splatting of the terrain raster into sensor images (camera pixels, LiDAR range cells).

Terrain is sampled on lattices aligned to the raster (stride 1, 2, 4... cells, coarser with range,
so every sensor cell still receives samples and far-away work stays small). Each sample is a small
upright box: its footprint (half-size ``half``, along the line of sight) and its height span
``[zlo, zhi]`` (the min and max over its lattice neighbours, so vertical faces of rocks and bushes
are closed surfaces and hide what lies behind them). A sample covers every sensor cell its box
projects onto; the nearest sample wins (``scatter_reduce`` amin of a key that packs the quantised
depth above the sample index). Coordinates are float32 relative to a per-frame origin near the
sensors, so world coordinates of hundreds of metres lose no precision.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dbff.sources.sim.world import Terrain

IDX_BITS = 23
"""Low bits of a z-buffer key hold the sample index (up to 8.4 M samples per render)."""
EMPTY = torch.iinfo(torch.int64).max
DEPTH_SCALE = 10000.0
"""Depth quantum of the z-buffer keys: 0.1 mm (up to 800 m fits above the index bits)."""
HALF_FOOTPRINT = 0.71
"""Half-size of a sample's footprint in lattice strides (0.5 tiles along the axes, 0.71 also along
diagonals). Boxes overlap; since each write's depth is interpolated across its box (a slanted
surface, not a card), the nearest box gives the right depth where boxes of one surface overlap."""


DepthFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``depth(sample_index, u, v) -> depth (m)`` of each z-buffer write."""


def interp_depth(c_lo: torch.Tensor, c_hi: torch.Tensor, d_lo: torch.Tensor, d_hi: torch.Tensor,
                 coord: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], inverse: bool = False) -> DepthFn:
    """Depth varying linearly (or, ``inverse``, its reciprocal: perspective-correct for a pinhole)
    between ``d_lo`` at cell coordinate ``c_lo`` and ``d_hi`` at ``c_hi`` along ``coord(u, v)``."""
    a = 1.0 / d_lo if inverse else d_lo
    b = 1.0 / d_hi if inverse else d_hi
    span = c_hi - c_lo
    flat = span.abs() < 1e-6
    # A box with no extent along the coordinate takes the mean depth of its two corners.
    slope = torch.where(flat, torch.zeros_like(span), 1.0 / torch.where(flat, torch.ones_like(span), span))
    base = torch.where(flat, 0.5 * (a + b), a)
    diff = torch.where(flat, torch.zeros_like(a), b - a)

    def fn(rep: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        # Cells just outside a box smaller than a cell extrapolate its slope (exact on a plane);
        # the clamp bounds how far.
        w = ((coord(u, v).to(torch.float32) - c_lo.index_select(0, rep)) * slope.index_select(0, rep)).clamp_(-1.0, 2.0)
        x = base.index_select(0, rep).addcmul_(w, diff.index_select(0, rep))
        return x.reciprocal_() if inverse else x

    return fn


class TerrainTensors:
    """Torch views of the truth rasters for fast gathers (no copies)."""

    def __init__(self, terrain: Terrain, device: str | torch.device = "cpu") -> None:
        self.terrain = terrain
        self.device = torch.device(device)
        self.h_flat = torch.from_numpy(terrain.height_m.reshape(-1)).to(self.device)
        self.rgb = torch.from_numpy(terrain.rgb_u8.reshape(-1, 3)).to(self.device)
        self.cls = torch.from_numpy(terrain.cls.reshape(-1)).to(self.device)
        self.ny, self.nx = terrain.shape
        self.x0, self.y0, self.res = terrain.x0, terrain.y0, terrain.res_m


@dataclass
class Samples:
    """Terrain samples relative to an origin ``o`` (world, float64)."""

    p: torch.Tensor
    """``(P, 3)`` float32 centre position minus ``o`` (m)."""
    zlo: torch.Tensor
    """``(P,)`` float32 lowest neighbour height minus ``o[2]`` (m)."""
    zhi: torch.Tensor
    """``(P,)`` float32 highest neighbour height minus ``o[2]`` (m)."""
    half: torch.Tensor
    """``(P,)`` float32 half-size of the footprint along any direction (m)."""
    cell: torch.Tensor
    """``(P,)`` int64 flat raster index (for colour and class)."""

    def __len__(self) -> int:
        return int(self.p.shape[0])

    @staticmethod
    def cat(parts: list[Samples]) -> Samples:
        return Samples(*(torch.cat([getattr(s, f) for s in parts]) for f in ("p", "zlo", "zhi", "half", "cell")))


def sample_terrain(tt: TerrainTensors, origin: np.ndarray, levels: list[tuple[float, float, int]],
                   heading_xy: np.ndarray | None = None, half_angle_rad: float = np.pi) -> Samples:
    """Lattice samples within annuli ``(r0, r1, stride_cells)`` (m, horizontal) of ``origin``,
    optionally only within ``half_angle_rad`` of the horizontal direction ``heading_xy``."""
    dev = tt.device
    parts = []
    cos_lim = float(np.cos(half_angle_rad))
    for r0, r1, k in levels:
        if r1 <= r0:
            continue
        # Lattice rows/cols are multiples of k: the same cells are sampled in every frame.
        i_lo = max(int(np.ceil(((origin[1] - r1) - tt.y0) / tt.res / k)) * k, 0)
        i_hi = min(int(np.floor(((origin[1] + r1) - tt.y0) / tt.res)), tt.ny - 1)
        j_lo = max(int(np.ceil(((origin[0] - r1) - tt.x0) / tt.res / k)) * k, 0)
        j_hi = min(int(np.floor(((origin[0] + r1) - tt.x0) / tt.res)), tt.nx - 1)
        if i_lo > i_hi or j_lo > j_hi:
            continue
        ii = torch.arange(i_lo, i_hi + 1, k, device=dev)
        jj = torch.arange(j_lo, j_hi + 1, k, device=dev)
        dy = ((tt.y0 - origin[1]) + (ii.to(torch.float64) + 0.5) * tt.res).to(torch.float32)
        dx = ((tt.x0 - origin[0]) + (jj.to(torch.float64) + 0.5) * tt.res).to(torch.float32)
        r2 = dy[:, None] ** 2 + dx[None, :] ** 2
        keep = (r2 >= r0 * r0) & (r2 < r1 * r1)
        if heading_xy is not None:
            along = dx[None, :] * float(heading_xy[0]) + dy[:, None] * float(heading_xy[1])
            keep &= along >= cos_lim * torch.sqrt(r2)
        flat_keep = torch.nonzero(keep.view(-1)).squeeze(1)
        if flat_keep.numel() == 0:
            continue
        ki = torch.div(flat_keep, jj.shape[0], rounding_mode="floor")
        kj = flat_keep - ki * jj.shape[0]
        i, j = ii.index_select(0, ki), jj.index_select(0, kj)
        cell = i * tt.nx + j
        # 1-D gathers (index_select) are several times faster than 2-D advanced indexing.
        h = tt.h_flat
        z = h.index_select(0, cell)
        lo = hi = z
        row = i * tt.nx
        for nb_cell in (row + (j + k).clamp(max=tt.nx - 1), row + (j - k).clamp(min=0),
                        (i + k).clamp(max=tt.ny - 1) * tt.nx + j, (i - k).clamp(min=0) * tt.nx + j):
            nb = h.index_select(0, nb_cell)
            lo, hi = torch.minimum(lo, nb), torch.maximum(hi, nb)
        oz = float(origin[2])
        p = torch.stack([dx.index_select(0, kj), dy.index_select(0, ki), z - oz], dim=1)
        half = torch.full((p.shape[0],), HALF_FOOTPRINT * k * tt.res, dtype=torch.float32, device=dev)
        parts.append(Samples(p, lo - oz, hi - oz, half, cell))
    if not parts:
        empty = torch.zeros(0, device=dev)
        return Samples(torch.zeros((0, 3), device=dev), empty, empty, empty, torch.zeros(0, dtype=torch.int64, device=dev))
    return Samples.cat(parts)


def extent_points(s: Samples, eye: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The near-low and far-high corners of each sample's box as seen from ``eye`` (relative, m):
    their projections bound the box's extent in elevation."""
    d = s.p[:, :2] - eye[:2]
    dist = torch.sqrt((d * d).sum(1)).clamp(min=1e-3)
    u = d / dist[:, None] * s.half[:, None]
    near = torch.cat([s.p[:, :2] - u, s.zlo[:, None]], dim=1)
    far = torch.cat([s.p[:, :2] + u, s.zhi[:, None]], dim=1)
    return near, far


def splat(n_cells_u: int, n_cells_v: int, u_lo: torch.Tensor, n_u: torch.Tensor, v_lo: torch.Tensor,
          n_v: torch.Tensor, depth: DepthFn, wrap_u: bool = False) -> torch.Tensor:
    """Z-buffer of boxes ``[u_lo, u_lo + n_u) x [v_lo, v_lo + n_v)`` (cells). ``depth(sample, u, v)``
    gives the depth (m, >= 0) of each write, so a box can be a slanted surface (ground seen at a
    grazing angle) rather than a flat card. Returns the ``(n_cells_v * n_cells_u,)`` int64 keys
    (``EMPTY`` where nothing landed); decode with :func:`winners`."""
    P = u_lo.shape[0]
    dev = u_lo.device
    buf = torch.full((n_cells_u * n_cells_v,), EMPTY, dtype=torch.int64, device=dev)
    if P == 0:
        return buf
    if P >= 1 << IDX_BITS:
        raise ValueError(f"too many samples for one z-buffer: {P}")
    # Clip boxes to the image first, so no write needs a bounds check.
    v0 = v_lo.clamp(min=0)
    n_v = ((v_lo + n_v).clamp(max=n_cells_v) - v0).clamp(min=0)
    if wrap_u:
        u0 = u_lo
    else:
        u0 = u_lo.clamp(min=0)
        n_u = ((u_lo + n_u).clamp(max=n_cells_u) - u0).clamp(min=0)
    counts = n_u * n_v
    rep = torch.repeat_interleave(torch.arange(P, device=dev), counts)
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(rep.shape[0], device=dev) - starts.index_select(0, rep)
    nu = n_u.index_select(0, rep).clamp(min=1)
    dv = torch.div(local, nu, rounding_mode="floor")
    u = u0.index_select(0, rep) + (local - dv * nu)
    v = v0.index_select(0, rep) + dv
    if wrap_u:
        u = u % n_cells_u
    d = depth(rep, u, v)
    key = (torch.round(d.clamp(min=0) * DEPTH_SCALE).to(torch.int64) << IDX_BITS) | rep
    buf.scatter_reduce_(0, v * n_cells_u + u, key, reduce="amin")
    return buf


def winners(buf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(valid mask, sample index, depth (m, 0.1 mm steps))`` per cell of a z-buffer from :func:`splat`."""
    valid = buf != EMPTY
    idx = torch.where(valid, buf & ((1 << IDX_BITS) - 1), torch.zeros_like(buf))
    depth = torch.where(valid, (buf >> IDX_BITS).to(torch.float32) / DEPTH_SCALE, torch.zeros((), device=buf.device))
    return valid, idx, depth


def take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` along dim 0 (``index_select``: the fast gather path on CPU)."""
    return x.index_select(0, idx)


def box_range(lo: torch.Tensor, hi: torch.Tensor, cap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cells whose centre (cell i is centred at coordinate i) lies in ``[lo, hi]``: first cell and
    count, at most ``cap``; a box smaller than a cell covers the cell holding its centre. Boxes of
    neighbouring samples overlap, so covering centres only leaves no holes."""
    a = torch.ceil(lo)
    b = torch.floor(hi)
    mid = torch.floor((lo + hi) * 0.5 + 0.5)
    empty = b < a
    a = torch.where(empty, mid, a).to(torch.int64)
    n = torch.where(empty, torch.ones_like(b), b - a + 1)
    return a, n.to(torch.int64).clamp(min=1, max=cap)
