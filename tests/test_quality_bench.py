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


# ---------------------------------------------------------------------------------- verdicts


def _per_sample(values: list[float], cells: int = 100) -> list[list[float]]:
    return [[v * cells, cells] for v in values]


def _table_row(rgb: list[float], height: list[float], observed: list[float] | None = None) -> dict:
    groups = lambda v: {"all": _per_sample(v), "0-6m": _per_sample(v), "20-30m": _per_sample(v),  # noqa: E731
                        "input_observed": _per_sample(observed or v), "input_unobserved": _per_sample(v)}
    return {"per_sample": {"rgb_mae": groups(rgb), "height_mae": groups(height),
                           "ssim": {"rgb": [[0.5, 1]] * len(rgb), "height": [[0.6, 1]] * len(rgb)}}}


def _tiny_tables() -> dict[str, dict]:
    """Two worlds, two samples each: the input, two fills (NN best on RGB, pull-push on height),
    UNet/e2 with two seeds and Bayes-UNet/e2 with one."""
    worlds = {}
    for w, shift in (("w1", 0.0), ("w2", 0.02)):
        rows = {ev.INPUT_ROW: _table_row([0.3 + shift] * 2, [0.5 + shift] * 2, observed=[0.1 + shift] * 2),
                "Baseline (NN fill)": _table_row([0.10 + shift] * 2, [0.30 + shift] * 2, observed=[0.1 + shift] * 2),
                "Baseline (pull-push fill)": _table_row([0.12 + shift] * 2, [0.20 + shift] * 2, observed=[0.1 + shift] * 2),
                "UNet/e2 #0": _table_row([0.08 + shift] * 2, [0.15 + shift] * 2, observed=[0.09 + shift] * 2),
                "UNet/e2 #1": _table_row([0.06 + shift] * 2, [0.25 + shift] * 2, observed=[0.09 + shift] * 2),
                "Bayes-UNet/e2 #0": _table_row([0.07 + shift] * 2, [0.18 + shift] * 2, observed=[0.12 + shift] * 2)}
        worlds[w] = {"tables": {t: {"samples": 2, "rows": rows} for t in ("label", "truth")}}
    return worlds


def test_verdicts_compare_each_model_with_the_best_fill_of_each_column(quality):
    scale = dataclasses.replace(quality.SCALES["smoke"], variants=quality.VARIANTS[1:3])
    checks = {c["bar"]: c for c in quality.verdicts(_tiny_tables(), {}, scale, {"commit": "c", "dirty": False})}
    # RGB: the NN fill is the best fill (0.11 pooled against pull-push's 0.13); UNet/e2's pooled
    # RGB MAE is the mean of its seeds' (0.08 + 0.06) / 2 + 0.01 = 0.08: -0.03.
    c = checks["UNet/e2 - best classical fill (NN fill), RGB MAE, overall, label"]
    assert c["value"] == pytest.approx(-0.03) and c["holds"] is (c["ci"][1] < 0) and c["reference"] == "Baseline (NN fill)"
    # Height: pull-push is best (0.21): UNet/e2 (0.15 + 0.25) / 2 + 0.01 = 0.21: a tie, which cannot hold.
    c = checks["UNet/e2 - best classical fill (pull-push fill), height MAE, overall, label"]
    assert c["value"] == pytest.approx(0.0, abs=1e-9) and not c["holds"]
    # Worlds shift every method alike and seeds 0 / 1 differ by -0.02 / +0.1: the interval is the seeds' draws.
    assert c["ci"] == pytest.approx([-0.05, 0.05], abs=1e-9)
    assert c["unit"] == "world x seed" and c["n_independent"] == 2 and c["n_seeds"] == [2, 1] and c["n_samples"] == 4
    assert c["fills"] == {"NN fill": pytest.approx(0.31), "pull-push fill": pytest.approx(0.21)}
    # Against the truth, also the cells the input did not observe; denoising: model / input < 1.
    assert "Bayes-UNet/e2 - best classical fill (pull-push fill), height MAE, cells the input did not observe, truth" in checks
    d = checks["Bayes-UNet/e2 / input, RGB MAE on cells the input observed, truth"]
    assert d["value"] == pytest.approx((0.12 + 0.14) / (0.1 + 0.12)) and d["want"] == "< 1" and not d["holds"]
    d = checks["UNet/e2 / input, RGB MAE on cells the input observed, truth"]
    assert d["value"] == pytest.approx((0.09 + 0.11) / (0.1 + 0.12)) and d["holds"] is (d["ci"][1] < 1)
    b = checks["Bayes-UNet/e2 - UNet/e2, RGB MAE 20-30m, label"]
    assert b["value"] == pytest.approx(0.08 - 0.08) and b["n_seeds"] == [1, 2]
    assert all(c["commit"] == "c" and c["dirty"] is False for c in checks.values())


