"""The ``dbff`` command line (typer). Heavy imports live inside commands so ``--help`` is instant.

Every command takes ``--preset NAME|FILE`` (presets ship in ``dbff/configs``: ``paper``, ``small``,
...) and ``--set section.key=value`` overrides, and writes its effective config next to its
outputs. Bad input ends with a one-line error naming the file or field (exit code 2), never a
traceback; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    name="dbff",
    help="Dense 2 cm BEV maps for off-road robots with Deep Bayesian Future Fusion.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

log = logging.getLogger("dbff")

PresetOpt = Annotated[
    str | None,
    typer.Option("--preset", "-p", help="Preset name (paper, small, ...) or a YAML file with sections grid/sim/mapper/fusion/store."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config value, e.g. --set fusion.past_s=4 (repeatable)."),
]
CalibrationOpt = Annotated[
    Path | None,
    typer.Option(help="calibration.json from `dbff calibrate --fit-on`: scale the uncertainty by its fitted factors."),
]

_STATE = {"debug": False}


def _user_errors(func, interrupted: str = "rerun the same command to resume"):
    """Print user errors (bad input, missing extras) as one line and exit 2; --debug re-raises.
    ``interrupted``: what Ctrl+C's one line tells the user to do."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from dbff.errors import InputError, MissingDependencyError, WorkerDied

        try:
            return func(*args, **kwargs)
        except (InputError, MissingDependencyError, FileExistsError, FileNotFoundError) as exc:
            if _STATE["debug"]:
                raise
            _fail(f"error: {exc}", 2)
        except WorkerDied as exc:  # not the input's fault: exit code 1
            if _STATE["debug"]:
                raise
            _fail(f"error: {exc}", 1)
        except OSError as exc:  # permissions, a full disk, a read-only filesystem
            if _STATE["debug"]:
                raise
            out = kwargs.get("out")
            _fail(f"error: {os_error_line(exc, f'{out} (writing under it)' if out else None)}", 2)
        except KeyboardInterrupt:
            _fail(f"interrupted; {interrupted}", 130)

    return wrapper


def _fail(line: str, code: int) -> None:
    """Print ``dbff: <line>`` and exit with ``code`` (no traceback)."""
    _STATE["failed"] = True
    print(f"dbff: {line}", file=sys.stderr)
    raise typer.Exit(code)


def os_error_line(exc: OSError, where_else: str | None = None) -> str:
    """One line for an operating-system error: the file (or ``where_else`` when the error names
    none, as zarr's asynchronous writes do), what went wrong, and what to do."""
    import errno

    where = exc.filename or where_else or "a file"
    what = exc.strerror or str(exc)
    hint = {
        errno.EACCES: "choose an output folder you can write to",
        errno.EPERM: "choose an output folder you can write to",
        errno.EROFS: "the filesystem is read-only; choose an output folder elsewhere",
        errno.ENOSPC: "free some space and rerun the same command: finished work is kept",
        errno.EDQUOT: "free some space and rerun the same command: finished work is kept",
    }.get(exc.errno)
    return f"{where}: {what}" + (f" ({hint})" if hint else "")


def command(*args, interrupted: str = "rerun the same command to resume", **kwargs):
    """``app.command`` with the user-error handling above."""

    def deco(func):
        return app.command(*args, **kwargs)(_user_errors(func, interrupted))

    return deco


@app.callback()
def _root(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log more detail.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks for errors.")] = False,
    offline: Annotated[bool, typer.Option("--offline", help="Never download the published VGG16 / Inception weights "
                                          "(also DBFF_OFFLINE=1); look only in the torch hub cache.")] = False,
) -> None:
    """Build future-fusion BEV datasets from off-road logs (or the built-in world) and look at them."""
    import os

    from rich.console import Console
    from rich.logging import RichHandler

    _STATE["debug"] = debug
    if offline:
        os.environ["DBFF_OFFLINE"] = "1"  # read where weights are looked for (dbff.models.weights)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=Console(stderr=True), show_path=False, rich_tracebacks=debug)],
        force=True,
    )
    # After a command failed (its one line printed), zarr's event loop may still hold the write
    # tasks of the failed sample; at exit asyncio logs each of them ("Task was destroyed but it is
    # pending!", hundreds of lines after a full disk). They say nothing the one line did not.
    logging.getLogger("asyncio").addFilter(lambda record: _STATE["debug"] or not _STATE.get("failed"))


def _settings(preset: str | None, overrides: list[str] | None, *extra: str):
    """The whole config (:class:`dbff.settings.DbffConfig`), checked before any work; ``extra``
    are overrides from the command's own options (applied last)."""
    from dbff.settings import load_settings

    return load_settings(preset, [*(overrides or []), *extra])


def _with_options(cfg, section: str, options: dict):
    """``cfg`` with the command's own options (those given) applied to one section, checked like
    the preset's values; the device is checked too."""
    import dataclasses

    from dbff.config import from_dict, to_dict

    base = getattr(cfg, section)
    merged = from_dict(type(base), {**to_dict(base), **{k: v for k, v in options.items() if v is not None}}, section)
    if hasattr(merged, "device"):
        merged = dataclasses.replace(merged, device=_device(merged.device))
    return dataclasses.replace(cfg, **{section: merged})


