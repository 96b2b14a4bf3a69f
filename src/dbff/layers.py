"""The map layers: one schema from the mapper to the model, with the unit in every field name.

Every map in dbff is a set of layers on one :class:`~dbff.grid.BevGrid` in one ego frame, arrays
``(rows, cols)`` = (lateral, forward)::

    field          dtype     shape      meaning                                       stored as
    rgb_u8         uint8     (3, H, W)  colour of the rgb source's winning point      rgb
    height_m       float32   (H, W)     m relative to the ego z; 0 where unobserved   height
    mask_stereo    bool      (H, W)     a stereo point landed in the cell             mask_stereo
    mask_lidar     bool      (H, W)     a LiDAR point landed in the cell              mask_lidar
    count_stereo   uint16    (H, W)     stereo points per cell, saturating at 65535   count_stereo
    count_lidar    uint16    (H, W)     LiDAR points per cell                         count_lidar

the true terrain of simulated runs: ``rgb_u8``, ``height_m`` (NaN outside the simulated corridor)
and ``cls`` (uint8 terrain class id); and the traversal-cost labels: ``cost``, ``speed_mps``,
``dt_s`` (float32, NaN where not driven over). ``stored as`` is the array name in a dataset
store of format 1 (unchanged, so every store written before still opens); formats 2 and 3 store
the height as ``height_mm`` (int16 millimetres) and derive the masks from the counts, and format 3
packs each chunk's observed colour and height ahead of the rest (:mod:`dbff.dataset.layout`);
all read back as these fields.

The same schema travels in three forms, one per stage boundary:

* :class:`BevMap`: what :class:`~dbff.fusion.mapping.LocalMapper` returns (torch tensors on the
  mapper's device, counts int32, plus the mapper's point statistics);
* a numpy dict keyed by field name: what :meth:`BevMap.arrays` gives, what
  :meth:`DatasetStore.write_sample <dbff.dataset.store.DatasetStore.write_sample>` takes and
  :meth:`~dbff.dataset.store.DatasetStore.read_layers` returns, and what the simulator's truth
  sampler returns;
* :class:`BevLayers` / :class:`TruthLayers`: what the torch dataset serves and the models see
  through :mod:`dbff.dataset.tensors` (colour as float in [0, 1]; no counts).

This module imports neither torch nor zarr (the store must open without torch).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

COUNT_MAX = int(np.iinfo(np.uint16).max)
"""Per-cell point counts are stored as uint16 and saturate here."""


@dataclass(frozen=True)
class Layer:
    """One layer of the schema."""

    name: str
    """Field name, with its unit (``height_m``) or type (``rgb_u8``)."""
    stored_as: str
    """Array name inside a store section (``input/``, ``label/``, ``truth/``)."""
    dtype: type
    """Stored dtype."""
    channels: int
    """Leading channels (0: a plain ``(H, W)`` layer)."""
    doc: str

    def shape(self, H: int, W: int) -> tuple[int, ...]:
        return (self.channels, H, W) if self.channels else (H, W)

    def check(self, a: np.ndarray, H: int, W: int, where: str) -> np.ndarray:
        """``a`` as this layer's stored dtype after checking its shape (counts saturate at
        :data:`COUNT_MAX`); ``where`` names it in the error."""
        a = np.asarray(a)
        want = self.shape(H, W)
        if a.shape != want:
            raise ValueError(f"{where}: layer {self.name} has shape {a.shape}, expected {want}")
        if np.dtype(self.dtype) == np.uint16 and a.dtype != np.uint16:
            a = np.minimum(a, COUNT_MAX)
        return a.astype(self.dtype, copy=False)


MAP_LAYERS: tuple[Layer, ...] = (
    Layer("rgb_u8", "rgb", np.uint8, 3, "colour of the rgb source's winning point (0 where unobserved)"),
    Layer("height_m", "height", np.float32, 0, "m relative to the ego position's z (0 where unobserved)"),
    Layer("mask_stereo", "mask_stereo", np.bool_, 0, "at least one stereo point in the cell"),
    Layer("mask_lidar", "mask_lidar", np.bool_, 0, "at least one LiDAR point in the cell"),
    Layer("count_stereo", "count_stereo", np.uint16, 0, "stereo points per cell (after voxel downsampling)"),
    Layer("count_lidar", "count_lidar", np.uint16, 0, "LiDAR points per cell (after voxel downsampling)"),
)
"""The layers of an input or label map, in store order."""

TRUTH_LAYERS: tuple[Layer, ...] = (
    Layer("rgb_u8", "rgb", np.uint8, 3, "true surface colour"),
    Layer("height_m", "height", np.float32, 0, "true ground height, m relative to the ego z (NaN outside the corridor)"),
    Layer("cls", "cls", np.uint8, 0, "true terrain class id"),
)
"""The layers of the true terrain (simulated runs)."""

COST_LAYERS: tuple[Layer, ...] = (
    Layer("cost", "cost", np.float32, 0, "normalised traversal cost in [0, 1]; NaN where not driven over"),
    Layer("speed_mps", "speed", np.float32, 0, "m/s at which the cell was driven over (NaN: not driven)"),
    Layer("dt_s", "dt", np.float32, 0, "s after the sample time at which the cell was driven over"),
)
"""The traversal-cost labels of a sample (:mod:`dbff.downstream.costs`, the store's ``costs/`` group)."""


def check_layers(arrays: Mapping[str, np.ndarray], layers: tuple[Layer, ...], H: int, W: int, where: str) -> dict[str, np.ndarray]:
    """``arrays`` (keyed by field name) checked against ``layers`` and cast to their stored dtypes;
    a missing field is a one-line error naming it."""
    missing = [la.name for la in layers if la.name not in arrays]
    if missing:
        raise ValueError(f"{where}: missing layer(s) {', '.join(missing)} (have {', '.join(arrays)})")
    return {la.name: la.check(arrays[la.name], H, W, f"{where}/{la.name}") for la in layers}


@dataclass
class BevMap:
    """The mapper's output: :data:`MAP_LAYERS` as tensors on the mapper's device.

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

    def to(self, device: str | torch.device) -> BevMap:
        """The same map on ``device``."""
        return BevMap(*(getattr(self, la.name).to(device) for la in MAP_LAYERS), dict(self.stats))

    def arrays(self) -> dict[str, np.ndarray]:
        """The layers as numpy arrays on the CPU, keyed by field name (what the store writes)."""
        return {la.name: getattr(self, la.name).cpu().numpy() for la in MAP_LAYERS}

    def numpy(self) -> dict[str, np.ndarray | dict[str, int]]:
        """:meth:`arrays` plus ``stats``."""
        return {**self.arrays(), "stats": dict(self.stats)}


@dataclass
class BevLayers:
    """One map as the torch dataset serves it; a leading batch dimension after collation."""

    rgb: torch.Tensor
    """``(3, h, w)`` float32 in [0, 1] (``rgb_u8 / 255``; 0 where unobserved)."""
    height_m: torch.Tensor
    """``(h, w)`` float32 metres relative to the ego z (0 where unobserved)."""
    mask_stereo: torch.Tensor
    """``(h, w)`` bool."""
    mask_lidar: torch.Tensor
    """``(h, w)`` bool."""

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> BevLayers:
        """From numpy layers keyed by field name (:meth:`DatasetStore.read_layers`)."""
        import torch

        def t(name: str) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(arrays[name]))

        return cls(rgb=t("rgb_u8").float().div_(255.0), height_m=t("height_m"),
                   mask_stereo=t("mask_stereo"), mask_lidar=t("mask_lidar"))

    @classmethod
    def from_map(cls, m: BevMap) -> BevLayers:
        """From the mapper's output (on the robot: :class:`~dbff.inference.predict.Completer`)."""
        return cls(rgb=m.rgb_u8.float() / 255.0, height_m=m.height_m.float(), mask_stereo=m.mask_stereo,
                   mask_lidar=m.mask_lidar)

    def to(self, device: str | torch.device) -> BevLayers:
        return BevLayers(self.rgb.to(device), self.height_m.to(device), self.mask_stereo.to(device), self.mask_lidar.to(device))


@dataclass
class TruthLayers:
    """The true terrain as the torch dataset serves it (simulated runs)."""

    rgb: torch.Tensor
    """``(3, h, w)`` float32 in [0, 1]."""
    height_m: torch.Tensor
    """``(h, w)`` float32 (NaN outside the simulated corridor)."""
    cls: torch.Tensor
    """``(h, w)`` int64 terrain class id."""

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> TruthLayers:
        import torch

        return cls(rgb=torch.from_numpy(np.ascontiguousarray(arrays["rgb_u8"])).float().div_(255.0),
                   height_m=torch.from_numpy(np.ascontiguousarray(arrays["height_m"])),
                   cls=torch.from_numpy(arrays["cls"].astype(np.int64)))
