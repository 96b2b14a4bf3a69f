"""The second probe of bad inputs and interruptions: each finding reproduced, and what dbff now
does about it (a one-line error naming the field or file, before any work where possible, or a
recovery). Findings that belong to one module's own tests are tested there (the demo's settings in
test_demo, the ARI of nothing in test_clustering, the stream's rates in test_stream, the train
interrupt hint in test_reliability)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run_dbff
from dbff.viz.report import write_report
from test_reliability import assert_one_line_error, invoke


def said(res) -> str:
    """A command's log as one line of words (rich wraps long log lines at the terminal's width)."""
    return " ".join(res.stderr.split())

# ------------------------------------------------------------------------- config up front


@pytest.mark.parametrize("text, fragment", [
    ("sim:\n  seed: 1\ngrid: {res_m: 0.04}\nsim:\n  seed: 2\n", "line 4: key 'sim' appears twice (lines 1 and 4)"),
    ("sim:\n  seed: 1\n  seed: 3\n", "line 3: key 'seed' appears twice (lines 2 and 3)"),
])
def test_a_preset_with_a_key_given_twice_is_refused(tmp_path, text, fragment):
    """Plain YAML keeps the last of two keys: a second ``sim:`` section silently replaced the first."""
    preset = tmp_path / "p.yaml"
    preset.write_text(text)
    line = assert_one_line_error(run_dbff("simulate", "--preset", preset, "--out", tmp_path / "r"), fragment)
    assert str(preset) in line and "the second would replace the first" in line
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, fragment", [
    (["train", "--data", "{missing}", "--out", "{out}", "--set", "train.lr_g=-1"], "config train.lr_g: must be > 0, got -1.0"),
    (["train", "--data", "{missing}", "--out", "{out}", "--set", "model.base_channels=0"],
     "config model.base_channels: must be >= 1, got 0"),
    (["train", "--data", "{missing}", "--out", "{out}", "--set", "model.name=bayes-unet-e2", "--set", "model.gru_kernel=2"],
     "config model.gru_kernel: must be a positive odd number, got 2"),
    (["simulate", "--out", "{out}", "--set", "sim.velodyne.n_azimuth=0"], "velodyne.n_azimuth: must be >= 1, got 0"),
    (["simulate", "--out", "{out}", "--set", "sim.stereo.decimation=0"], "stereo.decimation: must be >= 1, got 0"),
    (["simulate", "--out", "{out}", "--set", "sim.world.res_m=100"], "world.res_m: the truth raster's cell must lie in (0, 0.5] m"),
    (["generate", "{missing}", "--out", "{out}", "--set", "grid.res_m=0.002"],
     "15000 x 15000 cells (225 M) is more than the 25 M a map may have"),
])
def test_bad_values_that_got_past_the_up_front_check_are_one_line_in_seconds(tmp_path, args, fragment):
    """These used to start the work and end in a traceback (in the simulator's workers, or the optimiser)."""
    out = tmp_path / "out"
    t0 = time.perf_counter()
    res = run_dbff(*[a.format(out=out, missing=tmp_path / "missing") for a in args])
    assert_one_line_error(res, fragment)
    assert time.perf_counter() - t0 < 10 and not out.exists()


def test_show_with_no_samples_for_the_profile_is_one_line(tiny_store, tmp_path):
    assert_one_line_error(invoke("show", tiny_store, "--out", tmp_path / "f", "--max-samples", 0),
                          "--max-samples 0: the range profile needs at least 1 sample")
    assert not (tmp_path / "f").exists()


def test_export_with_a_tolerance_no_export_could_meet_is_refused_before_exporting(tiny_ckpt, tmp_path):
    t0 = time.perf_counter()
    assert_one_line_error(invoke("export", tiny_ckpt, "--out", tmp_path / "x", "--atol", -1),
                          "--atol -1.0: the largest accepted difference must be > 0")
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "x").exists()


# --------------------------------------------------------------------------------- stores


