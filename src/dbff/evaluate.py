"""Table I: MAE, FID and SSIM of RGB and height, for two baselines and every trained model.

Rows: the input map itself (:func:`input_baseline`: holes are 0 in normalised units, i.e. mid-grey
RGB and height 0 m = ego ground level), a non-learned fill (:func:`nn_fill`: every hole takes the
value of the nearest cell the input observed, per layer) and each checkpoint. Metrics and their
mask handling are those of :mod:`dbff.metrics`; the target is the future-fusion label and, for
stores with truth (simulated runs), also the true terrain (scored where the true height is
finite: truth is NaN outside the simulated corridor).

The core, :func:`score_methods`, takes any predictors ``x (B, 6, H, W) -> y (B, 4, H, W)`` in model
units (:mod:`dbff.tensors`); :func:`evaluate` loads checkpoints, scores them and writes
``table1.md``, ``table1.json`` and ``config.yaml``. Maps go through one at a time (batch 1,
no gradients), full maps by default; ``strip_rows`` scores lateral strips (all columns) and
``max_samples`` an evenly spread subset of each store, for speed.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from dbff.config import atomic_write_text, to_dict, write_config
from dbff.data import BevPair, BevPairDataset, collate_pairs, spread_evenly
from dbff.errors import InputError
from dbff.markdown import md_table
from dbff.metrics import (
    FILL,
    MODALITIES,
    SSIM_BORDER,
    SSIM_KERNEL,
    SSIM_SIGMA,
    FidSet,
    MeanAccumulator,
    Scored,
    TileSpec,
    cut_tiles,
    image01,
    update_mae,
    update_ssim,
)
from dbff.models import DISPLAY_NAMES
from dbff.settings import EvalConfig  # noqa: F401  (the evaluate config section)
from dbff.store import DatasetStore
from dbff.tensors import HEIGHT_RANGE_M, HEIGHT_SCALE_M, model_input, model_target

if TYPE_CHECKING:
    from dbff.inception import FidExtractor
    from dbff.stats import Interval

log = logging.getLogger(__name__)

Predictor = Callable[[torch.Tensor], torch.Tensor]
"""``x (B, 6, H, W) -> y (B, 4, H, W)``, model units (:mod:`dbff.tensors`)."""

INPUT_ROW = "Baseline (input)"
FILL_ROW = "Baseline (NN fill)"


@dataclass
class Method:
    """One row of the table: a predictor and what it is."""

    name: str
    predict: Predictor
    parameters: int | None = None
    """Parameter count (None for the non-learned baselines)."""
    source: str = ""
    """Checkpoint path, or what the baseline does."""


def input_baseline(x: torch.Tensor) -> torch.Tensor:
    """The input map as the prediction: ``x[:, :4]`` (holes stay 0 in normalised units)."""
    return x[:, :4].clone()


def nearest_fill(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``values`` (C, H, W) with each cell where ``observed`` (H, W) is False set to the value of the
    nearest observed cell (Euclidean distance in cells; scipy's ``distance_transform_edt`` picks
    among equally near ones). Unchanged when no cell, or every cell, was observed."""
    from scipy.ndimage import distance_transform_edt

    obs = observed.detach().cpu().numpy().astype(bool)
    if obs.all() or not obs.any():
        return values.clone()
    rows, cols = distance_transform_edt(~obs, return_distances=False, return_indices=True)
    r = torch.from_numpy(rows).to(values.device)
    c = torch.from_numpy(cols).to(values.device)
    return values[:, r, c]


