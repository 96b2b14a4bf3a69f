"""The near/far part of the quality benchmark (``quality.py --near-far``): how much does the near
field tell about the far field in this world, and does the Bayes filter's prediction (psi)
matter once the distal measurement is thin?

Doses, the same withheld cells for every method of a sample (:mod:`dbff.dataset.withhold`): the
full input; every observed input cell beyond the proximal split kept with probability ``f``
(0.5, 0.25, 0.1, 0.03, 0); every cell beyond ``d`` removed (20 m and 12 m where the grid reaches
past them, and the proximal split itself: the near field only; keeping none of the distal cells
is the same input as that last cut, so it is scored once, :func:`same_input_doses`). Under each dose every checkpoint
and every classical fill is scored (Table I without FID and SSIM, which no near/far bar reads,
under ``<work>/dose/<dose>/``), and
every Bayes-UNet/e2 checkpoint with ``psi=0`` and ``psi=mean`` (``<work>/dose-ablate/<dose>/``).

Bars, each over whole worlds crossed with training seeds (:mod:`dbff.evaluation.evidence`):

* the predictability bound ("proximal only ..."): with the input cut at the proximal split, each
  model (the one trained on the proximal region only among them) against the best classical
  extrapolation of the same input (the best of the fills, the map's own mean among them: the
  best constant a robot knows), at 6-20 m and 20-30 m;
* at every dose, each Bayes variant minus the UNet/e2 of the same training at 20-30 m, and the
  Bayes variant with ``psi=0`` / intact at 20-30 m.

Every line records the fraction of distal cells the scored stores' full input observes per
modality, before any dose (``distal_observed``; under "keep f" the model sees about f times it),
so a reader can place a grid (8 cm here, the paper's 2 cm) on the curve; ``dose_curve.png`` draws
the curve.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

KEEPS = (0.5, 0.25, 0.1, 0.03, 0.0)
CUTS_M = (20.0, 12.0)
PSI_ROWS = ("psi=0", "psi=mean")
FULL = "full input"


def doses(length_m: float, proximal_m: float) -> list[tuple[str, dict[str, Any]]]:
    """``(name, evaluation settings)`` of every dose but the full input, for a grid ``length_m``
    long with its proximal split at ``proximal_m``."""
    out = [(f"keep {f:g}", {"distal_keep": f}) for f in KEEPS]
    out += [(f"cut {d:g} m", {"cut_m": d}) for d in CUTS_M if proximal_m < d < length_m]
    out.append((f"cut {proximal_m:g} m", {"cut_m": proximal_m}))
    return out


def folder_name(dose: str) -> str:
    return dose.replace(" ", "-")


def stage_dose(scale, work: Path, ckpts: dict[tuple[str, int], Path], stores: list[Path], split: str,
               evaluate: Callable, ablate: Callable, grid) -> dict[str, tuple[dict, dict]]:
    """Every dose: ``name -> (world -> Table I data, (Bayes label, seed) -> psi ablation data)``;
    each part resumes as the quality benchmark's stages do."""
    bayes = {k: v for k, v in ckpts.items() if _model_of(scale, k[0]) == "bayes-unet-e2"}
    out: dict[str, Any] = {}
    same = same_input_doses(grid)
    for name, changes in doses(grid.length_m, grid.proximal_m):
        if name in same:  # scored once, under the dose it equals (filled in below, in this order)
            out[name] = None
            continue
        t0 = time.perf_counter()
        per_world = evaluate(scale, work, ckpts, stores, sub=f"dose/{split}/{folder_name(name)}",
                             changes={**changes, "fid": False, "ssim": False})
        psi = ablate(scale, work, bayes, stores, split, sub=f"dose-ablate/{folder_name(name)}", changes=changes,
                     only=PSI_ROWS) if bayes else {}
        out[name] = (per_world, psi)
        from _common import emit

        emit("quality", "dose", "wall", round(time.perf_counter() - t0, 1), "s", "evaluate + psi ablations under a dose",
             1, dose=name)
    for name, twin in same.items():
        out[name] = out[twin]
    return out


def same_input_doses(grid) -> dict[str, str]:
    """``{dose: dose with the very same input}``: keeping none of the distal cells (every observed
    cell at or beyond the proximal split withheld) is the cut at the proximal split (every cell
    beyond it withheld) unless a column lies exactly at the split, so it is scored once."""
    if bool((grid.col_distance_m().astype(np.float32) == np.float32(grid.proximal_m)).any()):  # as withhold compares
        return {}
    return {"keep 0": f"cut {grid.proximal_m:g} m"}


