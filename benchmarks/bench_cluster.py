"""Stage-wise clustering: k-means time per encoder stage on a full map (``dbff cluster``'s work).

What ``dbff cluster`` does per stage, on one sample's three rows (input, label, reconstruction) of
``--rows x --cols`` cells (default the paper's full 1500 x 1500 at 2 cm), with the encoder of
``--model`` (default Bayes-UNet/e2 at ``base_channels=16``, randomly initialised: weights do not
change the cost): the k-means fit (scikit-learn ``KMeans``, ``n_init=3``, k = 10, on ``--fit-cells``
random cells per row, standardised; :func:`dbff.clustering.fit_kmeans`) and the assignment of every
cell of the three rows to its nearest centre (:meth:`dbff.clustering.KMeansModel.assign`, torch).
Timed regions: ``fit`` (subsample already drawn) and ``assign`` (features already computed), each
the median of ``--repeats`` calls after one warm-up; the encoder's forward is reported once for
context. Inputs are random model-unit maps with the input's far half unobserved.

    python benchmarks/bench_cluster.py            # 1500 x 1500, 3 repeats, CPU (or --device cuda)
    python benchmarks/bench_cluster.py --smoke    # 64 x 320, a few seconds
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, median_time, parser  # noqa: E402

from dbff.clustering import KMeansModel, cells_of, fit_kmeans  # noqa: E402
from dbff.models import create_model  # noqa: E402

BENCH = "cluster"


def rows_of(H: int, W: int, device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """Three (1, 6, H, W) model inputs: a sparse input (far half unobserved), a label (10 %
    holes) and a dense reconstruction."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, keep in (("input", 0.5), ("label", 0.9), ("reconstruction", 1.0)):
        x = torch.rand(1, 6, H, W, generator=g) * 2 - 1
        mask = (torch.rand(1, 1, H, W, generator=g) < keep).float()
        if name == "input":
            mask[..., W // 2:] = 0.0
        x[:, :4] *= mask
        x[:, 4:] = mask
        out[name] = x.to(device)
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=1500, help="lateral cells (default: the full 2 cm map)")
    p.add_argument("--cols", type=int, default=1500, help="forward cells")
    p.add_argument("--model", default="bayes-unet-e2")
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--fit-cells", type=int, default=20000, help="cells per row drawn to fit each stage")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch threads on the CPU")
    p.add_argument("--fit-threads", type=int, default=1, help="OpenMP threads of the k-means fit")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    if args.smoke:
        args.rows, args.cols, args.repeats, args.fit_cells = 64, 320, 1, 2000
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    kwargs = {"proximal_px": 32} if args.smoke and args.model.startswith("bayes") else {}
    torch.manual_seed(0)
    model = create_model(args.model, **kwargs).to(device).eval()
    shape = f"{args.rows}x{args.cols}"

    feats = {}
    with torch.no_grad():
        for name, x in rows_of(args.rows, args.cols, device).items():
            t0 = time.perf_counter()
            feats[name] = model.encode(x)
            if device.type == "cuda":
                torch.cuda.synchronize()
            emit(BENCH, args.model, "encode_s", round(time.perf_counter() - t0, 3), "s", "model.encode(x), one row", 1,
                 shape=shape, row=name, device=str(device))

    g = torch.Generator().manual_seed(0)
    total = 0.0
    for s in range(len(model.stage_channels)):
        cells = [cells_of(feats[r][s][0]) for r in feats]
        fit = torch.cat([c[torch.randperm(c.shape[0], generator=g)[: args.fit_cells].to(c.device)].cpu() for c in cells])
        km: list[KMeansModel] = []

        def do_fit() -> None:
            km[:] = [fit_kmeans(fit, args.k, seed=0, n_init=3, threads=args.fit_threads)]

        def do_assign() -> None:
            for c in cells:
                km[0].assign(c)
            if device.type == "cuda":
                torch.cuda.synchronize()

        fit_s, _, fit_cpu = median_time(do_fit, args.repeats)
        assign_s, _, assign_cpu = median_time(do_assign, args.repeats)
        n_cells = sum(c.shape[0] for c in cells)
        total += fit_s + assign_s
        common = dict(shape=shape, stage=s + 1, channels=model.stage_channels[s], k=args.k, device=str(device),
                      load=round(load_average(), 1))
        emit(BENCH, args.model, "fit_s", round(fit_s, 3), "s", "fit_kmeans on the fitting subsample", args.repeats,
             fit_cells=fit.shape[0], cpu_s=round(sorted(fit_cpu)[len(fit_cpu) // 2], 3), **common)
        emit(BENCH, args.model, "assign_s", round(assign_s, 3), "s", "assign every cell of the 3 rows", args.repeats,
             cells=n_cells, cpu_s=round(sorted(assign_cpu)[len(assign_cpu) // 2], 3), **common)
    emit(BENCH, args.model, "kmeans_total_s", round(total, 3), "s", "fit + assign, all stages", args.repeats, shape=shape,
         device=str(device))


if __name__ == "__main__":
    main()
