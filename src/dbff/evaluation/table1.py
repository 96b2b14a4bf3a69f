"""The paper's Table I: ``evaluate`` scores checkpoints and the baselines (:mod:`dbff.evaluation.scoring`)
and writes ``table1.md``, ``table1.json``, the MAE-by-range plot and the config; the markdown and
console tables, paired intervals against a reference row, the headline for the report."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dbff.config import atomic_write_text, json_safe, to_dict, write_config
from dbff.dataset.store import DatasetStore
from dbff.dataset.tensors import HEIGHT_RANGE_M
from dbff.evaluation.fills import FILLS
from dbff.evaluation.metrics import (
    FILL,
    MODALITIES,
    SSIM_BORDER,
    SSIM_KERNEL,
    SSIM_SIGMA,
)
from dbff.evaluation.scoring import (
    BASELINE_ROWS,
    FILL_ROWS,
    EvalResult,
    Method,
    TableRows,
    baselines,
    checkpoint_methods,
    score_methods,
)
from dbff.sections import EvalConfig
from dbff.viz.markdown import md_table

if TYPE_CHECKING:
    from dbff.evaluation.stats import Interval
    from dbff.models.inception import FidExtractor

log = logging.getLogger(__name__)


def evaluate(ckpts: Sequence[str | Path], stores: Sequence[str | Path], out_dir: str | Path,
             cfg: EvalConfig | None = None, progress: bool = True, methods: Sequence[Method] | None = None,
             print_table: bool = True, extractor: FidExtractor | None = None) -> EvalResult:
    """Table I for ``ckpts`` (plus the baselines and any extra ``methods``) on ``stores``; writes
    ``out_dir/table1.md``, ``table1.json`` and ``config.yaml`` and prints the tables.
    ``extractor``: see :func:`score_methods`."""
    from dbff.hardware import resolve_precision

    cfg = cfg or EvalConfig()
    out = Path(out_dir)
    grids = [DatasetStore.open(s).grid.to_dict() for s in stores]
    precision = resolve_precision(cfg.precision, cfg.device)
    log.info("precision: %s", precision.describe())
    rows = [*baselines(cfg.fills), *checkpoint_methods(ckpts, cfg.device, grids, precision.value), *(methods or [])]
    result = score_methods(rows, stores, cfg, progress=progress, extractor=extractor)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table1.md", render_markdown(result))
    data = json_safe(to_json(result))
    atomic_write_text(out / "table1.json", json.dumps(data, indent=1, allow_nan=False))
    plot_mae_by_range(data, out / "mae_by_range.png")
    write_config({"evaluate": {**to_dict(cfg), "precision": precision.value}, "precision": precision.describe(),
                  "checkpoints": [str(c) for c in ckpts], "stores": [str(s) for s in stores],
                  "fid_extractor": result.fid_extractor}, out / "config.yaml", extra={"command": "dbff evaluate"})
    if print_table:
        print_tables(result)
    log.info("wrote %s and %s (%.0f s)", out / "table1.md", out / "table1.json", result.seconds)
    return result


def tables_from_json(data: dict[str, Any]) -> dict[str, TableRows]:
    """The :class:`TableRows` of a ``table1.json``."""
    return {k: TableRows(t["target"], t["samples"], dict(t.get("fid_tiles", {})), t.get("fid_feature_dim", 0), t["rows"])
            for k, t in data["tables"].items()}


HEADLINE = (("RGB MAE", "RGB MAE, overall"), ("RGB MAE, far bin", "RGB MAE, far bin"),
            ("height MAE (m)", "height MAE, overall"), ("height MAE, far bin (m)", "height MAE, far bin"))


def fill_rows(table: TableRows) -> list[str]:
    """The classical-fill rows of ``table``, in table order."""
    return [n for n in table.rows if n in FILL_ROWS]


def best_fill(table: TableRows, record: str, group: str) -> str | None:
    """The classical fill with the lowest pooled MAE in one column (``record`` ``rgb_mae`` /
    ``height_mae``, ``group`` as in :data:`PAIRED`; for SSIM the highest), or None."""
    def pooled(name: str) -> float:
        per = table.rows[name]["per_sample"][record]
        key = group_key(per, group)
        a = np.asarray(per[key], float) if key is not None else np.zeros((0, 2))
        return float(a[:, 0].sum() / a[:, 1].sum()) if a.size and a[:, 1].sum() > 0 else math.nan

    scores = {n: pooled(n) for n in fill_rows(table)}
    scores = {n: v for n, v in scores.items() if math.isfinite(v)}
    if not scores:
        return None
    return (max if record == "ssim" else min)(scores, key=scores.get)


def headline(data: dict[str, Any], target: str = "label") -> str:
    """The verdict of a ``table1.json`` in a few lines of Markdown: which model is best on each MAE
    and whether each beats the best classical fill of that column, with the paired 95 % interval
    of the difference."""
    tables = tables_from_json(data)
    table = tables.get(target) or next(iter(tables.values()))
    models = [n for n in table.rows if n not in BASELINE_ROWS]
    if not models or not fill_rows(table):
        return "No trained model was scored."
    lines = [f"Scored {_TARGET_TITLE[table.target]}, {table.samples} held-out samples, one training seed per "
             "checkpoint; intervals: paired 95 % bootstrap over the samples (maps of one drive overlap, so "
             "these are narrower than intervals over independent drives)."]
    for record, title in (("rgb_mae", "RGB MAE"), ("height_mae_m", "height MAE")):
        best = min(models, key=lambda n: table.rows[n][record])
        fill = min(fill_rows(table), key=lambda n: table.rows[n][record])
        lines.append(f"- Lowest {title} of the models: **{best}** ({table.rows[best][record]:.4f}; best classical "
                     f"fill {_short(fill)} {table.rows[fill][record]:.4f}).")
    if table.samples < 2:
        return "\n".join(lines)
    header = ["model - best classical fill", *[t for _, t in HEADLINE]]
    refs = {title: best_fill(table, record, group) for title, record, group, _ in PAIRED}
    intervals = {ref: paired_intervals(table, ref) for ref in set(refs.values()) if ref is not None}
    rows = []
    for name in models:
        cells = [name]
        for key, _ in HEADLINE:
            iv = intervals[refs[key]][name].get(key) if refs.get(key) else None
            if iv is None:
                cells.append("n/a")
                continue
            verdict = "beats the fill" if iv.high < 0 else ("worse than the fill" if iv.low > 0 else "no clear difference")
            cells.append(f"{iv.value:+.4f} [{iv.low:+.4f}, {iv.high:+.4f}] vs {_short(refs[key])}: {verdict}")
        rows.append(cells)
    got = [(name, key) for name in models for key, _ in HEADLINE if refs.get(key)
           and (iv := intervals[refs[key]][name].get(key)) is not None]
    wins = sum(1 for name, key in got if intervals[refs[key]][name][key].high < 0)
    lines.append(f"- Against the best classical fill of each column: {wins} of {len(got)} model x MAE comparisons are "
                 "won with the interval excluding 0.")
    return "\n".join([*lines, "", md_table(header, rows)])


def _short(row: str) -> str:
    """``Baseline (pull-push fill)`` -> ``pull-push fill``."""
    return row.removeprefix("Baseline (").removesuffix(")")


def plot_mae_by_range(data: dict[str, Any], path: Path, target: str = "label") -> Path | None:
    """``path`` (PNG): MAE by forward distance bin, RGB and height, one line per method (the
    baselines dashed), from a ``table1.json``; None when there are no distance bins."""
    from dbff.viz.figures import save_mae_by_range

    tables = tables_from_json(data)
    table = tables.get(target) or next(iter(tables.values()))
    first = next(iter(table.rows.values()))
    bins = [k for k in first["mae_splits"]["rgb"] if k.endswith("m") and "-" in k]
    if not bins:
        return None
    series = {name: {mod: [r["mae_splits"][mod].get(b) for b in bins] for mod in MODALITIES} for name, r in table.rows.items()}
    return save_mae_by_range(series, bins, set(BASELINE_ROWS), path,
                             f"MAE by range, {_TARGET_TITLE[table.target]} ({table.samples} samples)")


def conventions(result: EvalResult) -> dict[str, str]:
    """How every number was computed, for the table header and the JSON."""
    lo, hi = HEIGHT_RANGE_M
    return {
        "scored_cells": "cells the target observed: the label's stereo mask for RGB and its LiDAR mask for height; "
                        "against the true terrain, cells with a finite true height",
        "mae": "RGB in [0, 1] units, mean over the 3 channels; height in metres; cell-weighted over the dataset",
        "mae_splits": "input_observed / input_unobserved: whether the input observed the cell (same modality); "
                      "distance bins: forward distance of the column centre from the ego vehicle",
        "ssim": f"SSIM map (gaussian sigma {SSIM_SIGMA}, {SSIM_KERNEL}x{SSIM_KERNEL}, data range 1); "
                f"target-unobserved cells set to {FILL} in both images before filtering (so they enter every local "
                f"window identically); averaged over channels, then over scored cells at least {SSIM_BORDER} cells "
                "from the map edge (scikit-image's crop), cell-weighted over the dataset",
        "height_units": f"height for SSIM and FID: metres relative to the ego z mapped to [0, 1] over [{lo:g}, {hi:g}] m "
                        "(clipped)",
        "fid": f"square tiles evenly covering the map, kept with at least the configured fraction of target-observed "
               f"cells; target-unobserved cells set to {FILL} in real and predicted tiles alike; height replicated to 3 "
               "channels",
        "input_baseline": "the input map itself, holes as 0 in normalised units (mid-grey RGB, height 0 m)",
        "fill_baseline": "classical fills of the input's holes, per layer (observed cells kept): "
                         + "; ".join(f"{f.row}: {f.describe}" for f in FILLS.values() if f.row in result.methods),
        "window": result.window,
        "withheld": result.withheld or "nothing: the whole input",
    }


def to_json(result: EvalResult) -> dict[str, Any]:
    """Plain data for ``table1.json``."""
    return {
        "fid_extractor": result.fid_extractor,
        "stores": result.stores,
        "samples_per_store": result.samples_per_store,
        "methods": result.methods,
        "conventions": conventions(result),
        "seconds": round(result.seconds, 1),
        "tables": {k: {"target": t.target, "samples": t.samples, "fid_tiles": t.tiles, "fid_feature_dim": t.feature_dim, "rows": t.rows}
                   for k, t in result.tables.items()},
    }


def _num(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def _params(n: int | None) -> str:
    return "-" if n is None else f"{n / 1e6:.2f} M"


MAIN_COLUMNS = ("method", "params", "RGB MAE", "RGB FID", "RGB KID", "RGB SSIM", "height MAE (m)", "height FID",
                "height KID", "height SSIM")


RANK_DEFICIENT = "\u2020"
"""Marks a FID from fewer tiles than feature dimensions (see :func:`fid_note`)."""


def _fid(table: TableRows, mod: str, v: float) -> str:
    deficient = table.tiles.get(mod, 0) < table.feature_dim and not math.isnan(v)
    return _num(v) + (RANK_DEFICIENT if deficient else "")


def fid_note(table: TableRows) -> str | None:
    """The footnote of a table whose FIDs are marked, or None."""
    few = {m: n for m, n in table.tiles.items() if n < table.feature_dim}
    if not few:
        return None
    return (f"{RANK_DEFICIENT} FID from {', '.join(f'{n} {m}' for m, n in few.items())} tiles, fewer than its "
            f"{table.feature_dim} feature dimensions: the covariances are rank-deficient and the FID is mostly "
            "bias (it falls as tiles are added); compare KID (unbiased at any tile count) or score more tiles "
            "(evaluate.fid_max_tiles_per_map, more samples).")


def main_rows(table: TableRows) -> list[list[str]]:
    """Table I cells, one list per method (FIDs from too few tiles marked)."""
    return [[name, _params(r["parameters"]), _num(r["rgb_mae"]), _fid(table, "rgb", r["rgb_fid"]),
             _kid(r.get("rgb_kid")), _num(r["rgb_ssim"]), _num(r["height_mae_m"]), _fid(table, "height", r["height_fid"]),
             _kid(r.get("height_kid")), _num(r["height_ssim"])] for name, r in table.rows.items()]


def _kid(v: float | None) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.4f}"


def split_columns(table: TableRows) -> list[str]:
    first = next(iter(table.rows.values()))
    keys = list(first["mae_splits"]["rgb"])
    label = {"input_observed": "input-observed", "input_unobserved": "input-unobserved"}
    return ["method", *[f"RGB {label.get(k, k)}" for k in keys], *[f"height {label.get(k, k)} (m)" for k in keys]]


def split_rows(table: TableRows) -> list[list[str]]:
    """MAE split cells, one list per method."""
    out = []
    for name, r in table.rows.items():
        s = r["mae_splits"]
        out.append([name, *[_num(v) for v in s["rgb"].values()], *[_num(v) for v in s["height"].values()]])
    return out


PAIRED = (("RGB MAE", "rgb_mae", "all", -1), ("height MAE (m)", "height_mae", "all", -1),
          ("RGB MAE, far bin", "rgb_mae", "far", -1), ("height MAE, far bin (m)", "height_mae", "far", -1),
          ("RGB SSIM", "ssim", "rgb", 1), ("height SSIM", "ssim", "height", 1))
"""Columns of the paired comparison: title, per-sample record, group (``far``: the last distance
bin), and which sign of ``method - reference`` is better (-1: lower is better)."""


def paired_intervals(table: TableRows, reference: str, level: float = 0.95, n_boot: int = 2000,
                     seed: int = 0) -> dict[str, dict[str, Interval]]:
    """``method - reference`` for every other row and :data:`PAIRED` column, with a paired
    bootstrap interval over the table's samples (:func:`dbff.evaluation.stats.paired_difference`)."""
    from dbff.evaluation.stats import paired_difference

    ref = table.rows[reference]["per_sample"]
    out: dict[str, dict[str, Interval]] = {}
    for name, row in table.rows.items():
        if name == reference:
            continue
        out[name] = {}
        for title, record, group, _ in PAIRED:
            key = group_key(row["per_sample"][record], group)
            if key is None:
                continue
            a, b = np.asarray(row["per_sample"][record][key], float), np.asarray(ref[record][key], float)
            if not a.size or not (a[:, 1] > 0).any():
                continue
            out[name][title] = paired_difference(a[:, 0], b[:, 0], a[:, 1], n_boot=n_boot, level=level, seed=seed)
    return out


