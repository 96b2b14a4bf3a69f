"""The paper's Table II over stores: every row's cost against the dense labels, by speed, with the
checks that the protocol is not degenerate; rendered as markdown, JSON and a console table.

The protocol is described in :mod:`dbff.downstream.costmap`."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dbff.config import atomic_write_text, json_safe, write_config
from dbff.dataset.tensors import model_input
from dbff.downstream.baselines import Baselines
from dbff.downstream.costmap import Costmap, cost_norm, cut_band, fmt_value, load_costmap, load_generator
from dbff.downstream.costnet import CostMLP, FrozenEncoder, autocast_bf16, observed, prediction_input, truth_input
from dbff.downstream.costs import SPEED_BINS_MPS, labelled_slots, read_costs, require_costs, speed_bin, speed_bin_names
from dbff.errors import InputError
from dbff.models import DISPLAY_NAMES
from dbff.viz.markdown import md_table

log = logging.getLogger(__name__)

RAW_ROW = "Raw (input)"


LABEL_ROW = "Label (future fusion)"


PAPER_TABLE2 = {
    "Raw (input)": (0.1238, 0.1537, 0.1674),
    "UNet/e2": (0.0974, 0.1236, 0.1227),
    "Bayes-UNet/e2": (0.0864, 0.0943, 0.0986),
}
"""Table II of Aich et al., "Deep Bayesian Future Fusion" (MAE by speed 0-4, 4-8, > 8 m/s)."""


CONSTANT_ROW = "constant"
SPEED_ROW = "speed only"
ORACLE_ROW = "class oracle (true class + speed)"
BASELINE_ROWS = (CONSTANT_ROW, SPEED_ROW, ORACLE_ROW)
"""The map-free predictors of the sparse check (:mod:`dbff.downstream.baselines`)."""


class _Acc:
    """Sums of absolute errors per (table, row, speed stratum): pooled MAE over cells; and per
    (table, row, sample), for intervals paired over samples."""

    def __init__(self) -> None:
        self.sum: dict[tuple[str, str, int], float] = {}
        self.cells: dict[tuple[str, str, int], int] = {}
        self.samples: dict[tuple[str, str, int], set] = {}
        self.by_sample: dict[tuple[str, str], dict[Any, tuple[float, int]]] = {}

    def add(self, table: str, row: str, bins: np.ndarray | int, err: np.ndarray, sample: Any) -> None:
        per = self.by_sample.setdefault((table, row), {})
        s0, n0 = per.get(sample, (0.0, 0))
        per[sample] = (s0 + float(err.sum(dtype=np.float64)), n0 + int(err.size))
        bins = np.broadcast_to(np.asarray(bins), err.shape)
        for b in np.unique(bins[bins >= 0]):
            e = err[bins == b]
            key = (table, row, int(b))
            self.sum[key] = self.sum.get(key, 0.0) + float(e.sum(dtype=np.float64))
            self.cells[key] = self.cells.get(key, 0) + int(e.size)
            self.samples.setdefault(key, set()).add(sample)

    def versus(self, table: str, rows: Sequence[str], references: Sequence[str]) -> dict[str, dict[str, Any]]:
        """``row - reference`` pooled MAE with a 95 % paired bootstrap interval, per row and
        reference, on the samples both were scored on (the same cells). With two or more stores the
        unit is a whole store (one drive each: its maps overlap, so they are summed and resampled
        together); with one, the samples, which overlap (the interval is then too narrow, and says so)."""
        from dbff.evaluation.stats import paired_difference

        out: dict[str, dict[str, Any]] = {}
        for row in rows:
            a = self.by_sample.get((table, row), {})
            for ref in references:
                b = self.by_sample.get((table, ref), {})
                common = [k for k in a if k in b]
                if len(common) < 2 or (table, ref) == (table, row):
                    continue
                stores = sorted({k[0] for k in common})
                if len(stores) >= 2:
                    units = [[k for k in common if k[0] == st] for st in stores]
                    unit = "store (one drive)"
                else:
                    units, unit = [[k] for k in common], "sample (maps of one drive overlap: too narrow)"
                sa = np.array([[sum(a[k][0] for k in u) for u in units]])
                sb = np.array([[sum(b[k][0] for k in u) for u in units]])
                cells = np.array([sum(a[k][1] for k in u) for u in units], float)
                iv = paired_difference(sa, sb, cells)
                out.setdefault(row, {})[ref] = {"value": iv.value, "ci": [iv.low, iv.high], "n_samples": len(common),
                                                "unit": unit, "n_independent": len(units),
                                                "cells": int(cells.sum()), "lower": iv.high < 0}
        return out

    def table(self, table: str, rows: Sequence[str]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for row in rows:
            entry = {}
            for b, name in enumerate(speed_bin_names()):
                key = (table, row, b)
                n = self.cells.get(key, 0)
                entry[name] = {"mae": self.sum[key] / n if n else None, "cells": n, "samples": len(self.samples.get(key, ()))}
            tot = sum(self.cells.get((table, row, b), 0) for b in range(len(SPEED_BINS_MPS)))
            s = sum(self.sum.get((table, row, b), 0.0) for b in range(len(SPEED_BINS_MPS)))
            entry["all"] = {"mae": s / tot if tot else None, "cells": tot}
            if any(v["cells"] for v in entry.values()):
                out[row] = entry
        return out


@dataclass
class CostmapResult:
    """Table II and its checks (each ``{row: {stratum: {"mae", "cells", "samples"}}}``)."""

    table2: dict[str, dict[str, Any]]
    """Against the dense evaluation labels (MLP on label-map features), by sample speed."""
    vs_truth: dict[str, dict[str, Any]]
    """Against the MLP on the true terrain maps (simulated stores), by sample speed."""
    sparse: dict[str, dict[str, Any]]
    """Against the sparse IMU cost labels, by driven speed; includes the map-free predictors."""
    info: dict[str, Any]
    sparse_vs_baselines: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per feature row and map-free predictor: row MAE minus predictor MAE on the held-out sparse
    labels, with its interval (``lower``: the row's error is lower, interval below 0)."""


