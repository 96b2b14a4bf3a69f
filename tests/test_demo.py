"""`dbff demo` end to end on a tiny world: every stage's output, the timings, a resume that redoes
nothing, and the report rendered in headless Chromium with every picture loaded."""

from __future__ import annotations

import json
import time

import pytest

from conftest import TINY_PRESET, run_dbff
from test_report import render_in_chromium

TINY_DEMO = TINY_PRESET + """\
demo: {train_seed: 3, test_seed: 4, train_length_m: 24.0, test_length_m: 20.0, show_samples: 2, costmap_eval_samples: 2}
model: {base_channels: 4}
loss: {warmup_steps: 1, perceptual: feature-matching}
train: {max_steps: 2, batch_size: 1, crop: [strip, 32], num_workers: 0, val_every_steps: 0, val_max_batches: 1,
        ckpt_every_steps: 100, log_every_steps: 1}
evaluate: {fid: false, max_samples: 2}
costmap: {steps: 20, batch_cells: 256, cells_per_sample: 512}
cluster: {k: 4, max_samples: 1, fit_cells: 2000, n_init: 1}
"""

STAGES = ["simulate", "generate", "train unet", "train unet-e2", "train bayes-unet-e2", "evaluate", "predict", "show",
          "cost labels", "costmap", "cluster", "report"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    preset = root / "tiny_demo.yaml"
    preset.write_text(TINY_DEMO)
    res = run_dbff("demo", "--preset", preset, "--out", root / "out")
    assert res.returncode == 0, res.stderr[-3000:]
    return root / "out", preset, res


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
    page = (out / "report" / "index.html").read_text()
    assert "was not run" not in page  # every part of the pipeline is in the report
    for section in ("Table I", "Table II", "Stage-wise feature clustering", "density versus range", "Time per stage"):
        assert section in page, section


@pytest.mark.slow
def test_demo_resumes_without_redoing_work(demo_run):
    out, preset, _ = demo_run
    before = {p: p.stat().st_mtime for p in [out / "eval" / "table1.json", out / "costmap" / "mlp" / "costmap.pt",
                                              out / "costmap" / "table2.json", out / "cluster" / "clusters.json",
                                              out / "train" / "bayes-unet-e2" / "last.ckpt"]}
    t0 = time.perf_counter()
    res = run_dbff("demo", "--preset", preset, "--out", out)
    assert res.returncode == 0, res.stderr[-3000:]
    assert {p: p.stat().st_mtime for p in before} == before
    stages = json.loads((out / "timings.json").read_text())["stages_s"]
    assert stages["simulate"] < 1.0 and stages["costmap"] < 1.0 and stages["cluster"] < 1.0
    assert time.perf_counter() - t0 < 120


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
