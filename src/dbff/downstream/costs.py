"""HDIF-style traversal cost labels: how rough the ground felt, attached to the BEV cells driven over.

Recipe (Castro et al., "How Does It Feel? Self-Supervised Costmap Learning for Off-Road Vehicle
Traversability", HDIF), per run:

1. **Signal.** ``Run.imu`` specific force ``az`` (m/s^2). Readers already rotate the IMU into the
   vehicle frame (x forward, y left, z up; see :class:`dbff.sources.base.Run`), so ``az`` is the
   vertical axis of the body, as HDIF uses it. Optionally shock travel (``Run.shock``, m, the mean
   of the four corners' bandpowers) is mixed in (``shock_weight``).
2. **Fixed rate.** Each series is linearly interpolated onto a uniform grid at its own (rounded)
   rate, then resampled with a polyphase anti-alias filter (``scipy.signal.resample_poly``) to
   ``rate_hz`` (100 Hz, HDIF's). Samples inside a gap of the raw series (a step longer than 2.5
   raw periods) are marked invalid, and so is every window that touches one.
3. **Bandpower.** For every grid time ``tau``, the 1 s window centred on ``tau`` (centred, so the
   cost describes the ground under the vehicle at ``tau``, not the second before it) goes through
   ``scipy.signal.welch`` (``fs = rate_hz``, Hann window, ``detrend="constant"`` which removes
   gravity's +9.81, density scaling) with ``nperseg`` samples per segment: by default the whole
   window, one segment (100 samples, 1 Hz bins), which is what HDIF's code ends up doing (its
   requested segment is longer than the window and scipy clips it). The PSD is integrated over
   ``band_hz`` (1-30 Hz, bins included at both ends) with Simpson's rule (``scipy.integrate``).
4. **Normalisation.** ``cost = clip((bp - lo) / (hi - lo), 0, 1)``. ``lo`` / ``hi`` are quantiles
   (1 % and 99 % by default: a robust min / max; a single rock strike would otherwise squash every
   other cost towards 0) of the bandpower over the *training* runs' moving samples
   (speed >= ``min_speed_mps``), stored with the dataset; or HDIF's published 1-30 Hz statistics
   (:data:`~dbff.downstream.bandpower.HDIF_IMU_STATS`, min 1.42586 and max 15.10279 m^2/s^4 per Hz integrated), valid only for
   the HDIF recipe itself (100 Hz, 1 s, one segment, 1-30 Hz, IMU only). With shocks, each term is
   normalised with its own statistics and ``cost = (c_imu + w c_shock) / (1 + w)``.
5. **Footprint.** The cost at ``tau`` is attached to the BEV cells under the vehicle at ``tau``,
   for every future ``tau >= t`` of the sample at time ``t`` whose footprint lands in the map. By
   default the footprint is the four **tyre contact patches** (``tyre_length_m`` x
   ``tyre_width_m`` at ``(+-wheelbase/2, +-track/2)`` in the vehicle frame: the sim's ATV), as in
   the paper ("BEV pixels under the tyres"); ``footprint="body"`` uses one body rectangle instead.
   A cell is under a rectangle when its centre lies inside it. Poses come from the run's
   *estimated* trajectory, the one the label maps were built with, so the labels sit on the same
   ground as the map pixels. The path is stamped every ``res_m`` of arc length (so a stop adds no
   weight), each stamp at the first time the vehicle reaches that distance; a cell's cost, speed
   and time ahead are the means over every (stamp, rectangle) that covers it.

Storage: the labels become an extra zarr group ``costs/`` inside an existing dataset store
(:mod:`dbff.dataset.store` ignores groups it does not know, so stores with or without it open the same)::

    costs/cost      (N, H, W) float32   normalised cost in [0, 1]; NaN where not driven over
    costs/speed     (N, H, W) float32   m/s at which the cell was driven over (NaN: not driven)
    costs/dt        (N, H, W) float32   s after the sample time at which it was driven over
    costs/complete  (N,)      bool      written last for each sample

chunked one sample per chunk along N and ``store.rows_per_chunk`` lateral rows, like the store's
own layers; the group's attributes hold the recipe (:class:`CostConfig`), the normalisation
statistics (:class:`CostStats`, with the runs they came from) and the format version. Labelling is
resumable: samples whose flag is set are skipped; a different recipe or statistics is refused
unless ``overwrite``.

Public API: :func:`label_store`, :func:`read_costs`, :func:`cost_attrs`, :func:`footprint_hits`, :func:`sample_costs`,
:func:`cost_by_class`; steps 1-4 (:func:`~dbff.downstream.bandpower.run_costs`,
:func:`~dbff.downstream.bandpower.fit_stats`, :func:`~dbff.downstream.bandpower.bandpower`) are in :mod:`dbff.downstream.bandpower`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dbff.downstream.bandpower import CostConfig, CostSeries, CostStats, fit_stats, run_costs
from dbff.errors import InputError
from dbff.geometry import EgoFrame, time_at_arc, yaw_of
from dbff.grid import BevGrid
from dbff.layers import COST_LAYERS

if TYPE_CHECKING:
    from dbff.dataset.store import DatasetStore
    from dbff.sources.base import Run

log = logging.getLogger(__name__)

COSTS_GROUP = "costs"
COSTS_FORMAT_VERSION = 1
SPEED_BINS_MPS = ((0.0, 4.0), (4.0, 8.0), (8.0, math.inf))
"""Speed strata of the paper's Table II (m/s)."""