def evaluate_costmap(
    costmap_ckpt: str | Path,
    model_ckpts: Sequence[str | Path | nn.Module],
    stores: Sequence[str | Path],
    out: str | Path,
    max_samples: int | None = None,
    device: str = "cpu",
    precision: str = "auto",
    progress: bool = True,
) -> CostmapResult:
    """Table II on held-out ``stores`` for the Raw row and each of ``model_ckpts``; writes
    ``out/table2.md``, ``out/table2.json`` and ``out/config.yaml`` (see the module docstring).
    ``max_samples``: at most this many samples per store, evenly spread. ``precision``: of the
    encoder and the generators (resolved for ``device``)."""
    from rich.progress import track

    from dbff.dataset.store import DatasetStore
    from dbff.dataset.torch_dataset import BevPairDataset, spread_evenly
    from dbff.hardware import resolve_precision

    out = Path(out)
    dev = torch.device(device)
    resolved = resolve_precision(precision, dev)
    cm = load_costmap(costmap_ckpt, dev)
    out.mkdir(parents=True, exist_ok=True)
    cm.encoder.bf16 = resolved.bf16
    constant = cm.baselines.constant if cm.baselines is not None else float(cm.info["summary"]["train_mean_cost"])
    ctx = _Scoring(cm.encoder, cm.mlp, _generators(model_ckpts, dev), dev, resolved.bf16, constant, cm.baselines)
    acc = _Acc()
    t0 = time.perf_counter()
    n_samples = 0
    for path in [Path(p) for p in stores]:
        store = DatasetStore.open(path)
        slots, has_costs = _eval_slots(path, store, cm, costmap_ckpt)
        ds = BevPairDataset(path, indices=spread_evenly(slots, max_samples), with_truth=store.with_truth)
        for k in track(range(len(ds)), description=f"costmap eval {path.name}", disable=not progress):
            slot = int(ds.slots[k])
            n_samples += _score_sample(ctx, ds[k], store if has_costs else None, slot, (str(path), slot), acc)
    if n_samples == 0:
        raise InputError(f"costmap evaluate: no sample with label-observed cells in {[str(p) for p in stores]}")
    seconds = time.perf_counter() - t0
    info = {
        "costmap": str(costmap_ckpt), "encoder": cm.info["encoder"]["source"], "encoder_model": cm.info["encoder"]["name"],
        "models": {n: src for n, _, src in ctx.models}, "stores": [str(p) for p in stores], "samples": n_samples,
        "rows_window": cm.encoder.rows, "speed_bins_mps": [list(b) for b in SPEED_BINS_MPS], "seconds": seconds,
        "seconds_per_sample": seconds / n_samples, "train_summary": {k: v for k, v in cm.info["summary"].items() if k != "loss_log"},
        "paper_table2": PAPER_TABLE2, "cost_recipe": cm.info["cost_recipe"], "constant_cost": constant,
        "baseline_statistic": cm.baselines.statistic if cm.baselines is not None else "mean",
    }
    result = CostmapResult(
        table2=acc.table("table2", ctx.rows),
        vs_truth=acc.table("vs_truth", [LABEL_ROW, *ctx.rows]),
        sparse=acc.table("sparse", [LABEL_ROW, *ctx.rows, *BASELINE_ROWS]),
        info=info,
        sparse_vs_baselines=acc.versus("sparse", [LABEL_ROW, *ctx.rows], BASELINE_ROWS),
    )
    _write_outputs(result, out, {"costmap": str(costmap_ckpt), "models": [src for _, _, src in ctx.models],
                                 "stores": [str(p) for p in stores], "max_samples": max_samples, "device": device,
                                 "precision": resolved.describe()})
    return result


