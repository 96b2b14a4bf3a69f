"""`dbff demo` end to end on a tiny world: every stage's output, the timings, a resume that redoes
nothing, and the report rendered in headless Chromium with every picture loaded."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import yaml

from conftest import TINY_PRESET
from test_report import render_in_chromium

# The demo (`demo_run`, over a minute) is shared by every test here: one test worker runs them all.
pytestmark = pytest.mark.xdist_group("demo")

TINY_DEMO = TINY_PRESET + """\
demo: {train_seed: 3, test_seed: 4, train_length_m: 24.0, test_length_m: 20.0, show_samples: 2, costmap_eval_samples: 2}
model: {base_channels: 4}
loss: {warmup_steps: 1, perceptual: feature-matching}
train: {max_steps: 2, batch_size: 1, crop: [strip, 32], num_workers: 0, val_every_steps: 0, val_max_batches: 1,
        ckpt_every_steps: 100, log_every_steps: 1, val_fraction: 0}
evaluate: {fid: false, max_samples: 2}
costmap: {steps: 20, batch_cells: 256, cells_per_sample: 512}
cluster: {k: 4, max_samples: 1, fit_cells: 2000, n_init: 1}
"""

STAGES = ["simulate", "generate", "train unet", "train unet-e2", "train bayes-unet-e2", "evaluate", "predict", "show",
          "cost labels", "costmap", "costmap, own encoders", "cluster", "report"]


def dbff_in(cwd, *args, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dbff", *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The README's main command on the tiny world, from a working directory where the output
    folder is named like a preset (``demo``), as a user running it twice would have it."""
    root = tmp_path_factory.mktemp("demo")
    preset = root / "tiny_demo.yaml"
    preset.write_text(TINY_DEMO)
    res = dbff_in(root, "demo", "--preset", preset.name, "--out", "demo")
    assert res.returncode == 0, res.stderr[-3000:]
    return root / "demo", preset, res


@pytest.mark.slow
def test_demo_writes_every_stage_and_the_report(demo_run):
    out, _, res = demo_run
    timings = json.loads((out / "timings.json").read_text())
    assert list(timings["stages_s"]) == STAGES
    # Each stage and the total are rounded to 0.1 s on their own.
    assert timings["total_s"] == pytest.approx(sum(timings["stages_s"].values()), abs=0.05 * (len(STAGES) + 1))
    assert "time per stage" in res.stderr and "report" in res.stderr
    for path in ["eval/table1.md", "eval/table1.json", "costmap/mlp/costmap.pt", "costmap/table2.md",
                 "cluster/clusters.png", "cluster/clusters.json", "show/range_profile.png", "report/index.html",
                 "report/report.md", "config.yaml"]:
        assert (out / path).is_file(), path
    for model in ("unet", "unet-e2", "bayes-unet-e2"):
        assert (out / "train" / model / "last.ckpt").is_file()
        assert list((out / "pred" / model).glob("panels_*.png")), model
    # The costmap and the clustering use the Bayes-UNet/e2 encoder, as the paper does.
    assert json.loads((out / "cluster" / "clusters.json").read_text())["model"] == "bayes-unet-e2"
    table2 = (out / "costmap" / "table2.md").read_text()
    for row in ("Raw (input)", "UNet", "UNet/e2", "Bayes-UNet/e2"):
        assert f"| {row} |" in table2, row
    # Each model through its own encoder too: one cost MLP per model, gathered in one table.
    own = json.loads((out / "costmap" / "own" / "table2_own.json").read_text())
    assert list(own) == ["UNet", "UNet/e2", "Bayes-UNet/e2"]
    for shown, model in zip(own, ("unet", "unet-e2", "bayes-unet-e2")):
        assert own[shown]["encoder"].endswith(f"train/{model}/last.ckpt") and own[shown]["model_row"], shown
    page = (out / "report" / "index.html").read_text()
    assert "was not run" not in page  # every part of the pipeline is in the report
    assert "each model through its own encoder" in page
    # The precision the hardware chose, named in the log, the run's config and the report.
    from dbff.hardware import resolve_precision

    chosen = resolve_precision("auto", "cpu").describe()
    assert f"precision: {chosen}" in " ".join(res.stderr.split())
    assert yaml.safe_load((out / "config.yaml").read_text())["precision"] == chosen
    assert yaml.safe_load((out / "train" / "unet" / "config.yaml").read_text())["train"]["precision"] == chosen.split()[0]
    assert f"| precision | {chosen} |" in (out / "report" / "report.md").read_text()
    for section in ("Table I", "Table II", "Stage-wise feature clustering", "density versus range", "Time per stage"):
        assert section in page, section


def _files(root) -> dict:
    return {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_demo_run_twice_resumes_in_seconds_and_rewrites_nothing(demo_run):
    out, preset, _ = demo_run
    before = _files(out)
    timings = (out / "timings.json").read_text()
    t0 = time.perf_counter()
    res = dbff_in(out.parent, "demo", "--preset", preset.name, "--out", "demo")
    elapsed = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr[-3000:]
    assert _files(out) == before  # not one file written again, the timings of the real run kept
    assert (out / "timings.json").read_text() == timings
    assert "done before" in res.stderr
    assert elapsed < 30, elapsed


@pytest.mark.slow
def test_demo_with_other_settings_is_refused_naming_what_changed(demo_run):
    """A rerun with another config would report every stage "done before" and keep the old
    results: it is one line naming the changed keys, and nothing is written."""
    out, preset, _ = demo_run
    before = _files(out)
    res = dbff_in(out.parent, "demo", "--preset", preset.name, "--out", "demo", "--set", "evaluate.fid=true",
                  "--set", "sim.world.roughness=2.0")
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("dbff: error:")][0]
    assert "made with other settings" in line and "evaluate.fid (False -> True)" in line
    assert "sim.world.roughness (1.0 -> 2.0)" in line and "--overwrite" in line
    assert _files(out) == before


def test_demo_overwrite_empties_only_a_demo_folder(tmp_path):
    from dbff.demo import _DemoRun
    from dbff.errors import InputError
    from dbff.settings import load_settings

    cfg = load_settings("demo", [])
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(InputError, match="is not a `dbff demo` folder"):
        _DemoRun(cfg, mine, False).check_settings(overwrite=True)
    assert (mine / "notes.txt").read_text() == "keep"
    old = tmp_path / "old"
    (old / "train").mkdir(parents=True)
    (old / "config.yaml").write_text(yaml.safe_dump({"command": "dbff demo", **load_settings("demo", ["sim.seed=7"]).sections()}))
    with pytest.raises(InputError, match=r"sim.seed \(7 -> 0\)"):
        _DemoRun(cfg, old, False).check_settings(overwrite=False)
    _DemoRun(cfg, old, False).check_settings(overwrite=True)
    assert old.is_dir() and not any(old.iterdir())
    _DemoRun(cfg, old, False).check_settings(overwrite=False)  # an empty folder is a fresh start


@pytest.mark.slow
def test_demo_report_renders_offline_with_every_image(demo_run, tmp_path):
    out, _, _ = demo_run
    page = out / "report" / "index.html"
    n_img, n_tables = page.read_text().count("<img "), page.read_text().count("<table>")
    dom, lines = render_in_chromium(page, tmp_path / "profile")
    # Panels for 3 models, the cluster figure and the 4 `dbff show` pictures.
    assert len(lines) == n_img >= 3 + 1 + 4
    sizes = [line.rsplit(" ", 1)[1] for line in lines]
    assert all(s != "pending" and not s.startswith("0x") for s in sizes), lines
    assert dom.count("<table>") == n_tables >= 6
