"""Does ``precision: auto`` pick the faster precision on this machine? fp32 against bf16 autocast.

Times a UNet forward + backward (the core of a training step) on one strip in fp32 and under
bf16 autocast, and prints what ``auto`` resolves to, why, and whether that is the faster of the
two (``auto_is_faster``). On CPUs without native bf16 (no AVX512_BF16 / AMX, e.g. AMD Zen 2/3 or
Skylake Xeons) bf16 is emulated and several times slower; reproduce one on a newer CPU with
``ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2``.

    python benchmarks/bench_precision.py                 # a 128 x 752 strip (15 m at 2 cm), base 16
    python benchmarks/bench_precision.py --device cuda
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, load_average, parser  # noqa: E402
from dbff.hardware import resolve_precision  # noqa: E402
from dbff.models import create_model  # noqa: E402

BENCH = "precision"


def step_time(model: torch.nn.Module, x: torch.Tensor, bf16: bool, repeats: int) -> list[float]:
    """Wall seconds of ``repeats`` forward + backward passes (after one untimed)."""
    times = []
    for i in range(repeats + 1):
        if x.device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=bf16):
            y = model(x)
        y.float().abs().mean().backward()
        if x.device.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
        model.zero_grad(set_to_none=True)
    return times


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--rows", type=int, default=128)
    p.add_argument("--cols", type=int, default=752)
    p.add_argument("--base", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = p.parse_args()
    if args.smoke:  # a check that the benchmark runs: steps of milliseconds, whose times are noise
        args.rows, args.cols, args.base, args.repeats = 32, 128, 4, 3
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = create_model("unet", base_channels=args.base).to(device)
    x = torch.randn(1, 6, args.rows, args.cols, device=device)
    auto = resolve_precision("auto", device)
    region = f"UNet (base {args.base}) forward + backward on 1 x 6 x {args.rows} x {args.cols}"
    med = {}
    load0 = load_average()
    for precision in ("32", "bf16-mixed"):
        times = step_time(model, x, precision == "bf16-mixed", args.repeats)
        med[precision] = statistics.median(times)
        emit(BENCH, "unet", "seconds_per_step", round(med[precision], 4), "s", region, len(times),
             times=[round(t, 4) for t in times], device=str(device), precision=precision)
    faster = min(med, key=med.get)
    emit(BENCH, "auto", "bf16_over_fp32_time", round(med["bf16-mixed"] / med["32"], 3), "x", region, args.repeats,
         device=str(device), precision=auto.value, auto_reason=auto.reason, faster=faster,
         auto_is_faster=auto.value == faster, load_average=[round(load0, 2), round(load_average(), 2)])


if __name__ == "__main__":
    main()
