"""Downstream benchmark: do the map features carry cost information, on worlds the vehicle really
drives through? Table II's protocol with map-free baselines, costs by class, and clustering.

The worlds are the built-in world with ``vehicle.route: roam`` (the route leaves the trail now and
then, through grass, vegetation and bushes and over rocks, slowing to what the ground allows, with
random stops every ``stop_every_m``), so every speed bin and every class is driven over.

Stages (each resumable; outputs under ``--work``, default ``bench_out/downstream_<scale>``):

1. ``data``: simulate every world and build its store (the quality benchmark's world builder),
   then label every store with cost statistics fitted on all training runs;
2. ``encoder``: the frozen encoder whose stage-1 features the cost MLP reads: ``--encoder CKPT``
   (e.g. a Bayes-UNet/e2 of the quality benchmark at the same scale), or trained here briefly;
3. ``costmap``: the cost MLP on the training stores, then Table II on the held-out stores with the
   map-free predictors and paired intervals (:mod:`dbff.downstream.table2`);
4. ``cluster``: stage-wise clustering of each held-out store, with raw-channel and random-encoder
   baselines on one common cell set;
5. ``verdicts``: the bars of the issue, one JSON line each (``bar, holds, value, ci, n_samples,
   n_worlds, cpu, precision, command, commit, dirty``, ``wall_s``: this invocation's wall time,
   stages reused from an earlier one not counted), into ``<work>/downstream.jsonl`` and ``--results``.
   ``--results`` (the sealed test worlds, a clean tree) also records the scoring in
   ``benchmarks/results/sealed.json`` and refuses a second one at another commit.

    python benchmarks/downstream.py --encoder WORK_Q/train/bayes-unete2-s0/last.ckpt
    python benchmarks/downstream.py --smoke                       # tiny pipeline check
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_fields, parser, provenance  # noqa: E402
from quality import SCALES as QUALITY_SCALES  # noqa: E402
from quality import _make_world, check_sealed, record_sealed  # noqa: E402

BENCH = "downstream"
ROAM = ("sim.vehicle.route=roam", "sim.vehicle.stop_every_m=80")
log = logging.getLogger("downstream")


SEALED = (269146, 399530, 416545, 449308, 709347, 733289, 795953, 967692)
"""Sealed test worlds: seeds drawn once (2026-12-19, ``secrets.randbelow``, away from every seed
used before), for the final numbers only (``--split test``)."""
DEV_WORLDS = (931, 932, 933)
"""The held-out worlds of earlier rounds: the costmap's L1 loss was chosen on them, so they are
development worlds."""


@dataclass(frozen=True)
class Scale:
    preset: str | None
    train_worlds: tuple[int, ...] = (31, 32, 33, 34)
    dev_worlds: tuple[int, ...] = DEV_WORLDS
    test_worlds: tuple[int, ...] = SEALED
    train_length_m: float = 150.0
    test_length_m: float = 80.0
    overrides: tuple[str, ...] = ()
    max_eval_samples: int | None = 16
    min_class_cells: int = 500
    min_bin_samples: int = 2


SCALES = {
    # Clustering on as many samples per world as Table II, so its intervals span samples.
    "science": Scale("science", overrides=(*ROAM, "cluster.max_samples=16")),
    "smoke": Scale(None, train_worlds=(31,), dev_worlds=(931,), test_worlds=(932, 933), train_length_m=45.0, test_length_m=45.0,
                   max_eval_samples=3,
                   overrides=(*ROAM, *QUALITY_SCALES["smoke"].overrides, *QUALITY_SCALES["smoke"].sim_overrides,
                              "costmap.steps=20", "costmap.val_fraction=0", "costmap.batch_cells=256",
                              "costmap.cells_per_sample=512", "cluster.k=4", "cluster.max_samples=2",
                              "cluster.fit_cells=2000", "cluster.n_init=1", "cluster.random_seeds=2",
                              "cluster.kmeans_seeds=2")),
}


def settings(scale: Scale):
    from dbff.settings import load_settings

    return load_settings(scale.preset, list(scale.overrides))


def stage_data(scale: Scale, work: Path, workers: int, split: str = "dev") -> tuple[list[Path], list[Path]]:
    """Every world's run and store (the training worlds and those of ``split``: ``dev`` or
    ``test``), then cost labels with statistics fitted on all training runs."""
    scored = scale.dev_worlds if split == "dev" else scale.test_worlds
    jobs, stores = [], {}
    for seed, length in [*((s, scale.train_length_m) for s in scale.train_worlds),
                         *((s, scale.test_length_m) for s in scored)]:
        run, store = work / "runs" / f"sim{seed}", work / "data" / f"sim{seed}.zarr"
        stores[seed] = store
        if not (store / "zarr.json").is_file():
            jobs.append((scale.preset or "", seed, length, str(run), str(store), list(scale.overrides)))
    if jobs:
        from dbff.workers import map_ordered

        for info in map_ordered(_make_world, jobs, workers=min(workers, len(jobs)), what="downstream: simulate + generate"):
            log.info("world %s", info)
    train = [stores[s] for s in scale.train_worlds]
    test = [stores[s] for s in scored]
    _label(scale, work, train, test)
    return train, test


def _label(scale: Scale, work: Path, train: list[Path], test: list[Path]) -> None:
    from dbff.downstream.bandpower import fit_stats, run_costs
    from dbff.downstream.costs import cost_attrs, label_store
    from dbff.sources import open_run

    if all(cost_attrs(_open(p)) is not None for p in (*train, *test)):
        return
    cfg = settings(scale).costs
    runs = [open_run(work / "runs" / p.stem) for p in train]
    stats = fit_stats([run_costs(r, cfg) for r in runs], cfg, [r.name for r in runs])
    for p in (*train, *test):
        label_store(p, cfg, stats=stats, runs=[work / "runs" / p.stem], progress=False)


def _open(path: Path):
    from dbff.dataset.store import DatasetStore

    return DatasetStore.open(path)


def stage_encoder(scale: Scale, work: Path, train: list[Path], given: Path | None) -> Path:
    """The encoder checkpoint: given, or a Bayes-UNet/e2 trained here with the scale's settings."""
    if given is not None:
        return given
    from dbff.training.loop import train as run_train

    cfg = dataclasses.replace(settings(scale).train, model="bayes-unet-e2")
    return run_train(cfg, train, work / "encoder", devices=1, accelerator="cpu", resume=True)