def test_generate_overwrite_never_replaces_a_zarr_store_dbff_did_not_make(tiny_run, tiny_preset, tmp_path):
    """``--out RUN/truth/terrain.zarr --overwrite`` used to replace the run's terrain raster."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    terrain = run / "truth" / "terrain.zarr"
    before = sorted(p.relative_to(terrain) for p in terrain.rglob("*"))
    line = assert_one_line_error(invoke("generate", run, "--preset", tiny_preset, "--out", terrain, "--overwrite"),
                                 "is a zarr store that is not a dbff dataset store", "even with --overwrite")
    assert str(terrain) in line
    assert sorted(p.relative_to(terrain) for p in terrain.rglob("*")) == before


def test_a_store_killed_while_it_was_created_is_recreated_by_the_rerun(tiny_run, tiny_preset, tmp_path, monkeypatch):
    """A kill between the group's first write and its format attribute left "not a complete dbff
    dataset store (format_version None)", recoverable only with --overwrite."""
    import dbff.dataset.store as store_mod
    from dbff.dataset.store import DatasetStore

    out = tmp_path / "s.zarr"

    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "create_arrays", killed)  # the kill: right after the group's first write
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.exit_code == 130 and (out / "zarr.json").is_file()
    assert json.loads((out / "zarr.json").read_text())["attributes"]["format_version"]
    monkeypatch.undo()
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.exit_code == 0, res.stderr
    assert DatasetStore.open(out).complete_mask().all()


_FULL_DISK = textwrap.dedent("""
    import asyncio, errno, sys
    from zarr.storage import LocalStore
    real = LocalStore.set
    async def full(self, key, value, *a, **k):  # a disk that fills while a sample's label is written
        if key.startswith("label/") and "/c." in key:
            if "height" in key:
                raise OSError(errno.ENOSPC, "No space left on device")  # no file name, as zarr raises it
            await asyncio.sleep(30)
        return await real(self, key, value, *a, **k)
    LocalStore.set = full
    from dbff.cli import main
    sys.argv = ["dbff", *sys.argv[1:]]
    main()
""")


def test_a_full_disk_during_generate_is_one_line_naming_the_store(tiny_run, tiny_preset, tmp_path):
    """It was the one line, "a file:" instead of a path, then ~200 lines of asyncio's "Task was
    destroyed but it is pending!" for the write tasks of the failed sample."""
    script = tmp_path / "full_disk.py"
    script.write_text(_FULL_DISK)
    out = tmp_path / "s.zarr"
    res = subprocess.run([sys.executable, str(script), "generate", str(tiny_run), "--preset", str(tiny_preset),
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert_one_line_error(res, f"{out} (writing under it): No space left on device", "free some space")
    assert "Task was destroyed" not in res.stderr and "never retrieved" not in res.stderr
    assert len(res.stderr.strip().splitlines()) < 15, res.stderr[-3000:]


def test_runs_simulated_from_one_preset_get_their_folders_names(tmp_path):
    """They all took the preset's ``sim.name`` ("sim"), so `dbff generate runs/*` failed with "run
    names must be unique"."""
    from dbff.sources import open_run

    # A run takes its folder's name (not the preset's "sim"), so runs in distinct folders differ.
    res = run_dbff("simulate", "--out", tmp_path / "runs" / "drive0", "--length", 3,
                   "--set", "sim.world.half_width_m=6", "--set", "sim.world.ahead_m=12", "--set", "sim.stereo.decimation=8",
                   "--set", "sim.velodyne.n_azimuth=200", "--set", "sim.livox.points_per_frame=500")
    assert res.returncode == 0, res.stderr[-2000:]
    assert open_run(tmp_path / "runs" / "drive0").name == "drive0"
    named = run_dbff("simulate", "--out", tmp_path / "named", "--length", 3, "--set", "sim.name=mine",
                     "--set", "sim.world.half_width_m=6", "--set", "sim.world.ahead_m=12", "--set", "sim.stereo.decimation=8",
                     "--set", "sim.velodyne.n_azimuth=200", "--set", "sim.livox.points_per_frame=500")
    assert named.returncode == 0 and open_run(tmp_path / "named").name == "mine"


# ------------------------------------------------------------------------------ calibration


def test_a_factor_fitted_on_no_cells_is_refused_when_written_and_when_read(tmp_path, monkeypatch):
    """``calibrate --fit-on`` a store without labelled cells wrote a factor of 1.000, and
    ``--calibration`` accepted it."""
    import dbff.evaluation.uncertainty as unc
    from dbff.errors import InputError
    from dbff.inference.predict import CalibratedScale

    bad = tmp_path / "calibration.json"
    bad.write_text(json.dumps({"scale": {"rgb": 1.0, "height": 1.0}, "fit_cells": {"rgb": 0, "height": 120}}))

    class Head(CalibratedScale):
        has_uncertainty, name, uncertainty_scale = True, "m", {"rgb": 1.0, "height": 1.0}

    with pytest.raises(InputError, match="fitted on no cells"):
        Head().load_calibration(bad)
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"scale": {"rgb": 1.2, "height": 0.9}, "fit_cells": {"rgb": 10, "height": 10}}))
    assert Head().load_calibration(good).uncertainty_scale == {"rgb": 1.2, "height": 0.9}
    # The fit itself: a fitting store whose maps have no labelled RGB cells.
    empty = {"rgb": [(np.zeros(0), np.zeros(0))], "height": [(np.ones(5), np.ones(5))]}
    monkeypatch.setattr(unc, "_gather", lambda *a, **k: empty)
    with pytest.raises(InputError, match=r"fit.zarr\) have no label-observed rgb cells to fit a factor on"):
        unc.fit_factors(None, [tmp_path / "fit.zarr"], 2, 10, False, None)
    monkeypatch.setattr(unc, "_gather", lambda *a, **k: {"rgb": [(np.ones(4), np.full(4, 0.5))], "height": empty["height"]})
    scale, cells = unc.fit_factors(None, [tmp_path / "fit.zarr"], 2, 10, False, None)
    assert scale == {"rgb": 2.0, "height": 1.0} and cells == {"rgb": 4, "height": 5}  # mean(|e| / b)


