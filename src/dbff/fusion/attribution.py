"""The per-cell reductions behind :class:`dbff.fusion.mapping.LocalMapper`: Avg, IDW-Avg and Closest
accumulated with scatter operations over the cells of one map (the strategies are described in
:mod:`dbff.fusion.mapping`), and the int64 range keys that make Closest one ``scatter_reduce``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from dbff.layers import BevMap
from dbff.sections import MapperConfig

if TYPE_CHECKING:
    from dbff.fusion.mapping import LocalMapper, PointCloud

MAX_POINTS = 2**32
"""Closest packs the point index into the low 32 bits of an int64 key."""


LOW32 = 0xFFFFFFFF


KEY_NONE = torch.iinfo(torch.int64).max
"""Closest's "no point yet" key."""


Z_HALF = 2**15
"""Voxel z slices are clamped to [-Z_HALF, Z_HALF) so a voxel id fits an int64."""


def range_key(r: torch.Tensor, idx: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Closest's int64 keys ``(range bits << 32) | index`` (ranges >= 0, so their IEEE bits
    order like the values; clearing the sign bit turns -0.0 into +0.0). ``r`` is modified."""
    key = torch.empty(r.shape, dtype=torch.int64, device=r.device) if out is None else out
    key.copy_(r.view(torch.int32).bitwise_and_(0x7FFFFFFF))
    return key.bitwise_left_shift_(32).bitwise_or_(idx)


class Accumulators:
    """Per-cell sums and minima of one call, filled chunk by chunk, then turned into a BevMap."""

    def __init__(self, mapper: LocalMapper, cfg: MapperConfig, n_cells: int, cloud: PointCloud, xyz: torch.Tensor, z0: float) -> None:
        dev = mapper.device
        self.m, self.cfg, self.n_cells, self.z0 = mapper, cfg, n_cells, z0
        self.rng = cloud.range_m
        self.P = len(cloud)
        self.z_col = xyz[:, 2]
        self.rgb_cols = (
            [cloud.rgb_u8[:, ch] for ch in range(3)]
            if cloud.rgb_u8 is not None
            else [torch.zeros(self.P, dtype=torch.uint8, device=dev)] * 3
        )
        self.count = {
            name: torch.zeros(n_cells, dtype=torch.int32, device=dev) for name in ("stereo", "lidar")
        }
        # per layer: Closest keeps a best key per cell; Avg/IDW sums per channel (+ weights)
        self.layers = {}
        for layer, strategy, channels in (("rgb", cfg.rgb_strategy, 3), ("height", cfg.height_strategy, 1)):
            if strategy == "closest":
                state = mapper._buf("best_" + layer, (n_cells,), torch.int64).fill_(KEY_NONE)
            else:
                sums = mapper._buf("sum_" + layer, (channels, n_cells), torch.float32).zero_()
                wsum = mapper._buf("w_" + layer, (n_cells,), torch.float32).zero_() if strategy == "idw" else None
                state = (sums, wsum)
            self.layers[layer] = state

    def copy(self, n_points: int) -> Accumulators:
        """An independent copy of the sums, minima and counts so far, finishing as a map of the
        cloud's first ``n_points`` (the points accumulated so far; the columns are shared)."""
        out = object.__new__(Accumulators)
        out.__dict__.update(self.__dict__)
        out.P = n_points
        out.count = {k: v.clone() for k, v in self.count.items()}
        out.layers = {k: v.clone() if isinstance(v, torch.Tensor) else tuple(None if t is None else t.clone() for t in v)
                      for k, v in self.layers.items()}
        return out

    def _groups(self, parts: dict, source: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [parts[source]] if source != "all" else [parts["stereo"], parts["lidar"]]

    def add(self, parts: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Accumulate the used points ``{source: (global index, cell)}`` of one chunk."""
        m, cfg = self.m, self.cfg
        for name, (idx, cell) in parts.items():
            self.count[name].scatter_add_(0, cell, m._ones(idx.numel()))
        for layer, strategy, source in (
            ("rgb", cfg.rgb_strategy, cfg.rgb_source),
            ("height", cfg.height_strategy, cfg.height_source),
        ):
            state = self.layers[layer]
            for idx, cell in self._groups(parts, source):
                k = idx.numel()
                if k == 0:
                    continue
                r = torch.index_select(self.rng, 0, idx, out=m._buf("r", (k,), torch.float32))
                if strategy == "closest":
                    key = range_key(r, idx, out=m._buf("key", (k,), torch.int64))
                    state.scatter_reduce_(0, cell, key, reduce="amin", include_self=True)
                    continue
                sums, wsum = state
                w = None
                if wsum is not None:
                    w = r.clamp_(min=cfg.idw_d_min_m).reciprocal_()
                    wsum.scatter_add_(0, cell, w)  # (faster than index_add_ for 1-D)
                v = m._buf("v", (k,), torch.float32)
                if layer == "height":
                    # relative to the ego in float64, then float32
                    v.copy_(torch.index_select(self.z_col, 0, idx, out=m._buf("z", (k,), torch.float64)).sub_(self.z0))
                for ch in range(sums.shape[0]):
                    if layer == "rgb":
                        v.copy_(torch.index_select(self.rgb_cols[ch], 0, idx, out=m._buf("c", (k,), torch.uint8)))
                    if w is not None:
                        v.mul_(w)
                    sums[ch].scatter_add_(0, cell, v)

    def finish(self, H: int, W: int, stats: dict[str, int]) -> BevMap:
        cfg, n_cells = self.cfg, self.n_cells
        count_s, count_l = self.count["stereo"], self.count["lidar"]
        mask = {"stereo": count_s.bool(), "lidar": count_l.bool()}  # (cheaper than > 0)
        mask["all"] = mask["stereo"] | mask["lidar"]

        def count_of(source: str) -> torch.Tensor:
            return self.count[source] if source != "all" else count_s + count_l

        def winner(best: torch.Tensor) -> torch.Tensor:
            # empty cells decode to 0xFFFFFFFF; clamping keeps every index valid for the gathers
            return best.bitwise_and_(LOW32).clamp_(max=max(self.P - 1, 0))

        def means(layer: str, source: str) -> torch.Tensor:
            sums, wsum = self.layers[layer]
            return sums / (wsum if wsum is not None else count_of(source))

        if stats["n_used"] == 0:  # nothing to gather from (the cloud may be empty)
            rgb_u8 = torch.zeros((3, n_cells), dtype=torch.uint8, device=count_s.device)
            height = torch.zeros(n_cells, dtype=torch.float32, device=count_s.device)
        else:
            if cfg.rgb_strategy == "closest":
                win = winner(self.layers["rgb"])
                rgb_u8 = torch.empty((3, n_cells), dtype=torch.uint8, device=count_s.device)
                for ch in range(3):
                    torch.index_select(self.rgb_cols[ch], 0, win, out=rgb_u8[ch])
            else:
                rgb_u8 = means("rgb", cfg.rgb_source).round_().nan_to_num_(0.0).to(torch.uint8)
            rgb_u8.mul_(mask[cfg.rgb_source])
            if cfg.height_strategy == "closest":
                height = (torch.index_select(self.z_col, 0, winner(self.layers["height"])) - self.z0).to(torch.float32)
            else:
                height = means("height", cfg.height_source)[0]
            height.mul_(mask[cfg.height_source]).nan_to_num_(0.0)  # empty cells hold 0/0 or garbage
        return BevMap(
            rgb_u8.view(3, H, W),
            height.view(H, W),
            mask["stereo"].view(H, W),
            mask["lidar"].view(H, W),
            count_s.view(H, W),
            count_l.view(H, W),
            stats,
        )
