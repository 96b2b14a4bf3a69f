"""Is a model's per-cell uncertainty honest? Interval coverage and sparsification (``dbff calibrate``).

A model with an uncertainty head predicts, per cell and channel, the scale ``b`` of a Laplace
distribution around its estimate (:class:`dbff.inference.predict.CompletedMap`). On held-out maps,
at the cells the label observed (RGB where the stereo label did, in [0, 1] colour units; height
where the LiDAR label did, in metres):

* **coverage**: the share of cells whose label lies in the central ``p`` interval
  ``estimate +/- b ln(1 / (1 - p))``, for p = 50 / 80 / 95 %; calibrated scales cover p;
* **sparsification**: the MAE of the cells left after removing the fraction ``f`` with the
  largest ``b``, for f from 0 to 0.99, against the oracle order (largest error first). AUSE is
  the area between the two curves; a random order keeps the MAE flat, so its AUSE is the area
  between the flat line and the oracle. ``ause_ratio = AUSE / AUSE_random``: 0 is a perfect
  ranking, 1 no better than chance.

Coverage gets a 95 % bootstrap interval over samples (cells of one map are not independent).

A head trained on the training worlds' cells can be over- or under-confident elsewhere.
``fit_on`` (``dbff calibrate --fit-on``) fits one factor per modality on other held-out maps,
the maximum-likelihood factor ``s`` for Laplace scales ``s b`` or, with ``fit_level``
(``--fit-level 0.8``), the split-conformal factor that makes that one interval level cover its
share of the fit maps' cells (:func:`fit_scale`), and reports
the evaluation maps' coverage with the fitted scales beside the raw ones. The sparsification
curves do not change: a factor keeps the order. The factors go into ``calibration.json``
(``scale``), which ``Completer.load_calibration`` and ``--calibration`` of ``dbff predict`` /
``dbff stream`` apply.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dbff.errors import InputError

LEVELS = (0.5, 0.8, 0.95)
FRACTIONS = np.linspace(0.0, 0.99, 100)


def _area(y: np.ndarray, x: np.ndarray) -> float:
    """Trapezoid-rule area under ``y(x)``."""
    return float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2.0)


def halfwidth(b: np.ndarray, p: float) -> np.ndarray:
    """Half-width of the central ``p`` interval of a Laplace distribution of scale ``b``."""
    return np.asarray(b) * math.log(1.0 / (1.0 - p))


def coverage(abs_err: np.ndarray, b: np.ndarray, levels: Sequence[float] = LEVELS) -> dict[str, float]:
    """Share of entries with ``|error| <= halfwidth(b, p)``, per level (keys ``"50"``, ``"80"``, ...)."""
    return {f"{round(p * 100):d}": float(np.mean(abs_err <= halfwidth(b, p))) for p in levels}


def sparsification(abs_err: np.ndarray, key: np.ndarray, fractions: np.ndarray = FRACTIONS) -> np.ndarray:
    """MAE of the entries left after removing the fraction ``f`` with the largest ``key`` (ties
    in the given order), for each ``f`` in ``fractions``."""
    abs_err = np.asarray(abs_err, np.float64)
    n = abs_err.size
    if n == 0:
        raise ValueError("sparsification: no entries")
    removed_first = abs_err[np.argsort(-np.asarray(key), kind="stable")]
    removed_sum = np.concatenate([[0.0], np.cumsum(removed_first)])
    k = np.minimum(np.floor(np.asarray(fractions) * n).astype(np.int64), n - 1)
    return (removed_sum[-1] - removed_sum[k]) / (n - k)


def ause(abs_err: np.ndarray, b: np.ndarray, fractions: np.ndarray = FRACTIONS) -> dict[str, Any]:
    """The sparsification curves of ``b`` and of the oracle, their AUSE, the random order's, and
    the ratio (module docstring)."""
    model = sparsification(abs_err, b, fractions)
    oracle = sparsification(abs_err, abs_err, fractions)
    flat = np.full_like(oracle, float(np.mean(abs_err)))
    area = _area(model - oracle, fractions)
    area_random = _area(flat - oracle, fractions)
    return {"fractions": fractions.tolist(), "model": model.tolist(), "oracle": oracle.tolist(), "ause": area,
            "ause_random": area_random, "ause_ratio": area / area_random if area_random > 0 else float("nan")}


def calibration(per_sample: list[tuple[np.ndarray, np.ndarray]], seed: int = 0, n_boot: int = 2000) -> dict[str, Any]:
    """Coverage (with 95 % bootstrap intervals over samples), MAE and AUSE of pooled cells, from
    ``(abs_err, b)`` per sample."""
    err = np.concatenate([e for e, _ in per_sample])
    b = np.concatenate([s for _, s in per_sample])
    cov = coverage(err, b)
    rng = np.random.default_rng(seed)
    hits = [{k: (np.sum(e <= halfwidth(s, p)), e.size) for k, p in zip(cov, LEVELS)} for e, s in per_sample]
    ci = {}
    for k in cov:
        h = np.array([x[k][0] for x in hits], np.float64)
        n = np.array([x[k][1] for x in hits], np.float64)
        idx = rng.integers(0, len(hits), size=(n_boot, len(hits)))
        boots = h[idx].sum(1) / np.maximum(n[idx].sum(1), 1)
        ci[k] = [float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))]
    return {"cells": int(err.size), "samples": len(per_sample), "mae": float(err.mean()), "mean_b": float(b.mean()),
            "coverage": cov, "coverage_ci": ci, **ause(err, b)}


def fit_scale(per_sample: list[tuple[np.ndarray, np.ndarray]], level: float | None = None) -> float:
    """One factor ``s`` on the scales ``b`` from ``(abs_err, b)`` per sample.

    ``level=None``: the factor that maximises the Laplace likelihood of the errors under scales
    ``s b``, ``s = mean(|error| / b)`` over all cells. ``level=p``: the split-conformal factor for
    the central ``p`` interval, the ``ceil((n + 1) p)``-th smallest of the ``n`` ratios
    ``|error| / halfwidth(b, p)``: the smallest factor whose ``p`` interval covers at least that
    many of the cells it is fitted on, so on maps exchangeable with them it covers at least ``p``.
    It aims at one level; the likelihood factor fits the whole distribution and hits no level
    exactly when the errors are not Laplace."""
    ratio = np.concatenate([e / np.maximum(b, 1e-12) for e, b in per_sample])
    if ratio.size == 0:
        raise ValueError("fit_scale: no cells")
    if level is None:
        return float(ratio.mean())
    if not 0.0 < level < 1.0:
        raise ValueError(f"fit_scale: level must lie in (0, 1), got {level}")
    rank = min(math.ceil((ratio.size + 1) * level), ratio.size)  # 1-based
    return float(np.partition(ratio, rank - 1)[rank - 1] / math.log(1.0 / (1.0 - level)))


def calibrate(ckpt: str | Path, stores: Sequence[str | Path], out: str | Path, max_samples: int | None = 16,
              cells_per_sample: int = 50_000, device: str = "cpu", precision: str = "auto", progress: bool = True,
              fit_on: Sequence[str | Path] = (), fit_level: float | None = None) -> dict:
    """Calibration of ``ckpt``'s uncertainty on the label-observed cells of ``stores`` (at most
    ``max_samples`` per store, evenly spread; ``cells_per_sample`` random cells of each map and
    modality): ``out/calibration.json``, ``calibration.md`` and ``sparsification.png``. With
    ``fit_on`` (other held-out stores, sampled the same way) also a factor per modality fitted
    there (``scale``) and the coverage of ``stores`` with it (``recalibrated``): the maximum-likelihood
    factor, or with ``fit_level`` the split-conformal one for that interval level (:func:`fit_scale`)."""
    from dbff.config import atomic_write_text, json_safe, write_config
    from dbff.inference.predict import Completer

    if fit_level is not None and not fit_on:
        raise InputError("calibrate: --fit-level needs --fit-on (the maps to fit the factor on)")
    if fit_level is not None and not 0.0 < fit_level < 1.0:
        raise InputError(f"calibrate: --fit-level must lie strictly between 0 and 1, got {fit_level}")
    completer = Completer.from_checkpoint(ckpt, device=device, precision=precision)
    if not completer.has_uncertainty:
        raise InputError(f"{ckpt}: {completer.name} has no uncertainty head (train it with model.uncertainty: true)")
    overlap = {str(Path(p).resolve()) for p in stores} & {str(Path(p).resolve()) for p in fit_on}
    if overlap:
        raise InputError(f"calibrate: {sorted(overlap)} both fits the factors and is scored; use other stores for --fit-on")
    cells = _gather(completer, stores, max_samples, cells_per_sample, progress, seed=0)
    if not cells["rgb"] and not cells["height"]:
        raise InputError(f"calibrate: no label-observed cells in {[str(p) for p in stores]}")
    result = {"checkpoint": str(ckpt), "model": completer.name, "stores": [str(p) for p in stores],
              "precision": completer.precision, **{m: calibration(c) for m, c in cells.items() if c}}
    if fit_on:
        scale, fit_cells = fit_factors(completer, fit_on, max_samples, cells_per_sample, progress, fit_level)
        result.update(fit_on=[str(p) for p in fit_on], scale=scale, fit_cells=fit_cells, fit_level=fit_level, recalibrated={
            m: {k: v for k, v in calibration([(e, b * scale[m]) for e, b in c]).items()
                if k in ("cells", "samples", "mean_b", "coverage", "coverage_ci")}
            for m, c in cells.items() if c})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "calibration.json", json.dumps(json_safe(result), indent=1))
    atomic_write_text(out / "calibration.md", calibration_markdown(result))
    _plot(result, out / "sparsification.png")
    write_config({"max_samples": max_samples, "cells_per_sample": cells_per_sample, "fit_on": [str(p) for p in fit_on],
                  "fit_level": fit_level},
                 out / "config.yaml",
                 extra={"command": "dbff calibrate", "checkpoint": str(ckpt), "stores": [str(p) for p in stores],
                        "device": device, "precision": completer.precision})
    return result


def fit_factors(completer, fit_on: Sequence[str | Path], max_samples: int | None, cells_per_sample: int, progress: bool,
                fit_level: float | None) -> tuple[dict[str, float], dict[str, int]]:
    """One factor per modality fitted on the ``fit_on`` stores' maps (:func:`fit_scale`), and the
    cells each was fitted on; a modality without any labelled cell there is an error (a factor
    fitted on nothing would be a made-up 1.0)."""
    fit = _gather(completer, fit_on, max_samples, cells_per_sample, progress, seed=1)
    fit_cells = {m: int(sum(e.size for e, _ in c)) for m, c in fit.items()}
    empty = [m for m, n in fit_cells.items() if n == 0]
    if empty:
        raise InputError(f"calibrate: the --fit-on stores ({', '.join(map(str, fit_on))}) have no label-observed "
                         f"{' or '.join(empty)} cells to fit a factor on")
    scale = {m: fit_scale(c, fit_level) for m, c in fit.items()}
    if not all(v > 0 for v in scale.values()):
        raise InputError(f"calibrate: a fitted factor is not positive ({scale}): the --fit-on maps' errors are zero")
    return scale, fit_cells


def _gather(completer, stores: Sequence[str | Path], max_samples: int | None, n: int, progress: bool,
            seed: int) -> dict[str, list]:
    """``(|error|, b)`` per sample and modality over ``stores`` (:func:`_sample_cells`)."""
    from rich.progress import track

    from dbff.dataset.torch_dataset import BevPairDataset, spread_evenly

    rng = np.random.default_rng(seed)
    cells: dict[str, list] = {"rgb": [], "height": []}
    for path in stores:
        ds = BevPairDataset(path)
        ds = BevPairDataset(path, indices=spread_evenly(np.asarray(ds.slots), max_samples))
        for k in track(range(len(ds)), description=f"calibrate {Path(path).name}", disable=not progress):
            for name, pair in _sample_cells(completer, ds[k], rng, n).items():
                cells[name].append(pair)
    return cells


def _sample_cells(completer, pair, rng: np.random.Generator, n: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``(|error|, b)`` at up to ``n`` random label-observed cells per modality of one pair."""
    done = completer(pair.input).numpy()
    lab = pair.label
    rgb_err = np.abs(done["rgb_u8"] / 255.0 - lab.rgb.numpy())
    h_err = np.abs(done["height_m"] - lab.height_m.numpy())
    b = done["uncertainty"]
    out = {}
    parts = (("rgb", lab.mask_stereo.numpy(), rgb_err, b[:3]), ("height", lab.mask_lidar.numpy(), h_err[None], b[3:]))
    for name, mask, err, scale in parts:
        e, s = err[:, mask].reshape(-1), scale[:, mask].reshape(-1)
        if e.size > n:
            pick = rng.choice(e.size, n, replace=False)
            e, s = e[pick], s[pick]
        if e.size:
            out[name] = (e, s)
    return out


