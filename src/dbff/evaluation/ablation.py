"""What each part of a trained model contributes: the same checkpoint scored with one part removed.

Every ablation is applied at inference with forward hooks, so the trained weights and the model
code stay as they are, and ``ablated(model, name)`` undoes itself on exit:

* ``prior-only``: the network's residual is zeroed; the output is the parameter-free hole fill
  (models trained with ``fill_prior``) - what the network adds over its own prior.
* ``no-fill-prior``: the model runs as if built without the prior (holes stay 0 in its input and
  nothing is added to its output) - how much the trained network leans on the prior.
* ``no-blend`` (models trained with ``input_blend``): the output is the network's prediction
  everywhere, without the confidence blend with the input at the cells the input observed - what
  the blend keeps of the input;
* Bayes-UNet/e2 only:

  - ``psi=0``: the prediction step's output is zeroed (the update then queries with zeros and
    the fusion sees no prediction);
  - ``psi=mean``: psi replaced by its mean over the latent rows and columns of each map and
    channel (its level stays, its spatial content goes);
  - ``chi=0``: the measurement update's output (the attention) is zeroed; with
    ``update="residual"`` that leaves ``chi = psi``, the prediction alone;
  - ``distal-latent=0``: the fusion's output (the distal stage-5 latent the decoder starts from)
    is zeroed, so the whole filter (prediction, measurement and update) is gone and the distal
    region reaches the decoder only through the skips - whether the decoder reads the filter at all;
  - ``distal-skips=0``: the decoder's skip features (stages 1-4) of the distal columns are
    zeroed, so the distal region reaches the decoder only through the stage-5 fusion.

A part "carries information" when removing it raises the error by at least ``MIN_EFFECT`` (1 %)
of the intact value, with a paired interval over held-out samples that excludes 0
(:func:`dbff.evaluation.stats.paired_difference`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from dbff.errors import InputError
from dbff.viz.markdown import md_table

if TYPE_CHECKING:
    from dbff.sections import EvalConfig

COMMON = ("prior-only", "no-fill-prior")
BAYES = ("psi=0", "psi=mean", "chi=0", "distal-latent=0", "distal-skips=0")
MIN_EFFECT = 0.01
"""An ablation "matters" in ``ablation.md`` where it worsens a column by at least this fraction of
the intact value (and the interval excludes 0): a +0.0001 change on an MAE of 0.1 is not a part
earning its cost, however tight its interval."""


def ablations_for(model: torch.nn.Module) -> list[str]:
    """The ablations that apply to ``model`` (by its registry name and config)."""
    names = list(COMMON) if model.config.get("fill_prior", False) else []
    if model.config.get("input_blend", False):
        names.append("no-blend")
    if getattr(model, "name", "") == "bayes-unet-e2":
        names += BAYES
    return names


@contextmanager
def ablated(model: torch.nn.Module, name: str) -> Iterator[torch.nn.Module]:
    """``model`` with part ``name`` removed (see the module docstring) inside the ``with``."""
    if name not in ablations_for(model):
        raise InputError(f"ablation {name!r} does not apply to {model.name}; it has: {', '.join(ablations_for(model))}")
    handles = []
    saved_config = dict(model.config)
    saved_forward = None
    try:
        if name == "no-fill-prior":
            model.config["fill_prior"] = False
        elif name == "no-blend":
            model.config["input_blend"] = False
        elif name == "prior-only":
            saved_forward = model._forward_padded
            # Zeros on every head channel: the residual is 0, and with ``input_blend`` the
            # confidences are 0.5 for a blend of the input with a prior that equals it there.
            model._forward_padded = lambda x: torch.zeros(x.shape[0], model.head_channels, *x.shape[-2:],
                                                          dtype=x.dtype, device=x.device)
        elif name == "psi=0":
            handles.append(model.prediction.register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
        elif name == "psi=mean":
            handles.append(model.prediction.register_forward_hook(
                lambda m, i, out: out.mean(dim=(-2, -1), keepdim=True).expand_as(out)))
        elif name == "chi=0":
            handles.append(model.update.register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
        elif name == "distal-latent=0":
            handles.append(model.fuse.register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
        elif name == "distal-skips=0":
            handles.append(model.decoder.register_forward_pre_hook(_zero_distal_skips(model.proximal_px)))
        yield model
    finally:
        for h in handles:
            h.remove()
        model.config.clear()
        model.config.update(saved_config)
        if saved_forward is not None:
            del model._forward_padded  # back to the class's method


def _zero_distal_skips(proximal_px: int):
    """A decoder pre-hook: stage ``k``'s skip (1/2^(k-1) resolution) zeroed from its proximal
    column ``proximal_px / 2^(k-1)`` on; the stage-5 latent (last) is left alone."""

    def hook(module, args):
        feats = list(args[0])
        for k in range(len(feats) - 1):
            p = proximal_px // 2**k
            f = feats[k].clone()
            f[..., p:] = 0
            feats[k] = f
        return (feats, *args[1:])

    return hook


# ------------------------------------------------------------------------------------ scoring


def ablation_methods(ckpt: str | Path, device: str = "cpu", precision: str = "auto",
                     only: Sequence[str] | None = None) -> tuple[list, str]:
    """``Method`` rows for ``ckpt``: the intact model, then one per applicable ablation (those of
    ``only`` that apply, when given); and the model's name."""
    from dbff.evaluation.scoring import Method, checkpoint_methods
    from dbff.models import DISPLAY_NAMES

    (intact,) = checkpoint_methods([ckpt], device, precision=precision)
    model = intact.predict.model if hasattr(intact.predict, "model") else intact.predict

    def run_without(name: str):
        def predict(x: torch.Tensor) -> torch.Tensor:
            with ablated(model, name):
                return intact.predict(x)
        return predict

    rows = [Method(INTACT, intact.predict, intact.parameters, intact.source)]
    rows += [Method(name, run_without(name), intact.parameters, f"{intact.source} with {name}")
             for name in ablations_for(model) if only is None or name in only]
    return rows, DISPLAY_NAMES.get(model.name, model.name)