def group_key(groups: dict[str, Any], group: str) -> str | None:
    """``far``: the last distance bin's name (bins are named ``lo-hi m``); otherwise ``group``."""
    if group != "far":
        return group if group in groups else None
    bins = [k for k in groups if k.endswith("m") and "-" in k]
    return bins[-1] if bins else None


def paired_rows(table: TableRows, reference: str) -> tuple[list[str], list[list[str]]]:
    """The header and cells of the paired comparison against ``reference`` (Markdown)."""
    intervals = paired_intervals(table, reference)
    header = [f"method - {reference}", *[t for t, *_ in PAIRED]]
    rows = []
    for name, cols in intervals.items():
        cells = [name]
        for title, _, _, better in PAIRED:
            iv = cols.get(title)
            if iv is None:
                cells.append("n/a")
                continue
            mark = " **(better)**" if iv.excludes_zero and iv.value * better > 0 else (" (worse)" if iv.excludes_zero else "")
            cells.append(f"{iv.value:+.4f} [{iv.low:+.4f}, {iv.high:+.4f}]{mark}")
        rows.append(cells)
    return header, rows


_TARGET_TITLE = {"label": "against the future-fusion label", "truth": "against the true terrain (simulated runs)"}


def render_markdown(result: EvalResult) -> str:
    """``table1.md``: header with every convention, then Table I and the MAE splits per target."""
    conv = conventions(result)
    n = sum(result.samples_per_store.values())
    parts = [
        "# Table I: map completion",
        "",
        f"Stores: {', '.join(f'`{s}` ({k} samples)' for s, k in result.samples_per_store.items())}; {n} samples, "
        f"{result.window}. Lower MAE / FID and higher SSIM are better."
        + (f" **The input's measurement was withheld: {result.withheld}** (every method saw the same cells)."
           if result.withheld else ""),
        "",
        f"- FID feature extractor: {result.fid_extractor}.",
        f"- FID tiles: {conv['fid']}.",
        f"- SSIM: {conv['ssim']}.",
        f"- Height range: {conv['height_units']}.",
        f"- Scored cells: {conv['scored_cells']}.",
        f"- MAE: {conv['mae']}. Splits: {conv['mae_splits']}.",
        f"- Input baseline: {conv['input_baseline']}. Fill baselines: {conv['fill_baseline']}.",
        "- Methods: " + "; ".join(f"{k}: {v}" for k, v in result.methods.items()) + ".",
    ]
    for key, table in result.tables.items():
        tiles = ", ".join(f"{v} {k}" for k, v in table.tiles.items()) or "none"
        note = fid_note(table)
        parts += ["", f"## Scored {_TARGET_TITLE[key]} ({table.samples} samples; FID / KID tiles: {tiles})", "",
                  md_table(MAIN_COLUMNS, main_rows(table)), *(["", note] if note else []), "",
                  "MAE splits (RGB in [0, 1] units, height in m):", "",
                  md_table(split_columns(table), split_rows(table))]
        ref = best_fill(table, "rgb_mae", "all")
        if ref is not None and len(table.rows) > 1 and table.samples >= 2:
            header, rows = paired_rows(table, ref)
            parts += ["", f"Each method against the {_short(ref)} (the classical fill with the lowest RGB MAE here), "
                          f"paired over the {table.samples} samples: the difference of the pooled means and its 95 % "
                          "bootstrap interval (2000 draws; one training seed per checkpoint; maps of one drive "
                          "overlap, so the interval is narrower than one over independent drives). **(better)** / "
                          "(worse): the interval excludes 0.", "",
                      md_table(header, rows)]
    return "\n".join(parts) + "\n"


def print_tables(result: EvalResult, console=None) -> None:
    """The tables on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console(stderr=True)
    console.print(f"FID feature extractor: {result.fid_extractor}")
    for key, table in result.tables.items():
        for title, header, rows in (
            (f"Table I, {_TARGET_TITLE[key]}", MAIN_COLUMNS, main_rows(table)),
            (f"MAE splits, {_TARGET_TITLE[key]}", split_columns(table), split_rows(table)),
        ):
            t = Table(title=title)
            for i, h in enumerate(header):
                t.add_column(h, justify="left" if i == 0 else "right")
            for r in rows:
                t.add_row(*r)
            console.print(t)
        note = fid_note(table)
        if note:
            console.print(note)