def calibration_markdown(result: dict) -> str:
    from dbff.viz.markdown import md_table

    rows = []
    for m in ("rgb", "height"):
        if m not in result:
            continue
        r = result[m]
        cov = [f"{r['coverage'][k]:.3f} [{r['coverage_ci'][k][0]:.3f}, {r['coverage_ci'][k][1]:.3f}]" for k in r["coverage"]]
        rows.append([m, str(r["samples"]), str(r["cells"]), f"{r['mae']:.4f}", f"{r['mean_b']:.4f}", *cov,
                     f"{r['ause']:.4f}", f"{r['ause_random']:.4f}", f"{r['ause_ratio']:.3f}"])
        if m in result.get("recalibrated", {}):
            r = result["recalibrated"][m]
            cov = [f"{r['coverage'][k]:.3f} [{r['coverage_ci'][k][0]:.3f}, {r['coverage_ci'][k][1]:.3f}]" for k in r["coverage"]]
            rows.append([f"{m}, b x {result['scale'][m]:.3f}", str(r["samples"]), str(r["cells"]), "", f"{r['mean_b']:.4f}",
                         *cov, "", "", ""])
    head = ["modality", "samples", "cells", "MAE", "mean b", "50 % covered", "80 % covered", "95 % covered",
            "AUSE", "AUSE random", "AUSE / random"]
    fitted = ""
    if "scale" in result:
        level = result.get("fit_level")
        how = ("maximum likelihood" if level is None else
               f"split conformal at {level * 100:g} %: the smallest factor whose {level * 100:g} % interval covers "
               f"{level * 100:g} % of those cells")
        fitted = (" Rows `b x s`: the scales times the factor fitted on "
                  f"{', '.join(Path(s).name for s in result['fit_on'])} ({how}; the order, so AUSE, is unchanged).")
    return (f"# Uncertainty calibration: {result['model']}\n\n{result['checkpoint']} on "
            f"{', '.join(Path(s).name for s in result['stores'])}; label-observed cells (RGB in [0, 1], height in m); "
            "coverage: share of cells inside the central Laplace interval (95 % bootstrap over samples); AUSE: area "
            "between the sparsification curve and the oracle's (lower is better; a random order gives AUSE random)."
            f"{fitted}\n\n" + md_table(head, rows) + "\n")


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mods = [m for m in ("rgb", "height") if m in result]
    fig, axes = plt.subplots(1, len(mods), figsize=(5 * len(mods), 3.6), squeeze=False)
    for ax, m in zip(axes[0], mods):
        r = result[m]
        ax.plot(r["fractions"], r["model"], label=f"by predicted b (AUSE {r['ause']:.4f})")
        ax.plot(r["fractions"], r["oracle"], "--", label="oracle (by error)")
        ax.axhline(r["mae"], color="grey", lw=0.8, label=f"random (AUSE {r['ause_random']:.4f})")
        ax.set(xlabel="fraction of cells removed (most uncertain first)", ylabel="MAE of the rest",
               title=f"{result['model']}: {m}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
