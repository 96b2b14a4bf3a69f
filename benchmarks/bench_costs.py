"""Cost labels on labelled simulated stores: mean cost by true terrain class and driven speed, and the label bars.

For each store (``--stores``, labelled by ``dbff costmap label``; default: a small one built here
through the command line: ``dbff simulate`` of an 80 m drive, ``dbff generate`` on a 20 m x 6 m,
4 cm grid, then :func:`dbff.downstream.costs.label_store`) :func:`dbff.downstream.costs.cost_by_class` gives the mean
cost of the labelled cells by true class (``truth/cls``) and speed stratum (0-4, 4-8, > 8 m/s);
several stores are pooled by summing each class's cost and cell counts. Printed as JSON lines:

* ``mean_cost`` per class x stratum (``n`` = labelled cells; a ground cell counts once per
  sample whose map labels it);
* ``rough_minus_trail`` per rough class (rocks, bushes) and stratum, and ``speed_matched``: the
  stratum differences weighted by the rough class's cells per stratum, so a class driven faster
  than the trail does not win on speed alone. Bar: > 0 in every stratum where both were driven;
* ``fast_minus_slow`` per class: mean cost at > 8 m/s minus at 0-4 m/s on that class. Bar: > 0;
  ``fast_minus_mid``: > 8 minus 4-8 m/s (stores sampled only after 4 s of driving, such as the
  quality benchmark's, label no 0-4 m/s ground);
* ``not_measured`` for each bar input with no labelled cells (the simulated vehicle follows the
  trail centreline, so bushes, which the world places off the trail, are never driven over).

    python benchmarks/bench_costs.py                            # builds a small store (~3 min)
    python benchmarks/bench_costs.py --smoke                    # 40 m drive
    python benchmarks/bench_costs.py --stores data/sim*.zarr    # existing labelled stores
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, parser  # noqa: E402
from dbff.downstream.costs import cost_by_class, speed_bin_names  # noqa: E402

BENCH = "costs"
ROUGH = ("rocks", "bushes")
PRESET = """\
grid: {{length_m: 20.0, width_m: 6.0, res_m: 0.04, proximal_m: 4.0}}
sim:
  name: bench
  seed: {seed}
  length_m: {length}
  stereo: {{decimation: 4}}
  velodyne: {{n_azimuth: 600}}
