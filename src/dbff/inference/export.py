"""Exported models: a trained generator as a file that runs without dbff.

``dbff export CKPT --format onnx`` writes ``model.onnx`` (onnxruntime on a CPU, or any ONNX
runtime), ``--format pt2`` a ``torch.export`` program (``torch.export.load(path).module()``; the
input of AOTInductor for C++). Next to it go ``model.json`` (the input/output convention, the grid,
where the weights came from and the check) and ``README.md`` (the same in words).

The exported graph has one fixed shape: ``x`` ``(1, 6, rows, cols)`` float32 on the checkpoint's
training grid (Bayes-UNet/e2 splits its columns into proximal and distal at a fixed column, so
every model is exported for the grid it was trained on; ``shape`` overrides it). Before anything
is written the export is run on a check input (a store's first input map with ``data``, else a
synthetic sparse map that thins out with range, as the input maps do) and its output compared with
PyTorch's fp32 output: the largest absolute difference in model units must be at most ``atol``.

For ONNX, every GroupNorm is written out as plain means (:class:`StableGroupNorm`): the
exporter's ``InstanceNormalization`` runs in onnxruntime at a precision that misses 1e-4 on a
full map.

A model with an uncertainty head (``model.uncertainty``) is exported with a second output,
``log_b`` ``(1, 4, rows, cols)``: the log of each cell's Laplace scale in model units (what
``forward_with_scale`` returns), checked against PyTorch like ``y``; :class:`OnnxCompleter` turns
it into ``CompletedMap.uncertainty`` and takes ``dbff calibrate --fit-on``'s factors.

TorchScript is not offered: ``torch.jit.trace`` is deprecated in current PyTorch releases, and
``pt2`` is its successor.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from dbff.config import atomic_temp, atomic_write_text
from dbff.dataset.tensors import HEIGHT_SCALE_M, IN_CHANNELS, OUT_CHANNELS, model_input
from dbff.errors import InputError
from dbff.inference.checkpoints import LoadedModel
from dbff.inference.predict import CalibratedScale

log = logging.getLogger(__name__)

Format = Literal["onnx", "pt2"]
FORMATS: tuple[str, ...] = ("onnx", "pt2")
EXPORT_HINT = "pip install 'dbff[export]'"
OPSET = 18
"""ONNX opset of the exported graph (onnxruntime >= 1.14 runs it)."""
OUTPUTS = ("y", "log_b")
"""Output names: the estimate, and the log-scales of a model with an uncertainty head."""
ATOL = 1e-4
"""Largest accepted difference from PyTorch, in model units (RGB in [-1, 1], height / 2 m)."""


@dataclass
class Exported:
    """What :func:`export_model` wrote and measured."""

    path: Path
    convention: dict[str, Any]
    """The contents of ``model.json``."""


def require_onnx(export: bool = True) -> Any:
    """``onnxruntime`` (and with ``export`` the exporter's onnx and onnxscript), or an
    :class:`InputError` naming the extra that installs them."""
    try:
        if export:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        import onnxruntime
    except ImportError as exc:
        what = "ONNX export needs onnx, onnxscript and onnxruntime" if export else "running an ONNX model needs onnxruntime"
        raise InputError(f"{what} ({exc.name} is missing): {EXPORT_HINT}") from exc
    return onnxruntime


def onnx_session(path: str | Path, threads: int | None = None) -> Any:
    """An onnxruntime CPU session on ``path`` (``threads``: intra-op threads; None: onnxruntime's default)."""
    ort = require_onnx(export=False)
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...) for a bad file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: onnxruntime cannot load it ({first[:200]}); not a whole model.onnx of `dbff "
                         "export`: export the model again") from None


def synthetic_input(shape: tuple[int, int], seed: int = 0) -> torch.Tensor:
    """``(1, 6, rows, cols)`` model input of a plausible sparse map: smooth colour and height
    fields (heights within about +/-1 m), observed densely over the first fifth of the columns
    and ever more sparsely beyond, as the input maps are (stereo thinner than LiDAR)."""
    from dbff.layers import BevLayers

    rows, cols = shape
    g = torch.Generator().manual_seed(seed)

    def smooth(channels: int, cells: int = 16) -> torch.Tensor:
        coarse = torch.rand(1, channels, max(rows // cells, 2), max(cols // cells, 2), generator=g)
        return torch.nn.functional.interpolate(coarse, size=(rows, cols), mode="bilinear", align_corners=False)[0]

    reach = torch.linspace(0.0, 1.0, cols).expand(rows, cols)
    density = torch.where(reach < 0.2, torch.tensor(0.95), 0.6 * (1.0 - reach) ** 2 + 0.02)
    lidar = torch.rand(rows, cols, generator=g) < density
    stereo = (torch.rand(rows, cols, generator=g) < 0.7 * density) & lidar
    layers = BevLayers(smooth(3).clamp(0, 1), (smooth(1)[0] - 0.5) * 2.0, stereo, lidar)
    return model_input(layers)


def store_input(data: str | Path) -> torch.Tensor:
    """The model input of the first sample of a dataset store."""
    from dbff.dataset.torch_dataset import BevPairDataset

    ds = BevPairDataset(data)
    if len(ds) == 0:
        raise InputError(f"{data}: no complete samples to check the export on")
    return model_input(ds[0].input)


def export_model(ckpt: str | Path, out: str | Path, fmt: Format = "onnx", data: str | Path | None = None,
                 shape: tuple[int, int] | None = None, atol: float = ATOL) -> Exported:
    """Export the generator of ``ckpt`` into ``out`` (``model.onnx`` or ``model.pt2``, with
    ``model.json`` and ``README.md``); see the module docstring. Raises :class:`InputError` when
    the exported model's output differs from PyTorch's by more than ``atol``; nothing is written then."""
    from dbff.inference.checkpoints import load_checkpoint

    _check_format(fmt)
    _check_atol(atol)
    return export_loaded(load_checkpoint(ckpt, map_location="cpu"), out, fmt, data, shape, atol, source=str(ckpt))


def _check_atol(atol: float) -> None:
    """A tolerance no export could meet (or a NaN) is refused before the export, not after it."""
    if not atol > 0:
        raise InputError(f"--atol {atol}: the largest accepted difference must be > 0 (model units; default {ATOL:g})")


class WithScale(torch.nn.Module):
    """The graph exported for a model with an uncertainty head: ``x -> (y, log_b)``."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.forward_with_scale(x)


def export_loaded(loaded: LoadedModel, out: str | Path, fmt: Format = "onnx", data: str | Path | None = None,
                  shape: tuple[int, int] | None = None, atol: float = ATOL, source: str = "") -> Exported:
    """:func:`export_model` for a generator already in memory (``source``: where it came from)."""
    _check_format(fmt)
    _check_atol(atol)
    ckpt = source or loaded.name
    model = loaded.model.float().eval()
    head = bool(getattr(model, "has_uncertainty", False))
    net = WithScale(model).eval() if head else model
    names = OUTPUTS if head else OUTPUTS[:1]
    grid_shape = _grid_shape(loaded.grid, shape, ckpt)
    x = store_input(data) if data is not None else synthetic_input(grid_shape)
    if tuple(x.shape[-2:]) != grid_shape:
        raise InputError(f"{data}: its maps are {tuple(x.shape[-2:])} cells, the export is for {grid_shape}; "
                         "give a store on the checkpoint's grid or --shape ROWS COLS to match it")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"model.{fmt}"
    with torch.no_grad():
        t0 = time.perf_counter()
        ref = net(x)
        t_torch = time.perf_counter() - t0
    refs = list(ref) if head else [ref]
    tmp = _export(net, x, path, fmt, names)
    try:
        got, t_run = _run_exported(tmp, fmt, x, names)
        check = _compare(refs[0], got[0], atol)
        if head:
            check["log_b"] = scale_check = _compare_log_b(refs[1], got[1], atol)
            check["passed"] = check["passed"] and scale_check["passed"]
            check["max_abs_diff"] = max(check["max_abs_diff"], scale_check["max_abs_diff"])
        check.update(input="first sample of " + str(data) if data is not None else "synthetic sparse map (seed 0)",
                     seconds_torch=t_torch, seconds_exported=t_run)
        if not check["passed"]:
            raise InputError(f"{ckpt}: the exported model differs from PyTorch by {check['max_abs_diff']:.3g} "
                             f"(model units) > atol {atol:g}; nothing written")
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    convention = describe(loaded, grid_shape, fmt, path, check, source, head)
    atomic_write_text(out / "model.json", json.dumps(convention, indent=1))
    atomic_write_text(out / "README.md", readme(convention))
    return Exported(path, convention)


def _check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise InputError(f"export: unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "onnx":
        require_onnx()


def _grid_shape(grid: dict[str, Any], shape: tuple[int, int] | None, ckpt: str | Path) -> tuple[int, int]:
    if shape is not None:
        if len(shape) != 2 or min(shape) < 8:
            raise InputError(f"export: shape must be two sizes of at least 8 cells (rows, cols), got {shape}")
        return int(shape[0]), int(shape[1])
    from dbff.grid import BevGrid

    try:
        return BevGrid(**grid).shape
    except TypeError as exc:
        raise InputError(f"{ckpt}: the checkpoint names no training grid; give --shape ROWS COLS") from exc


class StableGroupNorm(torch.nn.Module):
    """:class:`torch.nn.GroupNorm` spelled out for export: two passes (the mean, then the mean
    squared deviation), each mean taken over columns, then rows, then the group's channels.

    The exporter writes GroupNorm as ONNX ``InstanceNormalization``, whose onnxruntime CPU
    kernel loses precision over a full map's group (two channels x 1500 x 1500 cells): 2e-4 off
    float64 on a trained UNet, where PyTorch stays within 1e-6. Means of at most a few thousand
    values at a time keep the rounding at the level of the other ops."""

    def __init__(self, gn: torch.nn.GroupNorm) -> None:
        super().__init__()
        self.groups, self.eps = gn.num_groups, gn.eps
        self.weight, self.bias = gn.weight, gn.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        xg = x.reshape(b, self.groups, c // self.groups, h, w)
        mean = xg.mean(4, keepdim=True).mean(3, keepdim=True).mean(2, keepdim=True)
        d = xg - mean
        var = (d * d).mean(4, keepdim=True).mean(3, keepdim=True).mean(2, keepdim=True)
        y = (d * torch.rsqrt(var + self.eps)).reshape(b, c, h, w)
        if self.weight is not None:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y


def for_export(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``model`` with every GroupNorm replaced by :class:`StableGroupNorm` (same maths)."""
    import copy

    out = copy.deepcopy(model)
    for mod in list(out.modules()):
        for child, sub in list(mod.named_children()):
            if isinstance(sub, torch.nn.GroupNorm):
                setattr(mod, child, StableGroupNorm(sub))
    return out.eval()


@contextmanager
def _quiet_exporter():
    """The exporters log every graph rewrite at INFO and warn about optional ops (torchvision's)
    and their own deprecations; the check on the output is what tells whether an export is right."""
    names = ("torch.onnx", "torch.export", "torch._export", "onnxscript", "onnx_ir")
    before = {n: logging.getLogger(n).level for n in names}
    try:
        for n in names:
            logging.getLogger(n).setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for n, level in before.items():
            logging.getLogger(n).setLevel(level)


def _export(model: torch.nn.Module, x: torch.Tensor, path: Path, fmt: str, names: tuple[str, ...] = ("y",)) -> str:
    """Write the exported model to a temporary file beside ``path``; returns its name."""
    fd, tmp = atomic_temp(path, suffix=path.suffix)
    os.close(fd)
    try:
        with torch.no_grad(), _quiet_exporter():
            if fmt == "onnx":
                torch.onnx.export(for_export(model), (x,), tmp, dynamo=True, input_names=["x"], output_names=list(names),
                                  opset_version=OPSET, external_data=False, verbose=False)
            else:
                torch.export.save(torch.export.export(model, (x,)), tmp)
    except Exception:
        Path(tmp).unlink(missing_ok=True)
        raise
    return tmp


def _run_exported(path: str, fmt: str, x: torch.Tensor, names: tuple[str, ...] = ("y",)) -> tuple[list[np.ndarray], float]:
    """The exported file's outputs ``names`` on ``x`` and the seconds the run took."""
    if fmt == "onnx":
        sess = onnx_session(path)
        t0 = time.perf_counter()
        ys = sess.run(list(names), {"x": x.numpy()})
        return ys, time.perf_counter() - t0
    prog = torch.export.load(path).module()
    with torch.no_grad():
        t0 = time.perf_counter()
        ys = prog(x)
        ys = list(ys) if isinstance(ys, (tuple, list)) else [ys]
        return [y.numpy() for y in ys], time.perf_counter() - t0


def _compare(ref: torch.Tensor, got: np.ndarray, atol: float) -> dict[str, Any]:
    """Differences of an exported output from PyTorch's: model units, RGB levels, height (m)."""
    r = ref.float().numpy()
    if got.shape != r.shape:
        return {"passed": False, "max_abs_diff": float("inf"), "shape": list(got.shape)}
    d = np.abs(got.astype(np.float64) - r)

    def rgb(y: np.ndarray) -> np.ndarray:
        return np.clip((y[:, :3] + 1.0) * 0.5, 0, 1) * 255.0

    return {"passed": bool(d.max() <= atol), "atol": atol, "max_abs_diff": float(d.max()),
            "mean_abs_diff": float(d.mean()), "max_rgb_levels": float(np.abs(rgb(got) - rgb(r)).max()),
            "max_height_m": float(d[:, 3].max() * HEIGHT_SCALE_M)}


def _compare_log_b(ref: torch.Tensor, got: np.ndarray, atol: float) -> dict[str, Any]:
    """Differences of the exported ``log_b`` from PyTorch's (a difference d is a factor e^d on b)."""
    r = ref.float().numpy()
    if got.shape != r.shape:
        return {"passed": False, "max_abs_diff": float("inf"), "shape": list(got.shape)}
    d = np.abs(got.astype(np.float64) - r)
    return {"passed": bool(d.max() <= atol), "atol": atol, "max_abs_diff": float(d.max()), "mean_abs_diff": float(d.mean())}


def describe(loaded: LoadedModel, shape: tuple[int, int], fmt: str, path: Path, check: dict[str, Any], ckpt: str | Path,
             head: bool = False) -> dict[str, Any]:
    """The convention written to ``model.json``."""
    rows, cols = shape
    extra = {"uncertainty": {
        "name": "log_b", "shape": [1, OUT_CHANNELS, rows, cols], "dtype": "float32", "channels": ["r", "g", "b", "h"],
        "meaning": "log of the Laplace scale b of each cell's error (model units); the central p interval is "
                   "y +- b ln(1 / (1 - p))",
        "decoding": {"b_rgb01": "exp(log_b[:, :3]) / 2", "b_height_m": f"exp(log_b[:, 3]) * {HEIGHT_SCALE_M:g}"}}} if head else {}
    return {
        "format": fmt, "file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "opset": OPSET if fmt == "onnx" else None,
        "model": loaded.name, "checkpoint": str(ckpt), "step": loaded.step, "parameters": loaded.parameter_count,
        "grid": loaded.grid,
        "input": {"name": "x", "shape": [1, IN_CHANNELS, rows, cols], "dtype": "float32",
                  "channels": ["r", "g", "b", "h", "mask_stereo", "mask_lidar"],
                  "layout": "rows = lateral (row 0 = far left), cols = forward (col 0 at the vehicle)",
                  "encoding": {"rgb": "2 * rgb01 - 1 where the stereo mask is 1, else 0",
                               "h": f"height_m / {HEIGHT_SCALE_M:g} where the LiDAR mask is 1, else 0 "
                                    "(height relative to the ego z)",
                               "mask_stereo, mask_lidar": "1 where the input map observed the cell, else 0"}},
        "output": {"name": "y", "shape": [1, OUT_CHANNELS, rows, cols], "dtype": "float32",
                   "channels": ["r", "g", "b", "h"],
                   "decoding": {"rgb01": "clip((y[:, :3] + 1) / 2, 0, 1)", "height_m": f"y[:, 3] * {HEIGHT_SCALE_M:g}"}},
        **extra,
        "check": check, "torch": torch.__version__, "dbff_version": __import__("dbff").__version__,
    }


def readme(c: dict[str, Any]) -> str:
    """``README.md`` next to the exported model."""
    i, o, ch = c["input"], c["output"], c["check"]
    u = c.get("uncertainty")
    outs = "y, log_b" if u else "y"
    run = ('sess = onnxruntime.InferenceSession("model.onnx", providers=["CPUExecutionProvider"])\n'
           + (f'{outs} = sess.run(["y", "log_b"], {{"x": x}})' if u else 'y = sess.run(["y"], {"x": x})[0]')
           if c["format"] == "onnx" else
           'prog = torch.export.load("model.pt2").module()\n' + f'{outs} = prog(torch.from_numpy(x))')
    unc = ""
    if u:
        udec = "\n".join(f"  - `{k}` = `{v}`" for k, v in u["decoding"].items())
        unc = (f"## Output `{u['name']}`: {u['dtype']} {u['shape']}\n\nThe {u['meaning']}.\n\n{udec}\n\n"
               f"Largest difference from PyTorch {ch['log_b']['max_abs_diff']:.3g}.\n\n")
    enc = "\n".join(f"  - `{k}`: {v}" for k, v in i["encoding"].items())
    dec = "\n".join(f"  - `{k}` = `{v}`" for k, v in o["decoding"].items())
    g = c["grid"]
    grid = (f"{g['length_m']:g} m forward x {g['width_m']:g} m lateral at {g['res_m'] * 100:g} cm"
            if {"length_m", "width_m", "res_m"} <= set(g) else "not recorded in the checkpoint")
    return (f"# {c['model']} exported as {c['format']}\n\n"
            f"`{c['file']}` from `{c['checkpoint']}` (step {c['step']}, {c['parameters']:,} parameters), "
            f"torch {c['torch']}, dbff {c['dbff_version']}. Grid: {grid}.\n\n"
            f"## Input `{i['name']}`: {i['dtype']} {i['shape']}\n\n"
            f"Channels {', '.join(i['channels'])}; {i['layout']}.\n\n{enc}\n\n"
            f"## Output `{o['name']}`: {o['dtype']} {o['shape']}\n\nChannels {', '.join(o['channels'])}.\n\n{dec}\n\n"
            f"{unc}## Run it\n\n```python\n{run}\n```\n\n"
            f"## Check\n\nOn {ch['input']}: largest difference from PyTorch {ch['max_abs_diff']:.3g} in model units "
            f"(atol {ch['atol']:g}), {ch['max_rgb_levels']:.3g} colour levels, {ch['max_height_m']:.3g} m of height.\n")


class OnnxCompleter(CalibratedScale):
    """Complete maps with an exported ONNX model on onnxruntime's CPU provider: the call of
    :class:`dbff.inference.predict.Completer` (a :class:`~dbff.layers.BevMap` or
    :class:`~dbff.layers.BevLayers` on the exported grid in, a
    :class:`~dbff.inference.predict.CompletedMap` out), with the grid and model name read from the
    ``model.json`` beside the file."""

    precision = "32"

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        path = Path(path)
        meta = path.with_name("model.json")
        if not path.is_file() or not meta.is_file():
            raise InputError(f"{path}: an exported model and its model.json (written by `dbff export`) are needed")
        try:
            self.convention = json.loads(meta.read_text())
            self.grid: dict = self.convention.get("grid", {})
            self.name = f"{self.convention['model']} (onnx)"
            self.shape = tuple(int(v) for v in self.convention["input"]["shape"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise InputError(f"{meta}: not the model.json `dbff export` writes ({type(e).__name__}: {e}); export the "
                             "model again") from None
        self.session = onnx_session(path, threads)
        self.has_uncertainty = "log_b" in {o.name for o in self.session.get_outputs()}
        """Whether the exported graph has the uncertainty head's ``log_b`` output."""
        self.uncertainty_scale = {"rgb": 1.0, "height": 1.0}

    def __call__(self, input_map):
        from dbff.inference.predict import as_layers, decode_output

        layers = as_layers(input_map)
        x = model_input(layers)
        if tuple(x.shape) != self.shape:
            raise InputError(f"{self.name}: exported for input {list(self.shape)}, got {list(x.shape)}")
        ys = self.session.run(list(OUTPUTS if self.has_uncertainty else OUTPUTS[:1]), {"x": x.numpy()})
        log_b = torch.from_numpy(ys[1]) if self.has_uncertainty else None
        return self.scaled(decode_output(torch.from_numpy(ys[0]), batched=layers.rgb.dim() == 4, log_b=log_b))

