"""The machine a run is on: CPU model and vector extensions, torch threads, devices, and the
numeric precision chosen for them (``precision: auto``).

bf16 autocast pays only where the hardware computes in bf16 natively. On a CPU without it, oneDNN
emulates bf16: measured on a 2-core AMD EPYC (AVX2 only) a UNet training step took 33 s in bf16
against 1.2 s in fp32, and on an AVX-512 Skylake Xeon without AVX512_BF16 a convolution was 1.6x
slower in bf16 (``benchmarks/bench_precision.py`` measures it on any machine). So ``auto`` picks:

* CUDA: bf16 where the GPU supports it natively (Ampere and newer), else fp32;
* x86 CPUs: bf16 where the CPU has AVX512_BF16 or AMX (``/proc/cpuinfo`` flags) *and* oneDNN is
  allowed to use them (``ONEDNN_MAX_CPU_ISA`` / ``ATEN_CPU_CAPABILITY`` may limit it, which is how
  an AVX2-only machine is reproduced on a newer one) *and* torch reports bf16 support; else fp32;
* ARM CPUs (Linux): bf16 where the CPU reports the ``bf16`` feature (Neoverse V1 / Graviton3 and
  newer) and torch reports bf16 support; anything else (MPS, unknown platforms): fp32.

torch's own ``torch.ops.mkldnn._is_mkldnn_bf16_supported()`` is not enough on its own: it answers
True on AVX-512 CPUs where bf16 is emulated (the Skylake case above). Nothing here imports torch
at module level, so configs can be checked before torch loads.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

PRECISIONS = ("auto", "32", "bf16-mixed")
"""Values of every ``precision`` setting: ``auto`` (from the hardware), fp32, bf16 autocast."""

VECTOR_EXTENSIONS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "asimd", "sve", "bf16")
"""The CPU flags reported with every benchmark line and in the report (those present)."""

_NATIVE_BF16_X86 = ("avx512_bf16", "amx_bf16")
_ISA_ENV = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")


@dataclass(frozen=True)
class Precision:
    """A resolved precision and why it was chosen."""

    value: str
    """``"32"`` or ``"bf16-mixed"`` (never ``auto``)."""
    reason: str
    """E.g. ``this CPU has no native bf16``; ``set explicitly``."""
    requested: str = "auto"

    @property
    def bf16(self) -> bool:
        return self.value == "bf16-mixed"

    def describe(self) -> str:
        """``32 (this CPU has no native bf16)``: what the log, configs and report print."""
        return f"{self.value} ({self.reason})"


@lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo`` ({} where there is none)."""
    try:
        text = open("/proc/cpuinfo", encoding="utf-8", errors="replace").read()
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip().lower(), value.strip())
    return out


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (x86 ``flags``, ARM ``Features``); empty where they cannot be read."""
    info = _cpuinfo()
    return frozenset((info.get("flags") or info.get("features") or "").split())


def cpu_model() -> str:
    """The CPU's model name, e.g. ``Intel(R) Xeon(R) Processor @ 2.00GHz``."""
    info = _cpuinfo()
    for key in ("model name", "hardware", "cpu model", "processor"):
        value = info.get(key, "")
        if value and not value.isdigit():
            return value
    if "cpu part" in info:
        return f"ARM implementer {info.get('cpu implementer', '?')} part {info['cpu part']}"
    return platform.processor() or platform.machine() or "unknown"


def vector_extensions() -> list[str]:
    """Which of :data:`VECTOR_EXTENSIONS` this CPU has, in that order."""
    flags = cpu_flags()
    return [f for f in VECTOR_EXTENSIONS if f in flags]


def isa_limit() -> str | None:
    """What limits oneDNN's / ATen's instruction set, as ``NAME=value`` (None: nothing)."""
    for name in (*_ISA_ENV, "ATEN_CPU_CAPABILITY"):
        value = os.environ.get(name, "").strip()
        if value:
            return f"{name}={value}"
    return None


def _isa_allows_bf16() -> str | None:
    """None when the environment lets oneDNN and ATen use native bf16, else the limiting setting."""
    for name in _ISA_ENV:
        value = os.environ.get(name, "").strip().upper()
        if value and value not in ("ALL", "DEFAULT") and not any(k in value for k in ("BF16", "AMX", "AVX10")):
            return f"{name}={os.environ[name].strip()}"
    aten = os.environ.get("ATEN_CPU_CAPABILITY", "").strip().lower()
    if aten and not aten.startswith("avx512"):
        return f"ATEN_CPU_CAPABILITY={os.environ['ATEN_CPU_CAPABILITY'].strip()}"
    return None


