"""Exported models: onnxruntime against PyTorch on full maps, for every registered model.

Each model at its defaults (``base_channels=16``; Bayes-UNet/e2 with ``proximal_px=304``; seeded
random weights), or the generator of ``--ckpt`` files (trained weights; exported at ``--rows x
--cols`` whatever their grid: the networks are convolutional), is exported with ``dbff export``'s
code path (:func:`dbff.inference.export.export_loaded`: ONNX opset 18 through ``torch.export``).
Reported per model:

* ``max_abs_diff``: the largest |onnxruntime - PyTorch| over the whole output in model units
  (RGB in [-1, 1], height / 2 m) on a synthetic sparse map other than the export's check (seed 5);
  bar: <= 1e-4 on the full 1500 x 1500 map;
* ``full_map_inference_s`` for ``impl`` ``torch`` and ``onnxruntime``: median wall time of one
  forward pass (fp32, batch 1, ``--threads`` threads for both), timed round-robin (one call of
  each runtime per round, after one warm-up round) so drifts of a shared machine hit both alike,
  and their ratio from the same rounds.

    python benchmarks/bench_export.py                 # 1500 x 1500, 3 rounds, 2 threads
    python benchmarks/bench_export.py --smoke         # 32 x 320, 1 round, seconds
    python benchmarks/bench_export.py --ckpt runs/train/*/last.ckpt   # trained weights
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, parser  # noqa: E402
from dbff.grid import BevGrid  # noqa: E402
from dbff.inference.checkpoints import LoadedModel, load_checkpoint  # noqa: E402
from dbff.inference.export import export_loaded, onnx_session, synthetic_input  # noqa: E402
from dbff.models import create_model, model_names  # noqa: E402

BENCH = "export"


def _generators(args) -> list[LoadedModel]:
    if args.ckpt:
        return [load_checkpoint(c) for c in args.ckpt]
    out = []
    for name in model_names():
        torch.manual_seed(0)
        m = create_model(name).eval()
        out.append(LoadedModel(model=m, name=name, config={}, step=0, parameter_count=m.parameter_count(),
                               grid=BevGrid().to_dict()))
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1500, help="lateral cells (default: the full 2 cm map)")
    p.add_argument("--cols", type=int, default=1500, help="forward cells")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds after one warm-up round")
    p.add_argument("--threads", type=int, default=2, help="threads of PyTorch and of onnxruntime")
    p.add_argument("--ckpt", type=Path, nargs="*", default=[], help="export these checkpoints (on their grids)")
    args = p.parse_args()
    if args.smoke:
        args.rows, args.cols, args.repeats, args.threads = 32, 320, 1, 1
    torch.set_num_threads(args.threads)
    shape = (args.rows, args.cols)
    with tempfile.TemporaryDirectory() as tmp:
        for loaded in _generators(args):
            _one(loaded, shape, Path(tmp) / loaded.name, args)


def _one(loaded: LoadedModel, shape: tuple[int, int], out: Path, args) -> None:
    t0 = time.perf_counter()
    done = export_loaded(loaded, out, shape=shape)
    t_export = time.perf_counter() - t0
    rows, cols = done.convention["input"]["shape"][-2:]
    x = synthetic_input((rows, cols), seed=5)
    model, sess = loaded.model, onnx_session(done.path, threads=args.threads)
    with torch.no_grad():
        ref = model(x).numpy()
    diff = float(np.abs(sess.run(["y"], {"x": x.numpy()})[0] - ref).max())
    common = {"shape": [1, 6, rows, cols], "threads": args.threads, "torch": torch.__version__,
              "onnxruntime": __import__("onnxruntime").__version__, "precision": "32", "model_source":
              f"trained checkpoint, step {loaded.step}" if args.ckpt else "defaults, seeded random weights"}
    emit(BENCH, loaded.name, "max_abs_diff", diff, "model units", "whole output, unseen synthetic map", 1,
         bar="<= 1e-4", holds=diff <= 1e-4, check_at_export=done.convention["check"]["max_abs_diff"],
         export_s=t_export, onnx_mb=done.path.stat().st_size / 2**20, **common)
    runs = {"torch": lambda: model(x), "onnxruntime": lambda: sess.run(["y"], {"x": x.numpy()})}
    times: dict[str, list[float]] = {k: [] for k in runs}
    load0 = load_average()
    with torch.no_grad():
        for rnd in range(args.repeats + 1):  # round 0 is the warm-up
            for k, fn in runs.items():
                t = time.perf_counter()
                fn()
                if rnd:
                    times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    for k in runs:
        emit(BENCH, f"{loaded.name}/{k}", "full_map_inference_s", med[k], "s", "one forward pass, input ready",
             args.repeats, hz=1.0 / med[k], times_s=times[k], load_avg_1m=[load0, load_average()], **common)
    emit(BENCH, f"{loaded.name}/onnxruntime:torch", "latency_ratio", med["onnxruntime"] / med["torch"], "x",
         "median time ratio, same rounds", args.repeats,
         per_round=[o / t for o, t in zip(times["onnxruntime"], times["torch"])], **common)


if __name__ == "__main__":
    main()