# ------------------------------------------------------------------------- exported models


@pytest.mark.parametrize("model_bytes, meta", [
    (b"", {"model": "unet", "input": {"shape": [1, 6, 8, 8]}}),
    (b"\x08\x07\x12\x04trunc", {"model": "unet", "input": {"shape": [1, 6, 8, 8]}}),
    (None, ""),
    (None, "{broken"),
    (None, {"input": {"shape": [1, 6, 8, 8]}}),
], ids=["empty onnx", "truncated onnx", "empty json", "broken json", "json without model"])
def test_stream_onnx_with_a_damaged_export_is_one_line_naming_the_file(tiny_run, tiny_ckpt, tmp_path, model_bytes, meta):
    pytest.importorskip("onnxruntime", reason="the export extra is not installed")
    folder = tmp_path / "export"
    if model_bytes is None:  # a real export, then its model.json damaged
        assert invoke("export", tiny_ckpt, "--out", folder).exit_code == 0
    else:
        folder.mkdir()
        (folder / "model.onnx").write_bytes(model_bytes)
    (folder / "model.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    res = invoke("stream", tiny_run, "--onnx", folder / "model.onnx", "--out", tmp_path / "s")
    damaged = "model.onnx" if model_bytes is not None else "model.json"
    line = assert_one_line_error(res, str(folder / damaged), "export the model again")
    assert ("onnxruntime cannot load it" in line) == (model_bytes is not None)
    assert not (tmp_path / "s").exists()


# -------------------------------------------------------------------------------- report


def test_report_on_a_damaged_table1_json_is_one_line(tmp_path):
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "table1.json").write_text('{"tables": {"label": ')
    assert_one_line_error(invoke("report", run), f"{run / 'eval' / 'table1.json'}: not readable JSON", "rerun the command")
    (run / "eval" / "table1.json").write_text('{"tables": {}}')
    assert_one_line_error(invoke("report", run), "not the table1.json `dbff evaluate` writes")


def test_report_names_table_i_once_and_a_demos_schedule(tmp_path):
    """The "Table I: map completion" heading appeared twice, the FID tiles line repeated the
    feature extractor, and the demo's verdict did not say its models trained only briefly."""
    from dbff.evaluation.scoring import EvalResult, TableRows
    from dbff.evaluation.table1 import render_markdown
    from test_report import table1_json

    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    data = table1_json()
    (run / "eval" / "table1.json").write_text(json.dumps(data))
    result = EvalResult(tables={"label": TableRows("label", 4, {"rgb": 12}, 2048, data["tables"]["label"]["rows"])},
                        fid_extractor="InceptionV3 (published weights)", stores=["t.zarr"], samples_per_store={"t.zarr": 4},
                        methods={}, window="full maps")
    md = render_markdown(result)
    (run / "eval" / "table1.md").write_text(md)
    assert md.count("InceptionV3 (published weights)") == 1
    (run / "config.yaml").write_text("command: dbff demo\ntrain: {max_steps: 30}\n")
    page = (write_report(run).parent / "report.md").read_text()
    assert page.count("Table I: map completion") == 1
    assert "These models trained 30 steps each" in page and "quality benchmark" in page
    (run / "config.yaml").write_text("command: dbff evaluate\n")
    assert "These models trained" not in (write_report(run).parent / "report.md").read_text()


# --------------------------------------------------------------------------- store integrity


def _flip_bytes(chunk: Path, n: int = 40) -> None:
    """Flip ``n`` bytes in the middle of a chunk file (a bad sector, a broken copy)."""
    data = bytearray(chunk.read_bytes())
    mid = len(data) // 2
    for i in range(mid, min(len(data), mid + n)):
        data[i] ^= 0xFF
    chunk.write_bytes(bytes(data))


