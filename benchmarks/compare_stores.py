"""Two dataset stores of the same plan, array by array: how much of each is equal, and by how much
the rest differs. For a change of the generation code: run ``dbff generate`` before and after it
on the same run (e.g. from two git worktrees), then compare the two stores.

Per stored array (``input/rgb``, ``label/height_mm``, ..., metadata included), one JSON line each
for ``equal_fraction`` (elements equal, NaN equal to NaN) and ``max_abs_diff`` (in the stored unit:
``height_mm`` in millimetres, colour in 8-bit levels, counts in points), plus ``arrays_identical``
(how many arrays are equal element for element) over all of them. Nothing is asserted: a
comparison, not a test.

    python benchmarks/compare_stores.py A.zarr B.zarr
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, parser  # noqa: E402

BENCH = "compare_stores"


def arrays(group, prefix: str = "") -> dict[str, object]:
    """Every array below ``group``, by its path."""
    out = {}
    for name, member in group.members():
        path = f"{prefix}{name}"
        if hasattr(member, "shape"):
            out[path] = member
        else:
            out.update(arrays(member, path + "/"))
    return out


def compare(a, b) -> tuple[int, int, float]:
    """(elements, equal elements, max |a - b|) of two arrays of one shape, one sample at a time."""
    n = equal = 0
    worst = 0.0
    for i in range(a.shape[0] if a.ndim else 1):
        x, y = (np.asarray(a[i]), np.asarray(b[i])) if a.ndim else (np.asarray(a[...]), np.asarray(b[...]))
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y
        n += same.size
        equal += int(np.count_nonzero(same))
        if not same.all():
            d = np.abs(x.astype(np.float64) - y.astype(np.float64))[~same]
            worst = max(worst, float(np.nanmax(d, initial=0.0)) if np.isfinite(d).any() else float("inf"))
    return n, equal, worst


def main() -> None:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    args = p.parse_args()
    import zarr

    ga, gb = zarr.open_group(str(args.a), mode="r"), zarr.open_group(str(args.b), mode="r")
    xa, xb = arrays(ga), arrays(gb)
    if set(xa) != set(xb):
        raise SystemExit(f"{args.a} and {args.b} hold different arrays: {sorted(set(xa) ^ set(xb))}")
    identical = 0
    for path in sorted(xa):
        if xa[path].shape != xb[path].shape:
            raise SystemExit(f"{path}: shape {xa[path].shape} in {args.a}, {xb[path].shape} in {args.b}")
        n, equal, worst = compare(xa[path], xb[path])
        identical += equal == n
        region = f"{args.a.name} vs {args.b.name}"
        emit(BENCH, path, "equal_fraction", equal / max(n, 1), "", region, n)
        emit(BENCH, path, "max_abs_diff", worst, "stored unit", region, n)
    emit(BENCH, "all", "arrays_identical", identical, "arrays", f"{args.a.name} vs {args.b.name}", len(xa))


if __name__ == "__main__":
    main()
