"""Generators behind one registry: ``create_model("unet" | "unet-e2" | "bayes-unet-e2", **kwargs)``.

Every model is a :class:`BevModel`: ``forward(x (B, 6, H, W)) -> (B, 4, H, W)`` in the units of
:mod:`dbff.dataset.tensors`, for any ``H, W`` (padded to the stride 16 inside, output cropped);
``encode(x)`` gives the five encoder stage features (stage 1 at full resolution);
``.config`` rebuilds it: ``create_model(m.name, **m.config)``.

The discriminator (:mod:`dbff.models.discriminator`) is not a generator and is not registered.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from dbff.errors import InputError
from dbff.models.bayes import BayesUNetE2, proximal_px_for
from dbff.models.blocks import N_STAGES, STRIDE, BevModel
from dbff.models.unet import UNet, UNetE2

DISPLAY_NAMES = {"unet": "UNet", "unet-e2": "UNet/e2", "bayes-unet-e2": "Bayes-UNet/e2"}
"""The paper's names of the registered generators (table rows, figure titles)."""

_REGISTRY: dict[str, Callable[..., BevModel]] = {
    UNet.name: UNet,
    UNetE2.name: UNetE2,
    BayesUNetE2.name: BayesUNetE2,
}


def model_names() -> list[str]:
    """Registered generator names, in the paper's order."""
    return list(_REGISTRY)


def create_model(name: str, **kwargs: Any) -> BevModel:
    """Build the generator ``name`` with its keyword arguments (e.g. ``base_channels=16``).

    Raises :class:`~dbff.errors.InputError` for an unknown name (listing the known ones) or an
    argument the model does not take (listing the ones it does)."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise InputError(f"model: unknown name {name!r}; known: {', '.join(model_names())}") from None
    accepted = list(inspect.signature(cls).parameters)
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise InputError(
            f"model {name!r}: unknown argument(s) {', '.join(unknown)}; it accepts: {', '.join(accepted) or 'none'}"
        )
    return cls(**kwargs)


__all__ = [
    "N_STAGES",
    "STRIDE",
    "BayesUNetE2",
    "BevModel",
    "UNet",
    "UNetE2",
    "create_model",
    "model_names",
    "proximal_px_for",
]
