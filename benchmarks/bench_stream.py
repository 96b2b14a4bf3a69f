"""Streaming: ``dbff stream``'s rate, per-stage latency and memory drift over a long drive.

Replays a simulated run (``--run``, for example a 10-minute drive from ``dbff simulate --length
2100 --set sim.vehicle.v_max_mps=3.5``) through a checkpoint with :func:`dbff.inference.stream.stream_run`
exactly as ``dbff stream --bag`` does (zarr sequence and ROS 2 mcap bag), then reports:

* ``ticks_written``: ticks in the zarr sequence and in the bag against the ticks scheduled (bar: all);
* ``achieved_hz`` and p50 / p95 latency of each stage (map, complete, write, total);
* ``rate_drop``: ``1 - rate of the last tenth of ticks / rate of the first tenth`` (bar: < 5 %);
* ``rss_growth``: the last tenth's median anonymous resident memory over the first tenth's, minus
  1 (bar: < 5 %), with the medians of every tenth (``per_tenth_mb``), so a warm-up rise and
  a steady climb look different; and the same for all resident memory, anonymous plus
  file-backed (``rss_total_growth``, bar: < 5 %), where a reader that maps the replayed log shows
  it growing by the log's size (:func:`dbff.inference.stream.memory_mb`).

The rate is the replay's own: ticks run back to back (``--realtime`` off), so it measures the
cost per tick, not the source clock.

Two replays of the same drive, each in a fresh process: ``pinned`` (glibc's mmap threshold fixed,
``dbff stream``'s default, :func:`dbff.inference.stream.pin_mmap_threshold`), whose bars are the
verdicts, and the baseline ``adaptive`` (glibc's own adaptive threshold, ``--no-pin-malloc``),
reported beside it with ``"baseline": true`` (``--no-baseline`` skips it).

    python benchmarks/bench_stream.py --run RUN --ckpt CKPT --preset science --results benchmarks/results/stream.jsonl
    python benchmarks/bench_stream.py --smoke        # a tiny simulated drive and an untrained model, seconds
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, git_commit, machine_fields, parser  # noqa: E402

BENCH = "stream"
ALLOCATORS = ("adaptive", "pinned")
"""glibc's mmap threshold: its own adaptive default (the baseline), then fixed (``dbff stream``'s default)."""


def tenths(values: list[float]) -> list[float]:
    """Median of each tenth of ``values`` (in order)."""
    parts = np.array_split(np.asarray(values, np.float64), 10)
    return [round(float(np.median(p)), 1) for p in parts if p.size]


def smoke_inputs(tmp: Path) -> tuple[Path, Path, str]:
    """A tiny simulated run and an untrained checkpoint on a tiny grid (for CI)."""
    import subprocess

    import torch

    from dbff.grid import BevGrid
    from dbff.inference.checkpoints import CKPT_KEY
    from dbff.models import create_model

    preset = tmp / "tiny.yaml"
    preset.write_text("grid: {length_m: 6.0, width_m: 4.0, res_m: 0.1, proximal_m: 1.2}\n"
                      "sim: {length_m: 25.0, stereo: {decimation: 8}, velodyne: {n_azimuth: 300, max_range_m: 15},"
                      " livox: {max_range_m: 15}, world: {half_width_m: 8}}\n")
    run = tmp / "run"
    subprocess.run([sys.executable, "-m", "dbff", "simulate", "--out", str(run), "--preset", str(preset)],
                   check=True, capture_output=True)
    grid = BevGrid(length_m=6.0, width_m=4.0, res_m=0.1, proximal_m=1.2)
    torch.manual_seed(0)
    model = create_model("unet", base_channels=4)
    ckpt = tmp / "model.ckpt"
    torch.save({CKPT_KEY: {"step": 0}, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": {"model": model.name, "model_config": model.config, "train": {}, "grid": grid.to_dict()}},
               ckpt)
    return run, ckpt, str(preset)


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, help="a readable run (a dbff simulate folder)")
    p.add_argument("--ckpt", type=Path, help="a dbff train checkpoint")
    p.add_argument("--preset", default=None, help="preset for the mapper and fusion.past_s (the grid is the checkpoint's)")
    p.add_argument("--rate", type=float, default=2.0, help="ticks per second of source time")
    p.add_argument("--out", type=Path, default=None, help="stream output folder (default: a temporary one)")
    p.add_argument("--results", type=Path, default=None, help="also write the bars (JSON lines) here")
    p.add_argument("--no-baseline", action="store_true", help="skip the replay with glibc's adaptive mmap threshold")
    p.add_argument("--allocator", choices=ALLOCATORS, default=None, help=argparse.SUPPRESS)  # one replay, in this process
    p.add_argument("--bars-out", type=Path, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.allocator is None:
        return compare(args)

    from dbff.config import atomic_write_text
    from dbff.inference.predict import Completer
    from dbff.inference.stream import StreamOptions, stream_run, tick_times
    from dbff.settings import load_settings
    from dbff.sources import open_run

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.smoke:
            args.run, args.ckpt, args.preset = smoke_inputs(tmp)
        elif args.run is None or args.ckpt is None:
            p.error("--run and --ckpt are needed (or --smoke)")
        cfg = load_settings(args.preset)
        run = open_run(args.run)
        completer = Completer.from_checkpoint(args.ckpt)
        opts = StreamOptions(rate_hz=args.rate, bag=True, pin_malloc=args.allocator == "pinned")
        out = args.out or tmp / "stream"
        summary = stream_run(run, completer, out, mapper_cfg=cfg.mapper, past_s=cfg.fusion.past_s, opts=opts,
                             progress=not args.smoke)
        logs = [json.loads(line) for line in (out / "ticks.jsonl").read_text().splitlines()]
        scheduled = len(tick_times(run, opts))
        import zarr
        from rosbags.rosbag2 import Reader

        written_zarr = int(zarr.open_group(str(out / "stream.zarr"), mode="r").attrs["ticks_written"])
        with Reader(out / "stream_bag") as reader:
            rgb = [c for c in reader.connections if c.topic == "/dbff/rgb"]
            written_bag = sum(1 for _ in reader.messages(connections=rgb))

    machine, commit = machine_fields(precision=completer.precision), git_commit()
    command = ("python benchmarks/bench_stream.py --smoke" if args.smoke else
               f"python benchmarks/bench_stream.py --run RUN --ckpt CKPT --preset {args.preset} --rate {args.rate:g}")
    seconds = float(run.poses.t[-1] - run.poses.t[0])
    common = {"n_samples": summary.ticks, "n_worlds": 1, "cpu": machine["cpu"], "precision": machine["precision"],
              "command": command, "commit": commit, "model": completer.name, "drive_s": round(seconds, 1),
              "allocator": args.allocator, "mmap_threshold": summary.mmap_threshold, "baseline": args.allocator != "pinned"}
    anon, file_mb = [g["rss_anon_mb"] for g in logs], [g["rss_file_mb"] for g in logs]
    bars = [
        {"bar": "ticks written (zarr and bag) / ticks scheduled", "holds": written_zarr == written_bag == scheduled,
         "value": min(written_zarr, written_bag) / scheduled, "ci": None, "want": "== 1", "zarr": written_zarr,
         "bag": written_bag, "scheduled": scheduled},
        {"bar": "achieved rate minus target (Hz)", "holds": summary.achieved_hz >= args.rate,
         "value": summary.achieved_hz - args.rate, "ci": None, "want": ">= 0",
         "latency_ms": {k: {q: round(v[q] * 1e3, 1) for q in ("p50", "p95")} for k, v in summary.latency_s.items()}},
        {"bar": "rate drop, first -> last tenth of ticks", "holds": summary.rate_drop < 0.05, "value": summary.rate_drop,
         "ci": None, "want": "< 0.05", "first_hz": summary.first_tenth["hz"], "last_hz": summary.last_tenth["hz"]},
        {"bar": "anonymous resident memory growth, first -> last tenth of ticks", "holds": summary.rss_growth < 0.05,
         "value": summary.rss_growth, "ci": None, "want": "< 0.05", "per_tenth_mb": tenths(anon),
         "file_backed_per_tenth_mb": tenths(file_mb)},
        {"bar": "all resident memory growth (anonymous + file-backed), first -> last tenth of ticks",
         "holds": summary.rss_total_growth < 0.05, "value": summary.rss_total_growth, "ci": None, "want": "< 0.05",
         "per_tenth_mb": tenths([a + f for a, f in zip(anon, file_mb)])},
    ]
    bars = [{**b, **common} for b in bars]
    atomic_write_text(args.bars_out, "".join(json.dumps(b) + "\n" for b in bars))


def compare(args) -> None:
    """Each replay in a fresh process (the allocator's settings are per process), the baseline
    first; the bars of both, printed and written to ``--results``."""
    import subprocess

    from dbff.config import atomic_write_text

    passed = [a for a in sys.argv[1:] if a not in ("--no-baseline",)]
    bars = []
    with tempfile.TemporaryDirectory() as tmp:
        for allocator in ALLOCATORS[1:] if args.no_baseline else ALLOCATORS:
            one = Path(tmp) / f"{allocator}.jsonl"
            out = [] if args.out is None else ["--out", str(args.out / allocator)]
            clean = [a for i, a in enumerate(passed) if a != "--out" and (i == 0 or passed[i - 1] != "--out")]
            subprocess.run([sys.executable, __file__, *clean, *out, "--allocator", allocator, "--bars-out", str(one)],
                           check=True, env={k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")})
            bars += [json.loads(line) for line in one.read_text().splitlines()]
    for b in bars:
        emit(BENCH, "bar" if not b["baseline"] else f"baseline ({b['allocator']})", b["bar"], b["holds"], "",
             "dbff.inference.stream.stream_run", b["n_samples"], estimate=b["value"], want=b["want"])
    if args.results:
        atomic_write_text(args.results, "".join(json.dumps(b) + "\n" for b in bars))


if __name__ == "__main__":
    main()
