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
    is invalid or hits the vehicle itself, and stereo depth error (``z^2 sigma_d / (f B)``, MultiSense S21 constants) is
    already under 1 cm, so there is nothing left to rank. It also bounds how far one very close
    capture can outweigh the others in its cell: weights differ at most by ``d / d_min`` (about
    34 for the far corner of a 30 m x 30 m map, 33.5 m out).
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
3-D voxels of ``res_m`` in the ego frame (the grid's cells in x/y and ``res_m`` slices of the
float64 height relative to the ego, so several heights in one cell stay resolvable), one voxel
per source, and only the minimum-range point of each voxel is kept (ties to the earliest). This
is how accumulated clouds are thinned (CMU's mapper downsamples at 2 cm); Closest results are
unchanged by it, averages and counts are then over voxels rather than raw points. z slices are
clamped to +-2**15 voxels (655 m at 2 cm).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dbff.errors import InputError
from dbff.fusion.attribution import KEY_NONE, LOW32, MAX_POINTS, Z_HALF, Accumulators, range_key
from dbff.geometry import EgoFrame
from dbff.grid import BevGrid
from dbff.layers import BevMap
from dbff.sections import MapperConfig

SOURCE_STEREO = 0
SOURCE_LIDAR = 1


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
    def empty(device: str | torch.device = "cpu") -> PointCloud:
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
    ) -> PointCloud:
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
    def cat(clouds: Sequence[PointCloud]) -> PointCloud:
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

    def head(self, n: int) -> PointCloud:
        """The first ``n`` points (views, no copy)."""
        return PointCloud(self.xyz[:n], self.range_m[:n], None if self.rgb_u8 is None else self.rgb_u8[:n],
                          self.source[:n])

    def to(self, device: str | torch.device) -> PointCloud:
        """The same cloud on ``device`` (no copy if already there)."""
        return PointCloud(
            self.xyz.to(device),
            self.range_m.to(device),
            None if self.rgb_u8 is None else self.rgb_u8.to(device),
            self.source.to(device),
        )


def _check_cloud(rng: torch.Tensor, src: torch.Tensor) -> bool:
    """Refuse negative ranges and unknown sources; whether any range is non-finite (so the
    per-point range test is needed at all: one pass over the ranges decides it)."""
    P = rng.numel()
    lowest, highest = (float(v) for v in torch.aminmax(rng)) if P else (0.0, 0.0)
    if lowest < 0 or (math.isnan(lowest) and bool((rng < 0).any())):
        raise InputError("PointCloud.range_m: ranges must be >= 0 (|p - sensor origin|)")
    if P and int(src.max()) > SOURCE_LIDAR:
        raise InputError(
            f"PointCloud.source: values must be {SOURCE_STEREO} (stereo) or {SOURCE_LIDAR} (lidar), "
            f"got {int(src.max())}"
        )
    return not (math.isfinite(lowest) and math.isfinite(highest))