fusion: {{past_s: 0.5, future_m: 21.0, sample_every_frames: 3}}
"""
"""Starts sampling 0.5 s into the drive, so the slow start (0-4 m/s) is labelled too."""


def _dbff(*args: object) -> None:
    res = subprocess.run([sys.executable, "-m", "dbff", *map(str, args)], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"dbff {' '.join(map(str, args[:1]))} failed:\n{res.stderr[-2000:]}")


def build_store(folder: Path, seed: int, length_m: float) -> Path:
    """Simulate, generate and label a small store; returns its path."""
    from dbff.downstream.costs import label_store

    preset = folder / "bench.yaml"
    preset.write_text(PRESET.format(seed=seed, length=length_m))
    run, store = folder / "run", folder / "bench.zarr"
    t0 = time.perf_counter()
    _dbff("simulate", "--preset", preset, "--out", run)
    _dbff("generate", run, "--preset", preset, "--out", store)
    t1 = time.perf_counter()
    label_store(store, runs=[run], progress=False)
    emit(BENCH, "build", "wall_s", round(t1 - t0, 1), "s", "dbff simulate + generate", 1, length_m=length_m, seed=seed)
    emit(BENCH, "build", "label_s", round(time.perf_counter() - t1, 1), "s", "label_store", 1)
    return store


def pooled(stores: list[Path], max_samples: int | None) -> dict[str, dict[str, dict[str, Any]]]:
    """``{class: {stratum or "all": {"mean", "cells"}}}`` pooled over ``stores``."""
    sums: dict[tuple[str, str], list[float]] = {}
    for path in stores:
        t0 = time.perf_counter()
        res = cost_by_class(path, max_samples=max_samples)
        emit(BENCH, "cost_by_class", "wall_s", round(time.perf_counter() - t0, 2), "s", "cost_by_class", res["samples"],
             store=str(path))
        for cls, entry in res["classes"].items():
            for b, v in entry.items():
                acc = sums.setdefault((cls, b), [0.0, 0])
                if v["cells"]:
                    acc[0] += v["mean"] * v["cells"]
                    acc[1] += v["cells"]
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (cls, b), (s, n) in sums.items():
        out.setdefault(cls, {})[b] = {"mean": s / n if n else None, "cells": int(n)}
    return out


def bars(table: dict[str, dict[str, dict[str, Any]]], stores: list[str]) -> None:
    """Emit the class table and the two bar checks."""
    bins = speed_bin_names()
    for cls, entry in sorted(table.items()):
        for b in ["all", *bins]:
            v = entry.get(b, {"mean": None, "cells": 0})
            emit(BENCH, "labels", "mean_cost", None if v["mean"] is None else round(v["mean"], 4), "cost",
                 "labelled cells by true class x driven speed", v["cells"], cls=cls, speed=b)

    def mean(cls: str, b: str) -> tuple[float | None, int]:
        v = table.get(cls, {}).get(b)
        return (v["mean"], v["cells"]) if v and v["cells"] else (None, 0)

    for cls in ROUGH:
        if not mean(cls, "all")[1]:
            emit(BENCH, "bar_rough_above_trail", "not_measured", None, "", "no labelled cells of the class", 0, cls=cls,
                 why="never driven over in these stores (the simulated vehicle follows the trail centreline)"
                 if cls == "bushes" else "no labelled cells")
            continue
        diffs, weights = [], []
        for b in bins:
            (r, nr), (t, nt) = mean(cls, b), mean("trail", b)
            if nr and nt:
                diffs.append(r - t)
                weights.append(nr)
            emit(BENCH, "bar_rough_above_trail", "rough_minus_trail", None if not (nr and nt) else round(r - t, 4),
                 "cost", "mean cost of the class minus trail, same speed stratum", nr, cls=cls, speed=b,
                 rough=None if r is None else round(r, 4), trail=None if t is None else round(t, 4), trail_cells=nt,
                 holds=None if not (nr and nt) else bool(r > t))
        matched = sum(d * w for d, w in zip(diffs, weights)) / sum(weights) if weights else None
        emit(BENCH, "bar_rough_above_trail", "speed_matched", None if matched is None else round(matched, 4), "cost",
             "stratum differences weighted by the class's cells per stratum", sum(weights), cls=cls,
             holds=None if matched is None else bool(all(d > 0 for d in diffs)), strata=len(diffs), stores=stores)
    fast = bins[-1]
    # The bar compares > 8 with 0-4 m/s; > 8 with 4-8 m/s is printed too (stores sampled only once
    # the vehicle is moving, like the quality stores with 4 s of past, label no 0-4 m/s ground).
    for slow, metric in ((bins[0], "fast_minus_slow"), (bins[1], "fast_minus_mid")):
        for cls in sorted(table):
            (s, ns), (f, nf) = mean(cls, slow), mean(cls, fast)
            emit(BENCH, "bar_fast_above_slow", metric, None if not (ns and nf) else round(f - s, 4), "cost",
                 f"mean cost at {fast} m/s minus at {slow} m/s, same class", min(ns, nf), cls=cls,
                 slow=None if s is None else round(s, 4), fast=None if f is None else round(f, 4), slow_cells=ns,
                 fast_cells=nf, holds=None if not (ns and nf) else bool(f > s))


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--stores", type=Path, nargs="+", help="labelled simulated stores (default: build one)")
    p.add_argument("--length", type=float, default=80.0, help="drive length (m) of the store built here")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-samples", type=int, default=None, help="at most N samples per store, evenly spread")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        stores = a.stores or [build_store(Path(tmp), a.seed, 40.0 if a.smoke else a.length)]
        bars(pooled(stores, a.max_samples), [str(s) for s in stores])


if __name__ == "__main__":
    main()
