"""Map quality as a function of forward distance: observed fraction and error against the truth.

This is the number behind the paper's premise: the input is dense and accurate in the proximal
6 m and sparse and noisy far out, while the future-fusion label is dense across all 30 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbff.grid import BevGrid


@dataclass
class RangeProfile:
    """Per forward-distance bin statistics, summed over samples (means are ratios of sums)."""

    edges_m: np.ndarray
    """``(B + 1,)`` bin edges (m) along the forward axis."""
    cells: np.ndarray = field(repr=False)
    """``(B,)`` number of cells per bin, over all samples."""
    sums: dict[str, np.ndarray] = field(repr=False)
    """``"{which}/{quantity}"`` -> ``(B,)`` sums; quantities: ``obs_stereo``, ``obs_lidar``, ``obs_any``,
    ``abs_err_height`` (m, over LiDAR-observed cells with a finite true height), ``n_err_height``,
    ``abs_err_rgb`` ([0, 1] units, mean over channels, stereo-observed cells), ``n_err_rgb``."""
    n_samples: int = 0

    @property
    def centers_m(self) -> np.ndarray:
        return 0.5 * (self.edges_m[1:] + self.edges_m[:-1])

    def observed_fraction(self, which: str, source: str) -> np.ndarray:
        """Fraction of cells observed by ``source`` ("stereo" | "lidar" | "any") per bin."""
        return self.sums[f"{which}/obs_{source}"] / np.maximum(self.cells, 1)

    def mae(self, which: str, layer: str) -> np.ndarray:
        """Mean absolute error against the truth per bin (NaN where no cell was observed)."""
        n = self.sums[f"{which}/n_err_{layer}"]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, self.sums[f"{which}/abs_err_{layer}"] / np.maximum(n, 1), np.nan)

    def between(self, which: str, quantity: str, x0_m: float, x1_m: float) -> float:
        """A quantity over the forward range [x0_m, x1_m): ``obs_stereo``, ``obs_lidar``,
        ``mae_height`` or ``mae_rgb`` (bins must align with the range)."""
        sel = (self.edges_m[:-1] >= x0_m - 1e-9) & (self.edges_m[1:] <= x1_m + 1e-9)
        if quantity.startswith("obs_"):
            return float(self.sums[f"{which}/{quantity}"][sel].sum() / max(self.cells[sel].sum(), 1))
        layer = quantity.removeprefix("mae_")
        n = self.sums[f"{which}/n_err_{layer}"][sel].sum()
        return float(self.sums[f"{which}/abs_err_{layer}"][sel].sum() / n) if n > 0 else float("nan")

    def to_dict(self) -> dict:
        """Plain-data form (per-bin observed fractions and errors) for JSON."""
        out: dict = {"distance_m": self.centers_m.round(4).tolist(), "n_samples": self.n_samples}
        for which in ("input", "label"):
            for src in ("any", "stereo", "lidar"):
                out[f"{which}_observed_{src}"] = self.observed_fraction(which, src).round(5).tolist()
            for layer in ("height", "rgb"):
                if f"{which}/n_err_{layer}" in self.sums:
                    out[f"{which}_mae_{layer}"] = [
                        None if np.isnan(v) else round(float(v), 5) for v in self.mae(which, layer)
                    ]
        return out


def range_profile(samples, grid: BevGrid, bin_m: float = 1.0) -> RangeProfile:
    """Accumulate a :class:`RangeProfile` over samples.

    ``samples`` yields mappings with ``input`` and ``label`` entries (each with ``rgb_u8``
    ``(3, H, W)``, ``height_m``, ``mask_stereo``, ``mask_lidar``) and optionally ``truth``
    (``rgb_u8``, ``height_m``); errors are computed only when the truth is present.
    """
    n_bins = int(round(grid.length_m / bin_m))
    edges = np.linspace(0.0, n_bins * bin_m, n_bins + 1)
    col_bin = np.minimum((grid.col_distance_m() // bin_m).astype(np.int64), n_bins - 1)
    cells = np.zeros(n_bins)
    sums: dict[str, np.ndarray] = {}

    def add(key: str, per_col: np.ndarray) -> None:
        acc = sums.setdefault(key, np.zeros(n_bins))
        acc += np.bincount(col_bin, weights=per_col, minlength=n_bins)

    n = 0
    for s in samples:
        n += 1
        cells += np.bincount(col_bin, minlength=n_bins) * grid.n_rows
        truth = s.get("truth")
        for which in ("input", "label"):
            m = s[which]
            ms = np.asarray(m["mask_stereo"], dtype=bool)
            ml = np.asarray(m["mask_lidar"], dtype=bool)
            add(f"{which}/obs_stereo", ms.sum(0))
            add(f"{which}/obs_lidar", ml.sum(0))
            add(f"{which}/obs_any", (ms | ml).sum(0))
            if truth is None:
                continue
            # Truth can be unknown (NaN height) outside a simulated world's corridor: not scored.
            true_h = np.asarray(truth["height_m"], np.float64)
            scored = ml & np.isfinite(true_h)
            err_h = np.abs(np.asarray(m["height_m"], np.float64) - true_h)
            add(f"{which}/abs_err_height", np.where(scored, err_h, 0.0).sum(0))
            add(f"{which}/n_err_height", scored.sum(0))
            err_rgb = np.abs(
                np.asarray(m["rgb_u8"], np.float64) - np.asarray(truth["rgb_u8"], np.float64)
            ).mean(0) / 255.0
            add(f"{which}/abs_err_rgb", np.where(ms, err_rgb, 0.0).sum(0))
            add(f"{which}/n_err_rgb", ms.sum(0))
    return RangeProfile(edges, cells, sums, n)


def paper_problem_summary(profile: RangeProfile, grid: BevGrid) -> dict[str, float]:
    """The numbers of issue 2's world bar: near/far observed fractions and far errors.

    Observed means observed by the layer's source: stereo for RGB, LiDAR for height; the
    headline fraction is of cells observed by either.
    """
    far0 = grid.length_m - 6.0
    out: dict[str, float] = {}
    for which in ("input", "label"):
        for src in ("any", "stereo", "lidar"):
            out[f"{which}_obs_{src}_0_6m"] = profile.between(which, f"obs_{src}", 0.0, 6.0)
            out[f"{which}_obs_{src}_far"] = profile.between(which, f"obs_{src}", far0, grid.length_m)
        for layer in ("height", "rgb"):
            if f"{which}/n_err_{layer}" in profile.sums:
                out[f"{which}_mae_{layer}_far"] = profile.between(which, f"mae_{layer}", far0, grid.length_m)
    return out