def stage_costmap(scale: Scale, work: Path, encoder: Path, train: list[Path], test: list[Path]) -> dict[str, Any]:
    from dbff.downstream.costmap import COSTMAP_FILE, train_costmap
    from dbff.downstream.table2 import evaluate_costmap, to_json

    mlp = work / "costmap" / "mlp" / COSTMAP_FILE
    if not mlp.is_file() or mlp.stat().st_mtime < encoder.stat().st_mtime:
        train_costmap(encoder, train, mlp.parent, settings(scale).costmap, progress=False)
    table = work / "costmap" / "eval" / "table2.json"
    if not table.is_file() or table.stat().st_mtime < mlp.stat().st_mtime:
        res = evaluate_costmap(mlp, [encoder], test, table.parent, max_samples=scale.max_eval_samples, progress=False)
        return json.loads(json.dumps(to_json(res), default=float))
    return json.loads(table.read_text())


def stage_cluster(scale: Scale, work: Path, encoder: Path, test: list[Path]) -> dict[str, dict]:
    from dbff.downstream.cluster_store import cluster_store

    cfg = settings(scale).cluster
    out = {}
    for store in test:
        folder = work / "cluster" / store.stem
        if not (folder / "clusters.json").is_file():
            cluster_store(encoder, store, folder, cfg=cfg, progress=False)
        out[store.stem] = json.loads((folder / "clusters.json").read_text())
    return out


