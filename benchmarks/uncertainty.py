"""Uncertainty benchmark: is each model's per-cell uncertainty calibrated, and does the head cost accuracy?

The three models of the quality benchmark (``benchmarks/quality.py``: the same worlds, stores,
training steps, crops and confidence blend) are trained once more with the uncertainty head
(``model.uncertainty``), in the quality benchmark's work folder, so its data, its plain
checkpoints and its Table I evaluations are reused. Then, on the held-out worlds:

* ``dbff calibrate`` per world and pooled over the worlds (``dbff.evaluation.uncertainty``):
  coverage of the 50 / 80 / 95 % intervals for RGB and height (bar: 80 % covered within 75-85 %),
  as the head predicts them and with one factor per modality fitted on the validation world
  (``--fit-on``: held out of training and never scored; the maximum-likelihood factor, and the
  split-conformal one aimed at 80 %, ``--fit-level 0.8``), and AUSE against a random order's (bar:
  at least 30 % lower, ``ause_ratio <= 0.7``);
* Table I MAE (RGB and height, all label-observed cells of the held-out worlds, pooled by cells)
  of each head model against the same model without the head over the quality benchmark's
  training seeds the head model does not share (its estimate is bit for bit the plain model of its
  own seed, so that seed cannot tell). Bar: the head model's MAE minus those plain seeds' mean is
  within their spread (max - min).

One JSON line per bar in ``<quality work>/uncertainty/verdicts.jsonl`` (and ``--results``), plus
``uncertainty.md``. Resumable stage by stage (training resumes checkpoint by checkpoint).

    python benchmarks/uncertainty.py --work QUALITY_WORK --results benchmarks/results/uncertainty.jsonl
    python benchmarks/uncertainty.py --smoke --work /tmp/u     # the pipeline on tiny worlds
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality as q  # noqa: E402
from _common import emit, machine_fields, parser, provenance  # noqa: E402

BENCH = "uncertainty"
HEAD = (("uncertainty", True),)
PLAIN = q.VARIANTS[:3]
"""UNet, UNet/e2 and Bayes-UNet/e2 as the quality benchmark trains them."""
WITH_HEAD = tuple(q.Variant(f"{v.label} uncertainty", v.model, (*v.kwargs, *HEAD), seeds=(0,)) for v in PLAIN)


def stage_calibrate(scale: q.Scale, work: Path, ckpts: dict, test: list[Path], fit_on: list[Path],
                    fit_level: float | None = None) -> dict[str, dict]:
    """``label -> {world or "pooled": calibration}`` (``dbff calibrate``'s JSON, with the factors
    fitted on ``fit_on``, the validation worlds: maximum likelihood, or split conformal at
    ``fit_level``), resumable."""
    from dbff.evaluation.uncertainty import calibrate

    out: dict[str, dict] = {}
    for v in WITH_HEAD:
        ckpt = ckpts[(v.label, 0)]
        out[v.label] = {}
        for name, stores in [*((s.stem, [s]) for s in test), ("pooled", test)]:
            folder = work / "uncertainty" / v.folder / (name if fit_level is None else f"{name}-at{fit_level:g}")
            done = folder / "calibration.json"
            old = json.loads(done.read_text()) if done.is_file() and done.stat().st_mtime > ckpt.stat().st_mtime else {}
            if not (old and old.get("fit_on", []) == [str(p) for p in fit_on] and old.get("fit_level") == fit_level):
                calibrate(ckpt, stores, folder, max_samples=scale.max_eval_samples, progress=False, fit_on=fit_on,
                          fit_level=fit_level)
            out[v.label][name] = json.loads(done.read_text())
    return out


def pooled_mae(per_world: dict[str, dict], row: str) -> dict[str, float]:
    """RGB and height MAE of one Table I row over every world's label-observed cells (pooled by cells)."""
    out = {}
    for record, key in (("rgb_mae", "rgb"), ("height_mae", "height")):
        s = n = 0.0
        for data in per_world.values():
            arr = np.asarray(data["tables"]["label"]["rows"][row]["per_sample"][record]["all"], float)
            s, n = s + arr[:, 0].sum(), n + arr[:, 1].sum()
        out[key] = s / n
    return out


