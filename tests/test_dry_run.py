"""`dbff generate --dry-run`: the pairs, time and bytes a generation would take, measured on a few
pairs, checked against the generation it predicts."""

from __future__ import annotations

import re

import pytest

from dbff.dataset.store import DatasetStore
from test_reliability import invoke


def _numbers(text: str) -> dict[str, float]:
    one = " ".join(text.split())
    m = re.search(r"(\d+) pairs planned, (\d+) to write", one)
    b = re.search(r"([\d.]+) s and ([\d.]+) MB per pair", one)
    assert m and b, one
    return {"planned": int(m[1]), "to_write": int(m[2]), "s": float(b[1]), "mb": float(b[2])}


def test_dry_run_predicts_the_pairs_and_bytes_and_writes_nothing(tiny_run, tiny_preset, tmp_path):
    out = tmp_path / "s.zarr"
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out, "--dry-run", "--workers", 4)
    assert res.exit_code == 0, res.output
    assert not out.exists()
    est = _numbers(res.stdout)
    assert "estimate:" in res.stdout and "with --workers 4" in res.stdout and "GB on disk" in res.stdout
    assert est["s"] > 0
    assert invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out).exit_code == 0
    store = DatasetStore.open(out)
    assert est["planned"] == est["to_write"] == store.n
    real_mb = sum(f.stat().st_size for f in out.rglob("c.*")) / store.n / 1e6
    # The probes come from the middle of the drive; the drive's first and last maps hold fewer
    # points, so the estimate errs a little high, not by a factor.
    assert est["mb"] == pytest.approx(real_mb, rel=0.5)
    # On the finished store it says nothing is left to write.
    again = _numbers(invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out, "--dry-run").stdout)
    assert again["planned"] == store.n and again["to_write"] == 0
