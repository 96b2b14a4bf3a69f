"""PNG figures (matplotlib, Agg): map panels, range profile, attribution comparison.

All map pictures follow :mod:`dbff.grid`: the vehicle sits at the middle of the left edge and
drives to the right; the top of the picture is the vehicle's left. Unobserved cells are drawn in
a flat grey so holes are obvious.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dbff.grid import BevGrid

HOLE_RGB = np.array([0.42, 0.42, 0.45])
"""Colour of unobserved cells."""
HEIGHT_RANGE_M = (-1.0, 1.5)
"""Colour range of height panels (m relative to the ego position), fixed so panels compare."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def rgb_image(rgb_u8: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """``(3, H, W)`` uint8 + mask -> ``(H, W, 3)`` float image with holes in grey."""
    img = np.moveaxis(np.asarray(rgb_u8), 0, -1).astype(np.float32) / 255.0
    if mask is not None:
        img = np.where(np.asarray(mask, dtype=bool)[..., None], img, HOLE_RGB)
    return img


def _extent(grid: BevGrid) -> list[float]:
    return [0.0, grid.length_m, -grid.width_m / 2.0, grid.width_m / 2.0]


def _decorate(ax, grid: BevGrid, title: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("forward (m)")
    ax.set_ylabel("lateral (m, + left)")
    ax.axvline(grid.proximal_m, color="white", lw=0.8, ls="--", alpha=0.8)
    ax.plot([0.0], [0.0], marker=">", color="red", ms=8, clip_on=False)


def save_panels(
    maps: Mapping[str, Mapping[str, np.ndarray]],
    grid: BevGrid,
    path: Path,
    title: str = "",
    columns: tuple[str, ...] = ("input", "label", "truth", "prediction"),
) -> Path:
    """Input / label / truth / prediction (whichever are present, in the order of ``columns``) as
    columns, RGB and height as rows.

    Each entry of ``maps`` has ``rgb_u8`` ``(3, H, W)``, ``height_m`` ``(H, W)`` and optionally
    ``mask_stereo`` / ``mask_lidar`` (truth and predictions have none: they are dense).
    """
    plt = _plt()
    names = [k for k in columns if k in maps] or list(maps)
    # Rows as tall as the map's aspect needs (a narrow lateral band gets short rows, not white space).
    row_h = float(np.clip(0.9 + 3.4 * grid.width_m / grid.length_m, 1.8, 4.3))
    fig, axes = plt.subplots(2, len(names), figsize=(4.6 * len(names), 2 * row_h), squeeze=False, constrained_layout=True)
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad(HOLE_RGB)
    im = None
    for j, name in enumerate(names):
        m = maps[name]
        obs = _observed_fraction(m.get("mask_stereo"))
        axes[0, j].imshow(rgb_image(m["rgb_u8"], m.get("mask_stereo")), extent=_extent(grid), interpolation="nearest")
        _decorate(axes[0, j], grid, f"{name} RGB" + (f" ({obs:.0%} observed)" if obs is not None else ""))
        h = np.asarray(m["height_m"], dtype=np.float32)
        mask = m.get("mask_lidar")
        h = np.ma.masked_array(h, mask=~np.asarray(mask, dtype=bool)) if mask is not None else h
        obs = _observed_fraction(mask)
        im = axes[1, j].imshow(
            h, extent=_extent(grid), cmap=cmap, vmin=HEIGHT_RANGE_M[0], vmax=HEIGHT_RANGE_M[1], interpolation="nearest"
        )
        _decorate(axes[1, j], grid, f"{name} height" + (f" ({obs:.0%} observed)" if obs is not None else ""))
    if im is not None:
        fig.colorbar(im, ax=axes[1, :].tolist(), shrink=0.8, label="height (m, relative to ego)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def save_uncertainty(uncertainty: np.ndarray, grid: BevGrid, path: Path, title: str = "") -> Path:
    """A model's per-cell uncertainty (``(4, H, W)`` Laplace scales: r, g, b in [0, 1], height in
    m) as two panels, the mean colour scale and the height scale, each with its own colour bar
    (clipped at its 99th percentile, so a few extreme cells do not wash the map out)."""
    plt = _plt()
    row_h = float(np.clip(0.9 + 3.4 * grid.width_m / grid.length_m, 1.8, 4.3))
    fig, axes = plt.subplots(1, 2, figsize=(9.6, row_h + 0.4), squeeze=False, constrained_layout=True)
    parts = ((np.asarray(uncertainty[:3]).mean(0), "colour scale b (of [0, 1])"),
             (np.asarray(uncertainty[3]), "height scale b (m)"))
    for ax, (img, label) in zip(axes[0], parts):
        im = ax.imshow(img, extent=_extent(grid), cmap="magma", vmin=0.0, vmax=float(np.percentile(img, 99)) or None,
                       interpolation="nearest")
        _decorate(ax, grid, label)
        fig.colorbar(im, ax=ax, shrink=0.8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def save_zoom(
    maps: Mapping[str, Mapping[str, np.ndarray]],
    grid: BevGrid,
    path: Path,
    windows_m: tuple[tuple[float, float], ...] | None = None,
    half_width_m: float | None = None,
) -> Path:
    """Native-resolution RGB crops near and far (default: 3 m x 3 m at 3-6 m and 26-29 m ahead
    on the paper's grid, scaled to smaller grids), one row per window, a column per map."""
    plt = _plt()
    names = [k for k in ("input", "label", "truth", "prediction") if k in maps]
    side = min(3.0, grid.length_m / 4, grid.width_m / 2)
    if windows_m is None:
        near = min(grid.length_m * 0.1, grid.length_m - side)
        far = grid.length_m * 0.97 - side
        windows_m = ((near, near + side), (far, far + side))
    half_width_m = side / 2 if half_width_m is None else half_width_m
    fig, axes = plt.subplots(len(windows_m), len(names), figsize=(3.2 * len(names), 3.3 * len(windows_m)),
                             squeeze=False, constrained_layout=True)
    r0 = max(int(round((grid.y_left_m - half_width_m) / grid.res_m)), 0)
    r1 = min(int(round((grid.y_left_m + half_width_m) / grid.res_m)), grid.n_rows)
    for i, (x0, x1) in enumerate(windows_m):
        cs = grid.cols_between(x0, x1)
        for j, name in enumerate(names):
            m = maps[name]
            img = rgb_image(m["rgb_u8"], m.get("mask_stereo"))[r0:r1, cs]
            axes[i, j].imshow(img, extent=[x0, x1, -half_width_m, half_width_m], interpolation="nearest")
            axes[i, j].set_title(f"{name}, {x0:.3g}-{x1:.3g} m ahead", fontsize=9)
            axes[i, j].set_xlabel("forward (m)")
    return _save(fig, path)


def save_range_profile(profile, path: Path, title: str = "", proximal_m: float = 6.0) -> Path:
    """Observed fraction and error against the truth versus forward distance, input vs label;
    a dotted line marks the grid's proximal split."""
    plt = _plt()
    has_err = "input/n_err_height" in profile.sums
    fig, axes = plt.subplots(1, 3 if has_err else 1, figsize=(15 if has_err else 5.5, 4.2), squeeze=False,
                             constrained_layout=True)
    x = profile.centers_m
    ax = axes[0, 0]
    for which, ls in (("input", "-"), ("label", "--")):
        ax.plot(x, profile.observed_fraction(which, "stereo"), ls, color="tab:orange", label=f"{which}: stereo")
        ax.plot(x, profile.observed_fraction(which, "lidar"), ls, color="tab:blue", label=f"{which}: LiDAR")
    ax.set_xlabel("forward distance (m)")
    ax.set_ylabel("observed fraction of cells")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8)
    ax.set_title(f"coverage ({profile.n_samples} samples)")
    if has_err:
        for k, (layer, unit) in enumerate((("height", "m"), ("rgb", "[0, 1]"))):
            ax = axes[0, k + 1]
            for which, ls in (("input", "-"), ("label", "--")):
                ax.plot(x, profile.mae(which, layer), ls, label=which)
            ax.set_xlabel("forward distance (m)")
            ax.set_ylabel(f"MAE vs true terrain ({unit})")
            ax.set_title(f"{layer} error where observed")
            ax.legend(fontsize=8)
    for a in axes[0]:
        a.axvline(proximal_m, color="grey", lw=0.8, ls=":")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def save_attribution(
    maps: Mapping[str, Mapping[str, np.ndarray]],
    grid: BevGrid,
    path: Path,
    notes: Mapping[str, str] | None = None,
    crop_m: tuple[float, float] | None = None,
    crop_half_width_m: float | None = None,
) -> Path:
    """The paper's attribution comparison: RGB from the same stereo points with Avg, IDW-Avg and
    Closest (plus the truth when given), full map on top and a native-resolution crop below."""
    plt = _plt()
    names = list(maps)
    side = min(3.0, grid.length_m / 4, grid.width_m / 2)
    if crop_m is None:  # 8-11 m ahead on the paper's grid: mid-range, where the strategies differ
        crop_m = (grid.length_m * 0.27, grid.length_m * 0.27 + side)
    crop_half_width_m = side / 2 if crop_half_width_m is None else crop_half_width_m
    fig, axes = plt.subplots(2, len(names), figsize=(4.4 * len(names), 9.0), squeeze=False, constrained_layout=True)
    for j, name in enumerate(names):
        m = maps[name]
        img = rgb_image(m["rgb_u8"], m.get("mask_stereo"))
        title = name + (f"\n{notes[name]}" if notes and name in notes else "")
        axes[0, j].imshow(img, extent=_extent(grid), interpolation="nearest")
        _decorate(axes[0, j], grid, title)
        if crop_m:
            cs = grid.cols_between(*crop_m)
            r0 = max(int(round((grid.y_left_m - crop_half_width_m) / grid.res_m)), 0)
            r1 = min(int(round((grid.y_left_m + crop_half_width_m) / grid.res_m)), grid.n_rows)
            axes[1, j].imshow(img[r0:r1, cs], extent=[crop_m[0], crop_m[1], -crop_half_width_m, crop_half_width_m],
                              interpolation="nearest")
            axes[1, j].set_title(f"{name}, {crop_m[0]:.3g}-{crop_m[1]:.3g} m ahead", fontsize=9)
            axes[1, j].set_xlabel("forward (m)")
    return _save(fig, path)


def save_mae_by_range(series: Mapping[str, Mapping[str, list]], bins: list[str], baselines: set[str], path: Path,
                      title: str = "") -> Path:
    """MAE by forward distance bin: ``series`` method -> ``rgb`` / ``height`` -> one value per bin
    (None: no cells), one line per method, ``baselines`` dashed."""
    plt = _plt()
    centres = [sum(float(v) for v in b[:-1].split("-")) / 2 for b in bins]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for ax, mod, unit in ((axes[0], "rgb", "RGB MAE ([0, 1] units)"), (axes[1], "height", "height MAE (m)")):
        for name, per in series.items():
            ys = [np.nan if v is None else v for v in per[mod]]
            ax.plot(centres, ys, "--" if name in baselines else "-", marker="o", label=name)
        ax.set_xticks(centres, bins)
        ax.set_xlabel("forward distance from the vehicle")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _observed_fraction(mask) -> float | None:
    return None if mask is None else float(np.asarray(mask, dtype=bool).mean())


def _save(fig, path: Path) -> Path:
    import os

    from dbff.config import atomic_temp

    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = atomic_temp(path, suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
    return path
