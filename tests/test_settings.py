"""The root config (every section checked before work, torch-free) and the precision the hardware
picks (``precision: auto``)."""

from __future__ import annotations

import inspect
import subprocess
import sys
import typing

import pytest

from dbff.config import preset_names
from dbff.errors import InputError
from dbff.sections import MODEL_ARGS
from dbff.settings import DbffConfig, load_settings


def test_the_model_table_matches_the_constructors():
    """``MODEL_ARGS`` checks the model: section without building a model; it must say exactly
    what each registered constructor takes."""
    from dbff.models import _REGISTRY, model_names

    assert model_names() == list(MODEL_ARGS)
    for name, cls in _REGISTRY.items():
        sig = inspect.signature(cls)
        hints = typing.get_type_hints(cls.__init__)
        assert list(sig.parameters) == list(MODEL_ARGS[name]), name
        assert {p: hints[p] for p in sig.parameters} == MODEL_ARGS[name], name


@pytest.mark.parametrize("name", preset_names())
def test_every_shipped_preset_loads_whole_and_round_trips(name):
    cfg = load_settings(name)
    assert DbffConfig.from_sections(cfg.sections()) == cfg
    assert cfg.train.precision == "auto"  # no preset fixes bf16: it is 26x slower where emulated


def test_checking_a_config_loads_no_torch():
    code = ("import sys; from dbff.settings import load_settings; load_settings('paper', ['train.lr_g=1e-3']); "
            "print(sorted(m for m in ('torch', 'lightning', 'scipy', 'zarr') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_reader_sections_are_checked_too():
    with pytest.raises(InputError, match=r"unknown key folder.max_gap"):
        load_settings(None, ["folder.max_gap=1"])
    assert load_settings(None, ["folder.max_gap_s=1"]).reader_options("folder") == {"max_gap_s": 1}
    assert load_settings("sim").reader_options("sim") == {}  # sim: the simulator's section


# ------------------------------------------------------------------------------- precision


@pytest.fixture()
def cpu(monkeypatch):
    """``cpu(flags, torch_says=True, machine="x86_64")``: pretend to be another CPU."""
    from dbff import hardware

    def set_cpu(flags: set[str], torch_says: bool = True, machine: str = "x86_64") -> None:
        monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset(flags))
        monkeypatch.setattr(hardware, "_torch_cpu_bf16", lambda: torch_says)
        monkeypatch.setattr(hardware.platform, "machine", lambda: machine)
        for k in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY"):
            monkeypatch.delenv(k, raising=False)

    return set_cpu


def test_auto_is_bf16_only_where_the_cpu_has_it_natively(cpu, monkeypatch):
    from dbff.hardware import resolve_precision

    cpu({"avx2", "avx512f", "amx_bf16", "amx_tile"})
    p = resolve_precision("auto")
    assert (p.value, p.describe()) == ("bf16-mixed", "bf16-mixed (this CPU has native bf16 (amx_bf16))")
    cpu({"avx2", "avx512f", "avx512_bf16"})
    assert resolve_precision("auto").value == "bf16-mixed"
    # AVX-512 without bf16 (Skylake): torch reports bf16 support, but it is emulated.
    cpu({"avx2", "avx512f"}, torch_says=True)
    p = resolve_precision("auto")
    assert p.describe() == "32 (this CPU has no native bf16 (no avx512_bf16 or amx_bf16))"
    cpu({"avx2"})
    assert resolve_precision("auto").value == "32"
    # An AMX CPU limited to AVX2 (how an AVX2-only machine is reproduced) is fp32.
    cpu({"avx512f", "amx_bf16"})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert resolve_precision("auto").describe() == "32 (ONEDNN_MAX_CPU_ISA=AVX2 rules out the CPU's native bf16)"
    cpu({"avx512f", "amx_bf16"})
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    assert resolve_precision("auto").value == "32"
    cpu({"avx512f", "amx_bf16"})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
    assert resolve_precision("auto").value == "bf16-mixed"
    cpu({"avx512f", "amx_bf16"}, torch_says=False)
    assert resolve_precision("auto").value == "32"
    cpu({"asimd", "bf16"}, machine="aarch64")
    assert resolve_precision("auto").value == "bf16-mixed"
    cpu({"asimd"}, machine="aarch64")
    assert resolve_precision("auto").value == "32"
    cpu(set())  # flags unreadable (not Linux)
    assert resolve_precision("auto").value == "32"


def test_an_explicit_precision_wins(cpu):
    from dbff.hardware import resolve_precision

    cpu({"avx2"})
    assert resolve_precision("bf16-mixed").describe() == "bf16-mixed (set explicitly)"
    assert resolve_precision("bf16").value == "bf16-mixed" and resolve_precision("32").value == "32"
    with pytest.raises(InputError, match="precision 'fp16': expected one of auto, 32, bf16-mixed"):
        resolve_precision("fp16")


def test_an_avx2_limited_process_resolves_to_fp32():
    """The real environment limit, in a fresh process: torch itself then reports no bf16."""
    code = "from dbff.hardware import resolve_precision; print(resolve_precision('auto').describe())"
    env = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, **env})
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("32 ("), res.stdout
