"""Cost predictors that see no map: what the cost MLP must beat before its features mean anything.

In the simulated drives cost correlates with speed (the vehicle is faster where the ground is
smooth), so "the MLP beats a constant" does not show that the map features carry cost
information. Three predictors are fitted on the same training cells as the MLP:

* **constant**: the training cells' mean cost;
* **speed only**: the mean training cost in speed bins of ``bin_mps`` (0.5 m/s), linear between
  the centres of the bins that hold at least ``min_cells`` cells and flat beyond the outermost;
  the speed is the one at which each cell was driven over, exactly what the MLP is given;
* **class oracle** (simulated stores, which know every cell's true terrain class): a speed-only
  predictor per class (the global one for a class with too few cells): what a perfect terrain
  classifier adds to the speed. Were cost a function of class and speed alone, no map feature
  could do better on new ground; it can do worse than the speed alone where the held-out
  world's classes differ from the training world's.

All three are plain tables (JSON in ``costmap.pt``), fitted and applied in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

BIN_MPS = 0.5
"""Width of the speed bins (m/s)."""
MIN_CELLS = 20
"""Fewest cells that make a speed bin (or a class) count."""


@dataclass
class SpeedCurve:
    """Mean cost as a function of speed: bin centres (m/s) and the mean cost in each."""

    centres: list[float]
    means: list[float]

    @classmethod
    def fit(cls, speed_mps: np.ndarray, cost: np.ndarray, bin_mps: float = BIN_MPS,
            min_cells: int = MIN_CELLS) -> SpeedCurve | None:
        """None when no bin holds ``min_cells`` cells."""
        speed_mps, cost = np.asarray(speed_mps, np.float64), np.asarray(cost, np.float64)
        ok = np.isfinite(speed_mps) & np.isfinite(cost)
        b = np.floor(np.maximum(speed_mps[ok], 0.0) / bin_mps).astype(np.int64)
        n = np.bincount(b) if b.size else np.zeros(0, np.int64)
        s = np.bincount(b, weights=cost[ok]) if b.size else np.zeros(0)
        keep = np.flatnonzero(n >= min_cells)
        if keep.size == 0:
            return None
        return cls(centres=((keep + 0.5) * bin_mps).tolist(), means=(s[keep] / n[keep]).tolist())

    def __call__(self, speed_mps: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(speed_mps, np.float64), self.centres, self.means)


@dataclass
class Baselines:
    """The three map-free predictors of one costmap (see the module docstring)."""

    constant: float
    speed: SpeedCurve
    by_class: dict[int, SpeedCurve] = field(default_factory=dict)
    """Class id -> its speed curve; empty without truth."""

    @classmethod
    def fit(cls, speed_mps: np.ndarray, cost: np.ndarray, classes: np.ndarray | None = None) -> Baselines:
        speed = SpeedCurve.fit(speed_mps, cost, min_cells=1)
        if speed is None:
            raise ValueError("Baselines.fit: no training cells with a finite speed and cost")
        by_class: dict[int, SpeedCurve] = {}
        if classes is not None:
            for c in np.unique(classes):
                m = classes == c
                if m.sum() >= MIN_CELLS and (curve := SpeedCurve.fit(speed_mps[m], cost[m])) is not None:
                    by_class[int(c)] = curve
        return cls(float(np.mean(cost)), speed, by_class)

    def speed_only(self, speed_mps: np.ndarray) -> np.ndarray:
        return self.speed(speed_mps)

    def class_oracle(self, speed_mps: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """Each cell's class curve at its speed (the global speed curve for an unfitted class)."""
        out = self.speed(speed_mps)
        for c, curve in self.by_class.items():
            m = classes == c
            if m.any():
                out[m] = curve(np.asarray(speed_mps)[m])
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"constant": self.constant, "speed": vars(self.speed),
                "by_class": {str(c): vars(v) for c, v in self.by_class.items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Baselines:
        return cls(float(d["constant"]), SpeedCurve(**d["speed"]),
                   {int(c): SpeedCurve(**v) for c, v in d.get("by_class", {}).items()})
