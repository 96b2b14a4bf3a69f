"""Training with Lightning: generator + GAN loss, manual optimisation (G then D), exact resume.

``train(cfg, stores, out_dir)`` trains one model of :mod:`dbff.models` on one or more dataset
stores and writes into ``out_dir``: ``config.yaml`` (the effective config), ``last.ckpt`` and
``step-NNNNNN.ckpt`` every ``ckpt_every_steps``, TensorBoard logs under ``tb/``.
:func:`dbff.inference.checkpoints.load_checkpoint` gives the generator back in eval mode, without
Lightning. The same call runs on the CPU, one GPU or DDP over several (``devices``,
``num_nodes``); ``batch_size`` is the global batch, each device gets ``batch_size / world_size``.

Data order, and why a resumed run is exact
    A *step* is one generator update (and one discriminator update once the loss's adversarial
    terms are active). The training samples form one endless stream: stream position ``p`` is
    sample ``perm_e[p % n]`` of epoch ``e = p // n``, where ``perm_e`` is a permutation seeded by
    ``(seed, e)`` only. Step ``s`` trains on positions ``[s * B, (s + 1) * B)`` (``B`` the global
    batch), and rank ``r`` of ``W`` takes the ``r``-th slice of ``B / W`` of them, so the global
    batch of a step is the same on any number of devices. The sampler yields ``(epoch, index)``
    keys and the dataset sets that epoch before reading (:meth:`BevPairDataset.set_epoch`: crop
    offsets are deterministic in ``(seed, epoch, index)``), so an epoch boundary inside a batch and
    any number of DataLoader workers are fine. A checkpoint stores the step count; the resumed
    sampler starts at that step's position (mid-epoch). It also stores the torch / CUDA / numpy /
    Python RNG states, restored when training restarts; the DataLoaders draw their worker seeds
    from their own generators, so iterating them consumes no global randomness. Optimiser and
    discriminator states (spectral-norm vectors included) are part of the checkpoint. With
    ``deterministic`` on the CPU, a resumed run ends with bit-identical weights
    (``tests/test_training.py``).

Validation split
    ``val_runs`` names whole runs held out for validation (across all stores); otherwise
    ``val_fraction`` of every run's samples, the *last* ones in time, so validation pairs form a
    contiguous block rather than random neighbours of training pairs (neighbouring pairs share
    most of their points). Even so, the last training maps before that block cover much of the
    same ground as the first validation maps (92-97 % of the footprint for adjacent samples), so
    training samples whose ground footprint (the grid's rectangle placed at the sample's pose)
    shares more than ``val_max_overlap`` of itself with any validation sample of the same run are
    dropped from training (:func:`footprint_overlap`). Whole validation runs are not checked: runs
    of different logs have unrelated frames. Validation reads the same window shape as training, at the offsets of
    epoch 0 (fixed), and reports the masked L1 (:func:`dbff.training.losses.masked_l1_sums`) of RGB, height and both.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import Callback

import dbff
from dbff.config import to_dict, write_config
from dbff.dataset.store import DatasetStore
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.sections import TrainConfig
from dbff.training.module import DbffDataModule, DbffModule
from dbff.training.resume import LAST_CKPT, StepCheckpoint, resume_step

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------ train


def _quiet_lightning() -> None:
    """Route Lightning's own log lines through dbff's handlers (once, not twice) and keep its
    start-up chatter (accelerator summary, tips) for ``--verbose``."""
    import warnings

    for name in ("lightning.pytorch", "lightning.fabric"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
        lg.setLevel(logging.INFO if log.isEnabledFor(logging.DEBUG) else logging.WARNING)
    # Lightning 2.6's own use of a torch pytree API that torch deprecates; nothing for users to do.
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")


def train(
    cfg: TrainConfig,
    stores: Sequence[str | Path],
    out_dir: str | Path,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    resume: bool = False,
    callbacks: Sequence[Callback] = (),
) -> Path:
    """Train ``cfg.model`` on ``stores``; returns the path of ``out_dir/last.ckpt``.

    ``resume``: continue from ``out_dir/last.ckpt`` when it exists (else start afresh); without it
    an existing ``last.ckpt`` is an error rather than being overwritten. ``devices`` per node,
    ``accelerator``: ``cpu``, ``gpu``, ``auto``. DDP (gloo on CPUs, NCCL on GPUs) whenever the
    world (``devices * num_nodes``) has more than one process. ``callbacks``: extra Lightning
    callbacks (they see the :class:`DbffModule`).
    """
    from dbff.hardware import accelerator_device, resolve_precision

    _quiet_lightning()
    stores = [Path(p) for p in stores]
    _check_world(stores, devices, num_nodes)
    precision = resolve_precision(cfg.precision, accelerator_device(accelerator))
    cfg = dataclasses.replace(cfg, precision=precision.value)
    log.info("precision: %s", precision.describe())
    grid = _common_grid(stores)
    out_dir = Path(out_dir)
    with _only_writer(out_dir):
        return _train_into(cfg, stores, out_dir, grid, precision, devices, num_nodes, accelerator, resume, callbacks)


LOCK_FILE = ".train.lock"


@contextmanager
def _only_writer(out_dir: Path):
    """Hold ``out_dir/.train.lock`` while training: a second ``dbff train`` into the same folder
    would interleave its checkpoints with this one's, so it is refused at once. Only the launching
    process locks (DDP's other ranks have ``LOCAL_RANK`` set); a no-op where there is no ``fcntl``."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    if int(os.environ.get("LOCAL_RANK", "0") or 0) != 0:
        yield
        return
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / LOCK_FILE, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"{out_dir}: another `dbff train` is writing into this folder; wait for it to finish "
                             "or choose another --out") from None
        try:
            yield
        finally:
            # A run refused before it wrote anything (a damaged store, say) leaves no folder behind.
            if created and [p.name for p in out_dir.iterdir()] == [LOCK_FILE]:
                (out_dir / LOCK_FILE).unlink()
                out_dir.rmdir()
            fcntl.flock(f, fcntl.LOCK_UN)