def nn_fill(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour fill of the input's holes, per layer: RGB from the cells the stereo mask
    (channel 4) observed, height from the cells the LiDAR mask (channel 5) observed."""
    out = []
    for b in range(x.shape[0]):
        rgb = nearest_fill(x[b, :3], x[b, 4] > 0.5)
        h = nearest_fill(x[b, 3:4], x[b, 5] > 0.5)
        out.append(torch.cat([rgb, h], dim=0))
    return torch.stack(out)


def baselines() -> list[Method]:
    """The two non-learned rows."""
    return [
        Method(INPUT_ROW, input_baseline, None, "the input map; holes 0 in normalised units (mid-grey, 0 m)"),
        Method(FILL_ROW, nn_fill, None, "nearest input-observed cell per layer (scipy distance_transform_edt)"),
    ]


@dataclass
class TableRows:
    """Scores of every method against one target (``label`` or ``truth``)."""

    target: str
    samples: int = 0
    tiles: dict[str, int] = field(default_factory=dict)
    """FID tiles kept per modality."""
    feature_dim: int = 0
    """Dimensions of the FID features (a FID from fewer tiles than this is marked)."""
    rows: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Method name -> ``rgb_mae``, ``rgb_fid``, ``rgb_ssim``, ``height_mae_m``, ``height_fid``,
    ``height_ssim``, ``parameters``, ``mae_splits`` {modality: {split: value}}, ``cells``."""


@dataclass
class EvalResult:
    """What :func:`score_methods` measured."""

    tables: dict[str, TableRows]
    """``label`` and, when any store had truth, ``truth``."""
    fid_extractor: str
    stores: list[str]
    samples_per_store: dict[str, int]
    methods: dict[str, str]
    """Method name -> its source (checkpoint or baseline description)."""
    window: str
    """``full maps`` or the strip size."""
    seconds: float = 0.0


class _Target:
    """Running sums of one target (label or truth) for every method."""

    def __init__(self, name: str, methods: Sequence[Method], extractor: torch.nn.Module | None, cfg: EvalConfig,
                 device: torch.device) -> None:
        self.name = name
        self.cfg = cfg
        self.mae: dict[str, dict[str, MeanAccumulator]] = {m.name: {} for m in methods}
        self.ssim: dict[str, MeanAccumulator] = {m.name: MeanAccumulator() for m in methods}
        self.fid = ({mod: FidSet(extractor, [m.name for m in methods]).to(device) for mod in MODALITIES}
                    if extractor is not None else None)
        self.spec = TileSpec(cfg.fid_tile, cfg.fid_min_observed)
        self.tiles: dict[str, list] = {}
        self.samples = 0

    def begin(self, target: torch.Tensor, scored: Scored) -> None:
        """A new map: pick its FID tiles and feed the real ones."""
        self.target, self.scored = target, scored
        self.samples += 1
        if self.fid is None:
            return
        for mod in MODALITIES:
            tiles = self.spec.select(scored.target(mod))
            self.tiles[mod] = spread_evenly(tiles, self.cfg.fid_max_tiles_per_map)
            self.fid[mod].update_real(cut_tiles(image01(target, mod), scored.target(mod), self.tiles[mod]))

    def add(self, name: str, pred: torch.Tensor) -> None:
        update_mae(self.mae[name], pred, self.target, self.scored, self.cfg.bins)
        update_ssim(self.ssim[name], pred, self.target, self.scored)
        if self.fid is not None:
            for mod in MODALITIES:
                self.fid[mod].update_fake(name, cut_tiles(image01(pred, mod), self.scored.target(mod), self.tiles[mod]))

    def result(self, methods: Sequence[Method]) -> TableRows:
        fids = {mod: self.fid[mod].compute() for mod in MODALITIES} if self.fid is not None else None
        kids = {mod: self.fid[mod].compute_kid() for mod in MODALITIES} if self.fid is not None else None
        table = TableRows(self.name, self.samples, {mod: self.fid[mod].n_real for mod in MODALITIES} if self.fid else {},
                          max(f.feature_dim for f in self.fid.values()) if self.fid else 0)
        for m in methods:
            mae = {mod: self.mae[m.name][mod].means() if mod in self.mae[m.name] else {} for mod in MODALITIES}
            ssim = self.ssim[m.name].means()
            table.rows[m.name] = {
                "parameters": m.parameters,
                "rgb_mae": mae["rgb"].get("all", math.nan),
                "rgb_fid": fids["rgb"][m.name] if fids else math.nan,
                "rgb_kid": kids["rgb"][m.name] if kids else math.nan,
                "rgb_ssim": ssim.get("rgb", math.nan),
                "height_mae_m": mae["height"].get("all", math.nan),
                "height_fid": fids["height"][m.name] if fids else math.nan,
                "height_kid": kids["height"][m.name] if kids else math.nan,
                "height_ssim": ssim.get("height", math.nan),
                "mae_splits": {mod: {k: v for k, v in mae[mod].items() if k != "all"} for mod in MODALITIES},
                "cells": {mod: self.mae[m.name][mod].counts.get("all", 0) if mod in self.mae[m.name] else 0
                          for mod in MODALITIES},
                # (sum, cells) of every sample, in order: paired intervals over samples.
                "per_sample": {**{f"{mod}_mae": {k: [list(v) for v in per] for k, per in self.mae[m.name][mod].per_add.items()}
                                  for mod in MODALITIES if mod in self.mae[m.name]},
                               "ssim": {k: [list(v) for v in per] for k, per in self.ssim[m.name].per_add.items()}},
            }
        return table


def sample_indices(n: int, max_samples: int | None) -> list[int]:
    """Dataset positions used: all, or ``max_samples`` evenly spread over ``n`` (first and last included)."""
    return spread_evenly(range(n), max_samples)


def truth_target(pair: BevPair) -> tuple[torch.Tensor, torch.Tensor]:
    """True terrain in model units ``(B, 4, H, W)`` and where it is known ``(B, H, W)`` (finite height)."""
    t = pair.truth
    rgb, h = t.rgb.float(), t.height_m.float()
    if rgb.dim() == 3:
        rgb, h = rgb.unsqueeze(0), h.unsqueeze(0)
    known = torch.isfinite(h)
    y = torch.cat([rgb * 2.0 - 1.0, (torch.nan_to_num(h, nan=0.0) / HEIGHT_SCALE_M).unsqueeze(1)], dim=1)
    return y * known.unsqueeze(1), known


def score_methods(methods: Sequence[Method], stores: Sequence[str | Path], cfg: EvalConfig | None = None,
                  progress: bool = True, extractor: FidExtractor | None = None) -> EvalResult:
    """Score every method on every store's samples (pooled); see the module doc.

    ``extractor`` replaces the FID network that ``cfg.fid_weights`` would select (any module with
    ``num_features`` mapping (N, 3, s, s) tiles in [0, 1] to features, and its name)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cfg = cfg or EvalConfig()
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"evaluate: two methods share a row name: {names}")
    if not stores:
        raise InputError("evaluate: no store given (--data)")
    device = torch.device(cfg.device)
    net, extractor_name = None, "none (FID not computed)"
    if cfg.fid:
        if extractor is None:
            from dbff.inception import fid_extractor

            extractor = fid_extractor(cfg.fid_weights, seed=cfg.seed, resize_to=cfg.fid_resize)
        net, extractor_name = extractor.net.to(device), extractor.name
    datasets = [_eval_dataset(s, cfg) for s in stores]
    targets = {"label": _Target("label", methods, net, cfg, device)}
    if any(ds.with_truth for ds in datasets):
        targets["truth"] = _Target("truth", methods, net, cfg, device)
    t0 = time.perf_counter()
    columns = (TextColumn("[bold]evaluate"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress) as bar, torch.inference_mode():
        task = bar.add_task("evaluate", total=sum(len(ds.indices) for ds in datasets))
        for ds in datasets:
            for i in ds.indices:
                _score_pair(collate_pairs([ds.dataset[i]]), ds.distance_m, methods, targets, device)
                bar.advance(task)
    window = f"lateral strips of {cfg.strip_rows} rows (all columns)" if cfg.strip_rows else "full maps"
    return EvalResult(
        tables={k: t.result(methods) for k, t in targets.items()},
        fid_extractor=extractor_name,
        stores=[ds.path for ds in datasets],
        samples_per_store={ds.path: len(ds.indices) for ds in datasets},
        methods={m.name: m.source for m in methods},
        window=window,
        seconds=time.perf_counter() - t0,
    )


@dataclass
class _EvalDataset:
    """One store as scored: its samples, which of them, and the forward distance of every column."""

    path: str
    dataset: BevPairDataset
    indices: list[int]
    distance_m: torch.Tensor
    with_truth: bool


def _eval_dataset(store_path: str | Path, cfg: EvalConfig) -> _EvalDataset:
    """Open ``store_path`` for scoring (strips if ``cfg.strip_rows``; truth where asked and stored),
    checked before any sample is scored."""
    store = DatasetStore.open(store_path)
    with_truth = cfg.truth and store.with_truth
    crop = ("strip", cfg.strip_rows) if cfg.strip_rows else None
    if crop is not None and cfg.strip_rows > store.grid.n_rows:
        raise InputError(f"evaluate.strip_rows={cfg.strip_rows}: more than the {store.grid.n_rows} rows of {store_path}")
    ds = BevPairDataset(store_path, crop=crop, with_truth=with_truth, seed=cfg.seed)
    if len(ds) == 0:
        raise InputError(f"{store_path}: no complete samples to evaluate")
    return _EvalDataset(str(store_path), ds, sample_indices(len(ds), cfg.max_samples),
                        torch.from_numpy(store.grid.col_distance_m()), with_truth)


def _score_pair(pair: Any, distance_m: torch.Tensor, methods: Sequence[Method], targets: dict[str, _Target],
                device: torch.device) -> None:
    """Every method's prediction of one (batched) pair against the label, and the truth where there is one."""
    x = model_input(pair.input).to(device)
    y, mask = model_target(pair.label)
    col0 = int(pair.meta.col0[0])
    dist = distance_m[col0:col0 + x.shape[-1]].to(device)
    inp_rgb, inp_h = x[:, 4] > 0.5, x[:, 5] > 0.5
    targets["label"].begin(y.to(device), Scored(mask[:, 0].bool().to(device), mask[:, 3].bool().to(device),
                                                inp_rgb, inp_h, dist))
    with_truth = pair.truth is not None
    if with_truth:
        ty, known = truth_target(pair)
        known = known.to(device)
        targets["truth"].begin(ty.to(device), Scored(known, known, inp_rgb, inp_h, dist))
    for m in methods:
        pred = m.predict(x).float()
        if pred.shape != y.shape:
            raise InputError(f"evaluate: {m.name} returned {tuple(pred.shape)} for input {tuple(x.shape)}, "
                             f"expected {tuple(y.shape)}")
        targets["label"].add(m.name, pred)
        if with_truth:
            targets["truth"].add(m.name, pred)


def checkpoint_methods(ckpts: Sequence[str | Path], device: str = "cpu", grids: Sequence[dict] = (),
                       precision: str = "auto") -> list[Method]:
    """One row per checkpoint (``dbff train`` output), named as the paper names the model; a grid
    different from the stores' is worth a warning (the model still runs on any grid). The models
    run in ``precision`` (resolved for ``device``; outputs are fp32 either way)."""
    from dbff.checkpoints import grid_mismatch, load_checkpoint
    from dbff.hardware import resolve_precision

    bf16 = resolve_precision(precision, device).bf16
    methods: list[Method] = []
    for ck in ckpts:
        loaded = load_checkpoint(ck, map_location=device)
        name = DISPLAY_NAMES.get(loaded.name, loaded.name)
        if any(m.name == name for m in methods):
            # Checkpoints are usually RUN/last.ckpt: the run folder tells them apart.
            name = f"{name} ({Path(ck).parent.name if Path(ck).stem == 'last' else Path(ck).stem})"
        for g in grids:
            mismatch = grid_mismatch(loaded.grid, g) if loaded.grid else None
            if mismatch:
                log.warning("%s: %s (evaluated on %s)", ck, mismatch, g)
        predict = _Autocast(loaded.model, device) if bf16 else loaded.model
        methods.append(Method(name, predict, loaded.parameter_count, f"{ck} (step {loaded.step})"))
    return methods


class _Autocast:
    """A model run under bf16 autocast, returning fp32."""

    def __init__(self, model: torch.nn.Module, device: str) -> None:
        self.model, self.device_type = model, torch.device(device).type

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=self.device_type, dtype=torch.bfloat16):
            return self.model(x).float()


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
    rows = [*baselines(), *checkpoint_methods(ckpts, cfg.device, grids, precision.value), *(methods or [])]
    result = score_methods(rows, stores, cfg, progress=progress, extractor=extractor)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table1.md", render_markdown(result))
    data = finite_json(to_json(result))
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