INTACT = "intact"
"""Row name of the unablated model."""


def ablate(ckpt: str | Path, stores: Sequence[str | Path], out_dir: str | Path, cfg: EvalConfig | None = None,
           progress: bool = True, only: Sequence[str] | None = None) -> dict[str, Any]:
    """Score ``ckpt`` intact and with each part removed on ``stores`` (MAE by distance bin, RGB
    and height, against the label and, on simulated stores, the truth) and compare every ablation
    with the intact model, paired over the samples; writes ``ablation.md``, ``ablation.json`` and
    ``config.yaml`` into ``out_dir`` and returns the JSON data. ``only``: just these ablations
    (of those that apply to the model)."""
    import dataclasses

    from dbff.config import atomic_write_text, json_safe, to_dict, write_config
    from dbff.evaluation.scoring import score_methods
    from dbff.evaluation.table1 import paired_intervals
    from dbff.hardware import resolve_precision
    from dbff.sections import EvalConfig

    cfg = dataclasses.replace(cfg or EvalConfig(), fid=False)
    precision = resolve_precision(cfg.precision, cfg.device)
    methods, model_name = ablation_methods(ckpt, cfg.device, precision.value, only)
    result = score_methods(methods, stores, cfg, progress=progress)
    data: dict[str, Any] = {"checkpoint": str(ckpt), "model": model_name, "stores": [str(s) for s in stores],
                            "samples": result.samples_per_store, "precision": precision.describe(), "tables": {},
                            "withheld": result.withheld, "per_sample": {}}
    for target, table in result.tables.items():
        rows = {name: {mod: r["mae_splits"][mod] | {"all": r[f"{mod}_mae" if mod == "rgb" else "height_mae_m"]}
                       for mod in ("rgb", "height")} for name, r in table.rows.items()}
        paired = paired_intervals(table, INTACT)
        data["tables"][target] = {
            "samples": table.samples,
            "mae": rows,
            "vs_intact": {name: {col: dataclasses.asdict(iv) for col, iv in cols.items()} for name, cols in paired.items()},
        }
        data["per_sample"][target] = {name: r["per_sample"] for name, r in table.rows.items()}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "ablation.json", json.dumps(json_safe(data), indent=1))
    atomic_write_text(out / "ablation.md", render_markdown(data))
    write_config({"evaluate": {**to_dict(cfg), "precision": precision.value}, "checkpoint": str(ckpt),
                  "stores": [str(s) for s in stores], "only": list(only) if only is not None else None}, out / "config.yaml",
                 extra={"command": "dbff ablate", "precision": precision.describe()})
    return data


