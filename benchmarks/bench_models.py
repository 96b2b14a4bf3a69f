"""Generator inference: parameters and full-map completion time per registered model.

For every model of :func:`dbff.models.model_names` at its defaults (``base_channels=16``,
Bayes-UNet/e2 with ``proximal_px=304``): parameter count, then the wall time of one forward pass
on a batch of 1 map of ``--rows x --cols`` (default the paper's full 1500 x 1500 at 2 cm) under
``torch.no_grad`` and eval mode, in fp32 and in bf16 autocast, each with contiguous (NCHW) and
channels_last tensors (model and input). Timed region: ``model(x)`` on an input already on the
device (on CUDA followed by ``torch.cuda.synchronize``). The models are timed round-robin (one
call of each per round, ``--repeats`` rounds after one warm-up round) so slow drifts of a shared
machine hit them alike; the median per model is reported, with Hz = 1 / median, and the
Bayes-UNet/e2 / UNet/e2 cost ratio from the same rounds (the issue's bar: at most 1.3). Inputs are
random model-unit maps (values do not change the cost of these dense networks).

    python benchmarks/bench_models.py                 # 1500 x 1500, 3 rounds, CPU (or --device cuda)
    python benchmarks/bench_models.py --smoke         # 32 x 320, 1 round, 1 thread, seconds
    python benchmarks/bench_models.py --threads 1 --dtypes bf16 --formats channels_last

On a CPU shared with other jobs, 2 threads inflate the cost of models with more, smaller ops
(each op's threads wait for the slowest one, which another job may have preempted); 1 thread
gives steadier ratios there.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, parser  # noqa: E402
from dbff.models import create_model, model_names  # noqa: E402

BENCH = "models"


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1500, help="lateral cells (default: the full 2 cm map)")
    p.add_argument("--cols", type=int, default=1500, help="forward cells")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds after one warm-up round")
    p.add_argument("--threads", type=int, default=2, help="torch threads on the CPU")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtypes", default="fp32,bf16", help="comma list of fp32, bf16 (autocast)")
    p.add_argument("--formats", default="contiguous,channels_last", help="comma list of contiguous, channels_last")
    args = p.parse_args()
    if args.smoke:
        # The narrowest map with a distal region at the default split (304 px); one thread.
        args.rows, args.cols, args.repeats, args.threads = 32, 320, 1, 1
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)

    models = {name: create_model(name).eval().to(device) for name in model_names()}
    for name, m in models.items():
        emit(BENCH, name, "parameters", m.parameter_count(), "count", "none", 1, config=m.config)

    x = torch.randn(1, 6, args.rows, args.cols, device=device)
    common = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "threads": args.threads,
        "shape": [1, 6, args.rows, args.cols],
        "torch": torch.__version__,
    }
    for dtype in args.dtypes.split(","):
        for fmt in args.formats.split(","):
            if dtype not in ("fp32", "bf16") or fmt not in ("contiguous", "channels_last"):
                p.error(f"unknown dtype {dtype!r} or memory format {fmt!r}")
            mf = torch.channels_last if fmt == "channels_last" else torch.contiguous_format
            for m in models.values():
                m.to(memory_format=mf)
            xi = x.contiguous(memory_format=mf)
            times: dict[str, list[float]] = {n: [] for n in models}
            cpu: dict[str, list[float]] = {n: [] for n in models}
            load0 = load_average()
            for rnd in range(args.repeats + 1):  # round 0 is the warm-up
                for name, m in models.items():
                    t, c = _time_forward(m, xi, dtype, device)
                    if rnd > 0:
                        times[name].append(t)
                        cpu[name].append(c)
            med = {n: statistics.median(v) for n, v in times.items()}
            for name in models:
                emit(
                    BENCH, name, "full_map_inference_s", med[name], "s", "model(x) under no_grad", args.repeats,
                    hz=1.0 / med[name], dtype=dtype, precision=PRECISION[dtype], memory_format=fmt, times_s=times[name], cpu_s=cpu[name],
                    load_avg_1m=[load0, load_average()], **common,
                )
            emit(
                BENCH, "bayes-unet-e2/unet-e2", "cost_ratio", med["bayes-unet-e2"] / med["unet-e2"], "x",
                "median model(x) time ratio, same rounds", args.repeats, dtype=dtype, precision=PRECISION[dtype],
                memory_format=fmt,
                per_round=[b / e for b, e in zip(times["bayes-unet-e2"], times["unet-e2"])], **common,
            )


PRECISION = {"fp32": "32", "bf16": "bf16-mixed"}
"""``--dtypes`` names as the ``precision`` field of the JSON lines."""


def _time_forward(model: torch.nn.Module, x: torch.Tensor, dtype: str, device: torch.device) -> tuple[float, float]:
    """Wall and process CPU time (s) of one ``model(x)``; checks the output is finite."""
    with torch.no_grad(), torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=dtype == "bf16"):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0, c0 = time.perf_counter(), time.process_time()
        y = model(x)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t, c = time.perf_counter() - t0, time.process_time() - c0
    if y.shape != (x.shape[0], 4, *x.shape[-2:]) or not torch.isfinite(y).all():
        raise RuntimeError(f"{model.name}: bad output {tuple(y.shape)} / non-finite values")
    return t, c


if __name__ == "__main__":
    main()
