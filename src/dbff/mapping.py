"""Points -> BEV layers: attribution strategies (Avg, IDW-Avg, Closest) and :class:`LocalMapper`.

A :class:`LocalMapper` rasterises a world-frame :class:`PointCloud` into the ego frame of one pose
(:class:`~dbff.geometry.EgoFrame`, gravity-aligned and yaw-only) on a :class:`~dbff.grid.BevGrid`:

* RGB, from the points of ``cfg.rgb_source`` (default: stereo) with ``cfg.rgb_strategy``
  (default: Closest, as in the paper: stereo is noisy, so the nearest observation wins);
* height (m, relative to the ego position's z), from ``cfg.height_source`` (default: LiDAR) with
  ``cfg.height_strategy`` (default: IDW-Avg: LiDAR is accurate within 30 m, so averaging denoises);
* one observation mask and one point count per source (stereo, LiDAR).

The distance used for attribution is the range at capture, ``|p - sensor origin at capture|``
(``PointCloud.range_m``): the distance to the ego at t would be almost the same for every point
of a cell and would not tell a good observation from a bad one.

Strategies, per cell, over the points that fall in it:

``avg``
    unweighted mean.
``idw``
    mean weighted by ``1 / max(d, d_min)``, ``d`` the capture range. ``d_min``
    (``MapperConfig.idw_d_min_m``, default 1 m) stops points captured very close to a sensor from
    taking all the weight (the weight of ``d -> 0`` is unbounded): below about 1 m a VLP-32C return
    is invalid or hits the vehicle itself, and stereo depth error (``z^2`` law, REFERENCE.md s.2) is
    already under 1 cm, so there is nothing left to rank. It also bounds the weight ratio across a
    30 m map to about 42 (the far corner), so a far cell is never decided by one point alone.
``closest``
    the point with the smallest capture range wins; exact ties go to the earliest point in the
    cloud's order (scan/capture order). Implemented with one ``scatter_reduce(amin)`` over an int64
    key ``(float32 range bits << 32) | point index``: ranges are non-negative, so their IEEE bits
    order like the values, and the low 32 bits break ties by index. Clouds of ``>= 2**32`` points
    are refused.

Points with a NaN/inf coordinate or range are dropped and counted (``stats["n_nonfinite"]``);
finite points outside the grid are counted in ``stats["n_outside"]``. An empty cloud gives an
empty map. The same code runs on CPU and CUDA: every tensor is created on the mapper's device.

Voxel downsampling (``MapperConfig.voxel_downsample``): before attribution, points are binned into
3-D voxels of ``res_m`` in the ego frame (the grid's cells in x/y, ``res_m`` slices in z, so
several heights in one cell stay resolvable), one voxel per source, and only the minimum-range
point of each voxel is kept (ties to the earliest). This is how accumulated clouds are thinned
(CMU's mapper downsamples at 2 cm); Closest results are unchanged by it, averages and counts are
then over voxels rather than raw points. z slices are clamped to +-2**15 voxels (655 m at 2 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
import torch

from dbff.errors import InputError
from dbff.geometry import EgoFrame
from dbff.grid import BevGrid

Strategy = Literal["avg", "idw", "closest"]
SourceSel = Literal["stereo", "lidar", "all"]

SOURCE_STEREO = 0
SOURCE_LIDAR = 1
_SOURCE_NAMES = {"stereo": SOURCE_STEREO, "lidar": SOURCE_LIDAR}
_STRATEGIES = ("avg", "idw", "closest")

_MAX_POINTS = 2**32
"""Closest packs the point index into the low 32 bits of an int64 key."""
_LOW32 = 0xFFFFFFFF
_Z_HALF = 2**15
"""Voxel z slices are clamped to [-_Z_HALF, _Z_HALF) so a voxel id fits an int64."""


@dataclass
class MapperConfig:
    """Which points and which strategy make each layer (defaults: the paper's)."""

    rgb_strategy: Strategy = "closest"
    rgb_source: SourceSel = "stereo"
    height_strategy: Strategy = "idw"
    height_source: SourceSel = "lidar"
    idw_d_min_m: float = 1.0
    """IDW weight is ``1 / max(range_m, idw_d_min_m)`` (m); see the module docstring for why."""
    voxel_downsample: bool = False
    """Keep only the minimum-range point per 3-D voxel of ``res_m`` (per source) before mapping."""

    def __post_init__(self) -> None:
        for name in ("rgb_strategy", "height_strategy"):
            if getattr(self, name) not in _STRATEGIES:
                raise InputError(
                    f"mapper.{name}: {getattr(self, name)!r} is not one of {list(_STRATEGIES)}"
                )
        for name in ("rgb_source", "height_source"):
            if getattr(self, name) not in ("stereo", "lidar", "all"):
                raise InputError(
                    f"mapper.{name}: {getattr(self, name)!r} is not one of ['stereo', 'lidar', 'all']"
                )
        if not (math.isfinite(self.idw_d_min_m) and self.idw_d_min_m > 0):
            raise InputError(f"mapper.idw_d_min_m must be a positive number, got {self.idw_d_min_m!r}")


@dataclass
class PointCloud:
    """Points in the WORLD frame, in scan/capture order (Closest ties go to the earliest point)."""

    xyz: torch.Tensor
    """``(P, 3)`` float64 (or float32) world coordinates (m)."""
    range_m: torch.Tensor
    """``(P,)`` float32 range at capture (m): ``|p - sensor origin at capture time|``."""
    rgb_u8: torch.Tensor | None
    """``(P, 3)`` uint8 colours, or None (uncoloured, e.g. LiDAR)."""
    source: torch.Tensor
    """``(P,)`` uint8: :data:`SOURCE_STEREO` or :data:`SOURCE_LIDAR`."""

    def __post_init__(self) -> None:
        P = self.xyz.shape[0] if self.xyz.ndim == 2 else -1
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3 or not self.xyz.is_floating_point():
            raise InputError(f"PointCloud.xyz: expected a (P, 3) float tensor, got {tuple(self.xyz.shape)} {self.xyz.dtype}")
        if self.range_m.shape != (P,) or self.range_m.dtype != torch.float32:
            raise InputError(
                f"PointCloud.range_m: expected ({P},) float32, got {tuple(self.range_m.shape)} {self.range_m.dtype}"
            )
        if self.source.shape != (P,) or self.source.dtype != torch.uint8:
            raise InputError(
                f"PointCloud.source: expected ({P},) uint8, got {tuple(self.source.shape)} {self.source.dtype}"
            )
        if self.rgb_u8 is not None and (self.rgb_u8.shape != (P, 3) or self.rgb_u8.dtype != torch.uint8):
            raise InputError(
                f"PointCloud.rgb_u8: expected ({P}, 3) uint8 or None, got {tuple(self.rgb_u8.shape)} {self.rgb_u8.dtype}"
            )

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def device(self) -> torch.device:
        return self.xyz.device

    @staticmethod
    def empty(device: str | torch.device = "cpu") -> "PointCloud":
        """A cloud of zero points."""
        return PointCloud(
            torch.zeros((0, 3), dtype=torch.float64, device=device),
            torch.zeros(0, dtype=torch.float32, device=device),
            None,
            torch.zeros(0, dtype=torch.uint8, device=device),
        )

    @staticmethod
    def from_origin(
        xyz: torch.Tensor | np.ndarray,
        origin: torch.Tensor | np.ndarray,
        rgb_u8: torch.Tensor | np.ndarray | None = None,
        source: int | torch.Tensor | np.ndarray = SOURCE_LIDAR,
    ) -> "PointCloud":
        """Cloud from world points ``(P, 3)`` (m) and the capturing sensor's world origin, either one
        ``(3,)`` for all points or ``(P, 3)`` per point; the range is computed in float64."""
        xyz_t = torch.as_tensor(xyz)
        if not xyz_t.is_floating_point():
            xyz_t = xyz_t.to(torch.float64)
        dev = xyz_t.device
        org = torch.as_tensor(origin, device=dev).to(torch.float64)
        if org.shape not in ((3,), tuple(xyz_t.shape)):
            raise InputError(
                f"PointCloud.from_origin: origin must be (3,) or {tuple(xyz_t.shape)}, got {tuple(org.shape)}"
            )
        rng = torch.linalg.vector_norm(xyz_t.to(torch.float64) - org, dim=-1).to(torch.float32)
        P = xyz_t.shape[0] if xyz_t.ndim == 2 else 0
        if isinstance(source, (int, np.integer)):
            src = torch.full((P,), int(source), dtype=torch.uint8, device=dev)
        else:
            src = torch.as_tensor(source, device=dev).to(torch.uint8)
        rgb = None if rgb_u8 is None else torch.as_tensor(rgb_u8, device=dev)
        return PointCloud(xyz_t, rng, rgb, src)

    @staticmethod
    def cat(clouds: Sequence["PointCloud"]) -> "PointCloud":
        """Concatenate clouds in order (float64 xyz if any input is float64). Clouds without
        colour get black RGB when others have colour (only matters for ``rgb_source="all"``)."""
        clouds = list(clouds)
        if not clouds:
            return PointCloud.empty()
        if len(clouds) == 1:
            return clouds[0]
        dev = clouds[0].device
        dtype = torch.float64 if any(c.xyz.dtype == torch.float64 for c in clouds) else clouds[0].xyz.dtype
        xyz = torch.cat([c.xyz.to(device=dev, dtype=dtype) for c in clouds])
        rng = torch.cat([c.range_m.to(dev) for c in clouds])
        src = torch.cat([c.source.to(dev) for c in clouds])
        rgb = None
        if any(c.rgb_u8 is not None for c in clouds):
            rgb = torch.cat(
                [
                    c.rgb_u8.to(dev)
                    if c.rgb_u8 is not None
                    else torch.zeros((len(c), 3), dtype=torch.uint8, device=dev)
                    for c in clouds
                ]
            )
        return PointCloud(xyz, rng, rgb, src)

    def to(self, device: str | torch.device) -> "PointCloud":
        """The same cloud on ``device`` (no copy if already there)."""
        return PointCloud(
            self.xyz.to(device),
            self.range_m.to(device),
            None if self.rgb_u8 is None else self.rgb_u8.to(device),
            self.source.to(device),
        )


@dataclass
class BevMap:
    """BEV layers on one grid in one ego frame; arrays are ``(rows, cols)`` = (lateral, forward).

    ``rgb_u8`` is defined where the rgb source's mask is set, ``height_m`` where the height source's
    mask is set (both 0 elsewhere).
    """

    rgb_u8: torch.Tensor
    """``(3, H, W)`` uint8."""
    height_m: torch.Tensor
    """``(H, W)`` float32 (m) relative to the ego position's z; 0 where unobserved."""
    mask_stereo: torch.Tensor
    """``(H, W)`` bool: at least one stereo point in the cell."""
    mask_lidar: torch.Tensor
    """``(H, W)`` bool: at least one LiDAR point in the cell."""
    count_stereo: torch.Tensor
    """``(H, W)`` int32 stereo points per cell (after voxel downsampling if enabled)."""
    count_lidar: torch.Tensor
    """``(H, W)`` int32 LiDAR points per cell (after voxel downsampling if enabled)."""
    stats: dict[str, int] = field(default_factory=dict)
    """``n_in`` (points given), ``n_nonfinite`` (dropped: NaN/inf xyz or range), ``n_outside``
    (finite but off the grid), ``n_voxel_dropped`` (removed by voxel downsampling), ``n_used``."""

    def to(self, device: str | torch.device) -> "BevMap":
        """The same map on ``device``."""
        return BevMap(
            self.rgb_u8.to(device),
            self.height_m.to(device),
            self.mask_stereo.to(device),
            self.mask_lidar.to(device),
            self.count_stereo.to(device),
            self.count_lidar.to(device),
            dict(self.stats),
        )

    def numpy(self) -> dict[str, np.ndarray | dict[str, int]]:
        """Layers as numpy arrays (on the CPU), keyed by field name, plus ``stats``."""
        out: dict[str, np.ndarray | dict[str, int]] = {
            name: getattr(self, name).cpu().numpy()
            for name in ("rgb_u8", "height_m", "mask_stereo", "mask_lidar", "count_stereo", "count_lidar")
        }
        out["stats"] = dict(self.stats)
        return out


class LocalMapper:
    """Rasterise world-frame clouds into BEV layers in the ego frame of one pose (CPU or CUDA)."""

    def __init__(self, grid: BevGrid, cfg: MapperConfig | None = None, device: str | torch.device = "cpu") -> None:
        self.grid = grid
        self.cfg = cfg if cfg is not None else MapperConfig()
        self.device = torch.device(device)

    def __call__(self, cloud: PointCloud, ego: EgoFrame) -> BevMap:
        """Map ``cloud`` (any device; moved to the mapper's) in the ego frame ``ego``."""
        cfg, grid, dev = self.cfg, self.grid, self.device
        H, W = grid.shape
        n_cells = H * W
        dummy = n_cells  # off-grid and dropped points are routed to this extra bin, then discarded
        P = len(cloud)
        if P >= _MAX_POINTS:
            raise InputError(
                f"LocalMapper: {P} points is too many for one call (limit {_MAX_POINTS - 1}); map "
                "the cloud in parts or voxel-downsample it first"
            )
        cloud = cloud.to(dev)

        # Ego-frame coordinates in float64: world coordinates may be large (UTM), and cell edges
        # must be decided exactly as BevGrid.cells decides them.
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        x0, y0, z0 = (float(v) for v in np.asarray(ego.xyz, dtype=np.float64).reshape(3))
        xyz = cloud.xyz
        dx = xyz[:, 0].to(torch.float64) - x0
        dy = xyz[:, 1].to(torch.float64) - y0
        ex = dx * c + dy * s
        ey = dy * c - dx * s
        z = (xyz[:, 2].to(torch.float64) - z0).to(torch.float32)
        row, col, inside = grid.cells(ex, ey)
        rng = cloud.range_m
        if P and bool((rng < 0).any()):
            raise InputError("PointCloud.range_m: ranges must be >= 0 (|p - sensor origin|)")
        finite_r = torch.isfinite(rng)
        nonfinite = ~(torch.isfinite(xyz).all(dim=1) & finite_r)
        # A finite point whose height overflows float32 cannot be averaged; treat as non-finite.
        nonfinite |= ~torch.isfinite(z)
        used = inside & ~nonfinite
        n_nonfinite = int(nonfinite.sum())
        n_used = int(used.sum())
        n_outside = P - n_nonfinite - n_used
        cell = torch.where(used, row * W + col, torch.full_like(row, dummy))

        n_voxel_dropped = 0
        if cfg.voxel_downsample and n_used > 0:
            keep = self._voxel_keep(cell, z, rng, cloud.source, used)
            n_voxel_dropped = n_used - int(keep.sum())
            cell = torch.where(keep, cell, torch.full_like(cell, dummy))
            n_used -= n_voxel_dropped

        src = cloud.source
        is_stereo = src == SOURCE_STEREO
        is_lidar = src == SOURCE_LIDAR
        count_stereo = self._count(cell, is_stereo, n_cells)
        count_lidar = self._count(cell, is_lidar, n_cells)
        mask_stereo = count_stereo > 0
        mask_lidar = count_lidar > 0
        masks = {"stereo": mask_stereo, "lidar": mask_lidar, "all": mask_stereo | mask_lidar}
        sel = {"stereo": is_stereo, "lidar": is_lidar, "all": None}

        # RGB
        rgb_sel = sel[cfg.rgb_source]
        rgb_cell = cell if rgb_sel is None else torch.where(rgb_sel, cell, torch.full_like(cell, dummy))
        rgb_vals = (
            cloud.rgb_u8
            if cloud.rgb_u8 is not None
            else torch.zeros((P, 3), dtype=torch.uint8, device=dev)
        )
        rgb_flat = self._attribute(rgb_cell, rgb_vals.to(torch.float32), rng, cfg.rgb_strategy, n_cells)
        rgb_mask = masks[cfg.rgb_source].reshape(-1)
        if cfg.rgb_strategy == "closest":
            rgb_u8 = rgb_flat.to(torch.uint8)
        else:
            rgb_u8 = torch.round(rgb_flat).clamp_(0, 255).to(torch.uint8)
        rgb_u8 = torch.where(rgb_mask[:, None], rgb_u8, torch.zeros_like(rgb_u8))
        rgb_u8 = rgb_u8.T.reshape(3, H, W).contiguous()

        # Height
        h_sel = sel[cfg.height_source]
        h_cell = cell if h_sel is None else torch.where(h_sel, cell, torch.full_like(cell, dummy))
        h_flat = self._attribute(h_cell, z[:, None], rng, cfg.height_strategy, n_cells)[:, 0]
        h_mask = masks[cfg.height_source].reshape(-1)
        height = torch.where(h_mask, h_flat, torch.zeros_like(h_flat)).reshape(H, W)

        stats = {
            "n_in": P,
            "n_nonfinite": n_nonfinite,
            "n_outside": n_outside,
            "n_voxel_dropped": n_voxel_dropped,
            "n_used": n_used,
        }
        return BevMap(
            rgb_u8,
            height.to(torch.float32),
            mask_stereo,
            mask_lidar,
            count_stereo.to(torch.int32),
            count_lidar.to(torch.int32),
            stats,
        )

    # -- pieces ------------------------------------------------------------------------------

    def _count(self, cell: torch.Tensor, which: torch.Tensor, n_cells: int) -> torch.Tensor:
        """``(H, W)`` number of points per cell among ``which`` (dummy-bin points are dropped)."""
        H, W = self.grid.shape
        idx = cell[which]
        counts = torch.bincount(idx, minlength=n_cells + 1)[:n_cells]
        return counts.reshape(H, W)

    def _attribute(
        self, cell: torch.Tensor, values: torch.Tensor, rng: torch.Tensor, strategy: str, n_cells: int
    ) -> torch.Tensor:
        """Per-cell value ``(n_cells, C)`` of ``values`` ``(P, C)`` under ``strategy`` (float64 for
        the averages, so RGB is rounded before any float32 cast); undefined (0 or NaN) in cells
        without points - the caller masks them."""
        dev = cell.device
        C = values.shape[1]
        if strategy == "closest":
            winner = self._closest(cell, rng, n_cells)
            has = winner >= 0
            out = torch.zeros((n_cells, C), dtype=torch.float32, device=dev)
            out[has] = values[winner[has]].to(torch.float32)
            return out
        if strategy == "idw":
            w = 1.0 / torch.clamp(rng, min=self.cfg.idw_d_min_m)
        else:
            w = torch.ones_like(rng)
        acc = torch.zeros((n_cells + 1, C + 1), dtype=torch.float64, device=dev)
        acc.index_add_(0, cell, torch.cat([values.to(torch.float64) * w[:, None].to(torch.float64), w[:, None].to(torch.float64)], dim=1))
        acc = acc[:n_cells]
        return acc[:, :C] / acc[:, C:]

    def _closest(self, cell: torch.Tensor, rng: torch.Tensor, n_cells: int) -> torch.Tensor:
        """Index of the minimum-range point of each cell (ties: lowest index), -1 for none."""
        dev = cell.device
        key = self._range_key(rng)
        best = torch.full((n_cells + 1,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=dev)
        best.scatter_reduce_(0, cell, key, reduce="amin", include_self=True)
        best = best[:n_cells]
        winner = best & _LOW32
        return torch.where(best == torch.iinfo(torch.int64).max, torch.full_like(winner, -1), winner)

    @staticmethod
    def _range_key(rng: torch.Tensor) -> torch.Tensor:
        """int64 key ``(float32 range bits << 32) | index``; ranges are >= 0 (checked by the caller;
        NaN keys are routed to the dummy bin, so their value does not matter)."""
        P = rng.shape[0]
        # Clearing the sign bit turns -0.0 into +0.0, which would otherwise beat every range.
        bits = (rng.contiguous().view(torch.int32) & 0x7FFFFFFF).to(torch.int64)
        return (bits << 32) | torch.arange(P, dtype=torch.int64, device=rng.device)

    def _voxel_keep(
        self, cell: torch.Tensor, z: torch.Tensor, rng: torch.Tensor, source: torch.Tensor, used: torch.Tensor
    ) -> torch.Tensor:
        """Mask of the points kept by voxel downsampling: the min-range point per (voxel, source)."""
        inv = self.grid.inv_res
        zbin = torch.floor(z.to(torch.float64) * inv).clamp_(-_Z_HALF, _Z_HALF - 1).to(torch.int64) + _Z_HALF
        vox = (cell * (2 * _Z_HALF) + zbin) * 2 + (source != SOURCE_STEREO).to(torch.int64)
        idx_used = torch.nonzero(used).squeeze(1)
        vox_u = vox[idx_used]
        uniq, inverse = torch.unique(vox_u, return_inverse=True)
        key = self._range_key(rng)[idx_used]
        best = torch.full((uniq.shape[0],), torch.iinfo(torch.int64).max, dtype=torch.int64, device=cell.device)
        best.scatter_reduce_(0, inverse, key, reduce="amin", include_self=True)
        keep = torch.zeros_like(used)
        keep[best & _LOW32] = True
        return keep
