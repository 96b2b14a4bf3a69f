"""`dbff report`: a fake run folder (one part missing) becomes a page with every table and picture,
and headless Chromium renders it with every image loaded."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from PIL import Image

from conftest import run_dbff
from dbff.viz.report import markdown_to_html, write_report

TABLE1 = """# Table I: map completion

Stores: `test.zarr` (3 samples); 3 samples, full maps. Lower MAE / FID and higher SSIM are better.

- FID feature extractor: ours.
- Scored cells: label-observed.

## Scored against the future-fusion label (3 samples; FID tiles: 12 rgb)

| method | params | RGB MAE | RGB FID | RGB SSIM | height MAE (m) | height FID | height SSIM |
|---|---|---|---|---|---|---|---|
| input | - | 0.1430 | 9.1001 | 0.3551 | 0.8987 | 9.4244 | 0.5540 |
| bayes-unet-e2 | 2.10 M | 0.1082 | 1.4990 | 0.3910 | 0.4039 | 1.2323 | 0.7502 |
"""

CLUSTERS_MD = """# Stage-wise clustering: bayes-unet-e2, k = 10, samples [0]

| stage | channels | noisy clusters |
|---:|---:|---:|
| 1 | 24 | 2 |
"""


def table1_json(shift_height: float = -0.01, pull_push: tuple[float, float] | None = None) -> dict:
    """A ``table1.json`` by hand: 4 samples, the NN fill, and a model whose per-cell error differs
    from the fill's by the same amount on every sample (so its interval has no spread)."""
    cells = [1000, 1200, 900, 1100]

    def row(rgb_err: float, h_err: float, params=None) -> dict:
        per = {"rgb_mae": {g: [[rgb_err * c, c] for c in cells] for g in ("all", "0-6m", "20-30m")},
               "height_mae": {g: [[h_err * c, c] for c in cells] for g in ("all", "0-6m", "20-30m")},
               "ssim": {"rgb": [[0.5, 1]] * 4, "height": [[0.6, 1]] * 4}}
        return {"parameters": params, "rgb_mae": rgb_err, "height_mae_m": h_err, "rgb_fid": 1.0, "height_fid": 1.0,
                "rgb_ssim": 0.5, "height_ssim": 0.6, "per_sample": per,
                "mae_splits": {"rgb": {"0-6m": rgb_err, "6-20m": None, "20-30m": rgb_err},
                               "height": {"0-6m": h_err, "6-20m": None, "20-30m": h_err}}}

    rows = {"Baseline (input)": row(0.2, 0.3), "Baseline (NN fill)": row(0.1, 0.05),
            "Bayes-UNet/e2": row(0.08, 0.05 + shift_height, 2_100_000)}
    if pull_push is not None:
        rows = {**dict(list(rows.items())[:2]), "Baseline (pull-push fill)": row(*pull_push), "Bayes-UNet/e2": rows["Bayes-UNet/e2"]}
    return {"tables": {"label": {"target": "label", "samples": 4, "fid_tiles": {"rgb": 12}, "fid_feature_dim": 2048,
                                 "rows": rows}}}


