"""Cost predictors that see no map: what the cost MLP must beat before its features mean anything.

In the simulated drives cost correlates with speed (the vehicle is faster where the ground is
smooth), so "the MLP beats a constant" does not show that the map features carry cost
information. Three predictors are fitted on the same training cells as the MLP, each with the
statistic that minimises the MLP's training loss (``costmap.loss``): the median for L1 (the
default, as Table II scores MAE), the mean for MSE:

* **constant**: the training cells' median (mean) cost;
* **speed only**: the median (mean) training cost in speed bins of ``bin_mps`` (0.5 m/s), linear between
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
from typing import Any, Literal

import numpy as np

BIN_MPS = 0.5
"""Width of the speed bins (m/s)."""
MIN_CELLS = 20
"""Fewest cells that make a speed bin (or a class) count."""
Statistic = Literal["median", "mean"]
STATISTIC_OF_LOSS: dict[str, Statistic] = {"l1": "median", "mse": "mean"}
"""The constant that minimises each training loss of the cost MLP."""


def _per_bin(b: np.ndarray, cost: np.ndarray, statistic: Statistic) -> tuple[np.ndarray, np.ndarray]:
    """Cells and the statistic of ``cost`` per non-negative integer bin ``b`` (0 where empty)."""
    n = np.bincount(b) if b.size else np.zeros(0, np.int64)
    if statistic == "mean":
        return n, np.bincount(b, weights=cost, minlength=n.size) / np.maximum(n, 1)
    order = np.argsort(b, kind="stable")
    groups = np.split(cost[order], np.cumsum(n)[:-1])
    return n, np.array([np.median(g) if g.size else 0.0 for g in groups])


@dataclass
class SpeedCurve:
    """Cost as a function of speed: bin centres (m/s) and the median (or mean) cost in each."""

    centres: list[float]
    values: list[float]
    """The statistic per bin."""

    @classmethod
    def fit(cls, speed_mps: np.ndarray, cost: np.ndarray, bin_mps: float = BIN_MPS,
            min_cells: int = MIN_CELLS, statistic: Statistic = "median") -> SpeedCurve | None:
        """None when no bin holds ``min_cells`` cells."""
        speed_mps, cost = np.asarray(speed_mps, np.float64), np.asarray(cost, np.float64)
        ok = np.isfinite(speed_mps) & np.isfinite(cost)
        b = np.floor(np.maximum(speed_mps[ok], 0.0) / bin_mps).astype(np.int64)
        n, stat = _per_bin(b, cost[ok], statistic)
        keep = np.flatnonzero(n >= min_cells)
        if keep.size == 0:
            return None
        return cls(centres=((keep + 0.5) * bin_mps).tolist(), values=stat[keep].tolist())

    def __call__(self, speed_mps: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(speed_mps, np.float64), self.centres, self.values)


@dataclass
class Baselines:
    """The three map-free predictors of one costmap (see the module docstring)."""

    constant: float
    speed: SpeedCurve
    by_class: dict[int, SpeedCurve] = field(default_factory=dict)
    """Class id -> its speed curve; empty without truth."""
    statistic: Statistic = "mean"
    """What every table holds (files written before the choice hold means)."""

    @classmethod
    def fit(cls, speed_mps: np.ndarray, cost: np.ndarray, classes: np.ndarray | None = None,
            statistic: Statistic = "median") -> Baselines:
        # Bins of at least MIN_CELLS cells, as for the classes (a bin of 3 cells would set the curve
        # on a whole speed range); only training data too thin for any such bin uses every bin.
        speed = (SpeedCurve.fit(speed_mps, cost, statistic=statistic)
                 or SpeedCurve.fit(speed_mps, cost, min_cells=1, statistic=statistic))
        if speed is None:
            raise ValueError("Baselines.fit: no training cells with a finite speed and cost")
        by_class: dict[int, SpeedCurve] = {}
        if classes is not None:
            for c in np.unique(classes):
                m = classes == c
                if m.sum() >= MIN_CELLS and (curve := SpeedCurve.fit(speed_mps[m], cost[m], statistic=statistic)):
                    by_class[int(c)] = curve
        constant = np.median(cost) if statistic == "median" else np.mean(cost)
        return cls(float(constant), speed, by_class, statistic)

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
        return {"constant": self.constant, "speed": vars(self.speed), "statistic": self.statistic,
                "by_class": {str(c): vars(v) for c, v in self.by_class.items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Baselines:
        def curve(v: dict[str, Any]) -> SpeedCurve:  # "means": written before the statistic was a choice
            return SpeedCurve(v["centres"], v["values"] if "values" in v else v["means"])

        return cls(float(d["constant"]), curve(d["speed"]), {int(c): curve(v) for c, v in d.get("by_class", {}).items()},
                   d.get("statistic", "mean"))