def _model_of(scale, label: str) -> str:
    return next(v.model for v in scale.variants if v.label == label)


def _cut_at_proximal(v) -> bool:
    return any(k == "input_cut_m" for k, _ in v.train)


def distal_observed(stores: list[Path], max_samples: int | None) -> dict[str, float]:
    """The fraction of input cells beyond the proximal split that the input observed, per
    modality (``rgb``, ``height``) and per distal bin (``rgb 20-30m`` ...: the bins Table I
    scores), over the scored samples of ``stores`` (the samples Table I scores)."""
    import torch

    from dbff.dataset.store import DatasetStore
    from dbff.dataset.tensors import model_input
    from dbff.dataset.torch_dataset import BevPairDataset
    from dbff.dataset.withhold import observed_fraction
    from dbff.evaluation.scoring import sample_indices
    from dbff.sections import DISTANCE_BINS_M

    seen: dict[str, float] = {}
    n = 0
    for path in stores:
        grid = DatasetStore.open(path).grid
        ds = BevPairDataset(path)
        dist = torch.from_numpy(grid.col_distance_m())
        bins = [(a, b) for a, b in DISTANCE_BINS_M if a >= grid.proximal_m and a < grid.length_m]
        for i in sample_indices(len(ds), max_samples):
            x = model_input(ds[i].input)
            x = x if x.dim() == 4 else x[None]
            parts = {"": observed_fraction(x, dist, grid.proximal_m)}
            parts.update({f" {a:g}-{b:g}m": observed_fraction(x, dist, a, b + 1e-6) for a, b in bins})
            for suffix, frac in parts.items():
                for k, v in frac.items():
                    seen[k + suffix] = seen.get(k + suffix, 0.0) + v
            n += 1
    return {k: round(v / max(n, 1), 6) for k, v in seen.items()}


def distal_bins(ws) -> list[str]:
    """The distance bins beyond the first (``6-20m``, ``20-30m`` at the paper's grid) with scored
    cells, nearest first; the last is the far bin."""
    bins = [g for g in ws.counts["rgb_mae"] if g.endswith("m") and "-" in g and ws.has("rgb_mae", g)]
    return sorted((g for g in bins if float(g.split("-")[0]) > 0), key=lambda g: float(g.split("-")[0]))


def _interval_fields(iv) -> dict:
    return {"value": round(iv.value, 6), "ci": [round(iv.low, 6), round(iv.high, 6)]}


def verdicts(scale, by_dose: dict[str, tuple[dict, dict]], full: tuple[dict, dict], common: dict,
             observed: dict[str, float], psi_verdicts: Callable) -> list[dict]:
    """The near/far bars (see the module doc); ``full``: the full input's Table I data and
    ablations (the quality benchmark's own evaluate and ablate stages)."""
    from dbff.evaluation.evidence import best_of, compare, unit_fields, world_sums
    from dbff.evaluation.fills import FILL_ROWS

    out: list[dict] = []
    proximal_dose = list(by_dose)[-1]  # :func:`doses` ends with the cut at the proximal split
    e2_pairs = _pairs(scale)
    for dose, (per_world, psi) in [(FULL, full), *by_dose.items()]:
        targets = [t for t in ("label", "truth") if all(t in d["tables"] for d in per_world.values())]
        for target in targets:
            ws = world_sums(per_world, target)
            bins = distal_bins(ws)
            far = bins[-1]
            extra = {"dose": dose, "target": target, "distal_observed": observed, "worlds": ws.worlds, **common}
            for bayes, e2 in e2_pairs:
                for record, name in (("rgb_mae", "RGB"), ("height_mae", "height")):
                    iv = compare(ws, bayes, e2, record, far)
                    out.append({"bar": f"{bayes} - {e2}, {name} MAE {far}, {dose}, {target}", "holds": bool(iv.high < 0),
                                **_interval_fields(iv), "want": "< 0", **unit_fields(ws, bayes, e2), **extra})
            if dose == proximal_dose:
                fills = [f for f in FILL_ROWS if f in ws.sums]
                for v in scale.variants:
                    for group in bins:
                        for record, name in (("rgb_mae", "RGB"), ("height_mae", "height")):
                            best = best_of(ws, fills, record, group)
                            iv = compare(ws, v.label, best, record, group)
                            short = best.removeprefix("Baseline (").removesuffix(")")
                            out.append({"bar": f"proximal only: {v.label} - best classical extrapolation ({short}), "
                                               f"{name} MAE {group}, {target}", "holds": bool(iv.high < 0),
                                        **_interval_fields(iv), "want": "< 0", **unit_fields(ws, v.label, best),
                                        "reference": best, "trained_on_proximal_only": _cut_at_proximal(v),
                                        "fills": {f: round(ws.pooled(f, record, group), 6) for f in fills}, **extra})
            for bayes in [v.label for v in scale.variants if v.model == "bayes-unet-e2"]:  # paired or not
                per_seed = {seed: data for (label, seed), data in sorted(psi.items()) if label == bayes}
                if per_seed:
                    for line in psi_verdicts(bayes, per_seed, far, target, common):
                        out.append({**line, "bar": line["bar"].replace(f", {target}", f", {dose}, {target}"),
                                    "dose": dose, "distal_observed": observed})
    return out