def headline(data: dict[str, Any], target: str = "label") -> str:
    """The verdict of a ``table1.json`` in a few lines of Markdown: which model is best on each MAE
    and whether each beats the NN fill, with the paired 95 % interval of the difference."""
    tables = tables_from_json(data)
    table = tables.get(target) or next(iter(tables.values()))
    models = [n for n in table.rows if n not in (INPUT_ROW, FILL_ROW)]
    if not models or FILL_ROW not in table.rows:
        return "No trained model was scored."
    lines = [f"Scored {_TARGET_TITLE[table.target]}, {table.samples} held-out samples, one training seed per "
             "checkpoint; intervals: paired 95 % bootstrap over the samples."]
    for record, title in (("rgb_mae", "RGB MAE"), ("height_mae_m", "height MAE")):
        best = min(models, key=lambda n: table.rows[n][record])
        fill = table.rows[FILL_ROW][record]
        lines.append(f"- Lowest {title} of the models: **{best}** ({table.rows[best][record]:.4f}; NN fill {fill:.4f}).")
    if table.samples < 2:
        return "\n".join(lines)
    intervals = paired_intervals(table, FILL_ROW)
    header = ["model - NN fill", *[t for _, t in HEADLINE]]
    rows = []
    for name in models:
        cells = [name]
        for key, _ in HEADLINE:
            iv = intervals[name].get(key)
            if iv is None:
                cells.append("n/a")
                continue
            verdict = "beats the fill" if iv.high < 0 else ("worse than the fill" if iv.low > 0 else "no clear difference")
            cells.append(f"{iv.value:+.4f} [{iv.low:+.4f}, {iv.high:+.4f}]: {verdict}")
        rows.append(cells)
    wins = sum(1 for name in models for key, _ in HEADLINE if (iv := intervals[name].get(key)) is not None and iv.high < 0)
    total = sum(1 for name in models for key, _ in HEADLINE if intervals[name].get(key) is not None)
    lines.append(f"- Against the NN fill: {wins} of {total} model x MAE comparisons are won with the interval excluding 0.")
    return "\n".join([*lines, "", md_table(header, rows)])