def test_psi_verdicts_pool_seeds_paired_and_resample_worlds(quality):
    # Two seeds, two worlds (one sample each): psi=0 raises the far error by 10 % everywhere.
    def ablation(intact):
        rows = {"intact": {"rgb_mae": {"20-30m": _per_sample(intact)}, "height_mae": {"20-30m": _per_sample(intact)}},
                "psi=0": {"rgb_mae": {"20-30m": _per_sample([1.1 * v for v in intact])},
                          "height_mae": {"20-30m": _per_sample([1.1 * v for v in intact])}}}
        return {"per_sample": {"label": rows}, "samples": {"/d/sim1.zarr": 1, "/d/sim2.zarr": 1}}

    out = quality.psi_verdicts("Bayes-UNet/e2", {0: ablation([0.1, 0.2]), 1: ablation([0.3, 0.1])}, "20-30m", "label", {})
    assert [c["bar"] for c in out] == ["Bayes-UNet/e2 with psi=0 / intact, RGB MAE 20-30m, label",
                                       "Bayes-UNet/e2 with psi=0 / intact, height MAE 20-30m, label"]
    for c in out:
        assert c["value"] == pytest.approx(1.1) and c["ci"] == pytest.approx([1.1, 1.1])
        assert c["holds"] and c["unit"] == "world x seed" and c["n_independent"] == 2 and c["worlds"] == ["sim1", "sim2"]


def test_a_second_scoring_of_sealed_worlds_at_another_commit_is_refused(quality, tmp_path):
    from dbff.errors import InputError

    ledger = tmp_path / "sealed.json"
    entry = quality.check_sealed("science", (5, 6), "aaa", ledger)
    quality.record_sealed("science", entry, ledger)
    assert quality.check_sealed("science", (5, 6), "aaa", ledger)["commit"] == "aaa"  # a resumed run of the same code
    with pytest.raises(InputError, match="were scored at commit aaa"):
        quality.check_sealed("science", (5, 6), "bbb", ledger)
    assert quality.check_sealed("science", (7, 8), "bbb", ledger)["worlds"] == [7, 8]  # newly drawn worlds


