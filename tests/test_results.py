"""Committed results (benchmarks/results/*.jsonl) name the code that computed them: every result
line has the fields, was computed from a clean tree, and its commit is in this checkout's history;
every interval states its resampling unit and how many independent units it resampled."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def problems(path: Path, is_ancestor) -> list[str]:
    """What is wrong with one results file (empty: nothing)."""
    out = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError:
            out.append(f"{path.name}:{k}: not JSON")
            continue
        where = f"{path.name}:{k} ({r.get('bar') or r.get('metric')})"
        for f in ("commit", "dirty"):
            if f not in r:
                out.append(f"{where}: no {f!r}")
        if r.get("dirty") is not False and "dirty" in r:
            out.append(f"{where}: computed from a dirty tree")
        if r.get("ci") is not None:
            for f in ("unit", "n_independent"):
                if f not in r:
                    out.append(f"{where}: an interval without {f!r}")
        commit = r.get("commit")
        if commit and not is_ancestor(commit):
            out.append(f"{where}: commit {commit[:12]} is not in this checkout's history")
    return out


def _git_ancestor():
    def check(commit: str) -> bool:
        r = subprocess.run(["git", "merge-base", "--is-ancestor", commit, "HEAD"], cwd=ROOT, capture_output=True)
        return r.returncode == 0
    return check


def _in_git() -> bool:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode == 0
    except OSError:
        return False


@pytest.mark.skipif(not _in_git(), reason="needs the git history")
@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.jsonl")), ids=lambda p: p.name)
def test_committed_results_name_the_clean_commit_that_computed_them(path):
    assert not problems(path, _git_ancestor())


@pytest.mark.skipif(not _in_git(), reason="needs the git history")
def test_the_sealed_ledger_names_commits_of_this_history():
    ledger = RESULTS / "sealed.json"
    if not ledger.is_file():
        pytest.skip("no sealed test world scored yet")
    for scale, entry in json.loads(ledger.read_text()).items():
        assert _git_ancestor()(entry["commit"]), scale
        assert entry["worlds"] and entry["at"]


def test_the_checker_finds_each_kind_of_problem(tmp_path):
    good = {"bar": "a", "value": 1, "ci": [0, 2], "unit": "world", "n_independent": 8, "commit": "abc", "dirty": False}
    lines = [good, {**good, "dirty": True}, {k: v for k, v in good.items() if k != "unit"},
             {k: v for k, v in good.items() if k != "commit"}, {**good, "commit": "zzz"}]
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in lines) + "not json\n")
    found = problems(path, lambda c: c == "abc")
    assert found == ["r.jsonl:2 (a): computed from a dirty tree", "r.jsonl:3 (a): an interval without 'unit'",
                     "r.jsonl:4 (a): no 'commit'", "r.jsonl:5 (a): commit zzz is not in this checkout's history",
                     "r.jsonl:6: not JSON"]
