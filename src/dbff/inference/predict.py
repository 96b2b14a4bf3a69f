"""Inference: :class:`Completer` (streaming-friendly, one map in, one completed map out) and
``dbff predict`` (a store in, completed maps and the paper's Fig. 1 panels out).

A completed map is dense: every cell has an RGB value and a height, the model's estimate where
the input had holes, its denoised estimate where it had points.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dbff.config import atomic_temp, atomic_write_text, write_config
from dbff.dataset.torch_dataset import BevPairDataset
from dbff.errors import InputError
from dbff.layers import BevLayers, BevMap

if TYPE_CHECKING:
    from dbff.dataset.store import DatasetStore

log = logging.getLogger(__name__)


@dataclass
class CompletedMap:
    """A dense predicted map: ``rgb_u8`` ``(3, H, W)`` uint8 and ``height_m`` ``(H, W)`` float32
    (m, relative to the ego z); a leading batch dimension when the input was batched."""

    rgb_u8: torch.Tensor
    height_m: torch.Tensor
    uncertainty: torch.Tensor | None = None
    """Models with an uncertainty head: ``(4, H, W)`` float32, each cell's Laplace scale ``b``
    for r, g, b (colour in [0, 1]) and height (m). The central ``p`` interval of a cell's value
    is ``estimate +/- b ln(1 / (1 - p))`` (``b ln 2`` for 50 %, ``b ln 5`` for 80 %, ``b ln 20``
    for 95 %), and ``b`` is the expected absolute error."""

    def numpy(self) -> dict[str, np.ndarray]:
        """Layers as numpy arrays on the CPU."""
        out = {"rgb_u8": self.rgb_u8.cpu().numpy(), "height_m": self.height_m.cpu().numpy()}
        if self.uncertainty is not None:
            out["uncertainty"] = self.uncertainty.cpu().numpy()
        return out


class CalibratedScale:
    """Recalibration shared by the completers: ``uncertainty_scale`` (factors on ``b`` for colour
    and height), set by :meth:`load_calibration`, applied by :meth:`scaled`. Subclasses define
    ``has_uncertainty``, ``name`` and ``uncertainty_scale``."""

    uncertainty_scale: dict[str, float]
    name: str
    has_uncertainty: bool

    def scaled(self, done: CompletedMap) -> CompletedMap:
        """``done`` with its uncertainty times the loaded factors (unchanged when they are 1)."""
        k = self.uncertainty_scale
        if done.uncertainty is not None and (k["rgb"] != 1.0 or k["height"] != 1.0):
            factor = torch.tensor([k["rgb"]] * 3 + [k["height"]], dtype=done.uncertainty.dtype, device=done.uncertainty.device)
            done.uncertainty = done.uncertainty * factor.view(4, 1, 1)  # (4, H, W) or (B, 4, H, W)
        return done

    def load_calibration(self, path: str | Path) -> CalibratedScale:
        """Scale the uncertainty by the factors of a ``calibration.json`` written by ``dbff
        calibrate --fit-on`` (its ``scale``); returns ``self``."""
        if not self.has_uncertainty:
            raise InputError(f"{path}: {self.name} has no uncertainty head to calibrate")
        try:
            data = json.loads(Path(path).read_text())
            scale = data["scale"]
            self.uncertainty_scale = {m: float(scale[m]) for m in ("rgb", "height")}
            fitted = {m: int(n) for m, n in (data.get("fit_cells") or {}).items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise InputError(f"{path}: not a calibration.json with fitted scales (dbff calibrate --fit-on): {e}") from None
        if not all(math.isfinite(v) and v > 0 for v in self.uncertainty_scale.values()):
            raise InputError(f"{path}: field 'scale' must hold positive factors, got {scale}")
        if any(n < 1 for n in fitted.values()):
            raise InputError(f"{path}: field 'fit_cells' says a factor was fitted on no cells ({fitted}); fit it on "
                             "stores with labelled cells")
        return self


class Completer(CalibratedScale):
    """Complete sparse BEV maps with a trained model.

    ``Completer.from_checkpoint("runs/train/bayes/last.ckpt")(bev_map)`` takes a
    :class:`dbff.layers.BevMap` (what :class:`dbff.fusion.mapping.LocalMapper` returns on the robot) or
    :class:`dbff.layers.BevLayers` (one map or a batch) on the model's grid and returns a
    :class:`CompletedMap` on the same device as the model. ``precision``: ``auto`` (bf16 autocast
    where the device computes bf16 natively, else fp32; :func:`dbff.hardware.resolve_precision`),
    ``32`` or ``bf16-mixed``; :attr:`precision` is the resolved value. The model sees exactly
    what training fed it (:mod:`dbff.dataset.tensors`).
    """

    def __init__(
        self, model: torch.nn.Module, device: str | torch.device = "cpu", precision: str = "auto", name: str | None = None
    ) -> None:
        from dbff.hardware import resolve_precision

        self.device = torch.device(device)
        self.precision = resolve_precision(precision, self.device).value
        self.model = model.to(self.device).eval()
        self.name = name or getattr(model, "name", "model")
        self.grid: dict = {}
        """The training grid (:class:`dbff.grid.BevGrid` fields) when loaded from a checkpoint."""
        self.uncertainty_scale: dict[str, float] = {"rgb": 1.0, "height": 1.0}
        """Factors on the predicted scales ``b`` (colour, height), fitted on held-out maps by
        ``dbff calibrate --fit-on`` (:func:`dbff.evaluation.uncertainty.fit_scale`); see
        :meth:`load_calibration`."""

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", precision: str = "auto") -> Completer:
        """Load the generator of a ``dbff train`` checkpoint."""
        from dbff.inference.checkpoints import load_checkpoint

        loaded = load_checkpoint(path, map_location="cpu")
        completer = cls(loaded.model, device=device, precision=precision, name=loaded.name)
        completer.grid = loaded.grid
        return completer

    @torch.no_grad()
    def __call__(self, input_map) -> CompletedMap:
        from dbff.dataset.tensors import model_input

        layers = as_layers(input_map)
        batched = layers.rgb.dim() == 4
        x = model_input(layers.to(self.device))
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16-mixed"):
            y, log_b = self.model.forward_with_scale(x)
        return self.scaled(decode_output(y, batched, log_b))

    @property
    def has_uncertainty(self) -> bool:
        return bool(getattr(self.model, "has_uncertainty", False))


def scale_units(log_b: torch.Tensor) -> torch.Tensor:
    """``(B, 4, H, W)`` log Laplace scales in model units -> scales in output units: colour in
    [0, 1] (model RGB spans 2) and metres (model height is ``height_m / HEIGHT_SCALE_M``)."""
    from dbff.dataset.tensors import HEIGHT_SCALE_M

    b = torch.exp(log_b.float())
    return torch.cat([b[:, :3] * 0.5, b[:, 3:] * HEIGHT_SCALE_M], dim=1)


def decode_output(y: torch.Tensor, batched: bool, log_b: torch.Tensor | None = None) -> CompletedMap:
    """A model's ``(B, 4, H, W)`` output (model units) and optional log-scales as a
    :class:`CompletedMap` (batch dimension dropped unless ``batched``)."""
    from dbff.dataset.tensors import to_height_m, to_rgb

    y = y.float()
    rgb_u8 = (to_rgb(y) * 255.0).round().to(torch.uint8)
    height = to_height_m(y).float()
    unc = scale_units(log_b) if log_b is not None else None
    if not batched:
        rgb_u8, height = rgb_u8[0], height[0]
        unc = unc[0] if unc is not None else None
    return CompletedMap(rgb_u8=rgb_u8, height_m=height, uncertainty=unc)


def as_layers(m) -> BevLayers:
    if isinstance(m, BevLayers):
        return m
    if isinstance(m, BevMap):
        return BevLayers.from_map(m)
    raise InputError(f"Completer: expected a BevMap or BevLayers, got {type(m).__name__}")


def predict_store(
    ckpt: Path,
    store_path: Path,
    out: Path,
    indices: Sequence[int] | None = None,
    max_samples: int | None = None,
    panels: int = 4,
    device: str = "cpu",
    precision: str = "auto",
    progress: bool = True,
    calibration: Path | None = None,
) -> list[Path]:
    """Complete the maps of a store: ``out/maps/<slot>.npz`` (``rgb_u8``, ``height_m``, and
    ``uncertainty`` for a model with the head) per sample and ``out/panels_<slot>.png`` (input /
    prediction / label, RGB and height; ``uncertainty_<slot>.png`` beside it) for the first
    ``panels`` of them. Resumable: samples whose ``.npz`` exists are skipped, as long as ``out``
    holds predictions of the same checkpoint, store and precision; otherwise its maps and panels
    are replaced (``out`` holds one prediction, the one its ``config.yaml`` names). ``calibration``:
    a ``calibration.json`` whose fitted factors scale the uncertainty (:meth:`Completer.load_calibration`)."""
    from rich.progress import track

    from dbff.dataset.store import DatasetStore
    from dbff.inference.checkpoints import grid_mismatch

    if max_samples is not None and max_samples < 1:
        raise InputError(f"max_samples={max_samples}: must be >= 1 (None predicts every sample)")
    completer = Completer.from_checkpoint(ckpt, device=device, precision=precision)
    if calibration is not None:
        completer.load_calibration(calibration)
    store = DatasetStore.open(store_path)
    ds = BevPairDataset(store_path, indices=indices)
    order = list(range(len(ds)))[: max_samples if max_samples else None]
    if not order:
        raise InputError(f"{store_path}: no complete samples to predict")
    mismatch = grid_mismatch(completer.grid, store.grid.to_dict())
    if mismatch:
        log.warning("%s: %s; predictions on %s will be poor", ckpt, mismatch, store_path)
    out = Path(out)
    source = {"checkpoint": str(Path(ckpt).resolve()), "checkpoint_mtime": Path(ckpt).stat().st_mtime,
              "store": str(Path(store_path).resolve()), "store_id": store.identity, "precision": completer.precision,
              "uncertainty_scale": completer.uncertainty_scale}
    _clear_other_prediction(out, source)
    (out / "maps").mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for k in track(order, description=f"predict {completer.name}", disable=not progress):
        written += _predict_one(completer, ds, k, store, Path(store_path).name, out, with_panel=k < panels)
    for stale in [*(out / "maps").glob("*.npz"), *out.glob("panels_*.png"), *out.glob("uncertainty_*.png")]:
        if stale not in written:  # from an earlier call with other samples or panels
            stale.unlink()
    write_config(
        {"checkpoint": str(ckpt), "store": str(store_path), "samples": [int(ds.slots[k]) for k in order],
         "device": device, "precision": completer.precision, "model": completer.name},
        out / "config.yaml",
        extra={"command": "dbff predict"},
    )
    atomic_write_text(out / "index.json", json.dumps(
        {"maps": [str(p.relative_to(out)) for p in written if p.suffix == ".npz"], "source": source}, indent=1))
    return written


def _predict_one(completer: Completer, ds: BevPairDataset, k: int, store: DatasetStore, store_name: str, out: Path,
                 with_panel: bool) -> list[Path]:
    """Sample ``k``'s completed maps (``maps/<slot>.npz``, kept if already there) and, with
    ``with_panel``, its input / prediction / label panels; returns the files it stands for."""
    from dbff.viz import figures
    from dbff.viz.show import read_sample

    slot = int(ds.slots[k])
    path = out / "maps" / f"{slot:06d}.npz"
    if path.exists() and not with_panel:
        return [path]
    pred = completer(ds[k].input).numpy()
    if not path.exists():
        _save_npz(path, pred)
    if not with_panel:
        return [path]
    maps = read_sample(store, slot)
    maps = {"input": maps["input"], "prediction": {"rgb_u8": pred["rgb_u8"], "height_m": pred["height_m"]},
            "label": maps["label"]}
    title = f"{completer.name} on {store_name}, sample {slot}"
    panel = figures.save_panels(maps, store.grid, out / f"panels_{slot}.png", title=title,
                                columns=("input", "prediction", "label"))
    if "uncertainty" not in pred:
        return [path, panel]
    return [path, panel, figures.save_uncertainty(pred["uncertainty"], store.grid, out / f"uncertainty_{slot}.png", title)]


def _clear_other_prediction(out: Path, source: dict) -> None:
    """Delete the maps and panels in ``out`` unless its ``index.json`` says they were made from
    ``source`` (same checkpoint file, store and precision), so a folder never mixes predictions."""
    index = out / "index.json"
    maps = list((out / "maps").glob("*.npz")) if (out / "maps").is_dir() else []
    panels = [*out.glob("panels_*.png"), *out.glob("uncertainty_*.png")]
    if not maps and not panels:
        return
    try:
        same = json.loads(index.read_text()).get("source") == source
    except (OSError, ValueError):
        same = False
    if not same:
        log.info("%s: replacing %d maps of another prediction", out, len(maps))
        index.unlink(missing_ok=True)
        for p in [*maps, *panels]:
            p.unlink()


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    import os

    fd, tmp = atomic_temp(path, suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