def test_every_scale_keeps_its_test_worlds_apart():
    spec = importlib.util.spec_from_file_location("quality_scales", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules[spec.name]
    for name, scale in mod.SCALES.items():
        used = set(scale.train_worlds) | set(scale.val_worlds)
        assert not used & set(scale.test_worlds) and not used & set(scale.dev_worlds), name
        assert not set(scale.dev_worlds) & set(scale.test_worlds), name
    sets = list(mod.SEALED.values())
    for k, a in enumerate(sets):  # every sealed set is drawn apart from every world used anywhere else
        assert not set(a) & {w for s in mod.SCALES.values() for w in (*s.train_worlds, *s.val_worlds, *s.dev_worlds)}
        assert all(not set(a) & set(b) for b in sets[k + 1:])
    assert len(mod.SEALED["science near-far"]) >= 8 and len(mod.SEALED["paper near-far"]) >= 3
    assert len(mod.SCALES["science"].test_worlds) >= 8 and len(mod.SCALES["paper"].test_worlds) >= 3
    assert len(mod.SCALES["science"].seeds) >= 3 and len(mod.SCALES["paper"].seeds) >= 2


def test_uncertainty_mae_bar_compares_with_seeds_the_head_does_not_share(quality):
    spec = importlib.util.spec_from_file_location("uncertainty_bench_under_test", BENCH.parent / "uncertainty.py")
    unc = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = unc
    try:
        spec.loader.exec_module(unc)
    finally:
        del sys.modules[spec.name]
    head, plain = unc.WITH_HEAD[0], unc.PLAIN[0]
    rows = {f"{plain.label} #0": _table_row([0.10], [0.2]), f"{plain.label} #1": _table_row([0.12], [0.2]),
            f"{plain.label} #2": _table_row([0.16], [0.3]), f"{head.label} #0": _table_row([0.10], [0.1])}
    per_world = {"w": {"tables": {"label": {"samples": 1, "rows": rows}}}}

    def bar(name, holds, value, ci, n, want, **extra):
        return {"bar": name, "holds": holds, "value": value, **extra}

    scale = dataclasses.replace(unc.q.SCALES["science"], seeds=(0, 1, 2))
    rgb, height = unc.mae_bars(head, plain, per_world, scale, bar)
    # The head shares seed 0 (identical by construction): it is compared with seeds 1 and 2 only.
    assert rgb["compared_seeds"] == [1, 2] and rgb["value"] == pytest.approx(0.10 - 0.14)
    assert rgb["spread"] == pytest.approx(0.04) and rgb["holds"]  # |-0.04| <= 0.04
    assert height["value"] == pytest.approx(0.1 - 0.25) and height["spread"] == pytest.approx(0.1)
    assert not height["holds"]  # |-0.15| > 0.1
    two = unc.mae_bars(head, plain, per_world, dataclasses.replace(scale, seeds=(0, 1)), bar)
    assert all(b["value"] is None and not b["holds"] and "not measured" in b["note"] for b in two)


def test_evaluation_with_other_settings_is_scored_again(quality, recorder, tmp_path):
    """A cached Table I is reused only under the settings it was made with (another fill list, or
    the measurement withheld, is scored again)."""
    a = quality.Variant("A", "unet")
    store = tmp_path / "data" / "w1.zarr"
    ck = {("A", 0): _ckpt(tmp_path / "a0.ckpt", "a0")}
    scale = dataclasses.replace(quality.SCALES["smoke"], variants=(a,))
    quality.stage_evaluate(scale, tmp_path, ck, [store])
    quality.stage_evaluate(scale, tmp_path, ck, [store])
    assert len(recorder) == 1
    quality.stage_evaluate(scale, tmp_path, ck, [store], changes={"fills": ["nn"]})
    assert len(recorder) == 2
    quality.stage_evaluate(scale, tmp_path, ck, [store], sub="dose/dev/keep-0.5", changes={"distal_keep": 0.5})
    assert recorder[2:] == [("w1", ["A #0"])] and (tmp_path / "dose" / "dev" / "keep-0.5" / "w1" / "table1.json").is_file()


@pytest.fixture()
def near_far(quality):
    import near_far  # benchmarks/ is on the path the quality fixture set

    return near_far


def test_doses_thin_then_cut_and_end_with_the_near_field_only(near_far):
    names = [n for n, _ in near_far.doses(30.0, 6.0)]
    assert names == ["keep 0.5", "keep 0.25", "keep 0.1", "keep 0.03", "keep 0", "cut 20 m", "cut 12 m", "cut 6 m"]
    assert dict(near_far.doses(30.0, 6.0))["cut 6 m"] == {"cut_m": 6.0}
    assert [n for n, _ in near_far.doses(12.0, 2.4)][-2:] == ["keep 0", "cut 2.4 m"]  # 20 m and 12 m: not inside


def test_keeping_no_distal_cell_is_scored_once_as_the_cut_at_the_proximal_split(near_far):
    """The two doses give the very same input (checked here with the withholding itself, on every
    column of the grid), unless a column lies exactly at the split."""
    import torch

    from dbff.dataset.withhold import withhold
    from dbff.grid import BevGrid

    for grid in (BevGrid(), BevGrid(res_m=0.08), BevGrid(length_m=12.0, width_m=4.0, res_m=0.04, proximal_m=2.4)):
        assert near_far.same_input_doses(grid) == {"keep 0": f"cut {grid.proximal_m:g} m"}
        x = torch.rand(1, 6, 3, grid.n_cols)
        dist = torch.from_numpy(grid.col_distance_m())
        assert torch.equal(withhold(x, dist, grid.proximal_m, keep=0.0), withhold(x, dist, grid.proximal_m, cut_m=grid.proximal_m))
    odd = BevGrid(length_m=30.0, width_m=30.0, res_m=0.08, proximal_m=6.04)  # a column centre at 6.04 m
    assert near_far.same_input_doses(odd) == {}
    x, dist = torch.rand(1, 6, 3, odd.n_cols), torch.from_numpy(odd.col_distance_m())
    assert not torch.equal(withhold(x, dist, 6.04, keep=0.0), withhold(x, dist, 6.04, cut_m=6.04))


def test_stage_dose_scores_each_distinct_input_once_and_keeps_the_order(quality, near_far, tmp_path):
    from dbff.grid import BevGrid

    scale = dataclasses.replace(quality.SCALES["smoke"], variants=(quality.Variant("Bayes-UNet/e2", "bayes-unet-e2"),))
    calls = []

    def evaluate(scale, work, ckpts, stores, sub, changes):
        calls.append(("evaluate", sub, changes))
        return {"sub": sub}

    def ablate(scale, work, ckpts, stores, split, sub, changes, only):
        calls.append(("ablate", sub, changes))
        return {"sub": sub}

    out = near_far.stage_dose(scale, tmp_path, {("Bayes-UNet/e2", 0): tmp_path / "a.ckpt"}, [], "test", evaluate, ablate,
                              BevGrid(res_m=0.08))
    assert list(out) == ["keep 0.5", "keep 0.25", "keep 0.1", "keep 0.03", "keep 0", "cut 20 m", "cut 12 m", "cut 6 m"]
    assert out["keep 0"] is out["cut 6 m"] and out["cut 6 m"][0] == {"sub": "dose/test/cut-6-m"}
    assert [c[1] for c in calls if c[0] == "evaluate"] == [f"dose/test/{near_far.folder_name(n)}" for n in out if n != "keep 0"]
    assert not any("keep-0/" in c[1] or c[1].endswith("keep-0") for c in calls)


def test_every_bayes_variant_gets_its_psi_bars_paired_or_not(quality, near_far):
    """The 2 cm run trains the dropout filter without the dropout UNet/e2: it has no Bayes - UNet/e2
    bar, but its psi=0 / intact bars are still there, under every dose."""
    bayes_dropout = next(v for v in quality.NEAR_FAR_VARIANTS if v.label == "Bayes-UNet/e2 dropout")
    scale = dataclasses.replace(quality.SCALES["smoke"], variants=(quality.Variant("UNet/e2", "unet-e2"),
                                                                    quality.Variant("Bayes-UNet/e2", "bayes-unet-e2"),
                                                                    bayes_dropout))
    tables = _tiny_tables()
    for w in tables.values():
        rows = w["tables"]["label"]["rows"]
        rows["Bayes-UNet/e2 dropout #0"] = rows["Bayes-UNet/e2 #0"]
    psi = {("Bayes-UNet/e2", 0): {}, ("Bayes-UNet/e2 dropout", 0): {}}

    def psi_verdicts(bayes, per_seed, far, target, common):
        return [{"bar": f"{bayes} with psi=0 / intact, RGB MAE {far}, {target}", "value": 1.0}]

    bars = [b["bar"] for b in near_far.verdicts(scale, {"keep 0.1": (tables, psi), "cut 6 m": (tables, psi)}, (tables, psi),
                                                {}, {"rgb": 0.5}, psi_verdicts)]
    for dose in ("full input", "keep 0.1", "cut 6 m"):
        for bayes in ("Bayes-UNet/e2", "Bayes-UNet/e2 dropout"):
            assert f"{bayes} with psi=0 / intact, RGB MAE 20-30m, {dose}, truth" in bars
    assert not any(b.startswith("Bayes-UNet/e2 dropout - ") for b in bars)
    assert "Bayes-UNet/e2 - UNet/e2, RGB MAE 20-30m, keep 0.1, truth" in bars


def test_near_far_bars_by_hand(quality, near_far):
    """Bayes-UNet/e2 - UNet/e2 at 20-30 m under each dose, and the proximal-only bars against the
    best fill, on the tiny tables: height 20-30 m, Bayes (0.18, 0.20) -> 0.19; UNet/e2 seeds
    (0.15, 0.25) and (0.17, 0.27) -> 0.21; pull-push, the best fill there, (0.20, 0.22) -> 0.21."""
    scale = dataclasses.replace(quality.SCALES["smoke"], variants=(quality.Variant("UNet/e2", "unet-e2"),
                                                                    quality.Variant("Bayes-UNet/e2", "bayes-unet-e2")))
    tables = _tiny_tables()
    bars = near_far.verdicts(scale, {"keep 0.1": (tables, {}), "cut 6 m": (tables, {})}, (tables, {}), {},
                             {"rgb": 0.5, "height": 0.4}, quality.psi_verdicts)
    by = {b["bar"]: b for b in bars}
    for dose in ("full input", "keep 0.1", "cut 6 m"):
        b = by[f"Bayes-UNet/e2 - UNet/e2, height MAE 20-30m, {dose}, truth"]
        assert b["value"] == pytest.approx(-0.02) and b["dose"] == dose and b["distal_observed"]["height"] == 0.4
        assert b["unit"] == "world x seed" and b["n_worlds"] == 2
    e2 = by["proximal only: UNet/e2 - best classical extrapolation (pull-push fill), height MAE 20-30m, label"]
    assert e2["value"] == pytest.approx(0.0) and not e2["holds"] and e2["reference"] == "Baseline (pull-push fill)"
    bayes = by["proximal only: Bayes-UNet/e2 - best classical extrapolation (pull-push fill), height MAE 20-30m, label"]
    assert bayes["value"] == pytest.approx(-0.02)
    assert not any(b["bar"].startswith("proximal only") and "keep" in b["bar"] for b in bars)


def test_the_recorded_command_names_no_machine_folder(quality):
    """A results line's command holds ``WORK`` where this machine's work folder was (either spelling)."""
    argv = ["--scale", "paper", "--split", "test", "--work", "/work/x/paper", "--results", "r.jsonl"]
    assert quality.portable_command(argv) == \
        "python benchmarks/quality.py --scale paper --split test --work WORK --results r.jsonl"
    assert quality.portable_command(["--work=/tmp/a", "--smoke"]) == "python benchmarks/quality.py --work=WORK --smoke"


def test_results_name_the_commit_of_the_latest_evaluation_doses_included(quality, tmp_path):
    """A near/far line reads the doses' tables too: their commits are recorded, the latest
    evaluation (a dose scored after the full input) names the line, and a dose scored once under
    two names counts its compute time once."""
    def prov(commit, at, wall):
        return {"commit": commit, "dirty": False, "at": at, "wall_s": wall}

    ck = tmp_path / "train" / "a-s0" / "last.ckpt"
    ck.parent.mkdir(parents=True)
    (ck.parent / quality.PROVENANCE).write_text(json.dumps(prov("t" * 40, "2026-01-01T00:00:00Z", 100.0)))
    per_world = {"w1": {"provenance": {"eval/w1": prov("e" * 40, "2026-01-02T00:00:00Z", 10.0)}}}
    ablations = {("A", 0): {"provenance": prov("e" * 40, "2026-01-02T01:00:00Z", 5.0)}}
    cut = ({"w1": {"provenance": {"dose/cut/w1": prov("d" * 40, "2026-01-03T00:00:00Z", 7.0)}}},
           {("A", 0): {"provenance": prov("d" * 40, "2026-01-03T01:00:00Z", 3.0)}})
    by_dose = {"keep 0": cut, "cut 6 m": cut}
    plain = quality.results_provenance(per_world, ablations, tmp_path, {("A", 0): ck})
    assert plain["commit"] == "e" * 40 and plain["wall_s"] == 115.0 and "dose" not in plain["stage_commits"]
    near_far = quality.results_provenance(per_world, ablations, tmp_path, {("A", 0): ck}, by_dose)
    assert near_far["commit"] == "d" * 40 and near_far["wall_s"] == 125.0 and near_far["dirty"] == plain["dirty"]
    assert near_far["stage_commits"]["dose"] == ["d" * 40] and near_far["stage_commits"]["dose-ablate"] == ["d" * 40]
    assert near_far["stage_commits"]["evaluate"] == ["e" * 40] and near_far["stage_commits"]["train"] == ["t" * 40]


def test_near_far_results_replace_only_the_near_far_lines(quality, tmp_path):
    path = tmp_path / "quality.jsonl"
    plain = [{"bar": "a", "commit": "c1"}, {"bar": "b", "commit": "c1"}]
    path.write_text(quality.results_text(path, plain, near_far=False))
    first = [{"bar": "a", "commit": "c2"}, {"bar": "x", "dose": "keep 0.1", "commit": "c2"}]
    path.write_text(quality.results_text(path, first, near_far=True))  # its plain bar "a" is not written
    assert [(r["bar"], r["commit"]) for r in map(json.loads, path.read_text().splitlines())] == \
        [("a", "c1"), ("b", "c1"), ("x", "c2")]
    again = [{"bar": "y", "dose": "cut 6 m", "commit": "c3"}]
    path.write_text(quality.results_text(path, again, near_far=True))  # a rerun replaces the near/far lines
    assert [(r["bar"], r["commit"]) for r in map(json.loads, path.read_text().splitlines())] == \
        [("a", "c1"), ("b", "c1"), ("y", "c3")]
    path.write_text(quality.results_text(path, plain, near_far=False))  # a plain run replaces the file
    assert [r["bar"] for r in map(json.loads, path.read_text().splitlines())] == ["a", "b"]


def test_near_far_means_by_hand(near_far, monkeypatch):
    """Maps whose far green is twice their near green minus a constant (correlation 1) and whose
    far height is unrelated to the near height, in three stores; unobserved cells are ignored."""
    import types

    import numpy as np

    import dbff.dataset.store as store_mod

    grid = types.SimpleNamespace(col_distance_m=lambda: np.array([1.0, 3.0, 22.0, 25.0]), proximal_m=6.0)
    rng = np.random.default_rng(0)

    class Fake:
        n = 4

        def __init__(self):
            self.grid = grid
            self.maps = []
            for _ in range(self.n):
                g, h_near, h_far = rng.uniform(0.2, 0.4), rng.normal(), rng.normal()
                rgb = np.zeros((3, 1, 4), np.uint8)
                rgb[1, 0, :2], rgb[1, 0, 2:] = round(g * 255), round((2 * g - 0.1) * 255)
                height = np.array([[h_near, h_near, h_far, 99.0]], np.float32)
                self.maps.append({"rgb_u8": rgb, "mask_stereo": np.ones((1, 4), bool), "height_m": height,
                                  "mask_lidar": np.array([[True, True, True, False]])})

        def read_layers(self, section, i):
            return self.maps[i]

    fakes = {f"w{k}": Fake() for k in range(3)}
    monkeypatch.setattr(store_mod.DatasetStore, "open", classmethod(lambda cls, p: fakes[str(p)]))
    out = near_far.near_far_means([Path(w) for w in fakes], every=1, n_boot=200)
    assert out["maps"] == 12 and out["worlds"] == 3 and out["far_bin"] == "20-30m"
    assert out["green"]["corr"] == pytest.approx(1.0, abs=0.01) and out["green"]["ci"][0] > 0.98
    a = np.array([[m["height_m"][0, 0], m["height_m"][0, 2]] for f in fakes.values() for m in f.maps])
    assert out["height_m"]["corr"] == pytest.approx(np.corrcoef(a[:, 0], a[:, 1])[0, 1], abs=1e-3)
    assert out["height_m"]["far_std"] == pytest.approx(a[:, 1].std(), abs=1e-4)


def test_the_near_far_report_answers_from_the_bars(near_far):
    common = {"ci": [-0.2, -0.1], "holds": True, "value": -0.15}
    checks = [{"bar": "UNet - best classical fill (mean fill), RGB MAE, overall, truth", **common},
              {"bar": "proximal only: UNet/e2 - best classical extrapolation (mean fill), RGB MAE 20-30m, truth", **common},
              {"bar": "proximal only: UNet/e2 - best classical extrapolation (mean fill), RGB MAE 20-30m, label", **common},
              {"bar": "Bayes-UNet/e2 with psi=0 / intact, RGB MAE 20-30m, keep 0.1, truth", "dose": "keep 0.1",
               "distal_observed": {"rgb": 0.5}, "value": 1.2, "ci": [1.1, 1.3], "holds": True},
              {"bar": "Bayes-UNet/e2 - UNet/e2, RGB MAE 20-30m, keep 0.1, truth", "dose": "keep 0.1", "value": 0.01,
               "ci": [-0.01, 0.03], "holds": False}]
    text = "\n".join(near_far.summary(checks, "curve.png"))
    assert "against the truth" in text and "label" not in text and "overall" not in text
    assert "UNet/e2 - best classical extrapolation (mean fill), RGB MAE 20-30m, truth: -0.1500 [-0.2000, -0.1000] (holds)" in text
    assert "keep 0.1, truth: +1.2000 [+1.1000, +1.3000] (holds)" in text
    assert "Bayes-UNet/e2 - UNet/e2, RGB MAE 20-30m, keep 0.1, truth: +0.0100 [-0.0100, +0.0300]\n" in text + "\n"
    assert "{'rgb': 0.5}" in text and "![MAE at the far bin under each dose](curve.png)" in text
    assert near_far.summary(checks[:1]) == []


POOL_SCRIPT = """
import dataclasses, json, shutil, sys
from pathlib import Path
import torch
import quality


def main():  # the workers import this file again: nothing may run then
    store, ckpt, work = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    stores = [store, work / "w2.zarr"]
    shutil.copytree(store, stores[1])
    ckpts = {}
    for seed in (0, 1):  # seed 1: the same model with its weights scaled, so every row differs
        (work / f"a-s{seed}").mkdir()
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        state["state_dict"] = {k: v * (1 + 0.05 * seed) if v.is_floating_point() else v for k, v in state["state_dict"].items()}
        torch.save(state, work / f"a-s{seed}" / "last.ckpt")
        ckpts[("A", seed)] = work / f"a-s{seed}" / "last.ckpt"
    smoke = quality.SCALES["smoke"]
    scale = dataclasses.replace(smoke, variants=(quality.Variant("A", "unet"),), max_eval_samples=2,
                                overrides=(*smoke.overrides, "evaluate.fills=[nn, pull-push]"))
    out = {}
    for name in ("serial", "pool"):
        with quality.evaluation_pool(2 if name == "pool" else 1) as pool:
            assert (pool is None) == (name == "serial")
            per_world = quality.stage_evaluate(scale, work / name, ckpts, stores, pool=pool)
            ablations = quality.stage_ablate(scale, work / name, ckpts, stores, pool=pool)
            assert pool is None or len(pool.pids()) == 2  # the pool's processes did the scoring
        out[name] = {"eval": {w: {t: {r: [v["rgb_mae"], v["height_mae_m"]] for r, v in table["rows"].items()}
                                  for t, table in d["tables"].items()} for w, d in per_world.items()},
                     "ablate": {f"{k[0]} #{k[1]}": v["tables"]["label"]["mae"] for k, v in ablations.items()},
                     "provenance": sorted({p["commit"] for d in per_world.values() for p in d["provenance"].values()})}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
"""


def _close(a, b) -> bool:
    """``a`` and ``b`` (numbers, None for NaN, or nested lists of them) equal to float rounding."""
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    return a is b is None or (a is not None and b is not None and b == pytest.approx(a, rel=1e-5, abs=1e-7))


def test_scoring_on_a_process_pool_gives_the_numbers_of_scoring_here(tiny_store, tiny_ckpt, tmp_path):
    """The evaluate and ablate stages on two worker processes (one torch thread each) score every
    world and checkpoint as one process does: the fills exactly, the model rows to float rounding."""
    import subprocess

    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(BENCH.parent), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, str(script), str(tiny_store), str(tiny_ckpt), str(tmp_path)],
                         capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    serial, pool = got["serial"], got["pool"]
    assert set(serial["eval"]) == set(pool["eval"]) == {"tiny", "w2"}
    for world, tables in serial["eval"].items():
        for target, rows in tables.items():
            assert set(rows) == set(pool["eval"][world][target]) and {"A #0", "A #1"} <= set(rows)
            for row, values in rows.items():  # (one torch thread or two: reductions round differently)
                assert _close(values, pool["eval"][world][target][row]), (world, target, row)
            assert rows["A #0"][0] != pytest.approx(rows["A #1"][0], rel=1e-3)  # two models, told apart
    assert set(serial["ablate"]) == set(pool["ablate"]) == {"A #0", "A #1"}
    for k, rows in serial["ablate"].items():
        for row, mods in rows.items():
            for mod, bins in mods.items():
                assert set(bins) == set(pool["ablate"][k][row][mod])
                assert all(_close(v, pool["ablate"][k][row][mod][b]) for b, v in bins.items()), (k, row, mod)
    assert serial["provenance"] == pool["provenance"] and len(pool["provenance"]) == 1