def test_flipped_bytes_in_a_chunk_fail_to_read_instead_of_decoding_to_wrong_heights(tiny_run, tiny_preset, tmp_path):
    """Stores had no chunk checksum (zstd ``checksum: false``): 40 flipped bytes decoded to
    heights up to 9e37 m. Every chunk now carries one, and a damaged one is refused by name."""
    from dbff.dataset.store import DatasetStore

    out = tmp_path / "s.zarr"
    assert invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out).exit_code == 0
    assert {"name": "zstd", "configuration": {"level": 1, "checksum": True}} in \
        json.loads((out / "label" / "rgb" / "zarr.json").read_text())["codecs"]
    # The height is byte-shuffled by blosc (format 3), which has no checksum of its own: a CRC32C after it.
    assert any(c["name"] == "crc32c" for c in json.loads((out / "label" / "height_mm" / "zarr.json").read_text())["codecs"])
    assert any(c["name"] == "crc32c" for c in json.loads((out / "meta" / "pose" / "zarr.json").read_text())["codecs"])
    chunk = max((out / "label" / "height_mm").glob("c.2.*"), key=lambda p: p.stat().st_size)
    _flip_bytes(chunk)
    assert_one_line_error(invoke("show", out, "--out", tmp_path / "f", "--index", 2), "sample 2: cannot read label/height_mm")
    # --verify reads the complete samples back and generates the damaged one again.
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out, "--verify")
    assert res.exit_code == 0, res.stderr
    store = DatasetStore.open(out)
    assert store.complete_mask().all() and np.isfinite(store.read_layers("label", 2)["height_m"]).any()
    assert np.nanmax(np.abs(store.read_layers("label", 2)["height_m"])) < 50


def test_generate_says_complete_samples_were_not_read_back_and_verify_finds_a_truncated_chunk(tiny_run, tiny_preset,
                                                                                             tmp_path):
    """A truncated chunk was reported "already complete"."""
    out = tmp_path / "s.zarr"
    assert invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out).exit_code == 0
    chunk = sorted((out / "input" / "rgb").glob("c.1.*"))[0]
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 3])
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.exit_code == 0 and "not read back: --verify reads them" in said(res)
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out, "--verify")
    assert res.exit_code == 0 and "sample 1: cannot read input/rgb" in said(res) and "wrote 1 pairs" in said(res)


def test_a_store_from_before_checksums_still_opens_and_resumes(tmp_path, tiny_run, tiny_preset):
    """Stores written without checksums, in format 1 (every store before those changes) read as
    before, and resuming one keeps its codecs and its format rather than refusing its store config."""
    out = tmp_path / "old.zarr"
    assert invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out, "--set", "store.checksum=false",
                  "--set", "store.format=1").exit_code == 0
    attrs = json.loads((out / "zarr.json").read_text())["attributes"]
    attrs["store"].pop("checksum")  # as an older dbff wrote it (before checksums and format 2)
    attrs["store"].pop("format")
    root = json.loads((out / "zarr.json").read_text())
    root["attributes"] = attrs
    (out / "zarr.json").write_text(json.dumps(root))
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.exit_code == 0, res.stderr
    codecs = json.loads((out / "label" / "height" / "zarr.json").read_text())["codecs"]
    assert {"name": "zstd", "configuration": {"level": 1, "checksum": False}} in codecs
    assert not (out / "label" / "height_mm").exists()


# ------------------------------------------------------------------------------- training


