"""``dbff show``: read a store (and its source run) and draw the pictures that make the paper's point.

Writes into the output folder:

* ``panels_<i>.png``: input / label / truth, RGB and height, of sample ``i``;
* ``zoom_<i>.png``: native-resolution 3 m x 3 m RGB crops near and far;
* ``range_profile.png`` (+ ``range_profile.json``): observed fraction and error against the
  truth versus forward distance, input vs label, over evenly spread samples;
* ``attribution_<i>.png``: the same stereo points of sample ``i``'s label rasterised with Avg,
  IDW-Avg and Closest (needs the source run: recorded in the store, or ``--run``);
* ``config.yaml``: what was drawn, from which store, with which options.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from dbff.config import atomic_write_text, write_config
from dbff.errors import InputError

log = logging.getLogger(__name__)


def read_sample(store, slot: int) -> dict[str, dict[str, np.ndarray]]:
    """Input, label (and truth) layers of one complete sample, keyed by field name (:mod:`dbff.layers`)."""
    if not 0 <= slot < store.n:
        raise InputError(f"{store.path}: sample index {slot} out of range [0, {store.n})")
    if not store.complete_mask()[slot]:
        done = store.complete_indices()
        hint = f"complete samples: {done[:10].tolist()}{' ...' if len(done) > 10 else ''}" if len(done) else "none is complete yet"
        raise InputError(f"{store.path}: sample {slot} is not complete ({hint}); rerun `dbff generate` to finish it")
    store.check_chunks([slot])
    maps = {s: store.read_layers(s, slot) for s in ("input", "label")}
    if store.with_truth:
        maps["truth"] = store.read_layers("truth", slot)
    return maps


def show_store(
    store_path: Path,
    out: Path,
    index: int = 0,
    max_samples: int = 50,
    run_path: Path | None = None,
    device: str = "cpu",
) -> list[Path]:
    """Draw sample ``index`` and the store-wide range profile; see the module docstring."""
    from dbff.dataset.store import DatasetStore
    from dbff.viz import figures

    if max_samples < 1:
        raise InputError(f"--max-samples {max_samples}: the range profile needs at least 1 sample")
    store = DatasetStore.open(store_path)
    grid = store.grid
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    maps = read_sample(store, index)
    meta = store.read_meta(index)
    run_name = store.run_names[int(meta["run_index"])]
    title = f"{run_name}, sample {index}: t = {float(meta['time']):.1f} s, speed {float(meta['speed']):.1f} m/s"
    written.append(figures.save_panels(maps, grid, out / f"panels_{index}.png", title=title))
    written.append(figures.save_zoom(maps, grid, out / f"zoom_{index}.png"))

    pick, profile_files = _store_range_profile(store, store_path, out, max_samples)
    written.extend(profile_files)

    run_paths = store.run_paths
    src = run_path or (Path(run_paths[int(meta["run_index"])]) if run_paths else None)
    if src is not None and Path(src).exists():
        try:
            written.append(_attribution(store, index, Path(src), maps.get("truth"), out, device))
        except InputError as e:
            if run_path is not None:  # the user named this run: say it is the wrong one
                raise
            log.warning("attribution figure skipped: the recorded source run has changed: %s", e)
    else:
        log.warning("attribution figure skipped: source run %s not found (pass --run)", src)

    write_config(
        {"store": str(store_path), "index": index, "max_samples": max_samples, "run": str(src) if src else None,
         "device": device, "samples_in_profile": [int(i) for i in pick]},
        out / "config.yaml",
        extra={"command": "dbff show"},
    )
    written.append(out / "config.yaml")
    return written


def _store_range_profile(store, store_path: Path, out: Path, max_samples: int) -> tuple[np.ndarray, list[Path]]:
    """The range profile of up to ``max_samples`` complete samples, evenly spread: its figure and
    JSON under ``out``; returns the sample indices used and the files written."""
    from rich.progress import track

    from dbff.viz import figures
    from dbff.viz.profile import paper_problem_summary, range_profile

    grid = store.grid
    done = store.complete_indices()
    pick = done[np.unique(np.linspace(0, len(done) - 1, min(max_samples, len(done))).round().astype(int))]
    profile = range_profile(
        (read_sample(store, int(i)) for i in track(pick, description="range profile", transient=True)), grid
    )
    figure = figures.save_range_profile(profile, out / "range_profile.png", title=str(store_path),
                                        proximal_m=grid.proximal_m)
    summary = paper_problem_summary(profile, grid)
    atomic_write_text(out / "range_profile.json", json.dumps({"summary": summary, "per_bin": profile.to_dict()}, indent=1))
    return pick, [figure, out / "range_profile.json"]


def attribution_maps(
    store, index: int, run_path: Path, device: str = "cpu", which: str = "label"
) -> dict[str, dict[str, np.ndarray]]:
    """RGB of sample ``index`` from the same stereo points (of its ``label`` or ``input`` window)
    with each attribution strategy.

    The label is the default: it holds every view of a cell, near and far, which is where the
    strategies differ (the paper's figure compares label-making strategies)."""
    import dataclasses

    from dbff.config import from_dict
    from dbff.fusion.mapping import LocalMapper, MapperConfig
    from dbff.fusion.pairs import PairBuilder
    from dbff.fusion.plan import plan_samples
    from dbff.sections import FusionConfig
    from dbff.sources import open_run

    run = open_run(run_path)
    fusion_cfg = from_dict(FusionConfig, store.attrs["fusion"])
    base_cfg = from_dict(MapperConfig, store.attrs["mapper"])
    meta = store.read_meta(index)
    plan = {p.index: p for p in plan_samples(run, fusion_cfg, store.grid)}
    sample = plan.get(int(meta["frame_index"]))
    if sample is None:
        raise InputError(f"{run_path}: sample {index} (clock index {int(meta['frame_index'])}) is not in this run's plan")
    from dbff.fusion.pairs import pose7

    here, stored = pose7(run.poses, sample.t), np.asarray(meta["pose"], float)
    if not np.allclose(here[:3], stored[:3], atol=1e-3):
        raise InputError(f"{run_path}: not the run sample {index} of {store.path} was made from (its pose there is "
                         f"{np.round(here[:3], 3).tolist()} m, the store's {np.round(stored[:3], 3).tolist()} m); pass --run "
                         "with the run the store was generated from")
    builder = PairBuilder(run, LocalMapper(store.grid, base_cfg, device=device), fusion_cfg)
    clouds = builder.clouds(sample)
    cloud = clouds.label if which == "label" else clouds.input
    out = {}
    for name, strategy in (("Avg", "avg"), ("IDW-Avg", "idw"), ("Closest", "closest")):
        cfg = dataclasses.replace(base_cfg, rgb_strategy=strategy, rgb_source="stereo")
        m = LocalMapper(store.grid, cfg, device=device)(cloud, clouds.ego).to("cpu")
        out[name] = {"rgb_u8": m.rgb_u8.numpy(), "height_m": m.height_m.numpy(), "mask_stereo": m.mask_stereo.numpy()}
    return out


def _attribution(store, index: int, run_path: Path, truth, out: Path, device: str) -> Path:
    from dbff.viz import figures

    maps = attribution_maps(store, index, run_path, device)
    notes = {}
    if truth is not None:
        for name, m in maps.items():
            mask = m["mask_stereo"]
            diff = np.abs(m["rgb_u8"].astype(np.float64) - truth["rgb_u8"].astype(np.float64)).mean(0) / 255.0
            mae = float(diff[mask].mean()) if mask.any() else float("nan")
            notes[name] = f"RGB MAE vs truth {mae:.4f}, detail kept {detail_ratio(m['rgb_u8'], truth['rgb_u8'], mask):.0%}"
        maps = {**maps, "truth": truth}
    return figures.save_attribution(maps, store.grid, out / f"attribution_{index}.png", notes=notes)


def detail_ratio(rgb_u8: np.ndarray, truth_rgb_u8: np.ndarray, mask: np.ndarray) -> float:
    """Fine texture kept: mean |difference| of grey levels between forward neighbours, over
    neighbour pairs observed in the map, relative to the same in the truth (1 = as sharp as the
    terrain; averaging many noisy views blurs it below 1). MAE alone rewards blur, this does not."""
    def grey(x):
        return x.astype(np.float64).mean(0)

    both = mask[:, 1:] & mask[:, :-1]
    if not both.any():
        return float("nan")
    g, t = grey(rgb_u8), grey(truth_rgb_u8)
    return float(np.abs(np.diff(g, axis=1))[both].mean() / max(np.abs(np.diff(t, axis=1))[both].mean(), 1e-9))
