"""Training speed per model: seconds per step and samples per second, fp32 and bf16-mixed.

The timed loop is the real one: :class:`dbff.training.module.DbffModule` in a Lightning ``Trainer`` (manual
optimisation: generator forward, ``GanLoss.generator_loss``, backward, Adam step, then the
discriminator's loss, backward and step), with the GAN terms on from the first step
(``loss.warmup_steps=0``, ``l_adv`` and ``l_perp`` at their defaults). The perceptual term is
discriminator feature matching (one more D forward on the label): no VGG16 weights can be
downloaded here; with them, ``loss.perceptual=vgg16`` adds a VGG16 forward/backward per step.
Data: one synthetic batch of 2 cm strips (``--rows`` lateral x 1500 forward = the full 30 m, on
the paper's grid, so Bayes-UNet/e2 splits at 304 px) held in memory and fed again every step, so
the numbers are the model + loss + optimiser cost without data loading; about 60 % of the input
and 80 % of the label cells observed.

Per (model, precision): ``--warmup`` untimed steps, then ``--steps`` timed ones; the time of a step
runs from one ``on_train_batch_end`` to the next (so it includes Lightning's per-step overhead);
reported: the median and every step's time, samples/s = batch / median.

    python benchmarks/bench_train.py                 # 256 x 1500 strips, base width 16, batch 1
    python benchmarks/bench_train.py --device cuda --batch 8
    python benchmarks/bench_train.py --smoke         # tiny sizes, well under a minute
"""

from __future__ import annotations

import logging
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lightning as L  # noqa: E402
from lightning.pytorch.callbacks import Callback  # noqa: E402

from _common import emit, load_average, parser  # noqa: E402
from dbff.dataset.tensors import ModelBatch  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.hardware import resolve_precision  # noqa: E402
from dbff.models import model_names  # noqa: E402
from dbff.sections import TrainConfig
from dbff.training.module import DbffModule  # noqa: E402

BENCH = "train"


class _Repeat(Dataset):
    """The same batch ``n`` times (``batch_size=None`` in the loader: items are whole batches)."""

    def __init__(self, batch: ModelBatch, n: int) -> None:
        self.batch, self.n = batch, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> ModelBatch:
        return self.batch


class _StepTimer(Callback):
    """Wall and process CPU time (all threads) at the end of every step."""

    def __init__(self) -> None:
        self.ends: list[tuple[float, float]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.strategy.root_device.type == "cuda":
            torch.cuda.synchronize()
        self.ends.append((time.perf_counter(), time.process_time()))


def synthetic_batch(batch: int, rows: int, cols: int, seed: int = 0) -> ModelBatch:
    """A batch in model units (see :mod:`dbff.dataset.tensors`) with partly observed input and label."""
    g = torch.Generator().manual_seed(seed)
    obs_in = (torch.rand(batch, 1, rows, cols, generator=g) < 0.6).float()
    obs_lab = (torch.rand(batch, 1, rows, cols, generator=g) < 0.8).float()
    y = (torch.rand(batch, 4, rows, cols, generator=g) * 2 - 1) * obs_lab
    x = torch.cat([y * obs_in, obs_in, obs_in], dim=1)
    return ModelBatch(x=x, y=y, mask=obs_lab.expand(-1, 4, -1, -1).contiguous())


def run_one(name: str, precision: str, grid: BevGrid, batch: ModelBatch, base: int, warmup: int, steps: int,
            accelerator: str) -> tuple[list[float], list[float], int]:
    """Per timed step: wall seconds, process CPU seconds; and the generator's parameter count."""
    precision = resolve_precision(precision, "cuda" if accelerator == "gpu" else "cpu").value
    cfg = TrainConfig.from_sections(
        {"name": name, "base_channels": base},
        {"warmup_steps": 0, "perceptual": "feature-matching", "d_base_channels": base},
        {"batch_size": batch.x.shape[0], "crop": ["strip", batch.x.shape[2]], "max_steps": warmup + steps,
         "precision": precision, "log_every_steps": 10_000, "num_workers": 0},
    )
    torch.manual_seed(0)
    module = DbffModule(cfg, grid)
    timer = _StepTimer()
    trainer = L.Trainer(
        accelerator=accelerator, devices=1, precision=precision, max_epochs=-1, max_steps=-1, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        limit_val_batches=0, num_sanity_val_steps=0, callbacks=[timer],
    )
    trainer.fit(module, train_dataloaders=DataLoader(_Repeat(batch, warmup + steps + 1), batch_size=None))
    ends = timer.ends
    if len(ends) != warmup + steps:
        raise RuntimeError(f"{name} {precision}: {len(ends)} steps ran, expected {warmup + steps}")
    pairs = list(zip(ends[warmup - 1:], ends[warmup:]))
    return [b[0] - a[0] for a, b in pairs], [b[1] - a[1] for a, b in pairs], module.model.parameter_count()


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--batch", type=int, default=1, help="samples per step")
    p.add_argument("--rows", type=int, default=256, help="strip rows (lateral)")
    p.add_argument("--base", type=int, default=16, help="generator and discriminator base width")
    p.add_argument("--steps", type=int, default=3, help="timed steps per configuration")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps first (at least 1)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--models", nargs="*", default=model_names())
    p.add_argument("--precisions", nargs="*", default=["32", "bf16-mixed"],
                   help="32, bf16-mixed and/or auto (what dbff picks on this machine)")
    args = p.parse_args()
    if args.smoke:
        # One thread: on shared cores a second one mostly waits (and smoke numbers mean nothing anyway).
        args.rows, args.base, args.steps, args.warmup, args.batch, args.threads = 32, 4, 1, 1, 1, 1
        grid = BevGrid(length_m=12.0, width_m=12.0, res_m=0.04, proximal_m=2.4)  # 300 columns
    else:
        grid = BevGrid(length_m=30.0, width_m=30.0, res_m=0.02, proximal_m=6.0)  # the paper's 1500 columns
    args.warmup = max(1, args.warmup)
    torch.set_num_threads(args.threads)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", module="lightning")
    accelerator = "gpu" if args.device == "cuda" else "cpu"
    batch = synthetic_batch(args.batch, args.rows, grid.shape[1])
    region = (f"one G+D training step (Lightning, manual optimisation, GAN terms on, feature-matching perceptual) on "
              f"{args.batch} x {args.rows} x {grid.shape[1]} strips at {grid.res_m * 100:.0f} cm")
    for name in args.models:
        for precision in args.precisions:
            load0 = load_average()
            times, cpu, params = run_one(name, precision, grid, batch, args.base, args.warmup, args.steps, accelerator)
            med = statistics.median(times)
            common = dict(device=args.device, precision=precision, requested=precision, batch=args.batch, rows=args.rows,
                          cols=grid.shape[1], base_channels=args.base, parameters=params, threads=args.threads,
                          load_average=[round(load0, 2), round(load_average(), 2)])
            emit(BENCH, name, "seconds_per_step", round(med, 4), "s", region, len(times),
                 times=[round(t, 4) for t in times], **common)
            # On shared cores the CPU time shows how much of the wall time the process actually ran.
            emit(BENCH, name, "cpu_seconds_per_step", round(statistics.median(cpu), 4), "s", region, len(cpu),
                 times=[round(t, 4) for t in cpu], **common)
            emit(BENCH, name, "samples_per_s", round(args.batch / med, 4), "samples/s", region, len(times), **common)


if __name__ == "__main__":
    main()