def summary(checks: list[dict], picture: str | None = None) -> list[str]:
    """The report's plain answers, from the near/far bars of ``checks`` (each with its interval):
    the predictability bound, the range of psi=0 / intact under every dose, and each filter against
    its UNet/e2 under every dose, at the far bin against the truth (the label where there is none)."""
    nf = [c for c in checks if "dose" in c or c["bar"].startswith("proximal only")]
    if not nf:
        return []
    target = "truth" if any(c.get("target") == "truth" or c["bar"].endswith(", truth") for c in nf) else "label"
    mine = [c for c in nf if c["bar"].endswith(f", {target}")]

    def iv(c: dict) -> str:
        return f"{c['value']:+.4f} [{c['ci'][0]:+.4f}, {c['ci'][1]:+.4f}]{' (holds)' if c['holds'] else ''}"

    out = ["", f"## Near field and far field (against the {target})", "",
           "1. How much does the near field tell about the far field? With the input cut at the proximal split, "
           "each model minus the best classical extrapolation of the same input (< 0: the model predicts more):", ""]
    out += [f"   - {c['bar'].removeprefix('proximal only: ')}: {iv(c)}" for c in mine if c["bar"].startswith("proximal only")]
    out += ["", "2. Does psi matter when the measurement is thin? psi=0 / intact at the far bin, per dose (> 1: the "
            "prediction carries information):", ""]
    out += [f"   - {c['bar']}: {iv(c)}" for c in mine if "psi=0 /" in c["bar"]]
    out += ["", "3. Each filter minus the UNet/e2 of the same training at the far bin, per dose (< 0: the filter is better):", ""]
    out += [f"   - {c['bar']}: {iv(c)}" for c in mine if " - UNet/e2" in c["bar"] and not c["bar"].startswith("proximal only")]
    observed = next((c["distal_observed"] for c in nf if "distal_observed" in c), None)
    if observed:
        out += ["", f"The scored worlds' full input (before any dose) observes these fractions of the distal cells: {observed} "
                "(place another grid on the curve with `python benchmarks/near_far.py STORE ...`)."]
    if picture:
        out += ["", f"![MAE at the far bin under each dose]({picture})"]
    return out


def _pairs(scale) -> list[tuple[str, str]]:
    """Each Bayes variant with the UNet/e2 of the same training (the same ``train`` settings)."""
    e2 = {v.train: v.label for v in scale.variants if v.model == "unet-e2"}
    return [(v.label, e2[v.train]) for v in scale.variants if v.model == "bayes-unet-e2" and v.train in e2]