def _write_outputs(result: CostmapResult, out: Path, config: dict[str, Any]) -> None:
    atomic_write_text(out / "table2.json", json.dumps(json_safe(to_json(result)), indent=1))
    atomic_write_text(out / "table2.md", render_markdown(result))
    write_config(config, out / "config.yaml", extra={"command": "dbff costmap evaluate",
                                                    "dbff_version": __import__("dbff").__version__})


@dataclass
class _Scoring:
    """What scoring one sample needs: the frozen encoder and cost MLP, the generators (row name,
    model, source), the device and whether to run them under bf16 autocast."""

    enc: FrozenEncoder
    mlp: CostMLP
    models: list[tuple[str, nn.Module, str]]
    dev: torch.device
    bf16: bool
    constant_cost: float
    """The constant predictor of the sparse check: the training labels' median (mean, for an MSE fit)."""
    baselines: Baselines | None = None
    """The speed-only and class-oracle predictors (None for a costmap written before them)."""

    @property
    def rows(self) -> list[str]:
        return [RAW_ROW, *[n for n, _, _ in self.models]]


def _generators(model_ckpts: Sequence[str | Path | nn.Module], dev: torch.device) -> list[tuple[str, nn.Module, str]]:
    """(row name, generator in eval mode, source) per checkpoint; a repeated name gets its folder."""
    models: list[tuple[str, nn.Module, str]] = []
    for ck in model_ckpts:
        lm = load_generator(ck, dev)
        name = DISPLAY_NAMES.get(lm.name, lm.name)
        if any(n == name for n, _, _ in models):
            name = f"{name} ({Path(str(ck)).parent.name})"
        models.append((name, lm.model.eval(), f"{lm.source} (step {lm.step})"))
    return models


def _eval_slots(path: Path, store, cm: Costmap, costmap_ckpt: str | Path) -> tuple[list[int], bool]:
    """The slots of ``store`` to score and whether it has cost labels (which must come from the
    costmap's recipe and statistics; a store the costmap trained on is named in a warning)."""
    if not _has_costs(store):
        log.warning("%s: no cost labels; the sparse-label check is skipped for it", path)
        return store.complete_indices(), False
    attrs = require_costs(store)
    if attrs["recipe"] != cm.info["cost_recipe"] or cost_norm(attrs["stats"]) != cost_norm(cm.info["cost_stats"]):
        raise InputError(f"{path}: its cost labels use another recipe or statistics than {costmap_ckpt}; "
                         f"label it with `dbff costmap label {path} --stats-from <training store>`")
    overlap = set(cm.info["summary"]["runs"]) & {f"{path.name}:{n}" for n in store.run_names}
    if overlap:
        log.warning("%s: runs %s were used to train the costmap: its sparse MAE is not held out", path, sorted(overlap))
    return labelled_slots(store), True