def _record(cfg, out: Path | str, command: str) -> None:
    """``settings.yaml`` next to a finished command's outputs: the whole root config it ran with,
    every section (``--preset OUT/settings.yaml`` gives it back), with the command line and the
    versions as comments. The stage's own ``config.yaml`` beside it holds only the sections that
    stage reads, and what it resolved (precision, grid, versions)."""
    import platform
    import shlex

    import yaml

    import dbff
    from dbff.dataset.location import store_path, where_of

    head = (f"# written by `dbff {command}` (dbff {dbff.__version__}, Python {platform.python_version()})\n"
            f"# command line: dbff {shlex.join(sys.argv[1:])}\n")
    where_of(store_path(out)).write_text("settings.yaml", head + yaml.safe_dump(cfg.sections(), sort_keys=False))


def _device(device: str) -> str:
    from dbff.hardware import check_device

    return check_device(device)


@command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder to write (e.g. runs/sim0).")],
    seed: Annotated[int | None, typer.Option(help="World seed (default from the preset, 0).")] = None,
    length: Annotated[float | None, typer.Option(help="Trail length to drive (m).")] = None,
    preset: PresetOpt = None,
    set_: SetOpt = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing run folder.")] = False,
) -> None:
    """Simulate a drive through the built-in off-road world: poses, stereo, LiDARs, IMU, shocks."""
    extra = [*([f"sim.seed={seed}"] if seed is not None else []), *([f"sim.length_m={length}"] if length is not None else [])]
    cfg = _settings(preset, set_, *extra)
    import dataclasses

    from dbff.sources.sim import SimConfig
    from dbff.sources.sim import simulate as run_sim

    if cfg.sim.name == SimConfig.name:  # not named by the preset or --set: the folder names the run,
        cfg.sim = dataclasses.replace(cfg.sim, name=Path(out).name)  # so runs of one preset stay apart
    run_sim(cfg.sim, out, overwrite=overwrite, progress=True)
    _record(cfg, out, "simulate")
    log.info("wrote run [bold]%s[/bold]", out, extra={"markup": True})