# ---------------------------------------------------------------------------------------- footprint


def footprint_hits(grid: BevGrid, centre_xy: np.ndarray, yaw: np.ndarray, length_m: np.ndarray,
                   width_m: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose centre lies inside each of ``S`` rectangles in the ego frame.

    ``centre_xy`` ``(S, 2)`` m, ``yaw`` ``(S,)`` rad (the rectangle's length runs along the
    heading), ``length_m`` / ``width_m`` ``(S,)``. Returns ``(rect_index (M,), flat_cell (M,))``
    with ``flat_cell = row * n_cols + col``, one entry per (rectangle, cell) pair."""
    centre_xy = np.asarray(centre_xy, np.float64).reshape(-1, 2)
    S = centre_xy.shape[0]
    yaw = np.broadcast_to(np.asarray(yaw, np.float64), (S,))
    length_m = np.broadcast_to(np.asarray(length_m, np.float64), (S,))
    width_m = np.broadcast_to(np.asarray(width_m, np.float64), (S,))
    if S == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    res = float(grid.res_m)
    k = int(math.ceil(float(np.hypot(length_m, width_m).max()) / 2 / res)) + 1
    off = np.arange(-k, k + 1)
    d_row, d_col = np.meshgrid(off, off, indexing="ij")
    d_row, d_col = d_row.ravel(), d_col.ravel()
    idx_out, cell_out = [], []
    for a in range(0, S, chunk):
        b = min(a + chunk, S)
        # The centre's cell, as BevGrid.cells computes it (float64, times the reciprocal).
        c0 = np.floor(centre_xy[a:b, 0] * grid.inv_res).astype(np.int64)
        r0 = np.floor((grid.y_left_m - centre_xy[a:b, 1]) * grid.inv_res).astype(np.int64)
        rows = r0[:, None] + d_row[None, :]
        cols = c0[:, None] + d_col[None, :]
        xc = (cols + 0.5) * res
        yc = grid.y_left_m - (rows + 0.5) * res
        dx = xc - centre_xy[a:b, 0:1]
        dy = yc - centre_xy[a:b, 1:2]
        c, s = np.cos(yaw[a:b])[:, None], np.sin(yaw[a:b])[:, None]
        u = c * dx + s * dy   # along the heading
        v = -s * dx + c * dy  # to the left
        inside = (np.abs(u) <= length_m[a:b, None] / 2) & (np.abs(v) <= width_m[a:b, None] / 2)
        inside &= (rows >= 0) & (rows < grid.n_rows) & (cols >= 0) & (cols < grid.n_cols)
        si, sj = np.nonzero(inside)
        idx_out.append(si + a)
        cell_out.append(rows[si, sj] * grid.n_cols + cols[si, sj])
    return np.concatenate(idx_out), np.concatenate(cell_out)


@dataclass
class SampleCosts:
    """One sample's cost layers (:data:`dbff.layers.COST_LAYERS`), ``(H, W)`` float32 each, NaN
    where not driven over."""

    cost: np.ndarray
    speed_mps: np.ndarray
    dt_s: np.ndarray


def sample_costs(run: Run, series: CostSeries, cost: np.ndarray, grid: BevGrid, t: float, cfg: CostConfig) -> SampleCosts:
    """The cost layers of the sample at time ``t`` (s): the future path's footprint in the ego
    frame of the estimated pose at ``t``, each cell the mean cost / speed / time ahead of the
    footprint stamps covering it. ``cost``: ``series.cost(cfg, stats)``."""
    poses = run.poses
    ego: EgoFrame = poses.ego_frame(t)
    arc = poses.arc_length()
    s0 = float(np.interp(t, poses.t, arc))
    rects = cfg.rects()
    reach = float(np.abs(rects[:, 0]).max() + np.hypot(rects[:, 2], rects[:, 3]).max())
    s1 = min(float(arc[-1]), s0 + grid.length_m + reach)
    H, W = grid.shape
    out = SampleCosts(*(np.full((H, W), np.nan, np.float32) for _ in range(3)))
    if s1 <= s0:
        return out
    s_q = s0 + np.arange(0.0, s1 - s0, float(grid.res_m))
    tau = np.maximum(np.nan_to_num(time_at_arc(poses.t, arc, s_q), nan=poses.t[-1]), t)  # past the end: the last pose
    # Cost and speed at each stamp (linear between grid times; invalid if either neighbour is).
    c_tau = np.interp(tau, series.t, np.nan_to_num(cost, nan=-1.0))
    j = np.clip(np.searchsorted(series.t, tau), 1, len(series.t) - 1)
    ok = np.isfinite(cost[j]) & np.isfinite(cost[j - 1]) & (tau >= series.t[0]) & (tau <= series.t[-1])
    tau, c_tau = tau[ok], c_tau[ok]
    if tau.size == 0:
        return out
    v_tau = np.interp(tau, series.t, np.nan_to_num(series.speed))
    rot, xyz = poses.interpolate(tau)
    yaw = yaw_of(rot.as_quat()) - ego.yaw
    ce, se = math.cos(ego.yaw), math.sin(ego.yaw)
    dx, dy = xyz[:, 0] - ego.xyz[0], xyz[:, 1] - ego.xyz[1]
    px, py = ce * dx + se * dy, -se * dx + ce * dy
    c, s = np.cos(yaw), np.sin(yaw)
    R = rects.shape[0]
    cx = px[:, None] + c[:, None] * rects[None, :, 0] - s[:, None] * rects[None, :, 1]
    cy = py[:, None] + s[:, None] * rects[None, :, 0] + c[:, None] * rects[None, :, 1]
    stamp, cell = footprint_hits(grid, np.stack([cx.ravel(), cy.ravel()], 1), np.repeat(yaw, R),
                                 np.tile(rects[:, 2], tau.size), np.tile(rects[:, 3], tau.size))
    stamp //= R
    n = np.bincount(cell, minlength=H * W)
    hit = n > 0
    for name, values in (("cost", c_tau), ("speed_mps", v_tau), ("dt_s", tau - t)):
        acc = np.bincount(cell, weights=values[stamp], minlength=H * W)
        layer = getattr(out, name).reshape(-1)
        layer[hit] = (acc[hit] / n[hit]).astype(np.float32)
    return out


# ------------------------------------------------------------------------------------------ storage


def cost_attrs(store: DatasetStore) -> dict[str, Any] | None:
    """The ``costs/`` group's attributes (recipe, stats, ...), or None if the store has no labels."""
    try:
        group = store.group[COSTS_GROUP]
    except KeyError:
        return None
    return dict(group.attrs)


def require_costs(store: DatasetStore) -> dict[str, Any]:
    """:func:`cost_attrs`, or a clear error naming the store and the command that adds them."""
    attrs = cost_attrs(store)
    if attrs is None:
        raise InputError(f"{store.path}: has no cost labels (costs/ group); run `dbff costmap label {store.path}` first")
    if attrs.get("format_version") != COSTS_FORMAT_VERSION:
        raise InputError(f"{store.path}: costs/ format_version {attrs.get('format_version')!r}, expected {COSTS_FORMAT_VERSION}")
    return attrs


def labelled_slots(store: DatasetStore) -> np.ndarray:
    """Slots whose sample and cost labels are both complete."""
    require_costs(store)
    done = np.asarray(store.group[f"{COSTS_GROUP}/complete"][:], dtype=bool)
    return np.flatnonzero(done & store.complete_mask())


def read_costs(store: DatasetStore, slot: int, rows: slice = slice(None), cols: slice = slice(None)) -> SampleCosts:
    """The cost layers of one sample (cropped), ``(h, w)`` float32 each; NaN where not driven."""
    require_costs(store)
    if not store.group[f"{COSTS_GROUP}/complete"][slot]:
        raise InputError(f"{store.path}: sample {slot} has no complete cost labels; rerun `dbff costmap label`")
    return SampleCosts(**{la.name: np.asarray(store.group[f"{COSTS_GROUP}/{la.stored_as}"][slot, rows, cols])
                          for la in COST_LAYERS})


def stats_of(source: str | Path | CostStats | None, cfg: CostConfig) -> CostStats | None:
    """Statistics to label with: a :class:`CostStats`, another labelled store's (a path), or None
    (fit them on the store's own runs, or HDIF's with ``normalisation='hdif'``)."""
    if source is None or isinstance(source, CostStats):
        return source
    from dbff.dataset.store import DatasetStore

    other = DatasetStore.open(source)
    attrs = require_costs(other)
    if attrs["recipe"] != _recipe(cfg):
        raise InputError(f"{source}: its cost labels use another recipe ({attrs['recipe']}); label with the same costs config")
    st = CostStats.from_dict(attrs["stats"])
    return CostStats(st.imu, st.shock, f"copied from {source}", st.runs)


def _recipe(cfg: CostConfig) -> dict[str, Any]:
    import json

    from dbff.config import to_dict

    return json.loads(json.dumps(to_dict(cfg)))


@dataclass
class LabelSummary:
    """What :func:`label_store` did."""

    store: str
    written: int
    skipped_existing: int
    labelled_cells: int
    """Cells with a cost over the samples written now."""
    stats: dict[str, Any]


def label_store(
    store_path: str | Path,
    cfg: CostConfig | None = None,
    *,
    stats: str | Path | CostStats | None = None,
    runs: Sequence[str | Path] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> LabelSummary:
    """Add HDIF-style cost labels (``costs/`` group, module docstring) to a dataset store.

    ``stats``: None fits the normalisation on this store's runs (use for the training store), a
    path copies another labelled store's (use the training store's for held-out stores), or a
    :class:`CostStats`. ``runs``: the source run paths in the store's run order (default: the
    ``run_paths`` the store recorded at generation). Resumable; ``overwrite`` replaces labels made
    with another recipe or statistics.
    """
    from dbff.dataset.store import DatasetStore

    cfg = cfg or CostConfig()
    store = DatasetStore.open(store_path, mode="r+")
    paths, opened = _open_runs(store, runs)
    series = [run_costs(r, cfg) for r in opened]
    given = stats_of(stats, cfg)
    st = given if given is not None else fit_stats(series, cfg, store.run_names)
    if cfg.shock_weight > 0 and st.shock is None:
        raise InputError("costs: shock_weight > 0 but the statistics have no shock term")
    attrs = {"format_version": COSTS_FORMAT_VERSION, "recipe": _recipe(cfg), "stats": st.to_dict(),
             "grid": store.grid.to_dict(), "n_samples": store.n, "run_paths": [str(p) for p in paths],
             "dbff_version": __import__("dbff").__version__}
    group = _open_costs_group(store, attrs, overwrite)
    costs = [s.cost(cfg, st) for s in series]
    written, skipped, cells = _label_samples(store, group, opened, paths, series, costs, cfg, progress)
    log.info("%s: cost labels for %d samples (%d already done), %d labelled cells", store_path, written, skipped, cells)
    return LabelSummary(str(store_path), written, skipped, cells, st.to_dict())


def _open_runs(store: DatasetStore, runs: Sequence[str | Path] | None) -> tuple[list[Path], list[Run]]:
    """The store's source runs (given, or the paths it recorded), checked against its run names."""
    from dbff.dataset.store import RUN_PATHS_ATTR
    from dbff.sources import open_run

    paths = [Path(p) for p in runs] if runs is not None else [Path(p) for p in store.run_paths]
    if len(paths) != len(store.run_names):
        raise InputError(
            f"{store.path}: {len(store.run_names)} runs ({', '.join(store.run_names)}) but {len(paths)} run paths "
            f"{'given' if runs is not None else f'recorded in its {RUN_PATHS_ATTR!r} attribute'}; pass the run folders "
            "in the store's run order (--run)"
        )
    opened = []
    for name, p in zip(store.run_names, paths):
        run = open_run(p)
        if run.name != name:
            raise InputError(f"{p}: run {run.name!r}, but the store's run at that position is {name!r}")
        opened.append(run)
    return paths, opened


def _label_samples(store: DatasetStore, group, opened: list[Run], paths: list[Path], series: list[CostSeries],
                   costs: list[np.ndarray], cfg: CostConfig, progress: bool) -> tuple[int, int, int]:
    """Stamp every complete sample not labelled yet; returns (written, skipped, labelled cells)."""
    from rich.progress import track

    meta = store.read_meta()
    todo = [int(i) for i in store.complete_indices()]
    done = np.asarray(group["complete"][:], dtype=bool)
    arrays = {la.name: group[la.stored_as] for la in COST_LAYERS}
    written = skipped = cells = 0
    for slot in track(todo, description="cost labels", disable=not progress):
        if done[slot]:
            skipped += 1
            continue
        r = int(meta["run_index"][slot])
        run, t = opened[r], float(meta["time"][slot])
        ego = run.poses.ego_frame(t)
        if np.abs(ego.xyz - meta["pose"][slot][:3]).max() > 1e-3:
            raise InputError(f"{paths[r]}: pose at t={t:.3f} s differs from the store's sample {slot}; "
                             "is this the run the store was generated from?")
        layers = sample_costs(run, series[r], costs[r], store.grid, t, cfg)
        for k in arrays:
            arrays[k][slot] = getattr(layers, k)
        group["complete"][slot] = True  # last: a killed labeller leaves this sample to redo
        written += 1
        cells += int(np.isfinite(layers.cost).sum())
    return written, skipped, cells


def _open_costs_group(store: DatasetStore, attrs: dict[str, Any], overwrite: bool):
    """The ``costs/`` group for ``attrs``: resumed when it matches, (re)created otherwise."""
    root = store.group
    if COSTS_GROUP in root:
        old = dict(root[COSTS_GROUP].attrs)
        same = all(old.get(k) == attrs[k] for k in ("format_version", "recipe", "stats", "grid", "n_samples"))
        if same and old.get("initialized"):
            return root[COSTS_GROUP]
        if old.get("initialized") and not overwrite:
            diff = [k for k in ("recipe", "stats", "grid", "n_samples") if old.get(k) != attrs[k]]
            raise InputError(f"{store.path}: already has cost labels with a different {', '.join(diff)}; "
                             "pass overwrite=True (--overwrite) to replace them")
        store.remove_group(COSTS_GROUP)
    # Mostly NaN (only the cells driven over are labelled): empty chunks are not written; each
    # sample's own ``complete`` flag says what was labelled.
    return store.create_sample_group(COSTS_GROUP, COST_LAYERS, attrs, fill_value=np.nan, write_empty_chunks=False)



# ------------------------------------------------------------------------------------------ summary


def speed_bin_names() -> list[str]:
    """``["0-4", "4-8", ">8"]`` (m/s)."""
    return [f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">{lo:g}" for lo, hi in SPEED_BINS_MPS]


def speed_bin(speed: np.ndarray) -> np.ndarray:
    """Index of the Table II speed stratum of each speed (m/s); -1 for NaN."""
    s = np.asarray(speed, dtype=np.float64)
    out = np.full(s.shape, -1, np.int64)
    for b, (lo, hi) in enumerate(SPEED_BINS_MPS):
        out[(s >= lo) & (s < hi)] = b
    return out


def cost_by_class(store_path: str | Path, max_samples: int | None = None) -> dict[str, Any]:
    """Mean cost of the labelled cells by true terrain class and driven-speed stratum (simulated
    stores only): ``{"classes": {name: {"all": {"mean", "cells"}, "0-4": {...}, ...}}}``.

    Each ground cell counts once per sample it is labelled in (the same ground appears in several
    samples' maps). The store's truth is sampled at the true pose and the labels at the estimated
    one, so odometry drift (centimetres over a short run) blurs class borders slightly."""
    from dbff.dataset.store import DatasetStore

    store = DatasetStore.open(store_path)
    if not store.with_truth:
        raise InputError(f"{store_path}: has no truth layers (a simulated run's store is needed for costs by class)")
    slots = labelled_slots(store)
    if max_samples is not None and len(slots) > max_samples:
        slots = slots[np.unique(np.round(np.linspace(0, len(slots) - 1, max_samples)).astype(int))]
    names = _class_names(store)
    nb = len(SPEED_BINS_MPS)
    sums = np.zeros((256, nb + 1))
    counts = np.zeros((256, nb + 1), np.int64)
    for slot in slots:
        c = read_costs(store, int(slot))
        cls = np.asarray(store.array("truth/cls")[int(slot)]).astype(np.int64)
        m = np.isfinite(c.cost)
        k, cost, b = cls[m], c.cost[m].astype(np.float64), speed_bin(c.speed_mps[m])
        for col, sel in [(nb, np.ones(k.shape, bool))] + [(i, b == i) for i in range(nb)]:
            sums[:, col] += np.bincount(k[sel], weights=cost[sel], minlength=256)
            counts[:, col] += np.bincount(k[sel], minlength=256)
    out: dict[str, Any] = {}
    bins = speed_bin_names()
    for k in np.flatnonzero(counts[:, nb]):
        entry = {"all": {"mean": float(sums[k, nb] / counts[k, nb]), "cells": int(counts[k, nb])}}
        for i, name in enumerate(bins):
            entry[name] = {"mean": float(sums[k, i] / counts[k, i]) if counts[k, i] else None, "cells": int(counts[k, i])}
        out[names.get(int(k), f"class {k}")] = entry
    return {"store": str(store_path), "samples": int(len(slots)), "classes": out}


def _class_names(store: DatasetStore) -> dict[int, str]:
    """Class id -> name for a simulated store (ids of :mod:`dbff.sources.sim.world`; 255 outside)."""
    from dbff.sources.sim.reader import OUTSIDE_CLS
    from dbff.sources.sim.world import CLASS_NAMES

    names = {i: n for i, n in enumerate(CLASS_NAMES)}
    names[OUTSIDE_CLS] = "outside"
    return names
