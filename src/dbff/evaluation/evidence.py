"""Comparisons over independent units: whole held-out worlds crossed with training seeds.

Maps scored along one drive overlap (sampled every few metres, 30 m long each), so their errors
are not independent and a bootstrap over maps is too narrow. Here every comparison first sums a
column's errors and cells over each world's maps, then resamples the worlds (all of a world's
maps together: a cluster bootstrap) and, crossed with them, each method's training seeds
(:func:`dbff.evaluation.stats.paired_bootstrap` with one world per unit). A pooled MAE is
unchanged by this (it is the same ratio of sums); only the interval widens to what the number
of independent worlds supports.

Inputs are Table I data (``table1.json`` of :func:`dbff.evaluation.table1.evaluate`), one per
world, whose rows are named ``<method> #<seed>`` for trained methods (seeds of one method are
stacked) and plainly for the baselines (one "seed").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from dbff.evaluation.stats import Interval, paired_difference, paired_ratio


def split_seed(row: str) -> tuple[str, int | None]:
    """``"UNet #2"`` -> ``("UNet", 2)``; a row without a seed -> ``(row, None)``."""
    base, sep, seed = row.rpartition(" #")
    if sep and seed.isdigit():
        return base, int(seed)
    return row, None


@dataclass
class WorldSums:
    """Per-world sums of one target's Table I columns.

    ``sums[method][record][group]`` is ``(S, W)``: the summed error (or SSIM) of each of the
    method's ``S`` seeds (in ``seeds[method]`` order) on each of the ``W`` worlds;
    ``counts[record][group]`` is ``(W,)``: the cells scored there (shared by every method, as the
    cells come from the target)."""

    worlds: list[str]
    sums: dict[str, dict[str, dict[str, np.ndarray]]] = field(default_factory=dict)
    counts: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    seeds: dict[str, list[int | None]] = field(default_factory=dict)
    samples: int = 0
    """Maps scored, over all worlds (for the record; the unit is the world)."""

    def pooled(self, method: str, record: str, group: str) -> float:
        """The method's pooled mean over all worlds, averaged over its seeds."""
        c = self.counts[record][group].sum()
        return float(self.sums[method][record][group].sum(axis=1).mean() / c) if c else float("nan")

    def has(self, record: str, group: str) -> bool:
        """Whether any world scored a cell in this column."""
        return group in self.counts.get(record, {}) and self.counts[record][group].sum() > 0


def world_sums(per_world: Mapping[str, dict], target: str = "label") -> WorldSums:
    """:class:`WorldSums` of ``target`` from each world's Table I data (``world -> table1.json``)."""
    out = WorldSums(worlds=list(per_world))
    seen: dict[str, int] = {}
    for w, data in enumerate(per_world.values()):
        table = data["tables"][target]
        out.samples += table["samples"]
        by_method: dict[str, dict[int | None, dict]] = {}
        for row, r in table["rows"].items():
            base, seed = split_seed(row)
            by_method.setdefault(base, {})[seed] = r["per_sample"]
        for base, per_seed in by_method.items():
            seen[base] = seen.get(base, 0) + 1
            seeds = sorted(per_seed, key=lambda s: -1 if s is None else s)
            if out.seeds.setdefault(base, seeds) != seeds:
                raise ValueError(f"{base}: seeds {seeds} in world {out.worlds[w]}, {out.seeds[base]} in the others")
            for record, groups in per_seed[seeds[0]].items():
                for group in groups:
                    arr = [np.asarray(per_seed[s][record][group], float).reshape(-1, 2) for s in seeds]
                    col = out.sums.setdefault(base, {}).setdefault(record, {}).setdefault(
                        group, np.zeros((len(seeds), len(per_world))))
                    col[:, w] = [a[:, 0].sum() for a in arr]
                    counts = out.counts.setdefault(record, {}).setdefault(group, np.zeros(len(per_world)))
                    counts[w] = arr[0][:, 1].sum()
    missing = {m: len(per_world) - n for m, n in seen.items() if n != len(per_world)}
    if missing:
        raise ValueError(f"rows missing from some worlds (method: worlds without it): {missing}")
    return out


def world_sums_of_samples(per_sample: Sequence, samples_per_world: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``(sum, cells)`` per world from per-sample ``[sum, cells]`` rows laid out world after world."""
    arr = np.asarray(per_sample, float).reshape(-1, 2)
    if arr.shape[0] != sum(samples_per_world):
        raise ValueError(f"{arr.shape[0]} samples, but the worlds hold {sum(samples_per_world)}")
    edges = np.cumsum([0, *samples_per_world])
    return (np.array([arr[a:b, 0].sum() for a, b in zip(edges[:-1], edges[1:])]),
            np.array([arr[a:b, 1].sum() for a, b in zip(edges[:-1], edges[1:])]))


def compare(ws: WorldSums, a: str, b: str, record: str, group: str, ratio: bool = False,
            n_boot: int = 4000, seed: int = 0) -> Interval:
    """``a - b`` (or ``a / b``) of pooled means with a 95 % cluster bootstrap interval over
    worlds, crossed with each method's seeds (independently: different networks)."""
    f = paired_ratio if ratio else paired_difference
    return f(ws.sums[a][record][group], ws.sums[b][record][group], ws.counts[record][group], n_boot=n_boot, seed=seed)


def best_of(ws: WorldSums, candidates: Sequence[str], record: str, group: str, higher_is_better: bool = False) -> str:
    """The candidate with the best pooled value in one column (the bar a model must clear)."""
    scored = {c: ws.pooled(c, record, group) for c in candidates if c in ws.sums}
    scored = {c: v for c, v in scored.items() if np.isfinite(v)}
    if not scored:
        raise ValueError(f"no candidate among {list(candidates)} was scored in {record} / {group}")
    return (max if higher_is_better else min)(scored, key=scored.get)


def unit_fields(ws: WorldSums, *methods: str) -> dict:
    """What a results line says about its resampling unit."""
    n_seeds = [len(ws.seeds[m]) for m in methods]
    return {"unit": "world x seed" if max(n_seeds) > 1 else "world", "n_independent": len(ws.worlds),
            "n_worlds": len(ws.worlds), "n_seeds": n_seeds if len(n_seeds) > 1 else n_seeds[0],
            "n_samples": ws.samples}
