"""The quality benchmark's evaluation resume: which checkpoints it scores again and which rows it
reuses, with the scoring itself replaced by a recorder (the real scoring is tested in
test_evaluate)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

import dbff.evaluation.scoring as ev
import dbff.evaluation.table1 as table1

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "quality.py"


@pytest.fixture()
def quality(monkeypatch):
    spec = importlib.util.spec_from_file_location("quality_bench_under_test", BENCH)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the module puts benchmarks/ on the path
    monkeypatch.setitem(sys.modules, spec.name, mod)  # its dataclasses look themselves up there
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "emit", lambda *a, **k: None)
    return mod


@pytest.fixture()
def recorder(monkeypatch):
    """Fake ``checkpoint_methods`` and ``evaluate``: each scored row's value is the checkpoint's
    file content, so a reused row shows which file (and version) it was scored from."""
    calls: list[tuple[str, list[str]]] = []

    def methods(paths, device="cpu", precision="auto"):
        return [ev.Method(f"ckpt {p}", None, 1, str(p)) for p in paths]

    def evaluate(ckpts, stores, out, cfg, progress=True, print_table=True, methods=()):
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        rows = {ev.INPUT_ROW: {"v": "input"}, ev.FILL_ROW: {"v": "fill"}}
        rows.update({m.name: {"v": Path(m.source).read_text()} for m in methods})
        (out / "table1.json").write_text(json.dumps({"tables": {"label": {"rows": rows}}}))
        (out / "table1.md").write_text("# Table I\nrows\n")
        calls.append((out.name, [m.name for m in methods]))

    monkeypatch.setattr(ev, "checkpoint_methods", methods)
    monkeypatch.setattr(table1, "evaluate", evaluate)
    return calls


def _ckpt(path: Path, content: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(content)
    return path


def test_evaluation_resumes_checkpoint_by_checkpoint(quality, recorder, tmp_path):
    a, b = quality.Variant("A", "unet"), quality.Variant("B x", "unet")
    store = tmp_path / "data" / "w1.zarr"
    ck = {("A", 0): _ckpt(tmp_path / "a0.ckpt", "a0"), ("A", 1): _ckpt(tmp_path / "a1.ckpt", "a1")}
    scale = dataclasses.replace(quality.SCALES["smoke"], variants=(a,))
    rows = lambda data: {n: r["v"] for n, r in data["w1"]["tables"]["label"]["rows"].items()}  # noqa: E731

    got = quality.stage_evaluate(scale, tmp_path, ck, [store])
    assert recorder == [("w1", ["A #0", "A #1"])]
    assert rows(got) == {ev.INPUT_ROW: "input", ev.FILL_ROW: "fill", "A #0": "a0", "A #1": "a1"}

    # A new variant: only its checkpoint is scored, into a subfolder; A's rows are reused.
    ck[("B x", 0)] = _ckpt(tmp_path / "b0.ckpt", "b0")
    scale = dataclasses.replace(scale, variants=(a, b))
    got = quality.stage_evaluate(scale, tmp_path, ck, [store])
    assert recorder[1:] == [("b-x", ["B x #0"])]
    assert rows(got) == {ev.INPUT_ROW: "input", ev.FILL_ROW: "fill", "A #0": "a0", "A #1": "a1", "B x #0": "b0"}
    assert got["w1"]["parts"] == [str(tmp_path / "eval" / "w1"), str(tmp_path / "eval" / "w1" / "b-x")]

    # Nothing changed: nothing is scored.
    quality.stage_evaluate(scale, tmp_path, ck, [store])
    assert len(recorder) == 2

    # A retrained checkpoint (newer than the table): the folder it was in is scored again, B's kept.
    _ckpt(ck[("A", 1)], "a1 retrained")
    later = (tmp_path / "eval" / "w1" / "table1.json").stat().st_mtime + 10
    os.utime(ck[("A", 1)], (later, later))
    got = quality.stage_evaluate(scale, tmp_path, ck, [store])
    assert recorder[2:] == [("w1", ["A #0", "A #1"])]
    assert rows(got)["A #1"] == "a1 retrained" and rows(got)["B x #0"] == "b0"

    # A partial run (one variant) takes its rows from wherever they were scored, and only those.
    got = quality.stage_evaluate(dataclasses.replace(scale, variants=(b,)), tmp_path, {("B x", 0): ck[("B x", 0)]}, [store])
    assert len(recorder) == 3
    assert rows(got) == {ev.INPUT_ROW: "input", ev.FILL_ROW: "fill", "B x #0": "b0"}