def _score_sample(ctx: _Scoring, pair, store, slot: int, sample: tuple[str, int], acc: _Acc) -> int:
    """One sample's errors into ``acc``: every row against the MLP on the label map (Table II), on
    simulated stores against the MLP on the true terrain, and with cost labels (``store`` given)
    against them. Returns 1 if scored, 0 when the label observed nothing in the band."""
    enc, mlp, dev = ctx.enc, ctx.mlp, ctx.dev
    band = enc.band(pair.label.rgb.shape[-2])
    lab, inp = cut_band(pair.label, band), cut_band(pair.input, band)
    speed = float(pair.meta.speed)
    speed_bin_ = int(speed_bin(np.array([speed]))[0])
    seen = observed(lab).to(dev)  # label-observed cells: where Table II is scored
    if not seen.any():
        return 0
    x_in = model_input(inp).to(dev)
    feats = {LABEL_ROW: enc(model_input(lab).to(dev))[0], RAW_ROW: enc(x_in)[0]}
    with torch.no_grad():
        for name, model, _ in ctx.models:
            # On the same window as the features (a band is a strip, what the models train on).
            with autocast_bf16(dev, ctx.bf16):
                pred = model(x_in).float()
            feats[name] = enc(prediction_input(pred))[0]
    dense = {r: mlp.cells(f, seen, speed).cpu().numpy() for r, f in feats.items()}
    for r in ctx.rows:
        acc.add("table2", r, speed_bin_, np.abs(dense[r] - dense[LABEL_ROW]), sample)
    if pair.truth is not None:
        xt, known = truth_input(pair.truth.rgb[:, band].unsqueeze(0), pair.truth.height_m[band].unsqueeze(0))
        seen_known = seen & known[0].to(dev)
        if seen_known.any():
            cost_truth = mlp.cells(enc(xt.to(dev))[0], seen_known, speed).cpu().numpy()
            for r in [LABEL_ROW, *ctx.rows]:
                acc.add("vs_truth", r, speed_bin_, np.abs(mlp.cells(feats[r], seen_known, speed).cpu().numpy() - cost_truth),
                        sample)
    if store is not None:
        c = read_costs(store, slot, rows=band)
        labelled = torch.from_numpy(np.isfinite(c.cost)).to(dev) & seen
        if labelled.any():
            cells = labelled.cpu().numpy()
            cost, cell_speed = c.cost[cells].astype(np.float64), c.speed_mps[cells]
            bins = speed_bin(cell_speed)
            speed_t = torch.from_numpy(cell_speed).to(dev)
            for r in [LABEL_ROW, *ctx.rows]:
                acc.add("sparse", r, bins, np.abs(mlp.cells(feats[r], labelled, speed_t).cpu().numpy() - cost), sample)
            for r, pred in _map_free(ctx, cell_speed, pair, band, cells).items():
                acc.add("sparse", r, bins, np.abs(pred - cost), sample)
    return 1


def _map_free(ctx: _Scoring, speed_mps: np.ndarray, pair, band: slice, cells: np.ndarray) -> dict[str, np.ndarray]:
    """The map-free predictions at the labelled cells: constant, speed only, and (simulated
    samples) the class oracle."""
    out = {CONSTANT_ROW: np.full(speed_mps.shape, ctx.constant_cost)}
    if ctx.baselines is not None:
        out[SPEED_ROW] = ctx.baselines.speed_only(speed_mps)
        if pair.truth is not None and ctx.baselines.by_class:
            out[ORACLE_ROW] = ctx.baselines.class_oracle(speed_mps, pair.truth.cls[band].numpy()[cells])
    return out


def _has_costs(store) -> bool:
    from dbff.downstream.costs import cost_attrs

    return cost_attrs(store) is not None


def to_json(result: CostmapResult) -> dict[str, Any]:
    """The result as plain JSON data."""
    return {"table2": result.table2, "vs_truth": result.vs_truth, "sparse": result.sparse,
            "sparse_vs_baselines": result.sparse_vs_baselines, "info": result.info}


def _cells(entry: dict[str, Any], bins: Sequence[str]) -> list[str]:
    return [f"{fmt_value(entry[b]['mae'])} ({entry[b]['samples']})" if entry[b]["mae"] is not None else "–" for b in bins]