def _train_into(cfg: TrainConfig, stores: list[Path], out_dir: Path, grid: BevGrid, precision, devices: int,
                num_nodes: int, accelerator: str, resume: bool, callbacks: Sequence[Callback]) -> Path:
    """:func:`train` with the folder held (see :func:`_only_writer`)."""
    last = out_dir / LAST_CKPT
    start_step = resume_step(last, resume, cfg, grid, stores)
    if start_step >= cfg.max_steps:
        log.info("%s is at step %d >= train.max_steps=%d: nothing to do", last, start_step, cfg.max_steps)
        return last

    L.seed_everything(cfg.seed, workers=False, verbose=False)
    module = DbffModule(cfg, grid, stores)
    data = DbffDataModule(stores, cfg, start_step=start_step)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = _trainer(cfg, out_dir, data, devices, num_nodes, accelerator, callbacks)
    if trainer.is_global_zero:
        _write_run_config(cfg, out_dir, module, stores, grid, precision.describe(), trainer.world_size)
    if cfg.batch_size % trainer.world_size:
        raise InputError(f"config train.batch_size={cfg.batch_size} does not divide by the world size {trainer.world_size}")
    log.info("training %s (%d parameters) on %d samples (%d for validation), %d steps of %d, world size %d",
             cfg.model, module.model.parameter_count(), len(data.train_set),
             len(data.val_set) if data.val_set is not None else 0, cfg.max_steps, cfg.batch_size, trainer.world_size)
    if num_nodes > 1:
        log.info("waiting for all %d nodes at %s:%s (this is node %s)", num_nodes, os.environ.get("MASTER_ADDR"),
                 os.environ.get("MASTER_PORT", "default port"), os.environ.get("NODE_RANK", "from the cluster"))
    _fit(trainer, module, data, last if last.exists() else None)  # exists only when resuming (checked above)
    return last


def _check_world(stores: list[Path], devices: int, num_nodes: int) -> None:
    if not stores:
        raise InputError("train: no dataset store given (--data)")
    if devices < 1 or num_nodes < 1:
        raise InputError(f"train: --devices and --num-nodes must be >= 1, got {devices} and {num_nodes}")
    if num_nodes > 1:
        _check_multinode(num_nodes)


def _write_run_config(cfg: TrainConfig, out_dir: Path, module: DbffModule, stores: list[Path], grid: BevGrid,
                      precision: str, world_size: int) -> None:
    """``out_dir/config.yaml``: the three training sections (a preset) plus what the run resolved."""
    write_config(cfg.sections(), out_dir / "config.yaml", extra={
        "dbff_version": dbff.__version__, "precision": precision,
        "data": [str(p) for p in stores], "grid": to_dict(grid),
        "world_size": world_size, "per_device_batch": cfg.batch_size // world_size,
        "model_config": to_dict(module.model.config), "parameter_count": module.model.parameter_count(),
        "loss_describe": module.loss.describe(),
    })


