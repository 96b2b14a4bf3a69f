"""The config sections of the stages, typed and checked on construction (torch-free).

:class:`dbff.settings.DbffConfig` holds one of each; a section is also what a stage's constructor
or function takes directly (``TrainConfig`` for :func:`dbff.training.loop.train`, ...)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from dbff.config import coerce, from_dict, to_dict
from dbff.errors import InputError

Precision = Literal["auto", "32", "bf16-mixed"]
"""``auto``: bf16 autocast where the device runs bf16 natively, else fp32
(:func:`dbff.hardware.resolve_precision`); ``32``; ``bf16-mixed`` (weights stay fp32)."""


# -------------------------------------------------------------------------------------------- models

MODEL_ARGS: dict[str, dict[str, type]] = {
    "unet": {"base_channels": int, "fill_prior": bool, "input_blend": bool, "uncertainty": bool, "scale_head": str},
    "unet-e2": {"base_channels": int, "fill_prior": bool, "input_blend": bool, "uncertainty": bool, "scale_head": str},
    "bayes-unet-e2": {"base_channels": int, "proximal_px": int, "attn_window_rows": int, "latent_dim": int,
                      "gru_kernel": int, "fill_prior": bool, "input_blend": bool, "update": str,
                      "distal_skip_dropout": float, "distal_skip_gate": bool, "uncertainty": bool, "scale_head": str},
}
"""Registered generators (the paper's order) and the keyword arguments of each constructor, so
the ``model:`` section is checked without building a model (a test keeps this table equal to the
constructors' signatures)."""


def model_names() -> list[str]:
    """Registered generator names, in the paper's order."""
    return list(MODEL_ARGS)


def check_model_args(name: Any, kwargs: dict[str, Any], where: str = "model") -> dict[str, Any]:
    """``kwargs`` of generator ``name`` with their types checked; unknown names and arguments list
    the known ones."""
    if not isinstance(name, str):
        raise InputError(f"config {where}.name: expected a string, got {name!r}")
    if name not in MODEL_ARGS:
        raise InputError(f"config {where}.name: unknown model {name!r}; known: {', '.join(MODEL_ARGS)}")
    accepted = MODEL_ARGS[name]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise InputError(f"config {where}.{unknown[0]}: model {name!r} takes no such argument; "
                         f"it accepts: {', '.join(accepted)}")
    out = {k: coerce(accepted[k], v, f"{where}.{k}") for k, v in kwargs.items()}
    for k, v in out.items():
        problem = _MODEL_ARG_LIMITS.get(k, lambda _: None)(v)
        if problem:
            raise InputError(f"config {where}.{k}: {problem}, got {v!r}")
    return out


_MODEL_ARG_LIMITS = {
    "base_channels": lambda v: None if v >= 1 else "must be >= 1",
    "latent_dim": lambda v: None if v >= 1 else "must be >= 1",
    "proximal_px": lambda v: None if v >= 1 else "must be >= 1 (cells)",
    "attn_window_rows": lambda v: None if v >= 1 and v % 2 else "must be a positive odd number",
    "gru_kernel": lambda v: None if v >= 1 and v % 2 else "must be a positive odd number",
    "distal_skip_dropout": lambda v: None if 0.0 <= v < 1.0 else "must lie in [0, 1)",
    "update": lambda v: None if v in ("concat", "residual") else "must be one of concat, residual",
    "scale_head": lambda v: None if v in ("branch", "shared") else "must be one of branch, shared",
}
"""What each model argument may be, checked with the config (before any model is built)."""


# -------------------------------------------------------------------------------------------- fusion


@dataclass(frozen=True)
class FusionConfig:
    """How poses are sampled and which frames feed the input and label maps."""

    sample_every_frames: int | None = 5
    """Sample every k-th clock tick (with 10 Hz poses, 5 = every 0.5 s). Ignored when
    ``sample_every_m`` is set."""
    sample_every_m: float | None = None
    """Sample each time the vehicle has driven this many metres (m); takes precedence over
    ``sample_every_frames`` when set (a stopped vehicle then yields no duplicate samples)."""
    past_s: float = 4.0
    """Past window (s) for the input and the label. 4 s: at 3-6 m/s the vehicle was 12-24 m back
    and saw the proximal 6 m from close up (the dense, reliable input the paper describes), while
    older frames only add points behind the vehicle (outside the forward map) and odometry drift."""
    require_full_past: bool = True
    """Skip (and count) poses less than ``past_s`` after the trajectory's start: their input would
    lack history that every later sample has (the very first pose has none at all)."""
    future_m: float = 32.0
    """Distance (m) the vehicle must drive after ``t`` for the label: at least the grid's 30 m
    length, so the label's far end has been seen from close by; 2 m more covers the vehicle's
    own length past the map edge."""
    future_s_max: float = 30.0
    """Cap (s) on the future window: poses whose ``future_m`` takes longer (a long stop) are
    skipped, so a label never mixes in frames from minutes later."""
    clock: Literal["poses", "stereo"] = "poses"
    """Which timestamps are sampled: the Run's (estimated) pose stamps, or the stamps of its first
    stereo stream (then every sample has a camera frame exactly at ``t``). The clock index is the
    sample's frame index."""
    cache_mb: float = 2048.0
    """Memory budget (MiB) of the LRU cache of registered frames."""

    def __post_init__(self) -> None:
        if self.sample_every_m is None:
            if self.sample_every_frames is None or self.sample_every_frames < 1:
                raise InputError(
                    "fusion.sample_every_frames must be an integer >= 1 when fusion.sample_every_m "
                    f"is not set, got {self.sample_every_frames!r}"
                )
        elif not (math.isfinite(self.sample_every_m) and self.sample_every_m > 0):
            raise InputError(f"fusion.sample_every_m must be > 0 m, got {self.sample_every_m!r}")
        for name in ("past_s", "future_m", "future_s_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"fusion.{name} must be a finite number >= 0, got {value!r}")
        if self.cache_mb <= 0:
            raise InputError(f"fusion.cache_mb must be > 0, got {self.cache_mb!r}")


# -------------------------------------------------------------------------------------------- mapper


Strategy = Literal["avg", "idw", "closest"]


SourceSel = Literal["stereo", "lidar", "all"]


@dataclass
class MapperConfig:
    """Which points and which strategy make each layer (defaults: the paper's)."""

    rgb_strategy: Strategy = "closest"
    rgb_source: SourceSel = "stereo"
    height_strategy: Strategy = "idw"
    height_source: SourceSel = "lidar"
    idw_d_min_m: float = 1.0
    """IDW weight is ``1 / max(range_m, idw_d_min_m)`` (m); see :mod:`dbff.fusion.mapping` for why."""
    voxel_downsample: bool = False
    """Keep only the minimum-range point per 3-D voxel of ``res_m`` (per source) before mapping."""

    def __post_init__(self) -> None:
        for name in ("rgb_strategy", "height_strategy"):
            if getattr(self, name) not in ("avg", "idw", "closest"):
                raise InputError(f"mapper.{name}: {getattr(self, name)!r} is not one of ['avg', 'idw', 'closest']")
        for name in ("rgb_source", "height_source"):
            if getattr(self, name) not in ("stereo", "lidar", "all"):
                raise InputError(f"mapper.{name}: {getattr(self, name)!r} is not one of ['stereo', 'lidar', 'all']")
        if not (math.isfinite(self.idw_d_min_m) and self.idw_d_min_m > 0):
            raise InputError(f"mapper.idw_d_min_m must be a positive number, got {self.idw_d_min_m!r}")


# ---------------------------------------------------------------------------------------------- loss


Perceptual = Literal["auto", "vgg16", "feature-matching", "none"]


PERCEPTUAL_LAYERS = ("relu1_2", "relu2_2", "relu3_3", "relu4_3")
"""LPIPS's VGG layers without relu5_3: at 2 cm a relu5_3 cell spans 16 x 16 px = 32 cm and costs a
third more compute for little texture signal; relu1_2..relu4_3 cover 2 cm to 16 cm detail."""


@dataclass
class LossConfig:
    """Loss weights and choices (config section ``loss``).

    Defaults: L1 leads (``l_rec = 1``) because MAE is the headline metric and the adversarial term
    alone would trade it for texture; ``l_adv = 0.01`` is pix2pix's L1:GAN ratio (100:1), enough to
    sharpen texture without the BCE (about 0.7 per head) swamping an L1 of about 0.1 in model
    units; ``l_perp = 0.1`` puts the LPIPS-style distance (about 0.1-0.5 before training) at a
    fraction of L1 as in perceptual-loss inpainting setups. ``warmup_steps`` of L1 only gives the
    discriminator a plausible generator to start from.
    """

    l_rec: float = 1.0
    l_adv: float = 0.01
    l_perp: float = 0.1
    warmup_steps: int = 500
    perceptual: Perceptual = "auto"
    """``auto``: VGG16 when its weights are found, else feature matching with a warning."""
    perceptual_weights: str | None = None
    """VGG16 weight file (or a folder holding ``vgg16-397923af.pth``); None: the torch hub cache."""
    perceptual_layers: tuple[str, ...] = PERCEPTUAL_LAYERS
    d_base_channels: int = 8
    """Discriminator widths 8, 16, 32, 64, 64 (0.33 M parameters): its forward costs about a third
    of UNet's (base 16) on the same map (3.0 vs 9.0 GFLOP on 128 x 752); a step runs D forward and
    backward on 2-3 maps and once more in the generator's pass, so at 8 D's share of a step is about
    the generator's, at 16 (1.3x UNet per map) about four times it. Raise it on a GPU."""
    d_sees_mask: bool = True
    """Give the discriminator the label's two mask channels after the masked map, so it need not
    infer where the holes are (they are the same for real and fake)."""
    cutmix: bool = False
    """CutMix consistency regularisation of the discriminator (Schonfeld et al.)."""
    cutmix_prob: float = 0.5
    """Share of discriminator steps that add the CutMix terms."""

    def __post_init__(self) -> None:
        for name in ("l_rec", "l_adv", "l_perp"):
            if getattr(self, name) < 0:
                raise InputError(f"loss.{name}: must be >= 0, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            raise InputError(f"loss.warmup_steps: must be >= 0, got {self.warmup_steps}")
        if self.d_base_channels < 1:
            raise InputError(f"loss.d_base_channels: must be >= 1, got {self.d_base_channels}")
        if not 0.0 <= self.cutmix_prob <= 1.0:
            raise InputError(f"loss.cutmix_prob: must be in [0, 1], got {self.cutmix_prob}")


# --------------------------------------------------------------------------------------------- train


@dataclass
class TrainConfig:
    """Everything a training run needs besides the data: model, loss, optimiser, schedule.

    Written to ``out_dir/config.yaml`` as three sections: ``model:`` (``name`` plus the model's
    keyword arguments), ``loss:`` (:class:`LossConfig`) and ``train:`` (the rest).
    """

    model: str = "bayes-unet-e2"
    """Registered generator name (:func:`model_names`)."""
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of :func:`dbff.models.create_model` (e.g. ``base_channels``)."""
    loss: LossConfig = field(default_factory=LossConfig)
    lr_g: float = 2e-4
    """Generator Adam learning rate."""
    lr_d: float = 2e-4
    """Discriminator Adam learning rate."""
    betas: tuple[float, float] = (0.5, 0.999)
    """Adam betas of both optimisers (the usual GAN choice)."""
    batch_size: int = 4
    """Global batch (samples per step over all devices); must divide by the world size."""
    crop: tuple[str, int] | tuple[str, int, int] | None = ("strip", 256)
    """Training window: ``["strip", rows]`` (full 30 m forward extent, a band of lateral rows; what
    Bayes-UNet/e2 needs), ``["crop", h, w]`` or null (full maps)."""
    max_steps: int = 2000
    """Training steps (generator updates) in total, counted across resumes."""
    val_every_steps: int = 500
    """Validate every this many steps (and at the end); 0: only at the end."""
    val_fraction: float = 0.1
    """Fraction of each run's samples (the last ones in time) held out, when ``val_runs`` is unset."""
    val_runs: list[str] | None = None
    """Run names held out for validation (overrides ``val_fraction``)."""
    val_max_overlap: float = 0.05
    """With ``val_fraction``: training samples sharing more than this fraction of their ground
    footprint with a validation sample of their run are dropped from training (1: no gap)."""
    val_max_batches: int | None = 16
    """At most this many validation batches per device per validation (null: all)."""
    seed: int = 0
    precision: Precision = "auto"
    """``auto`` (bf16 autocast where the device computes bf16 natively: recent GPUs, CPUs with
    AVX512_BF16 / AMX; fp32 elsewhere), ``32`` or ``bf16-mixed``; weights stay fp32. The resolved
    value is what ``config.yaml`` and the checkpoint record."""
    num_workers: int = 2
    """DataLoader worker processes per device (0: load in the training process)."""
    ckpt_every_steps: int = 500
    """Write ``step-NNNNNN.ckpt`` and refresh ``last.ckpt`` every this many steps (and at the end)."""
    log_every_steps: int = 10
    """Log losses (TensorBoard and one console line) every this many steps."""
    deterministic: bool = False
    """``torch.use_deterministic_algorithms`` (slower on GPUs; needed for bit-exact resume there)."""
    measurement_dropout: float = 0.0
    """Probability that a training sample's distal measurement is withheld (:mod:`dbff.dataset.withhold`):
    its observed cells beyond the proximal split thinned to a kept fraction drawn uniformly from
    ``measurement_keep``, so a filter must learn to predict from the near field. Off by default: on
    the built-in world's development worlds 0.5 made UNet/e2 better (height with the full input,
    colour on thinned input) and Bayes-UNet/e2 worse, and did not make the filter use its prediction."""
    measurement_keep: tuple[float, float] = (0.0, 1.0)
    """Range of the kept fraction of a withheld sample."""
    input_cut_m: float | None = None
    """Train (and validate) on inputs with no cell beyond this forward distance (m): a model of
    what the near field alone says about the far field."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_steps", "ckpt_every_steps", "log_every_steps"):
            if getattr(self, name) < 1:
                raise InputError(f"config train.{name}: must be >= 1, got {getattr(self, name)}")
        if self.val_every_steps < 0:
            raise InputError(f"config train.val_every_steps: must be >= 0, got {self.val_every_steps}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise InputError(f"config train.val_fraction: must lie in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.val_max_overlap <= 1.0:
            raise InputError(f"config train.val_max_overlap: must lie in [0, 1], got {self.val_max_overlap}")
        if self.num_workers < 0:
            raise InputError(f"config train.num_workers: must be >= 0, got {self.num_workers}")
        for name in ("lr_g", "lr_d"):
            if not getattr(self, name) > 0:
                raise InputError(f"config train.{name}: must be > 0, got {getattr(self, name)}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise InputError(f"config train.betas: two numbers in [0, 1), got {list(self.betas)}")
        lo, hi = self.measurement_keep
        if not (0.0 <= self.measurement_dropout <= 1.0 and 0.0 <= lo <= hi <= 1.0):
            raise InputError(f"config train.measurement_dropout / measurement_keep: a probability and a range in [0, 1], "
                             f"got {self.measurement_dropout}, {list(self.measurement_keep)}")
        if self.input_cut_m is not None and not self.input_cut_m >= 0:
            raise InputError(f"config train.input_cut_m: a forward distance >= 0 m or null, got {self.input_cut_m}")
        self.measurement_keep = tuple(self.measurement_keep)
        self.crop = tuple(self.crop) if self.crop is not None else None  # YAML gives lists

    @classmethod
    def from_sections(cls, model: dict[str, Any] | None, loss: dict[str, Any] | None,
                      train: dict[str, Any] | None) -> TrainConfig:
        """Build from the ``model:``, ``loss:`` and ``train:`` sections of a preset (clear errors)."""
        model = dict(model or {})
        name = model.pop("name", cls.model)
        kwargs = check_model_args(name, model)
        train = dict(train or {})
        for key in ("model", "model_kwargs", "loss"):
            if key in train:
                raise InputError(f"config train.{key}: set it in the {key.split('_')[0]}: section instead")
        cfg = from_dict(cls, train, "train")
        cfg.model = name
        cfg.model_kwargs = kwargs
        cfg.loss = from_dict(LossConfig, loss or {}, "loss")
        return cfg

    def sections(self) -> dict[str, Any]:
        """The ``model`` / ``loss`` / ``train`` sections (plain YAML-able data)."""
        train = {k: v for k, v in to_dict(self).items() if k not in ("model", "model_kwargs", "loss")}
        return {"model": {"name": self.model, **to_dict(self.model_kwargs)}, "loss": to_dict(self.loss), "train": train}


# ------------------------------------------------------------------------------------------ evaluate


SSIM_KERNEL = 11
"""SSIM's Gaussian window side: ``2 * int(3.5 * sigma + 0.5) + 1`` for sigma 1.5, scikit-image's truncation."""


SSIM_BORDER = (SSIM_KERNEL - 1) // 2
"""Cells this close to the map edge are not scored for SSIM (their window leaves the map)."""


DISTANCE_BINS_M: tuple[tuple[float, float], ...] = ((0.0, 6.0), (6.0, 20.0), (20.0, 30.0))
"""Forward distance bins (m) of the MAE split; the last bin includes its upper edge."""


FILL_NAMES, DEFAULT_FILLS = ("mean", "nn", "pull-push", "normconv", "biharmonic"), ("nn", "pull-push", "normconv")
"""The classical fills of :mod:`dbff.evaluation.fills`, and those Table I scores by default."""


@dataclass
class EvalConfig:
    """The ``evaluate:`` section of a preset."""

    max_samples: int | None = None
    """At most this many samples of each store, evenly spread over it (None: all)."""
    strip_rows: int | None = None
    """Score lateral strips of this many rows (all columns; random rows from ``seed``) instead of full maps."""
    fid: bool = True
    """Compute FID (on a CPU the Inception network is by far the slowest part)."""
    ssim: bool = True
    """Compute SSIM (off where only the MAE is read: at 2 cm its Gaussian window costs a model's
    forward pass per row and map)."""
    fid_weights: str | None = None
    """Published Inception weights (file or folder), ``"random"`` for the seeded fallback, or None
    to look in the torch hub cache (falls back with a warning)."""
    fid_tile: int = 256
    """FID tile side (cells)."""
    fid_min_observed: float = 0.5
    """Keep a tile when at least this fraction of its cells was observed by the target."""
    fid_max_tiles_per_map: int | None = None
    """Use at most this many of a map's kept tiles, evenly spread over them (None: all), for speed."""
    fid_resize: int | None = 299
    """Side tiles are resized to before the Inception network (299 as published; None: native)."""
    distance_bins_m: list[list[float]] = field(default_factory=lambda: [list(b) for b in DISTANCE_BINS_M])
    """Forward distance bins (m) for the MAE split; the last includes its upper edge."""
    truth: bool = True
    """Also score against the true terrain where a store has it."""
    fills: list[str] = field(default_factory=lambda: list(DEFAULT_FILLS))
    """Classical fills scored beside the models; ``biharmonic`` needs ``pip install 'dbff[fills]'``."""
    distal_keep: float = 1.0
    """Withhold the measurement: keep this fraction of the input's observed cells beyond the
    proximal split (:mod:`dbff.dataset.withhold`; the same cells for every method of a sample)."""
    cut_m: float | None = None
    """Withhold the measurement: no input cell beyond this forward distance (m)."""
    device: str = "cpu"
    precision: Precision = "auto"
    """Of the models' forward passes (metrics are computed in fp32); ``auto`` as in ``train``."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_samples is not None and self.max_samples < 1:
            raise InputError(f"evaluate.max_samples: expected a positive integer or null, got {self.max_samples}")
        if self.strip_rows is not None and self.strip_rows < 2 * SSIM_BORDER + 1:
            raise InputError(f"evaluate.strip_rows: at least {2 * SSIM_BORDER + 1} rows (the SSIM window), got {self.strip_rows}")
        if self.fid_tile < 16:
            raise InputError(f"evaluate.fid_tile: expected at least 16 cells, got {self.fid_tile}")
        if not 0.0 <= self.fid_min_observed <= 1.0:
            raise InputError(f"evaluate.fid_min_observed: expected a fraction in [0, 1], got {self.fid_min_observed}")
        if self.fid_max_tiles_per_map is not None and self.fid_max_tiles_per_map < 1:
            raise InputError(f"evaluate.fid_max_tiles_per_map: expected a positive integer or null, got {self.fid_max_tiles_per_map}")
        for b in self.distance_bins_m:
            if len(b) != 2 or not b[0] < b[1]:
                raise InputError(f"evaluate.distance_bins_m: each bin is [lo, hi] with lo < hi (m), got {b}")
        if not 0.0 <= self.distal_keep <= 1.0:
            raise InputError(f"evaluate.distal_keep: a kept fraction in [0, 1], got {self.distal_keep}")
        if self.cut_m is not None and not self.cut_m >= 0:
            raise InputError(f"evaluate.cut_m: a forward distance >= 0 m or null, got {self.cut_m}")
        if set(self.fills) - set(FILL_NAMES) or len(set(self.fills)) != len(self.fills):
            raise InputError(f"evaluate.fills: each of {', '.join(FILL_NAMES)} at most once, got {self.fills}")

    @property
    def bins(self) -> tuple[tuple[float, float], ...]:
        return tuple((float(lo), float(hi)) for lo, hi in self.distance_bins_m)


# ---------------------------------------------------------------------------------------------- demo


@dataclass
class DemoConfig:
    """The ``demo:`` section: which drives to simulate and which models to train."""

    train_seed: int = 0
    test_seed: int = 1
    train_length_m: float = 60.0
    test_length_m: float = 45.0
    models: list[str] = field(default_factory=lambda: ["unet", "unet-e2", "bayes-unet-e2"])
    panels: int = 1
    """Held-out samples drawn as input / prediction / label panels, per model."""
    show_samples: int = 8
    """Held-out samples in the density-versus-range profile (``dbff show``)."""
    downstream: bool = True
    """Run the downstream stages (cost labels, costmap and Table II, clustering)."""
    encoder: str = "bayes-unet-e2"
    """The trained model whose frozen encoder the costmap and the clustering use (the paper's)."""
    costmap_eval_samples: int | None = 4
    """Held-out samples in Table II (evenly spread); null: all."""
    own_encoders: bool = True
    """Also train a cost MLP on every other model's own encoder and score Table II that way
    (``costmap/own/table2_own.md``), beside the common-encoder table."""

    def __post_init__(self) -> None:
        if self.train_seed == self.test_seed:
            raise InputError("config demo: train_seed and test_seed must differ (the held-out drive is another world)")
        unknown = [m for m in self.models if m not in MODEL_ARGS]
        if unknown:
            raise InputError(f"config demo.models: unknown model(s) {unknown}; known: {', '.join(MODEL_ARGS)}")
        if self.downstream and self.encoder not in self.models:
            raise InputError(f"config demo.encoder: {self.encoder!r} is not among demo.models {self.models}")
