"""Shared helpers for the benchmark scripts: one JSON line per measurement, a ``--smoke`` flag.

Every benchmark accepts ``--smoke`` (tiny sizes, a few seconds, so CI can run it and it cannot
rot) and prints lines with the fields ``bench, impl, metric, value, unit, timed_region, n``, the
code that measured them (``commit``, ``dirty``: whether the tree differed from that commit) and
the machine they were measured on: ``cpu`` (model), ``cpu_ext`` (avx2 / avx512f / avx512_bf16 /
amx_bf16 ...), ``isa_limit`` (``ONEDNN_MAX_CPU_ISA`` / ``ATEN_CPU_CAPABILITY`` when set),
``torch_threads``, ``torch``, ``device`` and ``precision`` (resolved: ``32`` or ``bf16-mixed``;
``32`` for work that runs no autocast), so numbers from different machines are never compared
blindly.
Benchmarks are measurements, not tests: they assert only that the implementations they compare
produce the same result.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import psutil


def chunk_bytes(path: os.PathLike[str] | str, prefix: str = "", pattern: str = "c.*") -> int:
    """Bytes of a zarr store's chunk files (``pattern``) under ``path/prefix``, not its metadata documents."""
    from pathlib import Path

    return sum(p.stat().st_size for p in (Path(path) / prefix).rglob(pattern) if p.is_file())


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the common ``--smoke`` flag."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--smoke", action="store_true", help="tiny sizes, a few seconds (for CI)")
    return p


def emit(bench: str, impl: str, metric: str, value: Any, unit: str, timed_region: str, n: int, **extra: Any) -> None:
    """Print one measurement as a JSON line on stdout (extra fields are appended)."""
    rec = {
        "bench": bench,
        "impl": impl,
        "metric": metric,
        "value": value,
        "unit": unit,
        "timed_region": timed_region,
        "n": n,
    }
    rec.update(extra)
    machine = machine_fields(str(rec.get("device", "cpu")), str(rec.get("precision", "32")))
    rec.update({k: v for k, v in machine.items() if k not in ("device", "precision")})
    rec.setdefault("commit", _code()["commit"])
    rec.setdefault("dirty", _code()["dirty"])
    rec["device"], rec["precision"] = machine["device"], machine["precision"]
    sys.stdout.write(json.dumps(rec) + "\n")
    sys.stdout.flush()


_CODE: dict[str, Any] = {}


def _code() -> dict[str, Any]:
    """This process's commit and dirty flag, read once (the code does not change under a running benchmark)."""
    if not _CODE:
        _CODE.update(commit=git_commit(), dirty=git_dirty())
    return _CODE


def git_commit() -> str:
    """The commit the benchmarks' checkout is at ("unknown" outside git)."""
    import subprocess
    from pathlib import Path

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def git_dirty() -> bool:
    """Whether the checkout differs from its commit: a tracked file changed, or an untracked file
    under src/, benchmarks/ or configs/ (code the commit does not hold). True outside git."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    try:
        tracked = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, check=True, cwd=root).stdout.strip()
        untracked = subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "--", "src", "benchmarks", "configs"],
                                   capture_output=True, text=True, check=True, cwd=root).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return True
    return bool(tracked or untracked)


def provenance() -> dict[str, Any]:
    """The commit this code is at, whether the tree is dirty, and when (UTC): what a stage output
    records about the code that computed it."""
    return {"commit": git_commit(), "dirty": git_dirty(), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def machine_fields(device: str = "cpu", precision: str = "32") -> dict[str, Any]:
    """CPU model and extensions, ISA limit, torch threads and version, device, resolved precision
    (``auto`` resolved for ``device``; the common names ``fp32`` / ``bf16`` are accepted)."""
    from dbff.hardware import machine_info

    try:
        return machine_info(device, precision)
    except ValueError:  # not a precision name: a benchmark's own label, kept as given
        return {**machine_info(device), "precision": precision}


def median_time(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> tuple[float, list[float], list[float]]:
    """Median wall time (s) of ``fn()`` over ``repeats`` calls after ``warmup`` untimed calls,
    with every call's wall time and process CPU time (s; all threads, so on shared cores it
    shows how much of the wall time the process actually ran)."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), times, cpu


def load_average() -> float:
    """1-minute load average: other work on the machine's cores during the measurement."""
    return os.getloadavg()[0]


class RssPeak:
    """Peak resident-set-size growth (bytes) over a ``with`` block, sampled every ``period_s``
    by a thread (psutil). Work that holds the GIL for long stretches can hide short peaks."""

    def __init__(self, period_s: float = 0.001) -> None:
        self.period_s = period_s
        self._proc = psutil.Process()
        self.peak_delta = 0

    def __enter__(self) -> RssPeak:
        self._base = self._proc.memory_info().rss
        self._peak = self._base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self._peak = max(self._peak, self._proc.memory_info().rss)
            time.sleep(self.period_s)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, self._proc.memory_info().rss)
        self.peak_delta = self._peak - self._base
