"""`dbff cluster` over a store: samples read in a lateral band, the clustering of a checkpoint's
encoder, the cluster figure, ``clusters.json`` / ``clusters.md`` and the config next to them."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from dbff.config import atomic_write_text, to_dict, write_config
from dbff.downstream.clustering import RANDOM, ROWS, ClusterResult, Sample, baseline_methods, cluster_samples, reconstruction_input
from dbff.downstream.sections import ClusterConfig
from dbff.errors import InputError

log = logging.getLogger(__name__)


def cluster_store(
    ckpt: str | Path,
    store_path: str | Path,
    out: str | Path,
    cfg: ClusterConfig | None = None,
    progress: bool = True,
) -> ClusterResult:
    """Cluster a ``dbff train`` checkpoint's encoder stages on samples of a store; writes
    ``clusters.png``, ``clusters.json``, ``clusters.md`` and ``config.yaml`` into ``out``."""
    from dbff.dataset.store import DatasetStore
    from dbff.dataset.tensors import model_input
    from dbff.dataset.torch_dataset import BevPairDataset
    from dbff.hardware import resolve_precision
    from dbff.inference.checkpoints import grid_mismatch, load_checkpoint

    cfg = cfg or ClusterConfig()
    device = torch.device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    log.info("precision of the encoders: %s", precision.describe())
    loaded = load_checkpoint(ckpt, map_location=device)
    store = DatasetStore.open(store_path)
    mismatch = grid_mismatch(loaded.grid, to_dict(store.grid)) if loaded.grid else None
    if mismatch:
        log.warning("%s: %s (clustering %s)", ckpt, mismatch, store_path)
    ds = BevPairDataset(store_path, with_truth=store.with_truth)
    if len(ds) == 0:
        raise InputError(f"{store_path}: no complete samples to cluster")
    pick = _pick_samples(ds, cfg, store_path)
    baselines = (baseline_methods(loaded.model, cfg.seed, cfg.random_seeds) if cfg.baselines and store.with_truth
                 else [])
    band = band_rows(store.grid.shape[0], cfg.rows)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision.bf16):
        result = cluster_samples(loaded.model, _StoreSamples(ds, pick, device, band), cfg, baselines=baselines,
                                 progress=progress)
        first = _cut_pair(ds[pick[0]], band)
        with torch.no_grad():
            recon = reconstruction_input(loaded.model, model_input(first.input).to(device))[0].cpu()
    if result.ari_cells and not any(n for masks in result.ari_cells.values() for n in masks.values()):
        raise InputError(f"{store_path}: no cell of a known class was observed in the {len(pick)} samples clustered; "
                         "there is nothing to score the clusters on")
    result.model = loaded.name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shown = dataclasses.replace(store.grid, width_m=(band.stop - band.start) * store.grid.res_m)  # centred band
    result.paths.append(save_cluster_figure(
        result, _row_pictures(first, recon), shown, out / "clusters.png",
        title=f"{loaded.name} (step {loaded.step}) on {Path(store_path).name}, sample {result.slots[0]}: "
              f"k-means (k={cfg.k}) per encoder stage",
    ))
    _write_outputs(result, out, ckpt, store_path, loaded.step, cfg, precision)
    log.info("clustered %d samples in %.1f s; wrote %s", len(result.slots), result.seconds, out)
    return result


def _pick_samples(ds, cfg: ClusterConfig, store_path: str | Path) -> list[int]:
    """``max_samples`` dataset indices spread evenly over the store, ``cfg.index``'s sample first
    (the one the figure shows)."""
    pick = sorted(set(np.linspace(0, len(ds) - 1, min(cfg.max_samples, len(ds))).round().astype(int).tolist()))
    if cfg.index is not None:
        where = np.nonzero(ds.slots == cfg.index)[0]
        if not where.size:
            raise InputError(f"{store_path}: sample {cfg.index} is not a complete sample of the store")
        pick = [int(where[0]), *(p for p in pick if p != int(where[0]))]
    return pick


def _write_outputs(result: ClusterResult, out: Path, ckpt: str | Path, store_path: str | Path, step: int,
                   cfg: ClusterConfig, precision) -> None:
    """``clusters.json``, ``clusters.md`` and ``config.yaml`` (the figure is already written)."""
    data = {**result.to_json(), "checkpoint": str(ckpt), "store": str(store_path), "step": step,
            "config": {**to_dict(cfg), "precision": precision.value}, "precision": precision.describe()}
    atomic_write_text(out / "clusters.json", json.dumps(data, indent=1))
    atomic_write_text(out / "clusters.md", render_markdown(result))
    write_config({"cluster": {**to_dict(cfg), "precision": precision.value}, "checkpoint": str(ckpt),
                  "store": str(store_path)}, out / "config.yaml",
                 extra={"command": "dbff cluster", "precision": precision.describe()})
    result.paths += [out / "clusters.json", out / "clusters.md", out / "config.yaml"]


def band_rows(H: int, rows: int | None) -> slice:
    """The lateral rows used of an ``H``-row map: all, or ``rows`` centred on the ego row."""
    if rows is None or rows >= H:
        return slice(0, H)
    r0 = (H - rows) // 2
    return slice(r0, r0 + rows)


def _cut_pair(pair, band: slice):
    """``pair`` (a :class:`dbff.dataset.torch_dataset.BevPair`) with its maps cut to the lateral rows ``band``
    (every map tensor has its rows in dimension -2)."""

    def cut(layers):
        if layers is None:
            return None
        return dataclasses.replace(layers, **{f.name: getattr(layers, f.name)[..., band, :]
                                              for f in dataclasses.fields(layers)})

    return dataclasses.replace(pair, input=cut(pair.input), label=cut(pair.label), truth=cut(pair.truth))


class _StoreSamples:
    """Samples ``pick`` of a dataset cut to the rows ``band``, read afresh on every iteration (one
    map in memory at a time)."""

    def __init__(self, ds, pick: Sequence[int], device: torch.device, band: slice = slice(None)) -> None:
        self.ds, self.pick, self.device, self.band = ds, list(pick), device, band

    def __len__(self) -> int:
        return len(self.pick)

    def __iter__(self) -> Iterator[Sample]:
        from dbff.dataset.tensors import model_input

        for k in self.pick:
            pair = _cut_pair(self.ds[k], self.band)
            x = {"input": model_input(pair.input).to(self.device), "label": model_input(pair.label).to(self.device)}
            yield Sample(slot=int(self.ds.slots[k]), x=x, cls=pair.truth.cls if pair.truth is not None else None)


def _row_pictures(pair, recon_x: torch.Tensor) -> dict[str, np.ndarray]:
    """``(H, W, 3)`` RGB picture per row (holes grey) for the figure's first column."""
    from dbff.dataset.tensors import to_rgb
    from dbff.viz.figures import rgb_image

    def pic(layers) -> np.ndarray:
        rgb_u8 = (layers.rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        return rgb_image(rgb_u8, layers.mask_stereo.numpy())

    rec = (to_rgb(recon_x[None, :4])[0] * 255).round().to(torch.uint8).numpy()
    return {"input": pic(pair.input), "label": pic(pair.label), "reconstruction": rgb_image(rec, None)}


def save_cluster_figure(result: ClusterResult, pictures: dict[str, np.ndarray], grid, path: Path,
                        title: str = "") -> Path:
    """The paper's figure for the first sample: one row per kind (input, label, reconstruction),
    the RGB map, then one column per encoder stage with its cluster map upsampled to the grid
    (one colour per cluster id, the same in every row)."""
    from dbff.viz.figures import _extent, _plt, _save

    plt = _plt()
    n_st = len(result.stages)
    cmap = plt.get_cmap("tab10" if result.k <= 10 else "tab20", result.k)
    fig, axes = plt.subplots(len(ROWS), n_st + 1, figsize=(2.9 * (n_st + 1), 1.0 + 2.6 * len(ROWS) * max(
        grid.width_m / grid.length_m, 0.35)), squeeze=False, constrained_layout=True)
    for i, row in enumerate(ROWS):
        ax = axes[i, 0]
        ax.imshow(pictures[row], extent=_extent(grid), interpolation="nearest", aspect="auto")
        ax.set_title(f"{row} (RGB)", fontsize=9)
        ax.set_ylabel("lateral (m)", fontsize=8)
        for j, st in enumerate(result.stages):
            ax = axes[i, j + 1]
            lab = result.upsampled("trained", row, 0, st.stage).numpy()
            ax.imshow(lab, extent=_extent(grid), cmap=cmap, vmin=-0.5, vmax=result.k - 0.5, interpolation="nearest",
                      aspect="auto")
            note = ""
            if row == "input":
                note = f"\nnoisy clusters: {st.noisy_share_input:.0%} of cells"
            elif row == "reconstruction":
                note = f"\nin noisy clusters: {st.noisy_share_reconstruction:.0%}"
            ax.set_title(f"stage {st.stage} ({st.channels} ch, 1/{st.factor}){note}", fontsize=8)
        for ax in axes[i]:
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("forward (m)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def render_markdown(result: ClusterResult) -> str:
    """``clusters.md``: the noisy-cluster shares per stage and the stage-1 ARI comparison."""
    lines = [
        f"# Stage-wise clustering: {result.model}, k = {result.k}, samples {result.slots}",
        "",
        "Noisy clusters: clusters holding under 5 % of the label row's cells; the share of each row's "
        "cells in them (grid cells, clusters upsampled to the grid).",
        "",
        "| stage | channels | resolution | noisy clusters | input cells in them | reconstruction cells in them |"
        + (" ARI input | ARI label | ARI reconstruction |" if result.stages and result.stages[0].ari else ""),
        "|---:|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if result.stages and result.stages[0].ari else ""),
    ]
    for s in result.stages:
        line = (f"| {s.stage} | {s.channels} | 1/{s.factor} | {len(s.noisy_clusters)} | {s.noisy_share_input:.1%} "
                f"| {s.noisy_share_reconstruction:.1%} |")
        if s.ari:
            line += "".join(f" {s.ari[r]:.3f} |" for r in ROWS)
        lines.append(line)
    if result.ari_stage1:
        n_rand = len(result.ari_random_seeds.get("observed", []))
        n_km = len(result.ari_kmeans_seeds.get("observed", {}).get("trained", []))
        lines += [
            "",
            "Stage-1 clusters against the true terrain classes (adjusted Rand index; 0 = chance, 1 = the same "
            "partition). Scored per row: the cells of known class that the row's map observed in RGB and height "
            "(the dense reconstruction: every known cell), the same cells for every method; beside it, every cell "
            f"of known class (holes included). Every value is the mean over {n_km} k-means seeds; {RANDOM}: also "
            f"over {n_rand} randomly initialised encoders.",
            "",
            "| features clustered | " + " | ".join(f"{r} (observed)" for r in ROWS) + " | "
            + " | ".join(f"{r} (all known)" for r in ROWS) + " |",
            "|---|" + "---:|" * (2 * len(ROWS)),
            *(f"| {m} | " + " | ".join(f"{v[r]:.3f}" for r in ROWS) + " | "
              + " | ".join(f"{result.ari_stage1_known[m][r]:.3f}" for r in ROWS) + " |"
              for m, v in result.ari_stage1.items()),
        ]
        if n_km > 1:
            lines.append("| trained, per k-means seed | " + " | ".join(
                " / ".join(f"{v[r]:.3f}" for v in result.ari_kmeans_seeds[kind]["trained"]) for kind in ("observed", "known")
                for r in ROWS) + " |")
        if n_rand > 1:
            lines.append(f"| {RANDOM}, per encoder | " + " | ".join(
                " / ".join(f"{v[r]:.3f}" for v in result.ari_random_seeds[kind]) for kind in ("observed", "known")
                for r in ROWS) + " |")
        if result.ari_cells:
            lines.append("| cells scored | " + " | ".join(f"{result.ari_cells[kind][r]:,}" for kind in ("observed", "known")
                                                         for r in ROWS) + " |")
    lines += _common_cells_table(result)
    return "\n".join(lines) + "\n"


def _common_cells_table(result: ClusterResult) -> list[str]:
    """Every row and method on one cell set, with the spread over samples and the intervals."""
    if not result.ari_common_per_sample:
        return []
    n_cells = result.ari_cells.get("common", {}).get("input", 0)
    out = ["", f"On one common cell set for every row and method ({n_cells:,} cells of known class that both the "
           "input and the label observed): stage-1 ARI per sample, mean ± standard deviation over the "
           f"{len(result.slots)} samples (first k-means seed), and the trained encoder minus each baseline with a "
           "95 % bootstrap interval over samples.", "",
           "| features clustered | " + " | ".join(ROWS) + " |", "|---|" + "---:|" * len(ROWS)]
    for m, rows in result.ari_common_per_sample.items():
        cells = []
        for r in ROWS:
            v = np.asarray(rows[r], float)
            v = v[np.isfinite(v)]
            cells.append(f"{v.mean():.3f} ± {v.std(ddof=1):.3f}" if v.size > 1 else "–")
        out.append(f"| {m} | " + " | ".join(cells) + " |")
    for other in (m for m in result.ari_common_per_sample if m != "trained"):
        cells = []
        for r in ROWS:
            d = result.ari_common_vs.get(r, {}).get(other)
            cells.append(f"{d['value']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]" if d else "–")
        out.append(f"| trained − {other} | " + " | ".join(cells) + " |")
    return out