def class_cells(test: list[Path]) -> dict[str, dict]:
    from dbff.downstream.costs import cost_by_class

    return {p.stem: cost_by_class(p) for p in test}


# ------------------------------------------------------------------------------------- verdicts


def portable_command(args) -> str:
    """The command line with this machine's folders as placeholders: ``WORK`` for ``--work`` and
    ``ENCODER`` (``QUALITY_WORK/train/...`` for a quality-benchmark checkpoint) for ``--encoder``;
    ``--results`` names only where a copy went and is left out."""
    parts = ["python benchmarks/downstream.py"] + (["--smoke"] if args.smoke else [f"--scale {args.scale}"])
    if args.work is not None:
        parts.append("--work WORK")
    if args.encoder is not None:
        enc = Path(args.encoder).as_posix()
        parts.append("--encoder " + ("QUALITY_WORK/train/" + enc.split("/train/", 1)[1] if "/train/" in enc else "ENCODER"))
    return " ".join([*parts, f"--workers {args.workers}"])


def verdicts(scale: Scale, table2: dict, classes: dict[str, dict], clusters: dict[str, dict], command: str,
             split: str = "dev") -> list[dict]:
    machine = machine_fields("cpu", "auto")
    code = provenance()
    n_worlds = len(classes)

    def bar(name: str, holds: bool, value: Any, ci: list | None, n_samples: int, want: str, **extra: Any) -> dict:
        return {"bar": name, "holds": bool(holds), "value": value, "ci": ci, "n_samples": n_samples, "n_worlds": n_worlds,
                **extra, "split": split, "sealed": split == "test", "cpu": machine["cpu"], "precision": machine["precision"],
                "command": command, "commit": code["commit"], "dirty": code["dirty"], "want": want}

    from dbff.downstream.table2 import LABEL_ROW as label_row

    out = []
    for b, entry in table2["sparse"][label_row].items():
        if b != "all":
            out.append(bar(f"held-out samples with labels in speed bin {b} m/s", entry["samples"] >= scale.min_bin_samples,
                           entry["samples"], None, entry["samples"], f">= {scale.min_bin_samples}"))
    for cls in ("bushes", "low_grass"):
        cells = sum(c["classes"].get(cls, {}).get("all", {}).get("cells", 0) for c in classes.values())
        out.append(bar(f"labelled held-out cells driven over {cls}", cells >= scale.min_class_cells, cells, None,
                       sum(c["samples"] for c in classes.values()), f">= {scale.min_class_cells}"))
    # The deployable rows (features of maps a robot has: its completions, its raw input) first, the
    # label row (the future-fusion label: not available on a robot) after them.
    rows = sorted(table2["sparse_vs_baselines"].items(), key=lambda kv: kv[0] == label_row)
    for row, refs in rows:
        for ref in ("speed only", "constant"):
            if (d := refs.get(ref)) and (row == label_row or ref == "speed only"):
                what = "label features: not available on a robot" if row == label_row else f"{row} features: deployable"
                out.append(bar(f"cost MLP ({what}) - {ref}, MAE on held-out sparse labels", d["lower"], d["value"],
                               d["ci"], d["n_samples"], "< 0", unit=d.get("unit", "sample"),
                               n_independent=d.get("n_independent", d["n_samples"])))
    out += _class_bars(bar, classes)
    out += _cluster_bars(bar, clusters)
    return out


def _pooled(classes: dict[str, dict], name: str, b: str) -> tuple[float | None, int]:
    total, cells = 0.0, 0
    for c in classes.values():
        e = c["classes"].get(name, {}).get(b)
        if e and e["cells"] and e["mean"] is not None:
            total, cells = total + e["mean"] * e["cells"], cells + e["cells"]
    return (total / cells if cells else None), cells