def verdicts(cal: dict[str, dict], per_world: dict[str, dict] | None, scale: q.Scale, command: str,
             cal_level: dict[str, dict] | None = None) -> list[dict]:
    """The calibration bars (with ``cal_level``, also those of the factor aimed at 80 %), and the
    MAE bars once ``per_world`` (Table I of every checkpoint) is there."""
    machine, code = machine_fields(precision="32"), provenance()
    n_worlds = len(next(iter(cal.values()))) - 1  # the worlds, and "pooled"

    def bar(name, holds, value, ci, n, want, **extra):
        # Coverage intervals resample samples, which overlap along each drive: said in the line.
        unit = {"unit": "sample (maps of one drive overlap: too narrow)", "n_independent": n} if ci is not None else {}
        return {"bar": name, "holds": bool(holds), "value": value, "ci": ci, "n_samples": n, "n_worlds": n_worlds,
                "n_seeds": extra.pop("n_seeds", 1), **unit, "cpu": machine["cpu"], "precision": machine["precision"],
                "command": command, "commit": code["commit"], "dirty": code["dirty"], "want": want, **extra}

    out = []
    for v, plain in zip(WITH_HEAD, PLAIN):
        pooled = cal[v.label]["pooled"]
        for m in ("rgb", "height"):
            r = pooled[m]
            per = {w: round(c[m]["coverage"]["80"], 4) for w, c in cal[v.label].items() if w != "pooled"}
            out.append(bar(f"{v.label}: {m} 80 % interval coverage", 0.75 <= r["coverage"]["80"] <= 0.85,
                           r["coverage"]["80"], r["coverage_ci"]["80"], r["samples"], "in [0.75, 0.85]",
                           per_world=per, cells=r["cells"], coverage=r["coverage"]))
            if "recalibrated" in pooled:
                k, rc = pooled["scale"][m], pooled["recalibrated"][m]
                per = {w: round(c["recalibrated"][m]["coverage"]["80"], 4) for w, c in cal[v.label].items() if w != "pooled"}
                out.append(bar(f"{v.label}: {m} 80 % interval coverage, scales x factor fitted on the validation world",
                               0.75 <= rc["coverage"]["80"] <= 0.85, rc["coverage"]["80"], rc["coverage_ci"]["80"],
                               rc["samples"], "in [0.75, 0.85]", per_world=per, factor=k, fit_on=[Path(f).stem for f in pooled["fit_on"]],
                               coverage=rc["coverage"]))
            if cal_level is not None:
                lv = cal_level[v.label]
                k, rc = lv["pooled"]["scale"][m], lv["pooled"]["recalibrated"][m]
                per = {w: round(c["recalibrated"][m]["coverage"]["80"], 4) for w, c in lv.items() if w != "pooled"}
                out.append(bar(f"{v.label}: {m} 80 % interval coverage, scales x factor aimed at 80 % on the validation world"
                               " (split conformal)", 0.75 <= rc["coverage"]["80"] <= 0.85, rc["coverage"]["80"],
                               rc["coverage_ci"]["80"], rc["samples"], "in [0.75, 0.85]", per_world=per, factor=k,
                               fit_on=[Path(f).stem for f in lv["pooled"]["fit_on"]], fit_level=0.8, coverage=rc["coverage"]))
            out.append(bar(f"{v.label}: {m} AUSE / random order's AUSE", r["ause_ratio"] <= 0.7, r["ause_ratio"], None,
                           r["samples"], "<= 0.7", ause=r["ause"], ause_random=r["ause_random"]))
        if per_world is None:
            continue
        out += mae_bars(v, plain, per_world, scale, bar)
    return out


def mae_bars(v: q.Variant, plain: q.Variant, per_world: dict[str, dict], scale: q.Scale, bar) -> list[dict]:
    """Head model vs the plain model, Table I MAE: the head's seeds against plain seeds it does not
    share. With the default ``branch`` head, a head model's estimate is bit for bit the plain model
    of the same seed, so comparing with that seed could not fail; the other seeds say whether the
    head model is within the seed-to-seed spread. Needs two other seeds; with fewer the bar is
    reported as not measured (``holds`` false, ``value`` None)."""
    head_seeds = set(v.seeds or scale.seeds)
    others = [s for s in scale.seeds if s not in head_seeds]
    n = per_world[next(iter(per_world))]["tables"]["label"]["samples"] * len(per_world)
    out = []
    for m in ("rgb", "height"):
        name = f"{v.label}: {m} MAE minus {plain.label}'s mean over seeds {sorted(others)} (not the head's {sorted(head_seeds)})"
        if len(others) < 2:
            out.append(bar(name, False, None, None, n, "<= the seeds' spread (max - min)", n_seeds=len(others),
                           note=f"not measured: needs two plain seeds other than the head's, has {others}"))
            continue
        head = float(np.mean([pooled_mae(per_world, f"{v.label} #{s}")[m] for s in sorted(head_seeds)]))
        vals = [pooled_mae(per_world, f"{plain.label} #{s}")[m] for s in others]
        spread = max(vals) - min(vals)
        diff = head - float(np.mean(vals))
        out.append(bar(name, abs(diff) <= spread, diff, None, n, "|diff| <= the seeds' spread (max - min)",
                       spread=spread, head_mae=head, seed_maes=vals, n_seeds=len(vals), compared_seeds=others))
    return out