@command()
def generate(
    runs: Annotated[list[Path], typer.Argument(help="Run folder(s) or log path(s).")],
    out: Annotated[str, typer.Option("--out", "-o", help="zarr store to write (e.g. data/sim0.zarr), or an fsspec URL (s3://bucket/sim0.zarr) with fsspec and its backend installed.")],
    source: Annotated[str | None, typer.Option(help="Force a reader instead of guessing from the path.")] = None,
    preset: PresetOpt = None,
    set_: SetOpt = None,
    device: Annotated[str, typer.Option(help="Torch device for the mapper (cpu, cuda, cuda:1).")] = "cpu",
    overwrite: Annotated[bool, typer.Option(help="Replace an existing store instead of resuming it.")] = False,
    verify: Annotated[bool, typer.Option(help="Read every complete sample back first; generate again those that fail.")] = False,
    workers: Annotated[int | None, typer.Option(help="Generate the runs in parallel on this many Ray workers (implies --ray).")] = None,
    ray: Annotated[bool, typer.Option("--ray", help="Generate with Ray on a local cluster (one worker per core unless --workers).")] = False,
    ray_address: Annotated[str | None, typer.Option(help="Join this Ray cluster (e.g. auto, ray://head:10001; implies --ray).")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Write nothing: plan the pairs, build a few into a temporary store and print the pairs, the time and the bytes the whole generation would take here.")] = False,
) -> None:
    """Future fusion: per sampled pose, an input map (past points) and a label map (past + future).

    Resumable: run it again after an interruption and it completes the missing samples only.
    The reader is guessed from each path (or forced with --source); its options come from the
    preset's section of the same name (e.g. `tartandrive:`). With --ray / --workers /
    --ray-address the runs are generated by Ray workers into the same store (identical to the
    serial result); a run that fails is reported, the others finish, and the exit code is 1.
    """
    cfg = _settings(preset, set_)
    if dry_run:
        _generate_dry_run(runs, out, source, cfg, _device(device), workers)
        return
    if ray or workers is not None or ray_address:
        if verify and not overwrite:
            from dbff.dataset.layout import is_unfinished
            from dbff.dataset.location import where_of
            from dbff.dataset.store import DatasetStore

            if where_of(out).exists() and not is_unfinished(out):
                DatasetStore.open(out, mode="r+").verify(progress=True)
        _generate_ray(runs, out, source, cfg, device, overwrite, workers, ray_address)
        return
    from dbff.fusion.generate import generate as run_generate

    device = _device(device)
    opened = _open_runs(runs, source, cfg)
    summary = run_generate(
        opened if len(opened) > 1 else opened[0],
        out,
        grid=cfg.grid,
        mapper_cfg=cfg.mapper,
        fusion_cfg=cfg.fusion,
        store_cfg=cfg.store,
        device=device,
        overwrite=overwrite,
        verify=verify,
        progress=True,
    )
    _record_run_paths(out, runs)
    _record(cfg, out, "generate")
    _print_summary(summary)


def _open_runs(paths: list[Path], source: str | None, cfg):
    """Open each path with the forced reader or the one its path suggests, with that reader's
    options from the settings."""
    from dbff.sources import get_source, guess_source, open_run

    opened = []
    for p in paths:
        src = get_source(source) if source else guess_source(p)
        opened.append(open_run(p, source=src.name, **cfg.reader_options(src.name)))
    return opened


def _generate_dry_run(runs, out, source, cfg, device, workers) -> None:
    """`dbff generate --dry-run`: what the generation would take, measured on a few pairs here."""
    from dbff.fusion.generate import estimate

    opened = _open_runs(runs, source, cfg)
    est = estimate(opened, out, cfg.grid, cfg.mapper, cfg.fusion, cfg.store, device=device)
    typer.echo(f"dry run (nothing written): {est.planned} pairs planned, {est.to_write} to write into {out}")
    typer.echo(f"measured on {est.probe_pairs} pairs here ({device}, {_torch_threads()} torch threads): "
               f"{est.s_per_pair:.2f} s and {est.bytes_per_pair / 1e6:.2f} MB per pair (store format {est.store_format}, "
               f"truth layers {'included' if est.with_truth else 'none'})")
    line = f"estimate: {_duration(est.seconds)} in one process, {est.bytes / 1e9:.2f} GB on disk"
    if workers and workers > 1:
        line += (f"; with --workers {workers}, about {_duration(est.seconds / workers)} if they scale linearly "
                 "(each worker a core; benchmarks/bench_generate.py measures how Ray scales here)")
    typer.echo(line)


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def _duration(s: float) -> str:
    """Seconds as a reader says them (``45 s``, ``12 min``, ``3.4 h``, ``2.1 days``)."""
    if s < 90:
        return f"{s:.0f} s"
    if s < 90 * 60:
        return f"{s / 60:.0f} min"
    if s < 48 * 3600:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def _generate_ray(runs, out, source, cfg, device, overwrite, workers, ray_address) -> None:
    """`dbff generate` on Ray workers (each opens its runs itself, with the preset's reader options)."""
    from dbff.errors import InputError
    from dbff.fusion.distributed import RunSpec, generate_distributed
    from dbff.sources import get_source, sources

    if device != "cpu":
        raise InputError(f"--device {device}: Ray workers map on the CPU; drop --device or generate without Ray")
    if source:
        get_source(source)  # an unknown name fails here, not once per run on the workers
    options = {name: cfg.reader_options(name) for name in sources() if cfg.reader_options(name)}
    specs = [RunSpec(str(p.resolve()), source, options) for p in runs]
    summary = generate_distributed(
        specs, out, grid=cfg.grid, mapper_cfg=cfg.mapper, fusion_cfg=cfg.fusion, store_cfg=cfg.store,
        workers=workers, address=ray_address, overwrite=overwrite, progress=True,
    )
    _record_run_paths(out, [Path(p) for p in summary.run_paths])
    _record(cfg, out, "generate")
    _print_summary({k: v for k, v in summary.to_dict().items() if not isinstance(v, list)})
    if summary.failures:
        for f in summary.failures:
            print(f"dbff: {f.describe()}", file=sys.stderr)
            if _STATE["debug"] and f.traceback:
                print(f.traceback, file=sys.stderr)
        print(f"dbff: error: {summary.runs_failed} run(s) failed, {summary.samples_missing} samples missing; "
              "fix them and rerun the same command to resume", file=sys.stderr)
        raise typer.Exit(1)


def _record_run_paths(store_path: Path | str, runs: list[Path]) -> None:
    """Remember where each run came from, so `dbff show` can redraw from the raw points."""
    from dbff.dataset.store import DatasetStore

    DatasetStore.open(store_path, mode="r+").record_run_paths(runs)


def _print_summary(summary) -> None:
    import dataclasses

    from rich.console import Console
    from rich.table import Table

    table = Table(title="dbff generate", show_header=True)
    table.add_column("field")
    table.add_column("value", justify="right")
    items = dataclasses.asdict(summary) if dataclasses.is_dataclass(summary) else dict(summary)
    for k, v in items.items():
        table.add_row(k, f"{v:.3g}" if isinstance(v, float) else str(v))
    Console(stderr=True).print(table)


@command()
def show(
    store: Annotated[Path, typer.Argument(help="zarr store written by `dbff generate`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNG figures.")] = Path("figs"),
    index: Annotated[int, typer.Option("--index", "-i", help="Sample to draw.")] = 0,
    max_samples: Annotated[int, typer.Option(help="Samples used for the range profile (evenly spread).")] = 50,
    run: Annotated[
        Path | None, typer.Option(help="Source run for the attribution figure (default: the run recorded in the store).")
    ] = None,
    device: Annotated[str, typer.Option(help="Torch device for the attribution comparison.")] = "cpu",
) -> None:
    """Draw a sample's input / label / truth panels, the range profile and the attribution comparison."""
    device = _device(device)
    from dbff.viz.show import show_store

    written = show_store(store, out, index=index, max_samples=max_samples, run_path=run, device=device)
    for p in written:
        log.info("wrote %s", p)


@command()
def predict(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by `dbff train` (e.g. runs/train/bayes/last.ckpt).")],
    data: Annotated[Path, typer.Option("--data", "-d", help="zarr store whose input maps to complete.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the completed maps and panels.")] = Path("pred"),
    max_samples: Annotated[int | None, typer.Option(help="Complete at most this many samples (default all).")] = None,
    panels: Annotated[int, typer.Option(help="Draw input / prediction / label panels for this many samples.")] = 4,
    device: Annotated[str, typer.Option(help="Torch device (cpu, cuda, cuda:1).")] = "cpu",
    precision: Annotated[str, typer.Option(help="auto (bf16 autocast where the device has native bf16, else fp32), 32 or bf16-mixed.")] = "auto",
    calibration: CalibrationOpt = None,
) -> None:
    """Complete the input maps of a store with a trained model: maps/<slot>.npz plus PNG panels.

    The folder holds one prediction: maps of an earlier run into OUT with another checkpoint or
    store are replaced."""
    from dbff.errors import InputError
    from dbff.hardware import resolve_precision

    if max_samples is not None and max_samples < 1:
        raise InputError(f"--max-samples {max_samples}: must be >= 1 (leave it out to predict every sample)")
    if panels < 0:
        raise InputError(f"--panels {panels}: must be >= 0")
    device = _device(device)
    resolved = resolve_precision(precision, device)
    from dbff.inference.predict import predict_store

    written = predict_store(checkpoint, data, out, max_samples=max_samples, panels=panels, device=device,
                            precision=resolved.value, calibration=calibration)
    log.info("wrote %d files under %s", len(written), out)


@command()
def export(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by `dbff train`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for model.<format>, model.json and README.md.")] = Path("export"),
    fmt: Annotated[str, typer.Option("--format", "-f", help="onnx (onnxruntime, needs the export extra) or pt2 (torch.export).")] = "onnx",
    data: Annotated[Path | None, typer.Option("--data", "-d", help="Check on this store's first input map (default: a synthetic sparse map).")] = None,
    shape: Annotated[tuple[int, int] | None, typer.Option(help="ROWS COLS of the exported input (default: the checkpoint's grid).")] = None,
    atol: Annotated[float, typer.Option(help="Largest accepted difference from PyTorch, in model units.")] = 1e-4,
) -> None:
    """Export a trained model to run without dbff: ONNX (onnxruntime on a CPU) or a torch.export
    program, with its input/output convention next to it, after checking that its output matches
    PyTorch's on a full map."""
    from dbff.inference.export import export_model

    done = export_model(checkpoint, out, fmt=fmt, data=data, shape=shape, atol=atol)
    ch = done.convention["check"]
    log.info("wrote [bold]%s[/bold] (%s): largest difference from PyTorch %.3g (atol %g); %.2f s in PyTorch, "
             "%.2f s exported, on one map", done.path, done.convention["model"], ch["max_abs_diff"], atol,
             ch["seconds_torch"], ch["seconds_exported"], extra={"markup": True})


@command()
def calibrate(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint of a model trained with model.uncertainty: true.")],
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Held-out zarr store(s) (repeat the option).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for calibration.md / .json and sparsification.png.")] = Path("calibration"),
    max_samples: Annotated[int | None, typer.Option(help="At most this many samples per store, evenly spread (0: all).")] = 16,
    device: Annotated[str, typer.Option(help="Torch device (cpu, cuda).")] = "cpu",
    precision: Annotated[str, typer.Option(help="auto, 32 or bf16-mixed.")] = "auto",
    fit_on: Annotated[list[Path] | None, typer.Option("--fit-on", help="Other held-out store(s) to fit one scale factor per modality on (repeat the option); calibration.json keeps it for --calibration.")] = None,
    fit_level: Annotated[float | None, typer.Option(help="With --fit-on: aim the factor at this interval level (split conformal, e.g. 0.8: the 80 % interval covers 80 % of the --fit-on cells). Default: the maximum-likelihood factor.")] = None,
) -> None:
    """How honest is a model's per-cell uncertainty: coverage of its 50 / 80 / 95 % intervals and
    the sparsification curve (AUSE against the oracle and a random order) on held-out maps; with
    --fit-on, also the coverage after a scale factor fitted on other held-out maps."""
    from dbff.evaluation.uncertainty import calibrate as run_calibrate

    res = run_calibrate(checkpoint, data, out, max_samples=max_samples or None, device=_device(device), precision=precision,
                        fit_on=fit_on or (), fit_level=fit_level)
    for m in ("rgb", "height"):
        if m in res:
            r = res[m]
            log.info("%s: 80 %% interval covers %.3f, AUSE %.2f of a random order's (%d cells, %d samples)",
                     m, r["coverage"]["80"], r["ause_ratio"], r["cells"], r["samples"])
            if m in res.get("recalibrated", {}):
                log.info("%s: scales x %.3f (fitted on --fit-on): 80 %% interval covers %.3f",
                         m, res["scale"][m], res["recalibrated"][m]["coverage"]["80"])
    log.info("wrote %s", out / "calibration.md")


@command()
def stream(
    source_path: Annotated[Path, typer.Argument(help="A readable run (sim folder, TartanDrive, KITTI, bag, folder).")],
    checkpoint: Annotated[Path | None, typer.Option("--ckpt", "-c", help="Checkpoint written by `dbff train`.")] = None,
    onnx: Annotated[Path | None, typer.Option(help="Or a model.onnx written by `dbff export` (onnxruntime; the export extra).")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for stream.zarr, ticks.jsonl, summary.json (and stream_bag/).")] = Path("stream"),
    rate: Annotated[float, typer.Option(help="Ticks per second of source time.")] = 2.0,
    start: Annotated[float, typer.Option(help="Skip this many seconds after the first pose.")] = 0.0,
    duration: Annotated[float | None, typer.Option(help="Replay at most this many seconds (default: to the end).")] = None,
    realtime: Annotated[bool, typer.Option(help="Wait for each tick's source time instead of running ticks back to back.")] = False,
    bag: Annotated[bool, typer.Option(help="Also write a ROS 2 bag (mcap; needs the ros extra).")] = False,
    pin_malloc: Annotated[bool, typer.Option(help="Fix glibc's mmap threshold per stage (1 MiB mapping, 32 MiB completing) so memory follows the current tick.")] = True,
    source: Annotated[str | None, typer.Option(help="Force a reader instead of guessing from the path.")] = None,
    preset: PresetOpt = None,
    set_: SetOpt = None,
    device: Annotated[str, typer.Option(help="Torch device for the mapper and the model (cpu, cuda).")] = "cpu",
    precision: Annotated[str, typer.Option(help="auto (bf16 autocast where the device has native bf16, else fp32), 32 or bf16-mixed.")] = "auto",
    calibration: CalibrationOpt = None,
) -> None:
    """Replay a run in time order as a robot receives it: a rolling buffer of the past points, an
    input map at every tick at the current pose, the completed map, written as a zarr sequence
    (and a ROS 2 bag with --bag); prints the achieved rate and p50 / p95 latency per stage.

    The map's past window and mapper come from the preset (fusion.past_s, mapper); the grid is
    the checkpoint's."""
    from dbff.errors import InputError
    from dbff.inference.predict import Completer
    from dbff.inference.stream import StreamOptions, stream_run

    if (checkpoint is None) == (onnx is None):
        raise InputError("stream: give the model as --ckpt CKPT or --onnx MODEL.onnx (one of them)")
    opts = StreamOptions(rate_hz=rate, start_s=start, duration_s=duration, realtime=realtime, bag=bag, pin_malloc=pin_malloc)
    cfg = _settings(preset, set_)
    device = _device(device)
    if onnx is not None:
        from dbff.inference.export import OnnxCompleter

        completer = OnnxCompleter(onnx)
    else:
        completer = Completer.from_checkpoint(checkpoint, device=device, precision=precision)
    if calibration is not None:
        completer.load_calibration(calibration)
    run = _open_runs([source_path], source, cfg)[0]
    summary = stream_run(run, completer, out, mapper_cfg=cfg.mapper, past_s=cfg.fusion.past_s, opts=opts, device=device)
    _record(cfg, out, "stream")
    _print_stream(summary)


def _print_stream(summary) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(stderr=True)
    console.print(f"{summary.ticks} ticks in {summary.seconds:.1f} s: {summary.delivered_hz:.2f} Hz delivered (target "
                  f"{summary.rate_hz_target:g} Hz); {summary.achieved_hz:.2f} Hz back to back (processing alone)")
    table = Table()
    for col in ("stage", "p50 (ms)", "p95 (ms)"):
        table.add_column(col, justify="right" if col != "stage" else "left")
    for stage, v in summary.latency_s.items():
        table.add_row(stage, f"{v['p50'] * 1e3:.1f}", f"{v['p95'] * 1e3:.1f}")
    console.print(table)
    console.print(f"rate drop first -> last tenth {summary.rate_drop:+.1%}, anonymous memory {summary.rss_growth:+.1%} (all resident "
                  f"{summary.rss_total_growth:+.1%}); "
                  f"wrote {', '.join(summary.outputs.values())}")


@command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for everything the demo makes.")] = Path("demo"),
    preset: Annotated[str, typer.Option("--preset", "-p", help="Preset name or YAML file (default: demo).")] = "demo",
    set_: SetOpt = None,
    overwrite: Annotated[bool, typer.Option(help="Start OUT again when it was made with other settings.")] = False,
) -> None:
    """The whole pipeline on the built-in world: simulate, generate, train the three models
    briefly, evaluate (Table I), draw panels, cost labels, costmap (Table II), clustering, and one
    report (OUT/report/index.html), with a table of time per stage (resumable with the same
    settings; other settings are refused unless --overwrite)."""
    cfg = _settings(preset, set_)
    from dbff.demo import print_timings, run_demo

    stages = run_demo(cfg, out, overwrite=overwrite)
    print_timings(stages)
    log.info("demo output in [bold]%s[/bold]; open the report: %s", out, (out / "report" / "index.html").resolve(),
             extra={"markup": True})


@command(interrupted="rerun the same command with --resume to go on from the last checkpoint")
def train(
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder: config.yaml, last.ckpt, step-N.ckpt, tb/ logs.")],
    stores: Annotated[
        list[Path] | None,
        typer.Argument(help="More dataset stores (so that `--data data/*.zarr` works after shell expansion).", show_default=False),
    ] = None,
    data: Annotated[
        list[Path] | None, typer.Option("--data", "-d", help="Dataset store(s) written by `dbff generate` (repeatable).")
    ] = None,
    model: Annotated[
        str | None, typer.Option("--model", "-m", help="Generator: unet, unet-e2 or bayes-unet-e2 (default: the preset's model.name).")
    ] = None,
    preset: Annotated[
        str | None, typer.Option("--preset", "-p", help="Preset name (paper, small, ...) or a YAML file with sections model/loss/train.")
    ] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", "-s", help="Override a config value, e.g. --set train.max_steps=200 (repeatable).")
    ] = None,
    devices: Annotated[int, typer.Option(help="Devices (GPUs, or CPU processes) per node; more than one runs DDP.")] = 1,
    num_nodes: Annotated[int, typer.Option("--num-nodes", help="Machines for DDP (launch the command on each).")] = 1,
    accelerator: Annotated[str, typer.Option(help="cpu, gpu or auto (a GPU when one is visible).")] = "auto",
    resume: Annotated[bool, typer.Option(help="Continue from OUT/last.ckpt (exactly where it stopped) if it exists.")] = False,
) -> None:
    """Train a generator with its GAN loss (Lightning): checkpoints, TensorBoard logs, exact resume.

    `train.batch_size` is the global batch (split over devices); `train.crop` the window
    ([strip, rows] keeps the full 30 m forward extent). Logs: `tensorboard --logdir OUT/tb`.
    """
    from dbff.errors import InputError

    root = _settings(preset, set_, *([f"model.name={model}"] if model is not None else []))
    cfg = root.train
    paths = [*(data or []), *(stores or [])]
    if not paths:
        raise InputError("train: give at least one dataset store with --data")
    if accelerator not in ("cpu", "gpu", "cuda", "auto"):
        raise InputError(f"--accelerator {accelerator}: expected cpu, gpu or auto")
    if accelerator in ("gpu", "cuda"):
        _device("cuda")
    from dbff.training.loop import train as run_train

    last = run_train(cfg, paths, out, devices=devices, num_nodes=num_nodes, accelerator=accelerator, resume=resume)
    _record(root, out, "train")
    log.info("wrote [bold]%s[/bold]", last, extra={"markup": True})


