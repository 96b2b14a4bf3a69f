"""What each part of a trained model contributes: the same checkpoint scored with one part removed.

Every ablation is applied at inference with forward hooks, so the trained weights and the model
code stay as they are, and ``ablated(model, name)`` undoes itself on exit:

* ``prior-only``: the network's residual is zeroed; the output is the parameter-free hole fill
  (models trained with ``fill_prior``) - what the network adds over its own prior.
* ``no-fill-prior``: the model runs as if built without the prior (holes stay 0 in its input and
  nothing is added to its output) - how much the trained network leans on the prior.
* Bayes-UNet/e2 only:

  - ``psi=0``: the prediction step's output is zeroed (the update then queries with zeros and
    the fusion sees no prediction);
  - ``psi=mean``: psi replaced by its mean over the latent rows and columns of each map and
    channel (its level stays, its spatial content goes);
  - ``chi=0``: the measurement update's output is zeroed;
  - ``distal-skips=0``: the decoder's skip features (stages 1-4) of the distal columns are
    zeroed, so the distal region reaches the decoder only through the stage-5 fusion.

A part "carries information" when removing it raises the error, with a paired interval over
held-out samples that excludes 0 (:func:`dbff.stats.paired_difference`).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch

from dbff.errors import InputError

COMMON = ("prior-only", "no-fill-prior")
BAYES = ("psi=0", "psi=mean", "chi=0", "distal-skips=0")


def ablations_for(model: torch.nn.Module) -> list[str]:
    """The ablations that apply to ``model`` (by its registry name and config)."""
    names = list(COMMON) if model.config.get("fill_prior", False) else []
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
        elif name == "prior-only":
            saved_forward = model._forward_padded
            model._forward_padded = lambda x: torch.zeros(x.shape[0], model.out_channels, *x.shape[-2:],
                                                          dtype=x.dtype, device=x.device)
        elif name == "psi=0":
            handles.append(model.prediction.register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
        elif name == "psi=mean":
            handles.append(model.prediction.register_forward_hook(
                lambda m, i, out: out.mean(dim=(-2, -1), keepdim=True).expand_as(out)))
        elif name == "chi=0":
            handles.append(model.update.register_forward_hook(lambda m, i, out: torch.zeros_like(out)))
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