def render_markdown(result: CostmapResult) -> str:
    """Table II and its two checks as Markdown."""
    bins = speed_bin_names()
    info = result.info
    encoder = DISPLAY_NAMES.get(info["encoder_model"], info["encoder_model"])
    parts = [
        "# Table II: downstream costmap MAE by speed",
        "",
        f"Frozen stage-1 features of {encoder} ({info['encoder']}); every row goes through this one encoder; cost MLP {info['costmap']}. "
        f"{info['samples']} samples of {', '.join(Path(s).name for s in info['stores'])}; cells the label observed "
        "(RGB and height); MAE pooled over cells, (n) = samples per stratum of the sample's speed (m/s). "
        "Dense evaluation labels: the MLP on the label map's features at the sample's speed.",
        "",
        md_table([f"input features (all through {encoder}'s encoder)", *[f"{b} m/s" for b in bins],
                  *[f"paper {b}" for b in bins]],
            [[r, *_cells(e, bins), *[fmt_value(v) for v in PAPER_TABLE2.get(r, (None,) * 3)]] for r, e in result.table2.items()]),
    ]
    if result.vs_truth:
        parts += ["", "## Against the true terrain (simulated runs)", "",
                  "The same MLP on the true terrain maps at the sample's speed, where the truth is known and the label observed.", "",
                  md_table(["features", *[f"{b} m/s" for b in bins], "all"],
                      [[r, *_cells(e, bins), fmt_value(e["all"]["mae"])] for r, e in result.vs_truth.items()])]
    if result.sparse:
        constant, stat = info.get("constant_cost", info["train_summary"]["train_mean_cost"]), info.get("baseline_statistic", "mean")
        parts += ["", "## Against the sparse IMU cost labels", "",
                  "Each row's MLP cost at the labelled cells (at the speed each was driven over) vs the IMU cost, "
                  "next to predictors that see no map, fitted on the same training cells: "
                  f"constant = the training labels' {stat} ({constant:.4f}); speed only = the {stat} "
                  "training cost at the driven speed (0.5 m/s bins); class oracle = the same per true terrain class "
                  "(simulated stores): what knowing the terrain class exactly adds to the speed. Strata by driven "
                  "speed; (n) = samples.", "",
                  md_table(["features", *[f"{b} m/s" for b in bins], "all (cells)"],
                      [[r, *_cells(e, bins), f"{fmt_value(e['all']['mae'])} ({e['all']['cells']})"] for r, e in result.sparse.items()])]
    parts += _verdict(result)
    ts = info["train_summary"]
    if ts.get("held_out_mae_mlp") is not None:
        parts += ["", f"Training split (held-out cells of the training runs): MLP MAE {fmt_value(ts['held_out_mae_mlp'])}, "
                      f"constant {fmt_value(ts.get('held_out_mae_constant', ts.get('held_out_mae_constant_mean')))}, "
                      f"speed only {fmt_value(ts.get('held_out_mae_speed_only'))} over {ts['cells_held_out']} cells."]
    return "\n".join(parts) + "\n"


def verdict_lines(result: CostmapResult) -> list[str]:
    """Plain sentences: does the MLP on each row's features beat the map-free predictors on the
    held-out sparse labels (a 95 % interval of the MAE difference below 0)?"""
    lines = []
    for row, refs in result.sparse_vs_baselines.items():
        for ref, d in refs.items():
            if ref == ORACLE_ROW:
                continue
            word = "beats" if d["lower"] else "does NOT beat"
            lines.append(f"{row} {word} {ref}: MAE difference {d['value']:+.4f} "
                         f"[{d['ci'][0]:+.4f}, {d['ci'][1]:+.4f}] over {d['n_samples']} held-out samples")
    return lines


def _verdict(result: CostmapResult) -> list[str]:
    if not result.sparse_vs_baselines:
        return []
    label = result.sparse_vs_baselines.get(LABEL_ROW, {})
    flag = []
    if SPEED_ROW in label and not label[SPEED_ROW]["lower"]:
        flag = ["", "**The cost MLP does not beat the speed-only predictor on held-out sparse labels, even on the label "
                    "map's features: the rows of Table II may differ by what their maps say about speed, not about "
                    "the ground.**"]
    rows = [[row + (" (not available on a robot)" if row == LABEL_ROW else ""), ref, f"{d['value']:+.4f}",
             f"[{d['ci'][0]:+.4f}, {d['ci'][1]:+.4f}]", f"{d.get('n_independent', d['n_samples'])} {d.get('unit', 'sample')}",
             str(d["n_samples"]), "yes" if d["lower"] else "NO"]
            for row, refs in result.sparse_vs_baselines.items() for ref, d in refs.items()]
    return ["", "## Do the map features carry cost information?", "",
            "MAE of the MLP on each row's features minus that of a map-free predictor, on the held-out sparse labels; "
            "95 % paired bootstrap whose unit is a whole store (one drive: its maps overlap) when there are several, "
            "else a sample. Lower (interval below 0) means the features add something the predictor lacks. The label "
            "row reads the future-fusion label, which a robot does not have; the rows of completed maps are what it "
            "can deploy.", "",
            md_table(["features", "vs", "MAE difference", "95 % interval", "units", "samples", "lower"], rows), *flag]


