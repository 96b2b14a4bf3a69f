"""Stage-wise clustering: k-means time per encoder stage on a full map (``dbff cluster``'s work).

What ``dbff cluster`` does per stage, on one sample's three rows (input, label, reconstruction) of
``--rows x --cols`` cells (default the paper's full 1500 x 1500 at 2 cm), with the encoder of
``--model`` (default Bayes-UNet/e2 at ``base_channels=16``, randomly initialised: weights do not
change the cost): the k-means fit (scikit-learn ``KMeans``, ``n_init=3``, k = 10, on ``--fit-cells``
random cells per row, standardised; :func:`dbff.downstream.kmeans.fit_kmeans`) and the assignment of every
cell of the three rows to its nearest centre (:meth:`dbff.downstream.clustering.KMeansModel.assign`, torch).
Timed regions: ``fit`` (subsample already drawn) and ``assign`` (features already computed), each
the median of ``--repeats`` calls after one warm-up; the encoder's forward is reported once for
context. Inputs are random model-unit maps with the input's far half unobserved.

    python benchmarks/bench_cluster.py            # 1500 x 1500, 3 repeats, CPU (or --device cuda)
    python benchmarks/bench_cluster.py --smoke    # 64 x 320, a few seconds

With ``--ckpt`` (repeatable) and ``--data`` (repeatable, simulated stores with truth layers) it
also prints the issue's clustering bar: for every checkpoint and store, :func:`dbff.downstream.cluster_store.cluster_store`
on ``--ari-samples`` samples cut to a central band of ``--ari-rows`` rows, and one line per
method (``trained``, ``random-init`` (mean over ``--random-seeds`` encoders), ``raw-channels``), row
and scored-cell set (``observed``: the row's observed cells of known class; ``known``: every
cell of known class) with the stage-1 ARI against the true classes (mean over ``cluster.kmeans_seeds``
k-means seeds; each seed's value and each random encoder's alongside), plus ``bar_holds`` per
checkpoint, store, row and cell set (trained above both baselines):

    python benchmarks/bench_cluster.py --rows 64 --cols 64 --repeats 1 \
        --ckpt bench_out/quality/train/bayes-unet-e2/last.ckpt --data bench_out/quality/data/sim101.zarr
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, median_time, parser  # noqa: E402
from dbff.downstream.cluster_store import cluster_store
from dbff.downstream.clustering import ROWS
from dbff.downstream.kmeans import KMeansModel, cells_of, fit_kmeans
from dbff.downstream.sections import ClusterConfig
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
    p.add_argument("--ckpt", action="append", default=[], help="checkpoint whose stage-1 ARI to measure (repeatable)")
    p.add_argument("--data", action="append", default=[], help="simulated store with truth for the ARI (repeatable)")
    p.add_argument("--ari-rows", type=int, default=400, help="central lateral band of the ARI maps (0: full maps)")
    p.add_argument("--ari-samples", type=int, default=3, help="store samples per ARI measurement")
    p.add_argument("--random-seeds", type=int, default=3, help="randomly initialised encoders averaged")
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
    for ckpt in args.ckpt:
        for store in args.data:
            ari_lines(ckpt, store, args)


def ari_lines(ckpt: str, store: str, args) -> None:
    """The stage-1 ARI comparison of one checkpoint on one store (see the module doc)."""
    cfg = ClusterConfig(max_samples=args.ari_samples, rows=args.ari_rows or None, random_seeds=args.random_seeds,
                        fit_cells=args.fit_cells, k=args.k, fit_threads=args.fit_threads, device=args.device)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = cluster_store(ckpt, store, out, cfg, progress=False)
        wall = time.perf_counter() - t0
    if not res.ari_stage1:
        raise SystemExit(f"{store}: no truth layers, no ARI")
    common = dict(ckpt=ckpt, store=store, samples=res.slots, band_rows=cfg.rows, k=cfg.k)
    for kind, table in (("observed", res.ari_stage1), ("known", res.ari_stage1_known)):
        for method, per_row in table.items():
            for row in ROWS:
                emit(BENCH, res.model, "ari_stage1", per_row[row], "ARI", "none (quality)", len(res.slots), method=method,
                     row=row, cells=kind, n_cells=res.ari_cells[kind][row],
                     per_encoder=[v[row] for v in res.ari_random_seeds.get(kind, [])] if method == "random-init" else None,
                     per_kmeans_seed=[v[row] for v in res.ari_kmeans_seeds[kind][method]] if method != "random-init"
                     else None, **common)
        for row in ROWS:
            holds = table["trained"][row] > max(table["raw-channels"][row], table["random-init"][row])
            emit(BENCH, res.model, "bar_holds", holds, "bool", "trained ARI > raw-channels and > random-init", 1,
                 row=row, cells=kind, **common)
    emit(BENCH, res.model, "cluster_store_s", round(wall, 1), "s", "cluster_store (read, encode, fit, assign, figure)", 1,
         **common)


if __name__ == "__main__":
    main()