def render_markdown(data: dict[str, Any]) -> str:
    """``ablation.md``: MAE by distance bin per ablation, and each ablation's change against the
    intact model with its paired 95 % interval."""
    n = sum(data["samples"].values())
    parts = [f"# Ablations of {data['model']}", "",
             f"Checkpoint `{data['checkpoint']}`; {n} samples of {', '.join(f'`{s}`' for s in data['stores'])}; "
             f"precision {data['precision']}. Each row removes one part at inference (see `dbff.evaluation.ablation`). "
             "RGB MAE in [0, 1] units, height in m; lower is better."
             + (f" The input's measurement was withheld: {data['withheld']}." if data.get("withheld") else "")]
    for target, table in data["tables"].items():
        first = next(iter(table["mae"].values()))
        groups = [g for g in first["rgb"] if g not in ("input_observed", "input_unobserved")]
        header = ["row", *[f"RGB {g}" for g in groups], *[f"height {g}" for g in groups]]
        rows = [[name, *[_fmt(r["rgb"].get(g)) for g in groups], *[_fmt(r["height"].get(g)) for g in groups]]
                for name, r in table["mae"].items()]
        parts += ["", f"## Against the {target} ({table['samples']} samples)", "", md_table(header, rows)]
        cols = sorted({c for v in table["vs_intact"].values() for c in v}, key=_column_order)
        if cols:
            lines = ["| ablation - intact | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
            for name, ivs in table["vs_intact"].items():
                cells = []
                for c in cols:
                    iv = ivs.get(c)
                    if iv is None:
                        cells.append("n/a")
                        continue
                    raised = iv["low"] > 0 if "MAE" in c else iv["high"] < 0
                    ref = _intact_value(data["per_sample"].get(target, {}).get(INTACT), c)
                    raised = raised and (ref is None or abs(iv["value"]) >= MIN_EFFECT * abs(ref))
                    cells.append(f"{iv['value']:+.4f} [{iv['low']:+.4f}, {iv['high']:+.4f}]" + (" **(matters)**" if raised else ""))
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            parts += ["", "Change against the intact model (paired bootstrap over samples, 95 %); **(matters)**: "
                          f"removing the part makes it worse by at least {MIN_EFFECT:.0%} of the intact value, with the interval "
                          "excluding 0.", "", *lines]
    return "\n".join(parts) + "\n"


def _intact_value(per_sample: dict | None, title: str) -> float | None:
    """The intact model's pooled value of the paired column ``title`` (None where unknown)."""
    from dbff.evaluation.table1 import PAIRED, group_key

    spec = next(((rec, grp) for t, rec, grp, _ in PAIRED if t == title), None)
    if per_sample is None or spec is None or spec[0] not in per_sample:
        return None
    key = group_key(per_sample[spec[0]], spec[1])
    if key is None:
        return None
    arr = [row for row in per_sample[spec[0]][key] if row[0] is not None]
    cells = sum(r[1] for r in arr)
    return sum(r[0] for r in arr) / cells if cells else None


def _fmt(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4f}"


def _column_order(c: str) -> int:
    from dbff.evaluation.table1 import PAIRED

    titles = [t for t, *_ in PAIRED]
    return titles.index(c) if c in titles else len(titles)