def print_tables(result: CostmapResult, console=None) -> None:
    """Table II (and its checks) on the console."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    bins = speed_bin_names()
    for title, table, paper in (("Table II (vs dense labels)", result.table2, True), ("vs true terrain", result.vs_truth, False),
                                ("vs sparse IMU labels", result.sparse, False)):
        if not table:
            continue
        t = Table(title=title)
        t.add_column("features")
        for b in bins:
            t.add_column(f"{b} m/s", justify="right")
        if paper:
            for b in bins:
                t.add_column(f"paper {b}", justify="right")
        for r, e in table.items():
            extra = [fmt_value(v) for v in PAPER_TABLE2.get(r, (None,) * 3)] if paper else []
            t.add_row(r, *_cells(e, bins), *extra)
        console.print(t)
    for line in verdict_lines(result):
        console.print(line)


def evaluate_own_encoders(pairs: Sequence[tuple[str | Path, str | Path | nn.Module]], stores: Sequence[str | Path],
                          out: str | Path, max_samples: int | None = None, device: str = "cpu", precision: str = "auto",
                          progress: bool = True) -> dict[str, CostmapResult]:
    """Table II with every model through its own encoder: each ``(costmap, checkpoint)`` pair is a
    cost MLP trained on that model's frozen encoder and the model itself. Each pair is scored alone
    (``out/<model>/table2.*``: the model's row and Raw, both through its encoder, against its own
    dense labels), and the rows are gathered into ``out/table2_own.md`` and ``.json``. The dense
    labels differ between models here (each MLP on its own encoder's label features); the sparse
    IMU labels do not, so the last columns compare the models on the same ground truth."""
    out = Path(out)
    results: dict[str, CostmapResult] = {}
    for costmap, ckpt in pairs:
        res = evaluate_costmap(costmap, [ckpt], stores, out / "_pending", max_samples, device, precision, progress)
        name = next(iter(res.info["models"]))
        folder = out / name.replace("/", "_").replace(" ", "_")
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(out / "_pending", folder)
        results[name] = res
    data = own_encoder_rows(results)
    atomic_write_text(out / "table2_own.json", json.dumps(json_safe(data), indent=1))
    atomic_write_text(out / "table2_own.md", render_own_markdown(data))
    return results


def own_encoder_rows(results: dict[str, CostmapResult]) -> dict[str, dict[str, Any]]:
    """Per model: its Table II row and the Raw row through its own encoder (by speed), and the
    sparse-label MAE of the MLP on its label, Raw and model features next to the speed-only predictor."""
    out = {}
    for name, res in results.items():
        sparse = res.sparse
        out[name] = {
            "encoder": res.info["encoder"], "model_row": res.table2.get(name), "raw_row": res.table2.get(RAW_ROW),
            "sparse_mae": {r: sparse[r]["all"]["mae"] for r in (LABEL_ROW, RAW_ROW, name, SPEED_ROW) if r in sparse},
            "vs_speed_only": res.sparse_vs_baselines.get(name, {}).get(SPEED_ROW),
        }
    return out


def render_own_markdown(data: dict[str, dict[str, Any]]) -> str:
    bins = speed_bin_names()
    rows = []
    for name, d in data.items():
        for label, entry in ((name, d["model_row"]), (f"Raw (input), through {name}'s encoder", d["raw_row"])):
            if entry:
                rows.append([label, *_cells(entry, bins)])
    sparse_rows = [[name, *[fmt_value(d["sparse_mae"].get(r)) for r in (LABEL_ROW, RAW_ROW, name, SPEED_ROW)],
                    (f"{d['vs_speed_only']['value']:+.4f} [{d['vs_speed_only']['ci'][0]:+.4f}, "
                     f"{d['vs_speed_only']['ci'][1]:+.4f}]") if d["vs_speed_only"] else "–"] for name, d in data.items()]
    return "\n".join([
        "# Table II, each model through its own encoder", "",
        "Each model's cost MLP is trained on its own frozen stage-1 features and scored against its own dense "
        "labels (the same MLP on the label map), so the rows of different models use different labels; "
        "(n) = samples per stratum of the sample's speed (m/s).", "",
        md_table(["features", *[f"{b} m/s" for b in bins]], rows), "",
        "On the held-out sparse IMU labels (the same for every model): MAE of each model's MLP on the label "
        "map's, the input's and the model's own features, the speed-only predictor, and the model row minus "
        "the speed-only predictor with a 95 % paired interval over samples.", "",
        md_table(["model", "label features", "raw features", "model features", "speed only", "model - speed only"],
                 sparse_rows),
    ]) + "\n"