def plot_mae_by_range(data: dict[str, Any], path: Path, target: str = "label") -> Path | None:
    """``path`` (PNG): MAE by forward distance bin, RGB and height, one line per method (the
    baselines dashed), from a ``table1.json``; None when there are no distance bins."""
    from dbff.figures import save_mae_by_range

    tables = tables_from_json(data)
    table = tables.get(target) or next(iter(tables.values()))
    first = next(iter(table.rows.values()))
    bins = [k for k in first["mae_splits"]["rgb"] if k.endswith("m") and "-" in k]
    if not bins:
        return None
    series = {name: {mod: [r["mae_splits"][mod].get(b) for b in bins] for mod in MODALITIES} for name, r in table.rows.items()}
    return save_mae_by_range(series, bins, {INPUT_ROW, FILL_ROW}, path,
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
        "fid": f"feature extractor: {result.fid_extractor}; square tiles evenly covering the map, kept with at "
               f"least the configured fraction of target-observed cells; target-unobserved cells set to {FILL} in "
               "real and predicted tiles alike; height replicated to 3 channels",
        "input_baseline": "the input map itself, holes as 0 in normalised units (mid-grey RGB, height 0 m)",
        "fill_baseline": "each input hole takes the value of the nearest input-observed cell, per layer",
        "window": result.window,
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


def finite_json(x: Any) -> Any:
    """``x`` (nested dicts, lists, numbers) with every non-finite float as None (strict JSON)."""
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_json(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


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
    bootstrap interval over the table's samples (:func:`dbff.stats.paired_difference`)."""
    from dbff.stats import paired_difference

    ref = table.rows[reference]["per_sample"]
    out: dict[str, dict[str, Interval]] = {}
    for name, row in table.rows.items():
        if name == reference:
            continue
        out[name] = {}
        for title, record, group, _ in PAIRED:
            key = _group_key(row["per_sample"][record], group)
            if key is None:
                continue
            a, b = np.asarray(row["per_sample"][record][key], float), np.asarray(ref[record][key], float)
            if not a.size or not (a[:, 1] > 0).any():
                continue
            out[name][title] = paired_difference(a[:, 0], b[:, 0], a[:, 1], n_boot=n_boot, level=level, seed=seed)
    return out


def _group_key(groups: dict[str, Any], group: str) -> str | None:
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
        f"{result.window}. Lower MAE / FID and higher SSIM are better.",
        "",
        f"- FID feature extractor: {result.fid_extractor}.",
        f"- FID tiles: {conv['fid']}.",
        f"- SSIM: {conv['ssim']}.",
        f"- Height range: {conv['height_units']}.",
        f"- Scored cells: {conv['scored_cells']}.",
        f"- MAE: {conv['mae']}. Splits: {conv['mae_splits']}.",
        f"- Input baseline: {conv['input_baseline']}. NN-fill baseline: {conv['fill_baseline']}.",
        "- Methods: " + "; ".join(f"{k}: {v}" for k, v in result.methods.items()) + ".",
    ]
    for key, table in result.tables.items():
        tiles = ", ".join(f"{v} {k}" for k, v in table.tiles.items()) or "none"
        note = fid_note(table)
        parts += ["", f"## Scored {_TARGET_TITLE[key]} ({table.samples} samples; FID / KID tiles: {tiles})", "",
                  md_table(MAIN_COLUMNS, main_rows(table)), *(["", note] if note else []), "",
                  "MAE splits (RGB in [0, 1] units, height in m):", "",
                  md_table(split_columns(table), split_rows(table))]
        if FILL_ROW in table.rows and len(table.rows) > 1 and table.samples >= 2:
            header, rows = paired_rows(table, FILL_ROW)
            parts += ["", f"Each method against the NN fill, paired over the {table.samples} samples: the "
                          "difference of the pooled means and its 95 % bootstrap interval (2000 draws; one "
                          "training seed per checkpoint). **(better)** / (worse): the interval excludes 0.", "",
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