def write_report(work: Path, cal: dict[str, dict], checks: list[dict]) -> Path:
    from dbff.config import atomic_write_text
    from dbff.evaluation.uncertainty import calibration_markdown

    lines = ["# Uncertainty: calibration of the head on the held-out worlds", ""]
    for c in checks:
        ci = f" [{c['ci'][0]:.3f}, {c['ci'][1]:.3f}]" if c["ci"] else ""
        value = "not measured" if c["value"] is None else f"{c['value']:.4f}"
        lines.append(f"- {'holds' if c['holds'] else 'FAILS'}: {c['bar']} = {value}{ci} (want {c['want']})")
    for label, per in cal.items():
        lines += ["", calibration_markdown(per["pooled"]).split("\n", 1)[1].replace("# ", f"## {label} (pooled) ")]
    path = work / "uncertainty" / "uncertainty.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def save(work: Path, cal: dict[str, dict], checks: list[dict], results: Path | None) -> Path:
    """Verdicts as JSON lines (work folder and ``results``) and the report; returns the report's path."""
    from dbff.config import atomic_write_text

    text = "".join(json.dumps(c) + "\n" for c in checks)
    atomic_write_text(work / "uncertainty" / "verdicts.jsonl", text)
    if results:
        atomic_write_text(results, text)
    return write_report(work, cal, checks)


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("science",), default="science")
    p.add_argument("--work", type=Path, default=None, help="the quality benchmark's work folder (default bench_out/quality_<scale>)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--results", type=Path, default=None, help="also write the verdicts (JSON lines) here")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="training seeds of the plain models to compare with (default the quality benchmark's)")
    p.add_argument("--split", choices=("dev", "test"), default="dev",
                   help="score the quality benchmark's development worlds (default) or its sealed test worlds")
    args = p.parse_args()
    if args.results is not None and (args.split != "test" or args.smoke or provenance()["dirty"]):
        raise SystemExit("--results: the sealed test worlds' numbers (--split test), from a clean tree")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    name = "smoke" if args.smoke else args.scale
    base = q.SCALES[name]
    if args.seeds:
        base = dataclasses.replace(base, seeds=tuple(args.seeds))
    work = args.work or Path("bench_out") / f"quality_{name}"
    command = (f"python benchmarks/uncertainty.py {'--smoke' if args.smoke else '--scale ' + args.scale} --work QUALITY_WORK"
               + (f" --seeds {' '.join(map(str, args.seeds))}" if args.seeds else ""))
    t0 = time.perf_counter()
    train, test = q.stage_data(base, work, args.workers, args.split)
    # The head models and their calibration first: those bars need nothing else, and a long run
    # interrupted after them has already measured them (verdicts written at each step).
    heads = q.stage_train(dataclasses.replace(base, variants=WITH_HEAD), work, train)
    val = train[len(base.train_worlds):]  # the validation worlds: held out of training, not scored
    cal = stage_calibrate(base, work, heads, test, fit_on=val)
    cal80 = stage_calibrate(base, work, heads, test, fit_on=val, fit_level=0.8) if val else None
    report = save(work, cal, verdicts(cal, None, base, command, cal80), args.results)
    plain = q.stage_train(dataclasses.replace(base, variants=PLAIN), work, train)
    both = dataclasses.replace(base, variants=(*PLAIN, *WITH_HEAD))
    per_world = q.stage_evaluate(both, work, {**plain, **heads}, test)
    checks = verdicts(cal, per_world, base, command, cal80)
    report = save(work, cal, checks, args.results)
    for c in checks:
        emit(BENCH, "bar", c["bar"], c["holds"], "", "held-out worlds", c["n_samples"], estimate=c["value"], ci=c["ci"],
             want=c["want"])
    emit(BENCH, "total", "wall", round(time.perf_counter() - t0, 1), "s", "this invocation", 1, report=str(report))


if __name__ == "__main__":
    main()