@command()
def cluster(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by `dbff train` (e.g. demo/train/bayes-unet-e2/last.ckpt).")],
    data: Annotated[Path, typer.Option("--data", "-d", help="zarr store whose samples to cluster (truth layers add the ARI).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for clusters.png / .json / .md and config.yaml.")] = Path("cluster"),
    k: Annotated[int | None, typer.Option("--k", "-k", help="Clusters per encoder stage [default: 10].")] = None,
    samples: Annotated[int | None, typer.Option(help="Store samples used (evenly spread; the figure draws the first) [default: 2].")] = None,
    index: Annotated[int | None, typer.Option("--index", "-i", help="Store sample drawn in the figure.")] = None,
    fit_cells: Annotated[int | None, typer.Option(help="Cells per row per stage drawn at random to fit each k-means [default: 20000].")] = None,
    baselines: Annotated[bool | None, typer.Option("--baselines/--no-baselines", help="Also cluster raw input channels and a random encoder (ARI) [default: on].")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the fitting subsample, k-means and the random encoder [default: 0].")] = None,
    rows: Annotated[int | None, typer.Option(help="Central lateral band of this many rows (all forward columns); default full maps.")] = None,
    random_seeds: Annotated[int | None, typer.Option(help="Random encoders whose stage-1 ARI is averaged [default: 3].")] = None,
    kmeans_seeds: Annotated[int | None, typer.Option(help="k-means seeds the stage-1 ARI of every method is averaged over [default: 3].")] = None,
    device: Annotated[str | None, typer.Option(help="Torch device (cpu, cuda, cuda:1) [default: cpu].")] = None,
    precision: Annotated[str | None, typer.Option(help="Of the encoders: auto, 32 or bf16-mixed [default: auto].")] = None,
    preset: Annotated[str | None, typer.Option("--preset", "-p", help="Preset or YAML file with a cluster: section (the options above win).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", "-s", help="Override, e.g. --set cluster.n_init=5.")] = None,
) -> None:
    """Cluster each encoder stage's features (k-means) of input, label and reconstruction: the
    paper's cluster figure, noisy-cluster shares and (simulated stores) ARI with the true terrain."""

    options = {"k": k, "max_samples": samples, "index": index, "fit_cells": fit_cells, "baselines": baselines,
               "seed": seed, "rows": rows, "random_seeds": random_seeds, "kmeans_seeds": kmeans_seeds,
               "device": device, "precision": precision}
    root = _with_options(_settings(preset, set_), "cluster", options)
    cfg = root.cluster
    from rich.console import Console
    from rich.markdown import Markdown

    from dbff.downstream.cluster_store import cluster_store

    result = cluster_store(checkpoint, data, out, cfg=cfg)
    _record(root, out, "cluster")
    Console().print(Markdown((out / "clusters.md").read_text()))
    log.info("wrote %s", ", ".join(str(p) for p in result.paths))


@command()
def report(
    run_dir: Annotated[Path, typer.Argument(help="Output folder of `dbff demo` (or of the pipeline's commands).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Report folder (default RUN_DIR/report).")] = None,
) -> None:
    """One static page (HTML + Markdown, opens offline) with the tables, pictures, configs,
    timings and versions of a run folder; parts that were not run are named as such."""
    from dbff.viz.report import write_report

    page = write_report(run_dir, out)
    log.info("wrote [bold]%s[/bold] and %s", page, page.with_name("report.md"), extra={"markup": True})


@command()
def evaluate(
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Test store(s) written by `dbff generate` (repeatable).")],
    ckpts: Annotated[list[Path] | None, typer.Argument(help="Checkpoint(s) written by `dbff train` (none: baselines only).")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for table1.md, table1.json and config.yaml.")] = Path("eval"),
    max_samples: Annotated[int | None, typer.Option(help="At most N samples per store, evenly spread.")] = None,
    fid_weights: Annotated[
        str | None, typer.Option(help="Published FID Inception weights (file or folder), or 'random' for the seeded fallback.")
    ] = None,
    strip_rows: Annotated[int | None, typer.Option(help="Score lateral strips of N rows (all columns) instead of full maps.")] = None,
    device: Annotated[str | None, typer.Option(help="Torch device (cpu, cuda, cuda:1).")] = None,
    precision: Annotated[str | None, typer.Option(help="Of the models: auto, 32 or bf16-mixed [default: the preset's, auto].")] = None,
    preset: PresetOpt = None,
    set_: SetOpt = None,
) -> None:
    """Table I: MAE, FID and SSIM of RGB and height for the baselines and each checkpoint."""
    options = {"max_samples": max_samples, "fid_weights": fid_weights, "strip_rows": strip_rows, "device": device,
               "precision": precision}
    root = _with_options(_settings(preset, set_), "evaluate", options)
    from dbff.evaluation.table1 import evaluate as run_evaluate

    run_evaluate(ckpts or [], data, out, root.evaluate, progress=True)
    _record(root, out, "evaluate")


@command()
def ablate(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by `dbff train`.")],
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Held-out store(s) (repeatable).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for ablation.md, ablation.json and config.yaml.")] = Path("ablate"),
    max_samples: Annotated[int | None, typer.Option(help="At most N samples per store, evenly spread.")] = None,
    device: Annotated[str | None, typer.Option(help="Torch device (cpu, cuda, cuda:1).")] = None,
    distal_keep: Annotated[float | None, typer.Option(help="Withhold the measurement: keep this fraction of the observed input cells beyond the proximal split (0-1).")] = None,
    cut_m: Annotated[float | None, typer.Option(help="Withhold the measurement: no input cell beyond this forward distance (m).")] = None,
    preset: PresetOpt = None,
    set_: SetOpt = None,
) -> None:
    """What each part of a trained model contributes: MAE by distance bin with the part removed
    (Bayes-UNet/e2: psi, chi, the distal skips; every model: the fill prior), each compared with
    the intact model, paired over the held-out samples with a 95 % interval. With --distal-keep /
    --cut-m, on an input whose far measurement is thinned or cut (draw a dose curve)."""
    root = _with_options(_settings(preset, set_), "evaluate", {"max_samples": max_samples, "device": device,
                                                              "distal_keep": distal_keep, "cut_m": cut_m})
    from rich.console import Console
    from rich.markdown import Markdown

    from dbff.evaluation.ablation import ablate as run_ablate

    run_ablate(checkpoint, data, out, root.evaluate, progress=True)
    _record(root, out, "ablate")
    Console().print(Markdown((out / "ablation.md").read_text()))
    log.info("wrote %s", out / "ablation.md")


costmap_app = typer.Typer(
    name="costmap", help="Downstream costmap (the paper's Table II): cost labels, the cost MLP, evaluation.",
    no_args_is_help=True,
)
app.add_typer(costmap_app)


@costmap_app.command("label")
@_user_errors
def costmap_label(
    stores: Annotated[list[Path], typer.Argument(help="Dataset store(s) written by `dbff generate` to add cost labels to.")],
    stats_from: Annotated[
        Path | None, typer.Option(help="Copy the normalisation statistics of this labelled (training) store.")
    ] = None,
    run: Annotated[
        list[Path] | None, typer.Option(help="Source run folder(s) in the store's run order (default: the paths it recorded).")
    ] = None,
    hdif: Annotated[bool, typer.Option(help="Normalise with HDIF's published statistics instead of fitting them.")] = False,
    preset: Annotated[str | None, typer.Option("--preset", "-p", help="Preset or YAML file with a costs: section.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", "-s", help="Override, e.g. --set costs.shock_weight=0.5.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace labels made with another recipe or statistics.")] = False,
    fit_all: Annotated[bool, typer.Option(help="Fit the normalisation on the runs of every given store together "
                                                  "(several training stores) instead of the first store's.")] = False,
) -> None:
    """HDIF-style cost labels (IMU bandpower under the tyres) as a costs/ group of each store.

    The first store's runs fit the normalisation unless --stats-from, --hdif or --fit-all is
    given; the other stores reuse the first store's statistics (label the training store first)."""
    from dbff.errors import InputError

    cfg = _settings(preset, set_, *(["costs.normalisation=hdif"] if hdif else [])).costs
    from dbff.downstream.bandpower import fit_stats, run_costs
    from dbff.downstream.costs import label_store

    if fit_all and (stats_from is not None or hdif):
        raise InputError("--fit-all fits the statistics itself: drop --stats-from / --hdif")
    if fit_all and run:
        raise InputError("--fit-all reads the run paths each store recorded: drop --run")
    fitted = None
    if fit_all:
        from dbff.dataset.store import RUN_PATHS_ATTR, DatasetStore
        from dbff.sources import open_run

        opened = []
        for store in stores:
            paths = DatasetStore.open(store).run_paths
            if not paths:
                raise InputError(f"{store}: records no run paths ({RUN_PATHS_ATTR!r}); label it on its own with --run")
            opened += [open_run(Path(p)) for p in paths]
        fitted = fit_stats([run_costs(r, cfg) for r in opened], cfg, [r.name for r in opened])
    for i, store in enumerate(stores):
        stats = fitted or (stats_from if stats_from is not None else (stores[0] if i > 0 else None))
        summary = label_store(store, cfg, stats=stats, runs=run if len(stores) == 1 else None, overwrite=overwrite)
        log.info("%s: %d samples labelled (%d already), %d cells; stats %s", store, summary.written,
                 summary.skipped_existing, summary.labelled_cells, summary.stats["source"])


@costmap_app.command("train")
@_user_errors
def costmap_train(
    encoder: Annotated[Path, typer.Argument(help="Checkpoint whose frozen encoder supplies the features (the paper: Bayes-UNet/e2's).")],
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Labelled training store(s) (repeatable).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for costmap.pt, config.yaml, train_summary.json.")],
    device: Annotated[str, typer.Option(help="Torch device (cpu, cuda, cuda:1).")] = "cpu",
    preset: Annotated[str | None, typer.Option("--preset", "-p", help="Preset or YAML file with a costmap: section.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", "-s", help="Override, e.g. --set costmap.steps=500.")] = None,
) -> None:
    """Train the pixel-wise cost MLP on sparse IMU labels, from label-map features of the frozen encoder."""
    import json

    root = _settings(preset, set_)
    device = _device(device)
    from dbff.downstream.costmap import train_costmap

    path = train_costmap(encoder, data, out, root.costmap, device=device)
    _record(root, out, "costmap train")
    summary = json.loads((path.parent / "train_summary.json").read_text())
    log.info("wrote [bold]%s[/bold]: held-out MAE %s vs constant %s", path, summary.get("held_out_mae_mlp"),
             summary.get("held_out_mae_constant"), extra={"markup": True})


@costmap_app.command("evaluate")
@_user_errors
def costmap_evaluate(
    costmap: Annotated[Path, typer.Argument(help="costmap.pt (or its folder) written by `dbff costmap train`.")],
    data: Annotated[list[Path], typer.Option("--data", "-d", help="Held-out store(s), labelled with the training statistics.")],
    model: Annotated[
        list[Path] | None, typer.Option("--model", "-m", help="Generator checkpoint(s): one Table II row each (repeatable).")
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for table2.md, table2.json, config.yaml.")] = Path("costmap_eval"),
    max_samples: Annotated[int | None, typer.Option(help="At most N samples per store, evenly spread.")] = None,
    device: Annotated[str, typer.Option(help="Torch device (cpu, cuda, cuda:1).")] = "cpu",
    own: Annotated[list[str] | None, typer.Option(
        "--own", help="COSTMAP=CHECKPOINT: also score this model through a cost MLP trained on its own encoder "
                      "(repeatable; gathered in OUT/own/table2_own.md).")] = None,
) -> None:
    """Table II: costmap MAE by speed (0-4, 4-8, > 8 m/s) for Raw and each model, plus its checks."""
    from dbff.errors import InputError

    device = _device(device)
    pairs = []
    for item in own or []:
        cm, sep, ck = item.partition("=")
        if not sep or not cm or not ck:
            raise InputError(f"--own {item!r}: expected COSTMAP=CHECKPOINT")
        pairs.append((Path(cm), Path(ck)))
    from dbff.downstream.table2 import evaluate_costmap, evaluate_own_encoders, print_tables

    result = evaluate_costmap(costmap, model or [], data, out, max_samples=max_samples, device=device)
    print_tables(result)
    log.info("wrote %s", out / "table2.md")
    if pairs:
        evaluate_own_encoders(pairs, data, out / "own", max_samples=max_samples, device=device)
        log.info("wrote %s", out / "own" / "table2_own.md")


def main() -> None:
    """Console-script entry point."""
    app()