def _class_bars(bar, classes: dict[str, dict]) -> list[dict]:
    """Rocks costlier than the trail, and faster costlier within each class, stratified by speed."""
    out = []
    n = sum(c["samples"] for c in classes.values())
    for b in ("0-4", "4-8", ">8"):
        rock, nr = _pooled(classes, "rocks", b)
        trail, nt = _pooled(classes, "trail", b)
        if rock is not None and trail is not None and min(nr, nt) >= 50:
            out.append(bar(f"mean cost rocks - trail at {b} m/s", rock > trail, round(rock - trail, 4), None, n, "> 0"))
    names = sorted({k for c in classes.values() for k in c["classes"]})
    for name in names:
        means = [_pooled(classes, name, b) for b in ("0-4", "4-8", ">8")]
        seen = [(m, c) for m, c in means if m is not None and c >= 50]
        if len(seen) >= 2:
            ok = all(a[0] < b[0] for a, b in zip(seen, seen[1:]))
            out.append(bar(f"{name}: mean cost rises with speed bin", ok, [round(m, 4) for m, _ in seen], None, n,
                           "increasing"))
    return out


def _cluster_bars(bar, clusters: dict[str, dict]) -> list[dict]:
    """Trained encoder minus raw channels and minus a random encoder, stage-1 ARI on one common
    cell set, with the interval over samples (per held-out world: reported, whichever wins)."""
    out = []
    for world, data in clusters.items():
        for row, refs in (data.get("ari_common_vs") or {}).items():
            for ref, d in refs.items():
                out.append(bar(f"{world} {row} row: stage-1 ARI trained - {ref} (common cells)", d["ci"][0] > 0,
                               d["value"], d["ci"], d["n_samples"], "> 0 (reported either way)",
                               unit="sample (maps of one drive overlap: too narrow)", n_independent=d["n_samples"]))
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("science",), default="science")
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--encoder", type=Path, default=None, help="encoder checkpoint (default: train one here)")
    p.add_argument("--results", type=Path, default=None,
                   help="also write the verdicts (JSON lines) here: test split only, from a clean tree")
    p.add_argument("--split", choices=("dev", "test"), default="dev",
                   help="score the development worlds (default) or the sealed test worlds (final numbers, once)")
    args = p.parse_args()
    if args.results is not None and (args.split != "test" or args.smoke or provenance()["dirty"]):
        raise SystemExit("--results: the sealed test worlds' numbers (--split test), from a clean tree")
    sealed = None
    if args.results is not None:  # scored before at another commit: refused before any work
        from dbff.errors import InputError

        try:
            sealed = check_sealed("downstream " + args.scale, SCALES[args.scale].test_worlds, provenance()["commit"])
        except InputError as e:
            raise SystemExit(str(e)) from None
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    name = "smoke" if args.smoke else args.scale
    scale = SCALES[name]
    work = args.work or Path("bench_out") / f"downstream_{name}"
    work.mkdir(parents=True, exist_ok=True)
    command = portable_command(args)
    t0 = time.perf_counter()
    train, test = stage_data(scale, work, args.workers, args.split)
    encoder = stage_encoder(scale, work, train, args.encoder)
    table2 = stage_costmap(scale, work, encoder, train, test)
    clusters = stage_cluster(scale, work, encoder, test)
    checks = verdicts(scale, table2, class_cells(test), clusters, command, args.split)
    wall_s = round(time.perf_counter() - t0, 1)
    checks = [{**c, "wall_s": wall_s, "scored_once": sealed is not None} for c in checks]
    from dbff.config import atomic_write_text

    text = "".join(json.dumps(c) + "\n" for c in checks)
    atomic_write_text(work / "downstream.jsonl", text)
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.results, text)
        record_sealed("downstream " + args.scale, sealed)
    for c in checks:
        emit(BENCH, "bar", c["bar"], c["holds"], "", "held-out worlds", c["n_samples"], estimate=c["value"], ci=c["ci"],
             want=c["want"])
    emit(BENCH, "total", "wall", round(time.perf_counter() - t0, 1), "s", "this invocation", 1, scale=dataclasses.asdict(scale))


if __name__ == "__main__":
    main()