class LocalMapper:
    """Rasterise world-frame clouds into BEV layers in the ego frame of one pose (CPU or CUDA).

    A call is a fixed sequence of whole-tensor operations (no Python loop over points), run over
    the cloud in chunks of ``chunk_points`` (default 2**24, so scratch memory stays bounded for
    huge accumulated clouds; smaller chunks did not pay on the CPU: every operation is an
    OpenMP region, and thousands of short regions stall badly when the cores are shared).
    Per chunk:

    1. continuous cell coordinates in float64 with one matmul by ``EgoFrame.T_ego_world()``
       and the grid's scale; the on-grid test on them;
    2. the on-grid, finite points of each source are gathered by index (sources may be
       interleaved in any order) and their cells computed with the grid's formula
       (``floor(x * inv_res)``, ``floor((y_left - y) * inv_res)``, as :meth:`BevGrid.cells`);
    3. per layer, ``scatter_reduce_(amin)`` (Closest) or ``scatter_add_`` (Avg, IDW-Avg; counts)
       into the cells. Sums are float32: with heights relative to the ego, the rounding error
       of a mean of ``n`` points is about ``sqrt(n) * 6e-8`` of it.

    With voxel downsampling, the gathered points of all chunks are collected first (a voxel may
    span chunks), thinned, and then attributed.

    The mapper keeps its scratch buffers between calls (about 40 bytes per point of the largest
    chunk, plus the largest float32 cloud's coordinates in float64, 24 bytes per point, on its
    device): fresh ones each call would cost more than the arithmetic, because
    every new page must be faulted in. :meth:`release` frees them. A mapper is not
    thread-safe; use one per thread or process.
    """

    def __init__(
        self,
        grid: BevGrid,
        cfg: MapperConfig | None = None,
        device: str | torch.device = "cpu",
        chunk_points: int = 1 << 24,
    ) -> None:
        if chunk_points < 1:
            raise InputError(f"LocalMapper: chunk_points must be >= 1, got {chunk_points}")
        self.grid = grid
        self.cfg = cfg if cfg is not None else MapperConfig()
        self.device = torch.device(device)
        self.chunk_points = int(chunk_points)
        self._ws: dict[str, torch.Tensor] = {}

    def release(self) -> None:
        """Free the scratch buffers (they are re-made on the next call)."""
        self._ws.clear()

    @property
    def scratch_bytes(self) -> int:
        """Bytes held in scratch buffers between calls."""
        return sum(t.numel() * t.element_size() for t in self._ws.values())

    def _buf(self, name: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """A contiguous scratch tensor of ``shape`` (contents undefined), reused across calls."""
        need = math.prod(shape)
        buf = self._ws.get(name)
        if buf is None or buf.numel() < need or buf.dtype != dtype:
            buf = torch.empty(need, dtype=dtype, device=self.device)
            self._ws[name] = buf
        return buf[:need].view(shape)

    def _ones(self, n: int) -> torch.Tensor:
        ones = self._ws.get("ones")
        if ones is None or ones.numel() < n:
            ones = torch.ones(n, dtype=torch.int32, device=self.device)
            self._ws["ones"] = ones
        return ones[:n]

    def __call__(self, cloud: PointCloud, ego: EgoFrame) -> BevMap:
        """Map ``cloud`` (any device; moved to the mapper's) in the ego frame ``ego``."""
        return self._map(cloud, ego, ((0, len(cloud)),))[0]

    def map_pair(self, cloud: PointCloud, n_first: int, ego: EgoFrame,
                 mark: Callable[[], None] | None = None) -> tuple[BevMap, BevMap]:
        """The maps of the cloud's first ``n_first`` points and of the whole cloud, mapping every
        point once: the whole cloud's sums and minima continue from a copy of the first part's.
        Bit-identical to ``(self(cloud.head(n_first), ego), self(cloud, ego))``: the reductions see
        the same values in the same order (a future fusion pair: the input's points first, then
        the label's future points). ``mark`` is called once the first map is done (profiles).
        With voxel downsampling (a voxel may take points from both parts) it maps both clouds."""
        if not 0 <= n_first <= len(cloud):
            raise InputError(f"LocalMapper.map_pair: n_first must be in [0, {len(cloud)}], got {n_first}")
        if self.cfg.voxel_downsample:
            first = self(cloud.head(n_first), ego)
            if mark is not None:
                mark()
            return first, self(cloud, ego)
        first, whole = self._map(cloud, ego, ((0, n_first), (n_first, len(cloud))), mark)
        return first, whole

    def _map(self, cloud: PointCloud, ego: EgoFrame, parts_of: tuple[tuple[int, int], ...],
             mark: Callable[[], None] | None = None) -> list[BevMap]:
        """One map per ``(begin, end)`` of ``parts_of`` (consecutive, from 0), each of the points
        before its ``end``; voxel downsampling with one part only."""
        cfg = self.cfg
        H, W = self.grid.shape
        n_cells = H * W
        P = len(cloud)
        if P >= MAX_POINTS:
            raise InputError(
                f"LocalMapper: {P} points is too many for one call (limit {MAX_POINTS - 1}); map "
                "the cloud in parts or voxel-downsample it first"
            )
        cloud = cloud.to(self.device)
        rng, src = cloud.range_m, cloud.source
        # float64 coordinates in a reused buffer: a fresh (P, 3) float64 tensor per call costs more
        # in page faults than the conversion itself (the exact same values either way)
        xyz = cloud.xyz if cloud.xyz.dtype == torch.float64 else self._buf("xyz", (P, 3), torch.float64).copy_(cloud.xyz)
        check_range = _check_cloud(rng, src)
        A, b, lim, z0 = self._to_cells(ego)
        acc = Accumulators(self, cfg, n_cells, cloud, xyz, z0)
        n_nonfinite = n_used = 0
        collected: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {"stereo": [], "lidar": []}
        maps = []
        for k, (begin, end) in enumerate(parts_of):
            for start in range(begin, end, self.chunk_points):
                stop = min(end, start + self.chunk_points)
                parts, bad = self._bin_chunk(xyz[start:stop], rng[start:stop], src[start:stop], start, A, b, lim,
                                             check_range)
                n_nonfinite += bad
                for name, (idx, cell) in parts.items():
                    n_used += idx.numel()
                    if cfg.voxel_downsample:
                        collected[name].append((idx.clone(), cell.clone()))
                if not cfg.voxel_downsample:
                    acc.add(parts)
            n_voxel_dropped = 0
            if cfg.voxel_downsample:  # (one part only: map_pair maps each cloud on its own)
                parts = self._voxel_parts(collected, xyz, rng, z0)
                n_kept = sum(p[0].numel() for p in parts.values())
                n_voxel_dropped, n_used = n_used - n_kept, n_kept
                acc.add(parts)
            stats = {"n_in": end, "n_nonfinite": n_nonfinite, "n_outside": end - n_nonfinite - n_used - n_voxel_dropped,
                     "n_voxel_dropped": n_voxel_dropped, "n_used": n_used}
            if k == len(parts_of) - 1:
                maps.append(acc.finish(H, W, stats))
            else:  # an earlier part's map from a copy: the sums and minima go on in acc
                maps.append(acc.copy(end).finish(H, W, stats))
                if mark is not None:
                    mark()
        return maps

    def _to_cells(self, ego: EgoFrame) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
        """The ego transform and the grid's scale as one affine map to continuous cell coordinates
        (``A @ p + b``, row 0 -> x_ego, row 1 -> y_left - y_ego; y_left folded into the offset: for an
        ego on the world axes this is bit-identical to y_left - y_ego), the grid size and the ego z."""
        grid, dev = self.grid, self.device
        T = ego.T_ego_world()
        A = torch.tensor(np.stack([T[0, :3], -T[1, :3]]), dtype=torch.float64, device=dev)
        b = torch.tensor([[T[0, 3]], [grid.y_left_m - T[1, 3]]], dtype=torch.float64, device=dev)
        lim = torch.tensor([[grid.shape[1]], [grid.shape[0]]], dtype=torch.float64, device=dev)
        return A, b, lim, float(np.asarray(ego.xyz, dtype=np.float64).reshape(3)[2])

    def _voxel_parts(self, collected: dict[str, list[tuple[torch.Tensor, torch.Tensor]]], xyz: torch.Tensor,
                     rng: torch.Tensor, z0: float) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Each source's binned points, thinned to one per voxel."""
        parts = {}
        for name, pieces in collected.items():
            empty = torch.zeros(0, dtype=torch.int64, device=self.device)
            idx = torch.cat([p[0] for p in pieces]) if pieces else empty
            cell = torch.cat([p[1] for p in pieces]) if pieces else empty
            parts[name] = self._voxel_keep(idx, cell, xyz, rng, z0)
        return parts

    def _bin_chunk(
        self,
        xyz: torch.Tensor,
        rng: torch.Tensor,
        src: torch.Tensor,
        start: int,
        A: torch.Tensor,
        b: torch.Tensor,
        lim: torch.Tensor,
        check_range: bool,
    ) -> tuple[dict[str, tuple[torch.Tensor, torch.Tensor]], int]:
        """Global indices and int64 cells of the used points of each source in one chunk, and
        the chunk's number of non-finite points. The tensors live in reused buffers."""
        n = xyz.shape[0]
        W = self.grid.n_cols
        E = torch.mm(A, xyz.T, out=self._buf("E", (2, n), torch.float64))
        E.add_(b).mul_(self.grid.inv_res)  # (mm + add is cheaper than addmm, which copies b first)
        # On the grid: 0 <= u < W and 0 <= v < H, i.e. floor(u) in [0, W), floor(v) in [0, H).
        b1 = torch.ge(E, 0, out=self._buf("b1", (2, n), torch.bool))
        b1 &= torch.lt(E, lim, out=self._buf("b2", (2, n), torch.bool))
        ok = torch.logical_and(b1[0], b1[1], out=self._buf("ok", (n,), torch.bool))
        # NaN/inf coordinates are never on the grid (comparisons with NaN fail, inf is beyond
        # it; the transform's 0 * z term makes a NaN/inf z a NaN coordinate), so they only need
        # counting, and only when the chunk's sum is not finite (x * 0 == 0 fails only for NaN
        # and inf; coordinates beyond ~1e300 m overflow the sum, are tested, and count too).
        fin = None
        if check_range:
            fin = torch.lt(rng, math.inf, out=self._buf("fin", (n,), torch.bool))  # NaN, inf fail
        if not math.isfinite(float(E.sum())):
            finite = torch.eq(E * 0.0, 0.0)
            fin = finite[0] & finite[1] if fin is None else fin.logical_and_(finite[0]).logical_and_(finite[1])
        bad = 0
        if fin is not None:
            ok &= fin
            bad = n - int(torch.count_nonzero(fin))
        parts = {}
        sel = self._buf("sel", (n,), torch.bool)
        is_lidar = src.view(torch.bool)  # sources are 0/1 (checked by the caller)
        for name in ("stereo", "lidar"):
            if name == "stereo":
                torch.gt(ok, is_lidar, out=sel)  # ok and not lidar
            else:
                torch.logical_and(ok, is_lidar, out=sel)
            k = int(torch.count_nonzero(sel))
            idx = torch.nonzero(sel, out=self._buf("idx_" + name, (k, 1), torch.int64))[:, 0]
            uv = self._buf("uv", (2, k), torch.float64)
            torch.index_select(E[0], 0, idx, out=uv[0])
            torch.index_select(E[1], 0, idx, out=uv[1])
            flat = uv.floor_()[0].add_(uv[1], alpha=W)  # row * W + col, exact in float64
            cell = self._buf("cell_" + name, (k,), torch.int64).copy_(flat)
            parts[name] = (idx.add_(start), cell)
        return parts, bad

    def _voxel_keep(
        self, idx: torch.Tensor, cell: torch.Tensor, xyz: torch.Tensor, rng: torch.Tensor, z0: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Of one source's points, keep the min-range point per voxel (index order preserved)."""
        if idx.numel() == 0:
            return idx, cell
        z = (xyz[idx, 2] - z0) * self.grid.inv_res
        zbin = torch.floor(z).clamp_(-Z_HALF, Z_HALF - 1).to(torch.int64) + Z_HALF
        _, inverse = torch.unique(cell * (2 * Z_HALF) + zbin, return_inverse=True)
        best = torch.full((int(inverse.max()) + 1,), KEY_NONE, dtype=torch.int64, device=self.device)
        best.scatter_reduce_(0, inverse, range_key(rng[idx], idx), reduce="amin", include_self=True)
        kept = torch.sort(best & LOW32).values
        return kept, cell[torch.searchsorted(idx, kept)]