def test_a_second_train_into_the_same_folder_is_refused_at_once(tiny_store, tiny_train_preset, tmp_path):
    """Two runs into one --out interleaved their checkpoints, and config.yaml named the other run."""
    out = tmp_path / "t"
    args = ["train", "--model", "unet", "--data", tiny_store, "--out", out, "--preset", tiny_train_preset,
            "--set", "train.max_steps=100000", "--set", "train.ckpt_every_steps=1000"]
    first = subprocess.Popen([sys.executable, "-m", "dbff", *map(str, args)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while not (out / "config.yaml").is_file() and time.time() < deadline and first.poll() is None:
            time.sleep(0.1)
        assert first.poll() is None
        t0 = time.perf_counter()
        res = run_dbff(*args, "--resume")
        assert_one_line_error(res, f"{out}: another `dbff train` is writing into this folder")
        # Refused without waiting for the first run (100,000 steps: hours); the time is the CLI's
        # start-up (torch, Lightning), which takes half a minute on a loaded 2-core machine.
        assert time.perf_counter() - t0 < 90
    finally:
        first.kill()
        first.wait()
    res = run_dbff(*args[:-4], "--set", "train.max_steps=2", "--resume")  # once it is gone, the folder is free
    assert res.returncode == 0, res.stderr[-2000:]


def test_training_and_evaluation_say_a_store_is_unfinished(tiny_store, tiny_train_preset, tmp_path):
    import shutil

    from dbff.dataset.store import DatasetStore

    part = tmp_path / "part.zarr"
    shutil.copytree(tiny_store, part)
    store = DatasetStore.open(part, mode="r+")
    store.array("complete")[1] = False
    res = invoke("train", "--model", "unet", "--data", part, "--out", tmp_path / "t", "--preset", tiny_train_preset)
    assert res.exit_code == 0, res.stderr
    assert f"1 of {store.n} samples are not generated" in said(res) and "training uses the" in said(res)
    res = invoke("evaluate", "--data", part, "--out", tmp_path / "e", "--max-samples", 1, "--set", "evaluate.fid=false")
    assert res.exit_code == 0 and "evaluation uses the" in said(res)


# -------------------------------------------------------------------- a store made again in place


def _two_stores(tiny_preset, tmp_path, runs: list[Path]) -> Path:
    """One store path, generated from ``runs[0]``; the caller regenerates it from ``runs[1]``."""
    out = tmp_path / "s.zarr"
    assert invoke("generate", runs[0], "--preset", tiny_preset, "--out", out).exit_code == 0
    return out


@pytest.fixture(scope="module")
def other_run(tmp_path_factory, tiny_preset) -> Path:
    """A second tiny run (another seed) under its own name."""
    out = tmp_path_factory.mktemp("other") / "other"
    res = run_dbff("simulate", "--preset", tiny_preset, "--out", out, "--seed", 9, "--set", "sim.name=tiny")
    assert res.returncode == 0, res.stderr[-2000:]
    return out


@pytest.mark.xdist_group("other-run")  # one test worker simulates other_run once
def test_predict_replaces_its_maps_when_the_store_was_regenerated_in_place(tiny_run, other_run, tiny_ckpt, tiny_preset,
                                                                           tmp_path):
    out = _two_stores(tiny_preset, tmp_path, [tiny_run])
    pred = tmp_path / "pred"
    assert invoke("predict", tiny_ckpt, "--data", out, "--out", pred, "--max-samples", 2, "--panels", 0).exit_code == 0
    first = np.load(pred / "maps" / "000000.npz")["height_m"]
    assert invoke("generate", other_run, "--preset", tiny_preset, "--out", out, "--overwrite").exit_code == 0
    res = invoke("predict", tiny_ckpt, "--data", out, "--out", pred, "--max-samples", 2, "--panels", 0)
    assert res.exit_code == 0 and "replacing 2 maps of another prediction" in said(res)
    assert not np.array_equal(np.load(pred / "maps" / "000000.npz")["height_m"], first)


@pytest.mark.xdist_group("other-run")  # one test worker simulates other_run once
def test_train_resume_refuses_a_store_regenerated_in_place(tiny_run, other_run, tiny_preset, tiny_train_preset, tmp_path):
    out = _two_stores(tiny_preset, tmp_path, [tiny_run])
    args = ["train", "--model", "unet", "--data", out, "--out", tmp_path / "t", "--preset", tiny_train_preset]
    assert invoke(*args).exit_code == 0
    assert invoke("generate", other_run, "--preset", tiny_preset, "--out", out, "--overwrite").exit_code == 0
    assert_one_line_error(invoke(*args, "--set", "train.max_steps=4", "--resume"),
                          f"cannot resume: {out} is another store than the one this run trained on")


@pytest.mark.xdist_group("other-run")  # one test worker simulates other_run once
def test_show_checks_the_recorded_run_is_the_one_the_store_was_made_from(tiny_run, other_run, tiny_preset, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    out = tmp_path / "s.zarr"
    assert invoke("generate", run, "--preset", tiny_preset, "--out", out).exit_code == 0
    shutil.rmtree(run)
    shutil.copytree(other_run, run)  # another run copied to the recorded path
    res = invoke("show", out, "--out", tmp_path / "f", "--index", 1)
    assert res.exit_code == 0 and "attribution figure skipped: the recorded source run has changed" in said(res)
    assert not list((tmp_path / "f").glob("attribution*"))
    assert_one_line_error(invoke("show", out, "--out", tmp_path / "g", "--index", 1, "--run", run),
                          f"{run}: not the run sample 1 of", "pass --run with the run the store was generated from")
