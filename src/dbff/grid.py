"""The bird's-eye-view grid and the one map convention used everywhere in dbff.

Ego frame
    Origin at the vehicle's pose position at time t; gravity-aligned and yaw-only: the pose's roll
    and pitch are removed, so +x is the vehicle heading projected onto the horizontal plane, +y is
    to the vehicle's left and +z is up. Heights in maps are metres relative to the ego position's z.

Map layout (arrays are ``(rows, cols)`` = ``(lateral, forward)``)
    * columns run forward: column 0 touches the vehicle, the last column is ``length_m`` ahead;
    * rows run from the vehicle's far left (row 0, y = +width_m / 2) to its far right;
    * the ego vehicle sits at the middle of the left edge of the picture (as in the paper's figures,
      where the vehicle drives left to right).

Cells are half-open and indices are computed in float64 as ``floor(value * (1 / res_m))``::

    col = floor(x * inv_res)                 covers x in [col * res, (col + 1) * res)
    row = floor((width_m / 2 - y) * inv_res) covers y in (y_left - (row + 1) * res, y_left - row * res]

so the map covers x in [0, length_m) and y in (-width_m / 2, +width_m / 2]. Multiplying by the
reciprocal (50 for 2 cm) rather than dividing by ``res_m`` puts decimal edges such as x = 0.06 m
exactly on the boundary of column 3, as a reader would expect.

The proximal region (the paper's reliable first 6 m, the Bayes filter's "state") is the first
``proximal_cols`` columns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported where a method needs it: configs load without it
    import torch


MAX_CELLS = 25_000_000
"""Most cells a map may have (5000 x 5000: 100 m x 100 m at 2 cm; the paper's map has 2.25 M), so a
typo in ``res_m`` is an error before any work, not an allocation that runs out of memory."""
BYTES_PER_CELL = 64
"""Rough working memory per cell of one (input, label) pair while it is mapped and written."""


@dataclass(frozen=True)
class BevGrid:
    """A forward-looking BEV grid in the ego frame (defaults: the paper's 30 m x 30 m at 2 cm)."""

    length_m: float = 30.0
    """Forward extent (m), along +x, mapped to columns."""
    width_m: float = 30.0
    """Lateral extent (m), centred on the vehicle, mapped to rows."""
    res_m: float = 0.02
    """Cell size (m)."""
    proximal_m: float = 6.0
    """Forward distance (m) of the proximal region (dense, reliable input)."""

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "res_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"BevGrid.{name} must be a positive number, got {value!r}")
        if not 0 <= self.proximal_m <= self.length_m:
            raise ValueError(
                f"BevGrid.proximal_m must lie in [0, length_m={self.length_m}], got {self.proximal_m}"
            )
        for name, extent in (("length_m", self.length_m), ("width_m", self.width_m)):
            cells = extent / self.res_m
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(
                    f"BevGrid.{name}={extent} is not a whole number of cells of res_m={self.res_m}"
                )
        cells = round(self.length_m / self.res_m) * round(self.width_m / self.res_m)
        if cells > MAX_CELLS:
            raise ValueError(
                f"BevGrid: {round(self.width_m / self.res_m)} x {round(self.length_m / self.res_m)} cells "
                f"({cells / 1e6:.0f} M) is more than the {MAX_CELLS / 1e6:.0f} M a map may have (one pair would need "
                f"about {cells * BYTES_PER_CELL / 2**30:.0f} GiB); choose a coarser res_m or a smaller extent"
            )

    @property
    def inv_res(self) -> float:
        """Cells per metre (float64)."""
        return 1.0 / float(self.res_m)

    @property
    def n_cols(self) -> int:
        """Number of forward cells (1500 for the default grid)."""
        return int(round(self.length_m / self.res_m))

    @property
    def n_rows(self) -> int:
        """Number of lateral cells (1500 for the default grid)."""
        return int(round(self.width_m / self.res_m))

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_rows, n_cols)`` = ``(lateral, forward)``."""
        return (self.n_rows, self.n_cols)

    @property
    def y_left_m(self) -> float:
        """Lateral coordinate (m) of the top edge of row 0 (the vehicle's far left)."""
        return self.width_m / 2.0

    @property
    def proximal_cols(self) -> int:
        """Number of columns in the proximal region (300 for 6 m at 2 cm)."""
        return int(round(self.proximal_m / self.res_m))

    def col_of(self, x_m: float) -> int:
        """Column index of forward distance ``x_m`` (may lie outside the grid)."""
        return math.floor(float(x_m) * self.inv_res)

    def cells(self, x_m: torch.Tensor, y_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Map ego-frame coordinates (m) to ``(row, col, inside)``; computed in float64.

        ``row`` and ``col`` are int64 tensors; they are only meaningful where ``inside`` is True.
        """
        import torch

        x = x_m.to(torch.float64)
        y = y_m.to(torch.float64)
        col = torch.floor(x * self.inv_res)
        row = torch.floor((self.y_left_m - y) * self.inv_res)
        inside = (col >= 0) & (col < self.n_cols) & (row >= 0) & (row < self.n_rows)
        # NaN coordinates compare False above, so they are never inside.
        return row.nan_to_num(-1).to(torch.int64), col.nan_to_num(-1).to(torch.int64), inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame ``(x_m, y_m)`` of every cell centre, each of shape ``(n_rows, n_cols)``."""
        cols = (np.arange(self.n_cols, dtype=np.float64) + 0.5) * self.res_m
        rows_y = self.y_left_m - (np.arange(self.n_rows, dtype=np.float64) + 0.5) * self.res_m
        x, y = np.meshgrid(cols, rows_y)
        return x, y

    def col_distance_m(self) -> np.ndarray:
        """Forward distance (m) of each column's centre, shape ``(n_cols,)``."""
        return (np.arange(self.n_cols, dtype=np.float64) + 0.5) * self.res_m

    def cols_between(self, x0_m: float, x1_m: float) -> slice:
        """Column slice covering forward distances [x0_m, x1_m) (clipped to the grid)."""
        c0 = min(max(self.col_of(x0_m), 0), self.n_cols)
        c1 = min(max(math.ceil(float(x1_m) * self.inv_res - 1e-9), 0), self.n_cols)
        return slice(c0, c1)

    def to_dict(self) -> dict[str, float]:
        """Plain-dict form, for configs and zarr attributes."""
        return {
            "length_m": self.length_m,
            "width_m": self.width_m,
            "res_m": self.res_m,
            "proximal_m": self.proximal_m,
        }