def plot(by_dose: dict[str, tuple[dict, dict]], full: tuple[dict, dict], scale, path: Path,
         ablation_world_sums: Callable, target: str = "label") -> Path:
    """MAE at 20-30 m (RGB, height) of every model and the best fill under every dose, with each
    model's 95 % interval over worlds x seeds; each Bayes variant with psi=0 dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dbff.evaluation.evidence import world_sums
    from dbff.evaluation.fills import FILL_ROWS
    from dbff.evaluation.stats import paired_difference

    names = [FULL, *by_dose]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, (record, title) in zip(axes, (("rgb_mae", "RGB MAE"), ("height_mae", "height MAE (m)"))):
        lines: dict[str, list[tuple[float, float, float]]] = {}
        for dose in names:
            per_world = (full if dose == FULL else by_dose[dose])[0]
            ws = world_sums(per_world, target)
            far = distal_bins(ws)[-1]
            c = ws.counts[record][far]
            for m in [v.label for v in scale.variants] + ["best fill"]:
                if m == "best fill":
                    fills = [f for f in FILL_ROWS if f in ws.sums]
                    m_row = min(fills, key=lambda f: ws.pooled(f, record, far))
                else:
                    m_row = m
                s = ws.sums[m_row][record][far]
                iv = paired_difference(s, np.zeros_like(s), c)
                lines.setdefault(m, []).append((iv.value, iv.low, iv.high))
            psi = (full if dose == FULL else by_dose[dose])[1]
            for label in dict.fromkeys(k[0] for k in psi if _model_of(scale, k[0]) == "bayes-unet-e2"):
                per_seed = {k[1]: psi[k] for k in sorted(psi) if k[0] == label}
                s, c_psi = ablation_world_sums(per_seed, target, "psi=0", record, far)
                iv = paired_difference(s, np.zeros_like(s), c_psi)
                lines.setdefault(f"{label}, psi=0", []).append((iv.value, iv.low, iv.high))
        x = np.arange(len(names))
        for m, pts in lines.items():
            v = np.array(pts)
            if len(v) != len(names):  # not scored under every dose
                continue
            ax.errorbar(x, v[:, 0], yerr=[v[:, 0] - v[:, 1], v[:, 2] - v[:, 0]], marker="o", capsize=3, label=m,
                        ls=":" if m == "best fill" else "--" if m.endswith("psi=0") else "-")
        ax.set_xticks(x, names, rotation=35, ha="right")
        ax.set_title(f"{title}, {far}, {target}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def near_far_means(stores: list[Path], every: int = 2, n_boot: int = 2000) -> dict[str, dict]:
    """How much a map's near field says about its far field, at the coarsest level: per label map,
    the mean colour (green, on the cells stereo observed) and mean height (on the cells LiDAR
    observed) over the proximal region and over the last distance bin; per quantity the Pearson
    correlation of near and far across maps, with a 95 % bootstrap interval over whole stores
    (worlds), and the spread of the far mean. Descriptive: the statistic a real log (e.g. TartanDrive
    2.0 through :mod:`dbff.sources`) can be compared with."""
    from dbff.dataset.store import DatasetStore
    from dbff.sections import DISTANCE_BINS_M

    rows: list[tuple[int, float, float, float, float]] = []  # store, near green, far green, near height, far height
    for k, path in enumerate(stores):
        st = DatasetStore.open(path)
        dist = st.grid.col_distance_m()
        lo, hi = DISTANCE_BINS_M[-1]
        near, far = dist < st.grid.proximal_m, (dist >= lo) & (dist <= hi)
        for i in range(0, st.n, every):
            lab = st.read_layers("label", i)
            g = np.where(lab["mask_stereo"], lab["rgb_u8"][1] / 255.0, np.nan)
            h = np.where(lab["mask_lidar"], lab["height_m"], np.nan)
            with np.errstate(invalid="ignore"):
                rows.append((k, *(float(np.nanmean(a[:, c])) for a in (g, h) for c in (near, far))))
    a = np.array(rows)
    a = a[np.isfinite(a).all(1)]
    rng = np.random.default_rng(0)
    out = {"maps": int(len(a)), "worlds": len(stores), "far_bin": f"{DISTANCE_BINS_M[-1][0]:g}-{DISTANCE_BINS_M[-1][1]:g}m"}
    for name, (n, f) in (("green", (1, 2)), ("height_m", (3, 4))):
        boot = []
        for _ in range(n_boot):
            pick = np.concatenate([a[a[:, 0] == w] for w in rng.integers(0, len(stores), len(stores))])
            if len(pick) > 2 and pick[:, n].std() > 0 and pick[:, f].std() > 0:
                boot.append(np.corrcoef(pick[:, n], pick[:, f])[0, 1])
        out[name] = {"corr": round(float(np.corrcoef(a[:, n], a[:, f])[0, 1]), 3),
                     "ci": [round(float(q), 3) for q in np.percentile(boot, [2.5, 97.5])],
                     "far_std": round(float(a[:, f].std()), 4), "far_minus_near_std": round(float((a[:, f] - a[:, n]).std()), 4)}
    return out


if __name__ == "__main__":  # where a store lies on the dose curve: python benchmarks/near_far.py STORE ... [--samples N]
    import argparse
    import json
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    p = argparse.ArgumentParser(description="The fraction of distal input cells the stores' inputs observe, per modality "
                                            "and distance bin, over evenly spread samples (the distal_observed of the near/far lines), "
                                            "and how a label map's near-field means correlate with its far-field means.")
    p.add_argument("stores", nargs="+", type=Path)
    p.add_argument("--samples", type=int, default=8, help="samples per store (evenly spread)")
    a = p.parse_args()
    print(json.dumps({"stores": [s.name for s in a.stores], "samples_per_store": a.samples,
                      "distal_observed": distal_observed(a.stores, a.samples), "near_far_means": near_far_means(a.stores)}))