def _torch_cpu_bf16() -> bool:
    import torch

    check = getattr(getattr(torch.ops, "mkldnn", None), "_is_mkldnn_bf16_supported", None)
    try:
        return bool(check()) if check is not None else False
    except RuntimeError:
        return False


def cpu_native_bf16() -> tuple[bool, str]:
    """Whether this CPU computes bf16 natively (as the environment lets torch use it), and why."""
    flags = cpu_flags()
    machine = platform.machine().lower()
    if not flags:
        return False, f"cannot read this CPU's flags ({platform.system()} {machine}); fp32 is the safe choice"
    if machine in ("x86_64", "amd64", "i386", "i686"):
        native = [f for f in _NATIVE_BF16_X86 if f in flags]
        if not native:
            return False, "this CPU has no native bf16 (no avx512_bf16 or amx_bf16)"
        limit = _isa_allows_bf16()
        if limit is not None:
            return False, f"{limit} rules out the CPU's native bf16"
        if not _torch_cpu_bf16():
            return False, "torch reports no bf16 support on this CPU"
        return True, f"this CPU has native bf16 ({', '.join(native)})"
    if machine in ("aarch64", "arm64"):
        if "bf16" not in flags:
            return False, "this CPU has no native bf16 (no bf16 feature)"
        if not _torch_cpu_bf16():
            return False, "torch reports no bf16 support on this CPU"
        return True, "this CPU has native bf16 (bf16 feature)"
    return False, f"no native bf16 known for {machine} CPUs"


def device_native_bf16(device: Any) -> tuple[bool, str]:
    """Whether ``device`` (a ``torch.device`` or its string) computes bf16 natively, and why."""
    import torch

    dev = torch.device(device)
    if dev.type == "cpu":
        return cpu_native_bf16()
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return False, "CUDA is not available"
        index = dev.index if dev.index is not None else torch.cuda.current_device()
        name = torch.cuda.get_device_name(index)
        major, _ = torch.cuda.get_device_capability(index)
        # Ampere (compute capability 8) and newer have bf16 tensor cores; older GPUs emulate it.
        if major >= 8:
            return True, f"{name} supports bf16"
        return False, f"{name} (compute capability {major}.x) has no native bf16"
    return False, f"no native bf16 known for {dev.type} devices"


def resolve_precision(requested: str, device: Any = "cpu") -> Precision:
    """``auto`` -> ``bf16-mixed`` where ``device`` runs bf16 natively, else ``32``; an explicit
    ``32`` / ``bf16-mixed`` is kept. Accepts ``bf16`` as ``bf16-mixed`` and ``fp32`` as ``32``."""
    from dbff.errors import InputError

    text = str(requested).strip().lower()
    text = {"bf16": "bf16-mixed", "fp32": "32", "32-true": "32"}.get(text, text)
    if text not in PRECISIONS:
        raise InputError(f"precision {requested!r}: expected one of {', '.join(PRECISIONS)}")
    if text != "auto":
        return Precision(text, "set explicitly", requested=text)
    native, why = device_native_bf16(device)
    return Precision("bf16-mixed" if native else "32", why)


def accelerator_device(accelerator: str = "auto") -> str:
    """The device Lightning's ``accelerator`` picks on this machine: ``cuda`` or ``cpu``."""
    import torch

    if accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available()):
        return "cuda"
    return "cpu"


def check_device(device: str) -> str:
    """``device`` if torch can use it here, else a one-line :class:`InputError` saying why."""
    import torch

    from dbff.errors import InputError

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"--device {device!r}: not a torch device (use cpu, cuda or cuda:N): {exc}") from None
    if dev.type == "cuda":
        if not torch.backends.cuda.is_built():
            raise InputError(f"--device {device}: this torch build has no CUDA (CPU build {torch.__version__}); "
                             "use --device cpu or install a CUDA build of torch")
        if not torch.cuda.is_available():
            raise InputError(f"--device {device}: no CUDA GPU is visible to torch; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    elif dev.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise InputError(f"--device {device}: MPS is not available on this machine; use --device cpu")
    elif dev.type != "cpu":
        raise InputError(f"--device {device}: dbff runs on cpu, cuda[:N] or mps")
    return device


def machine_info(device: Any = "cpu", precision: str | None = None) -> dict[str, Any]:
    """What a measurement must be read with: CPU model and extensions, torch threads, the ISA
    limit in force, the device, and the resolved precision (resolved for ``device`` when given
    as ``auto``)."""
    import torch

    info: dict[str, Any] = {
        "cpu": cpu_model(),
        "cpu_ext": vector_extensions(),
        "isa_limit": isa_limit(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "device": str(device),
    }
    if str(device).startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device).index or 0)
    if precision is not None:
        info["precision"] = resolve_precision(precision, device).value
    return info