def _png(path: Path, size: tuple[int, int], colour: tuple[int, int, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, colour).save(path)


def fake_run(root: Path) -> Path:
    """A run folder in the demo's layout, without the costmap stage (Table II)."""
    (root / "eval").mkdir(parents=True)
    (root / "eval" / "table1.md").write_text(TABLE1)
    (root / "eval" / "table1.json").write_text(json.dumps(table1_json()))
    for i, model in enumerate(("unet", "bayes-unet-e2")):
        _png(root / "pred" / model / "panels_3.png", (64 + i, 40), (200, 30 * i, 0))
        (root / "train" / model).mkdir(parents=True)
        (root / "train" / model / "config.yaml").write_text(f"model:\n  name: {model}\n")
    (root / "timings.json").write_text(json.dumps({"stages_s": {"simulate": 10.0, "train unet": 60.5}, "total_s": 70.5}))
    (root / "config.yaml").write_text("command: dbff demo\ngrid: {res_m: 0.02}\n")
    cl = root / "cluster" / "bayes-unet-e2"
    _png(cl / "clusters.png", (90, 30), (0, 90, 200))
    (cl / "clusters.md").write_text(CLUSTERS_MD)
    (cl / "clusters.json").write_text(json.dumps({"model": "bayes-unet-e2", "ari_stage1": {
        "trained": {"input": 0.31, "label": 0.4, "reconstruction": 0.35},
        "raw-channels": {"input": 0.2, "label": 0.3, "reconstruction": 0.25},
        "random-init": {"input": 0.1, "label": 0.2, "reconstruction": 0.15}}}))
    show = root / "show"
    for name in ("range_profile.png", "attribution_0.png", "panels_0.png", "zoom_0.png"):
        _png(show / name, (50, 20), (10, 200, 10))
    (show / "range_profile.json").write_text(json.dumps({"summary": {"input_observed_far": 0.123456}, "per_bin": {}}))
    return root


def test_report_gathers_every_part_and_names_the_missing_one(tmp_path):
    run = fake_run(tmp_path / "demo")
    page = write_report(run)
    assert page == run / "report" / "index.html"
    text = page.read_text()
    # Tables: the verdict, timings, Table I, the cluster table, the range-profile summary, versions.
    assert text.count("<table>") == 6
    assert text.index("Verdict") < text.index("Table I: map completion")
    assert "Lowest height MAE of the models: <strong>Bayes-UNet/e2</strong>" in text and "beats the fill" in text
    assert "bayes-unet-e2</td>" in text and "1.4990" in text
    assert "Table II" in text and "costmap/table2.md" in text and "was not run" in text
    assert "agrees better than both" in text
    assert "0.1235" in text  # range-profile summary, 4 significant digits
    assert "<script" not in text and "http" not in text.replace("http-equiv", "")
    # Every picture is copied under report/img and referenced relative to the page.
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert len(srcs) == 2 + 1 + 4
    for src in srcs:
        assert not src.startswith("/") and (page.parent / src).is_file(), src
    # Range profile first among the data pictures.
    show_srcs = [s for s in srcs if s.startswith("img/show/")]
    assert show_srcs[0].endswith("range_profile.png")
    md = (page.parent / "report.md").read_text()
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (page.parent / link).is_file(), link
    assert "| bayes-unet-e2 | 2.10 M |" in md and "was not run" in md
    # Versions are recorded.
    assert "torch</td>" in text and "python</td>" in text


def test_report_shows_table2_when_the_costmap_stage_ran(tmp_path):
    run = fake_run(tmp_path / "demo")
    (run / "costmap" / "eval").mkdir(parents=True)
    (run / "costmap" / "eval" / "table2.md").write_text(
        "# Table II\n\n| input features | 0-4 m/s |\n|---|---:|\n| Raw | 0.1238 |\n")
    text = write_report(run).read_text()
    assert text.count("<table>") == 7 and "<td>Raw</td>" in text and "costmap/table2.md" not in text


def test_report_shows_the_uncertainty_only_when_there_is_some(tmp_path):
    run = fake_run(tmp_path / "demo")
    assert "Uncertainty" not in write_report(run).read_text()
    png = next((run / "pred").glob("*/panels_*.png"))
    shutil.copy(png, png.with_name("uncertainty_0.png"))
    (run / "calibration" / "unet").mkdir(parents=True)
    (run / "calibration" / "unet" / "calibration.md").write_text(
        "# Uncertainty calibration: unet\n\n| modality | 80 % covered |\n|---|---:|\n| height | 0.7802 |\n")
    shutil.copy(png, run / "calibration" / "unet" / "sparsification.png")
    text = write_report(run).read_text()
    assert "Uncertainty: the per-cell Laplace scale" in text and ">0.7802</td>" in text
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert any(src.endswith("uncertainty_0.png") for src in srcs) and any("sparsification" in src for src in srcs)


def test_report_of_an_empty_folder_says_what_is_missing(tmp_path):
    page = write_report(tmp_path)
    text = page.read_text()
    assert text.count('class="missing"') == 8
    assert "eval/table1.md" in text and "cluster/clusters.json" in text


def test_report_command_errors_on_a_missing_folder(tmp_path):
    res = run_dbff("report", tmp_path / "nope")
    assert res.returncode == 2 and "not a folder" in res.stderr


def test_markdown_to_html_escapes_and_marks_number_cells():
    out = markdown_to_html("# T\n\nsome `a<b` **bold**\ntext <b>raw</b>\n\n- one\n- two\n\n"
                           "| x | y | z |\n|---|---:|---|\n| 7 | 1.5 | 2 s |\n| a | b | c |\n")
    assert "<h1>T</h1>" in out
    assert "<code>a&lt;b</code> <strong>bold</strong>" in out
    assert "&lt;b&gt;raw&lt;/b&gt;" in out and "<b>" not in out  # raw HTML in a .md file is shown, not run
    assert re.search(r"<ul>\s*<li>one</li>\s*<li>two</li>\s*</ul>", out)
    cells = re.findall(r"<td( class=\"num\")?>([^<]*)</td>", out)
    # The first column is text even when it looks like a number; a right-aligned column is num throughout.
    assert cells == [("", "7"), (' class="num"', "1.5"), (' class="num"', "2 s"), ("", "a"), (' class="num"', "b"), ("", "c")]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if shutil.which(name):
            return shutil.which(name)
    return None


# Appended to a copy of the page for the test only (the report itself has no scripts): after the
# load event, one line per <img> with its natural size (0 x 0 when it failed to load).
_CHECK = """<script>
window.addEventListener('load', function () {
  var lines = [];
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    lines.push(im.getAttribute('src') + ' ' + (im.complete ? im.naturalWidth + 'x' + im.naturalHeight : 'pending'));
  }
  var pre = document.createElement('pre');
  pre.id = 'img-check';
  pre.textContent = lines.join('\\n');
  document.body.appendChild(pre);
});
</script>
"""


def render_in_chromium(page: Path, profile: Path) -> tuple[str, list[str]]:
    """Load ``page`` in headless Chromium (offline, file://); returns the rendered DOM and one
    ``"<src> <width>x<height>"`` line per image as loaded. Skips when Chromium is absent, except
    in CI (where it fails)."""
    binary = _chromium()
    if binary is None:
        if os.environ.get("CI"):
            pytest.fail("CI: chromium is not installed (.ci/run installs Debian's chromium package)")
        pytest.skip("chromium not installed (apt-get install chromium)")
    probe = page.with_name("_render_check.html")
    probe.write_text(page.read_text().replace("</body>", _CHECK + "</body>"))
    try:
        res = subprocess.run(
            [binary, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", f"--user-data-dir={profile}",
             "--virtual-time-budget=10000", "--dump-dom", probe.as_uri()],
            capture_output=True, text=True, timeout=120,
        )
    finally:
        probe.unlink()
    dom = res.stdout
    assert res.returncode == 0 and "<h1>" in dom, res.stderr[-2000:]
    check = re.search(r'<pre id="img-check">(.*?)</pre>', dom, flags=re.S)
    assert check, "the load event never fired"
    return dom, check.group(1).strip().splitlines()


def test_report_renders_in_headless_chromium(tmp_path):
    dom, lines = render_in_chromium(write_report(fake_run(tmp_path / "demo")), tmp_path / "profile")
    assert len(lines) == 7
    sizes = dict(line.rsplit(" ", 1) for line in lines)
    # Every image loaded, at the size it was written with.
    assert sizes["img/pred/unet/panels_3.png"] == "64x40"
    assert sizes["img/pred/bayes-unet-e2/panels_3.png"] == "65x40"
    assert sizes["img/cluster/bayes-unet-e2/clusters.png"] == "90x30"
    assert all(v != "pending" and not v.startswith("0x") for v in sizes.values()), sizes
    assert dom.count("<table>") == 6 and "Table I: map completion" in dom


def test_headline_says_who_beats_the_fill_with_intervals():
    from dbff.evaluation.table1 import headline

    better = headline(table1_json(-0.01))
    # A constant per-cell shift: the paired interval is exactly the shift.
    assert "Lowest RGB MAE of the models: **Bayes-UNet/e2** (0.0800; best classical fill NN fill 0.1000)" in better
    assert "-0.0200 [-0.0200, -0.0200] vs NN fill: beats the fill" in better
    assert "-0.0100 [-0.0100, -0.0100] vs NN fill: beats the fill" in better
    assert "4 of 4 model x MAE comparisons are won" in better
    worse = headline(table1_json(+0.02))
    assert "+0.0200 [+0.0200, +0.0200] vs NN fill: worse than the fill" in worse and "2 of 4" in worse
    assert "Lowest height MAE of the models: **Bayes-UNet/e2** (0.0700; best classical fill NN fill 0.0500)" in worse
    # Each column's reference is the best fill of that column: pull-push for RGB, NN for height.
    mixed = headline(table1_json(-0.01, pull_push=(0.09, 0.06)))
    assert "best classical fill pull-push fill 0.0900" in mixed and "best classical fill NN fill 0.0500" in mixed
    assert "-0.0100 [-0.0100, -0.0100] vs pull-push fill: beats the fill" in mixed
    assert "-0.0100 [-0.0100, -0.0100] vs NN fill: beats the fill" in mixed
    assert "-0.0200" not in mixed  # the weaker fill of a column is not the bar


def test_the_mae_by_range_plot_is_written(tmp_path):
    from dbff.evaluation.table1 import plot_mae_by_range

    path = plot_mae_by_range(table1_json(), tmp_path / "mae.png")
    with Image.open(path) as im:
        assert im.size[0] > 600 and im.size[1] > 250