def _trainer(cfg: TrainConfig, out_dir: Path, data: DbffDataModule, devices: int, num_nodes: int, accelerator: str,
             callbacks: Sequence[Callback]) -> L.Trainer:
    """The Lightning trainer: step-counted validation and checkpoints, DDP over more than one process."""
    from lightning.pytorch.loggers import TensorBoardLogger
    from lightning.pytorch.strategies import DDPStrategy

    multi = devices * num_nodes > 1
    return L.Trainer(
        accelerator=accelerator,
        devices=devices,
        num_nodes=num_nodes,
        # D's parameters get no gradient during the warm-up and G's none in D's backward.
        strategy=DDPStrategy(find_unused_parameters=True) if multi else "auto",
        precision=cfg.precision,
        max_epochs=-1,  # the stream is endless; the module stops at cfg.max_steps
        max_steps=-1,
        # In steps (an endless stream has no epochs to count in); 0: only at the end.
        val_check_interval=cfg.val_every_steps or cfg.max_steps + 1,
        check_val_every_n_epoch=None,
        limit_val_batches=0 if data.val_set is None else cfg.val_max_batches if cfg.val_max_batches is not None else 1.0,
        num_sanity_val_steps=0,
        use_distributed_sampler=False,  # StreamSampler shards by rank itself
        deterministic=cfg.deterministic,
        logger=TensorBoardLogger(str(out_dir), name="tb", version="", default_hp_metric=False),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[StepCheckpoint(out_dir, cfg.ckpt_every_steps, cfg.max_steps), *callbacks],
        default_root_dir=str(out_dir),
    )


def _fit(trainer: L.Trainer, module: DbffModule, data: DbffDataModule, ckpt_path: Path | None) -> None:
    """``trainer.fit``; an interruption (Ctrl+C) is raised as KeyboardInterrupt."""
    try:
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None)
    except SystemExit:
        # Lightning turns Ctrl+C into a graceful shutdown and exit(1), ignoring SIGINT from then
        # on; report it as an interruption (the command line prints how to resume, exit 130).
        if trainer.interrupted:
            import signal

            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt from None
        raise
    except RuntimeError as exc:  # torch names a DataLoader worker that died (killed, out of memory)
        if "DataLoader worker" not in str(exc):
            raise
        from dbff.errors import WorkerDied

        first = str(exc).strip().splitlines()[0].rstrip(".")
        raise WorkerDied(f"train: {first}; the checkpoints written so far are kept, rerun the same "
                         "command with --resume") from exc
    except (ConnectionError, EOFError) as exc:
        # A worker killed while it hands over a batch (its tensors' shared memory travels over a
        # socket) resets the connection before torch sees the worker gone.
        if data.cfg.num_workers == 0 or trainer.world_size > 1:
            raise
        from dbff.errors import WorkerDied

        raise WorkerDied(f"train: DataLoader worker connection lost while reading a batch ({type(exc).__name__}: "
                         f"{exc}): a worker died (killed, or out of memory?); the checkpoints written so far "
                         "are kept, rerun the same command with --resume") from exc
    if trainer.interrupted:
        raise KeyboardInterrupt


_CLUSTER_ENV = ("SLURM_JOB_ID", "TORCHELASTIC_RUN_ID", "LSB_JOBID", "OMPI_COMM_WORLD_SIZE", "KUBERNETES_SERVICE_HOST")


def _check_multinode(num_nodes: int) -> None:
    """Without a cluster launcher, a multi-node run needs ``MASTER_ADDR`` and ``NODE_RANK`` on each
    machine; without them every process would wait for nodes that never come."""
    if any(os.environ.get(k) for k in _CLUSTER_ENV):
        return
    missing = [k for k in ("MASTER_ADDR", "NODE_RANK") if not os.environ.get(k)]
    if missing:
        raise InputError(
            f"--num-nodes {num_nodes}: set {' and '.join(missing)} (and MASTER_PORT) on each machine, "
            "e.g. MASTER_ADDR=head NODE_RANK=0 on the first, or launch with SLURM / torchrun; "
            "on one machine use --devices instead")


def _common_grid(stores: Sequence[Path]) -> BevGrid:
    grids = [DatasetStore.open(p).grid for p in stores]
    for p, g in zip(stores[1:], grids[1:]):
        if g != grids[0]:
            raise InputError(f"{p}: grid {g} differs from {stores[0]}'s {grids[0]}; train on stores of one grid")
    return grids[0]


