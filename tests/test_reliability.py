"""Bad input and interruptions, as a user meets them: every command checks its whole config before
it works; operating-system errors, damaged stores and bad devices are one line (exit 2, no
traceback); nothing already written is lost; reruns resume or repair.

Operating-system failures (permissions, a read-only filesystem, a full disk) are injected where
the kernel would raise them (``os.mkdir``, zarr's chunk writes, the checkpoint write), in process,
so the tests also run as root and on any filesystem.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import run_dbff
from dbff.cli import app


def assert_one_line_error(res, *fragments, code: int = 2) -> str:
    """Exit ``code``, no traceback, and ``fragments`` on the stderr's one ``dbff: error:`` line."""
    stderr = res.stderr
    returncode = getattr(res, "returncode", getattr(res, "exit_code", None))
    assert returncode == code, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [line for line in stderr.splitlines() if line.startswith("dbff: error:")]
    assert len(lines) == 1, stderr[-3000:]
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def invoke(*args) -> object:
    """The command line in this process (so a monkeypatch reaches it)."""
    return CliRunner().invoke(app, [str(a) for a in args])


# ------------------------------------------------------------------------- config up front

COMMANDS = {
    "simulate": ["simulate", "--out", "{out}"],
    "generate": ["generate", "{missing}", "--out", "{out}"],
    "train": ["train", "--data", "{missing}", "--out", "{out}"],
    "evaluate": ["evaluate", "--data", "{missing}", "--out", "{out}"],
    "demo": ["demo", "--out", "{out}"],
    "cluster": ["cluster", "{missing}", "--data", "{missing}", "--out", "{out}"],
    "costmap label": ["costmap", "label", "{missing}"],
    "costmap train": ["costmap", "train", "{missing}", "--data", "{missing}", "--out", "{out}"],
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_bad_set_fails_in_under_2_s_before_any_output(tmp_path, command):
    """The whole config is checked first: a bad value in any section stops any command, in one
    line, before an output folder exists (and before the missing inputs are even looked at)."""
    out, missing = tmp_path / "out", tmp_path / "missing"
    args = [a.format(out=out, missing=missing) for a in COMMANDS[command]]
    for bad, fragment in (("train.precision=16", "train.precision: 16 is not one of"),
                          ("costmap.hiden=3", "unknown key costmap.hiden (known in CostmapConfig:")):
        t0 = time.perf_counter()
        res = run_dbff(*args, "--set", bad)
        elapsed = time.perf_counter() - t0
        assert_one_line_error(res, fragment)
        assert elapsed < 2.0, f"{command}: {elapsed:.2f} s"
        assert not out.exists()


def test_every_shape_of_config_mistake_is_one_line(tmp_path):
    out = tmp_path / "r"
    cases = [
        (["--set", "sim.seed=abc"], "config sim.seed: expected an integer, got 'abc'"),
        (["--set", "nope.x=1"], "unknown section 'nope' (known: grid, sim"),
        (["--set", "model.base_chanels=8"], "model 'bayes-unet-e2' takes no such argument; it accepts: base_channels"),
        (["--set", "train.crop=[strip"], "the value is not valid YAML"),
        (["--set", "grid.res_m=0.07"], "not a whole number of cells"),
        (["--preset", "nope"], "--preset nope: unknown preset; presets: demo, paper"),
        (["--preset", str(tmp_path)], "is a folder, not a YAML file"),
    ]
    for extra, fragment in cases:
        assert_one_line_error(invoke("simulate", "--out", out, *extra), fragment)
    # YAML reads 32 as a number and 1e-3 as a string: both are taken as meant.
    res = invoke("train", "--data", tmp_path / "missing", "--out", out, "--set", "train.precision=32",
                 "--set", "train.lr_g=1e-3")
    assert_one_line_error(res, "missing")  # the config passed; the missing store is the error


def test_a_preset_name_is_never_a_local_folder_or_file(tmp_path):
    """`dbff demo --out demo` leaves a folder named like the preset, and any command run next to a
    folder or file called like a preset must still get the shipped preset."""
    (tmp_path / "demo").mkdir()
    (tmp_path / "small").write_text("not: [a, preset\n")
    for preset in ("demo", "small"):
        res = run_dbff_in(tmp_path, "simulate", "--preset", preset, "--out", "r", "--set", "sim.seed=abc")
        assert_one_line_error(res, "config sim.seed: expected an integer")  # the shipped preset loaded
    assert_one_line_error(run_dbff_in(tmp_path, "simulate", "--preset", "./demo", "--out", "r"),
                          "--preset ./demo: is a folder")


def run_dbff_in(cwd: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dbff", *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_bad_devices_are_one_line(tmp_path, tiny_store):
    assert_one_line_error(invoke("generate", tmp_path, "--out", tmp_path / "x.zarr", "--device", "tpu9"),
                          "--device 'tpu9': not a torch device")
    if not torch.cuda.is_available():
        expect = "this torch build has no CUDA" if not torch.backends.cuda.is_built() else "no CUDA GPU is visible"
        assert_one_line_error(invoke("show", tiny_store, "--out", tmp_path / "f", "--device", "cuda"), expect)
        assert_one_line_error(invoke("train", "--data", tiny_store, "--out", tmp_path / "t", "--accelerator", "gpu"),
                              expect)


# ------------------------------------------------------------------- operating-system errors


@pytest.fixture()
def refuse_dir(monkeypatch):
    """``refuse(folder, errno)``: creating anything under ``folder`` fails as the kernel would."""

    def refuse(folder: Path, code: int) -> None:
        real_mkdir, real_open = os.mkdir, os.open
        messages = {errno.EACCES: "Permission denied", errno.EROFS: "Read-only file system"}

        def guarded(path) -> None:
            if str(Path(os.fspath(path)).absolute()).startswith(str(folder)):
                raise OSError(code, messages[code], os.fspath(path))

        def mkdir(path, *a, **k):
            guarded(path)
            return real_mkdir(path, *a, **k)

        def open_(path, flags, *a, **k):
            if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                guarded(path)
            return real_open(path, flags, *a, **k)

        monkeypatch.setattr(os, "mkdir", mkdir)
        monkeypatch.setattr(os, "open", open_)

    return refuse


@pytest.mark.parametrize("code, words", [(errno.EACCES, "Permission denied"), (errno.EROFS, "Read-only file system")])
def test_an_unwritable_output_is_one_line_for_every_command(tmp_path, tiny_preset, tiny_run, tiny_store, tiny_ckpt,
                                                             refuse_dir, code, words):
    locked = tmp_path / "locked"
    locked.mkdir()
    refuse_dir(locked, code)
    runs = {
        "simulate": ["simulate", "--preset", tiny_preset, "--out", locked / "run"],
        "generate": ["generate", tiny_run, "--preset", tiny_preset, "--out", locked / "x.zarr"],
        "show": ["show", tiny_store, "--out", locked / "figs"],
        "train": ["train", "--data", tiny_store, "--out", locked / "train", "--set", "train.max_steps=1",
                  "--set", "train.num_workers=0"],
        "evaluate": ["evaluate", "--data", tiny_store, "--out", locked / "eval", "--set", "evaluate.fid=false",
                     "--max-samples", 1],
        "predict": ["predict", tiny_ckpt, "--data", tiny_store, "--out", locked / "pred", "--max-samples", 1],
        "report": ["report", tmp_path, "--out", locked / "report"],
    }
    for name, args in runs.items():
        line = assert_one_line_error(invoke(*args), words)
        assert str(locked) in line, (name, line)


def test_a_full_disk_during_generate_keeps_the_finished_samples(tmp_path, tiny_preset, tiny_run, monkeypatch):
    """zarr's chunk writes fail with ENOSPC after a few samples: one line, the finished samples
    stay complete, the failing one is not marked complete, and the rerun finishes the rest."""
    from zarr.storage import LocalStore

    from dbff.dataset.store import DatasetStore

    out = tmp_path / "x.zarr"
    real_set, flags = LocalStore.set, {"n": 0}

    async def full_after(self, key, value, *a, **k):
        if key.startswith("complete/c."):
            flags["n"] += 1
        elif key.startswith("label/") and "/c." in key and flags["n"] >= 3:  # the 4th sample's label
            raise OSError(errno.ENOSPC, "No space left on device", key)
        return await real_set(self, key, value, *a, **k)

    monkeypatch.setattr(LocalStore, "set", full_after)
    line = assert_one_line_error(invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out),
                                 "No space left on device", "rerun the same command")
    assert "label/" in line
    monkeypatch.setattr(LocalStore, "set", real_set)
    store = DatasetStore.open(out)
    assert store.complete_mask().sum() == 3
    assert not store.missing_chunks()  # every sample marked complete is whole
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", out)
    assert res.exit_code == 0, res.stderr
    assert DatasetStore.open(out).complete_mask().all()


def test_a_full_disk_during_a_checkpoint_leaves_no_truncated_checkpoint(tmp_path, tiny_train_preset, tiny_store,
                                                                       monkeypatch):
    import lightning as L

    out = tmp_path / "train"
    real_save, calls = L.Trainer.save_checkpoint, {"n": 0}

    def save(self, filepath, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint: half of it lands, then the disk is full
            Path(filepath).write_bytes(b"\x80" * 1000)
            raise OSError(errno.ENOSPC, "No space left on device", str(filepath))
        return real_save(self, filepath, *a, **k)

    monkeypatch.setattr(L.Trainer, "save_checkpoint", save)
    res = invoke("train", "--model", "unet", "--data", tiny_store, "--out", out, "--preset", tiny_train_preset,
                 "--set", "train.max_steps=2", "--set", "train.ckpt_every_steps=1")
    assert_one_line_error(res, "No space left on device")
    from dbff.inference.checkpoints import load_checkpoint

    ckpts = sorted(p.name for p in out.iterdir() if p.suffix == ".ckpt" or ".ckpt" in p.name)
    assert ckpts == ["last.ckpt", "step-000001.ckpt"], ckpts  # no partial file under any name
    assert load_checkpoint(out / "last.ckpt").step == 1
    monkeypatch.setattr(L.Trainer, "save_checkpoint", real_save)
    res = invoke("train", "--model", "unet", "--data", tiny_store, "--out", out, "--preset", tiny_train_preset,
                 "--set", "train.max_steps=2", "--set", "train.ckpt_every_steps=1", "--resume")
    assert res.exit_code == 0, res.stderr
    assert load_checkpoint(out / "last.ckpt").step == 2


# ---------------------------------------------------------------------------- damaged stores


@pytest.fixture()
def store_copy(tiny_store, tmp_path) -> Path:
    path = tmp_path / "copy.zarr"
    shutil.copytree(tiny_store, path)
    return path


@pytest.mark.parametrize("array", ["label/height_mm", "complete", "meta/pose", "input/count_stereo"])
def test_a_missing_array_is_named(store_copy, tmp_path, tiny_train_preset, array):
    shutil.rmtree(store_copy / array)
    assert_one_line_error(invoke("show", store_copy, "--out", tmp_path / "f"), str(store_copy),
                          f"array {array} is missing")
    assert_one_line_error(invoke("train", "--data", store_copy, "--out", tmp_path / "t", "--preset", tiny_train_preset),
                          f"array {array} is missing")


def test_removed_chunk_files_are_refused_then_repaired(store_copy, tiny_store, tiny_preset, tiny_run, tmp_path,
                                                      tiny_train_preset):
    """`rm STORE/label/rgb/c.*` once read as all-black labels; now readers name the sample and
    `dbff generate` (same arguments) rewrites exactly the damaged samples."""
    import zarr

    for p in (store_copy / "label" / "rgb").glob("c.*"):
        p.unlink()
    assert_one_line_error(invoke("show", store_copy, "--out", tmp_path / "f"), "sample 0 lacks chunk file label/rgb/c.0")
    assert_one_line_error(invoke("train", "--data", store_copy, "--out", tmp_path / "t", "--preset", tiny_train_preset),
                          "lacks chunk file label/rgb/", "rerun `dbff generate`")
    assert not (tmp_path / "t").exists()
    res = invoke("generate", tiny_run, "--preset", tiny_preset, "--out", store_copy)
    assert res.exit_code == 0, res.stderr
    fixed, ref = zarr.open_group(str(store_copy), mode="r"), zarr.open_group(str(tiny_store), mode="r")
    for name in ("label/rgb", "input/rgb", "label/height_mm", "complete"):
        np.testing.assert_array_equal(fixed[name][:], ref[name][:], err_msg=name)
    assert invoke("show", store_copy, "--out", tmp_path / "f").exit_code == 0


def test_a_truncated_chunk_names_the_store_sample_and_array(store_copy, tmp_path, tiny_train_preset):
    chunk = sorted((store_copy / "input" / "rgb").glob("c.2.*"))[0]
    chunk.write_bytes(chunk.read_bytes()[: max(1, chunk.stat().st_size // 3)])
    assert_one_line_error(invoke("show", store_copy, "--out", tmp_path / "f", "--index", 2),
                          str(store_copy), "sample 2: cannot read input/rgb")
    assert_one_line_error(invoke("train", "--data", store_copy, "--out", tmp_path / "t", "--preset", tiny_train_preset,
                                 "--set", "train.val_fraction=0"),
                          "sample 2: cannot read input/rgb")


# ---------------------------------------------------------------------------- simulate


def test_simulate_overwrite_replaces_only_run_folders(tmp_path, tiny_preset):
    mine = tmp_path / "mydata"
    mine.mkdir()
    (mine / "NOTES.txt").write_text("mine")
    assert_one_line_error(invoke("simulate", "--preset", tiny_preset, "--out", mine, "--overwrite"),
                          "is not a run folder written by `dbff simulate`")
    assert (mine / "NOTES.txt").read_text() == "mine"


@pytest.mark.slow
def test_a_killed_simulation_leaves_nothing_behind_after_the_rerun(tmp_path, tiny_preset):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "dbff", "simulate", "--preset", str(tiny_preset), "--out", str(out),
                             "--length", "12"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(tmp_path.glob(".run.tmp-*")) and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(tmp_path.glob(".run.tmp-*")) and not out.exists()
    res = run_dbff("simulate", "--preset", tiny_preset, "--out", out, "--length", 12)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# ---------------------------------------------------------------------------- predict


def test_predict_replaces_another_checkpoints_maps(tiny_ckpt, tiny_store, tmp_path):
    import json

    other = tmp_path / "other.ckpt"
    shutil.copyfile(tiny_ckpt, other)
    out = tmp_path / "pred"
    assert invoke("predict", tiny_ckpt, "--data", tiny_store, "--out", out, "--max-samples", 3, "--panels", 2).exit_code == 0
    assert len(list((out / "maps").glob("*.npz"))) == 3
    res = invoke("predict", other, "--data", tiny_store, "--out", out, "--max-samples", 1, "--panels", 1)
    assert res.exit_code == 0, res.stderr
    maps = sorted((out / "maps").glob("*.npz"))
    index = json.loads((out / "index.json").read_text())
    assert len(maps) == 1 and len(index["maps"]) == 1 and len(list(out.glob("panels_*.png"))) == 1
    assert index["source"]["checkpoint"] == str(other.resolve())
    assert "other.ckpt" in (out / "config.yaml").read_text()


def test_predict_rejects_zero_samples_and_warns_about_another_grid(tiny_ckpt, tiny_store, tmp_path):
    assert_one_line_error(invoke("predict", tiny_ckpt, "--data", tmp_path, "--max-samples", 0), "--max-samples 0")
    # The tiny 4 cm checkpoint, relabelled as trained at 2 cm on a 6 m x 6 m grid.
    ckpt = torch.load(tiny_ckpt, weights_only=True)
    ckpt["hyper_parameters"]["grid"] = {**ckpt["hyper_parameters"]["grid"], "res_m": 0.02, "length_m": 6.0,
                                        "width_m": 6.0, "proximal_m": 1.2}
    fine = tmp_path / "fine.ckpt"
    torch.save(ckpt, fine)
    res = run_dbff("predict", fine, "--data", tiny_store, "--out", tmp_path / "p", "--max-samples", 1, "--panels", 0)
    assert res.returncode == 0, res.stderr
    assert "trained on another grid: length_m 6.0 -> 12.0, width_m 6.0 -> 12.0, res_m 0.02 -> 0.04" in " ".join(res.stderr.split())
    assert "another cell size" in " ".join(res.stderr.split())


# ---------------------------------------------------------------------------- sources


def test_a_folder_of_empty_or_nan_clouds_is_an_error(tmp_path):
    from _formats import write_folder
    from _synthetic import make_run

    run = make_run(duration_s=8.0, n_stereo=50, n_lidar=50, with_truth=False)
    root = tmp_path / "run"
    write_folder(run, root, "npy")
    for f in (root / "clouds").rglob("*.npy"):
        a = np.load(f)
        np.save(f, np.full_like(a, np.nan))
    args = ["generate", root, "--out", tmp_path / "x.zarr", "--set", "grid.length_m=8", "--set", "grid.width_m=8",
            "--set", "grid.res_m=0.1", "--set", "grid.proximal_m=2", "--set", "fusion.past_s=1",
            "--set", "fusion.future_m=2", "--set", "fusion.sample_every_frames=10"]
    assert_one_line_error(invoke(*args), "samples is empty: no point landed in any map")
    # The refused samples are not left marked complete: a rerun refuses again, and nothing trains on them.
    from dbff.dataset.store import DatasetStore

    assert not DatasetStore.open(tmp_path / "x.zarr").complete_mask().any()
    assert_one_line_error(invoke(*args), "samples is empty: no point landed in any map")
    assert_one_line_error(invoke("train", "--data", tmp_path / "x.zarr", "--out", tmp_path / "t"), "no complete samples")


# ---------------------------------------------------------------------------- training


def test_resume_on_other_data_is_refused(tiny_store, store_copy, tiny_train_preset, tmp_path):
    out = tmp_path / "t"
    args = ["train", "--model", "unet", "--out", out, "--preset", tiny_train_preset, "--set", "train.max_steps=1"]
    assert invoke(*args, "--data", tiny_store).exit_code == 0
    assert_one_line_error(invoke(*args, "--data", store_copy, "--resume", "--set", "train.max_steps=2"),
                          "cannot resume on other data")


def test_a_checkpoint_from_before_the_validation_gap_resumes_under_the_old_behaviour(tiny_store, tiny_train_preset,
                                                                                     tmp_path):
    """Checkpoints written before ``train.val_max_overlap`` existed trained with no gap (1.0): they
    resume under 1.0 and refuse another gap, which would change their split."""
    import torch

    out = tmp_path / "t"
    args = ["train", "--model", "unet", "--out", out, "--preset", tiny_train_preset, "--data", tiny_store]
    assert invoke(*args, "--set", "train.max_steps=1").exit_code == 0
    ckpt = torch.load(out / "last.ckpt", weights_only=True)
    del ckpt["hyper_parameters"]["train"]["train"]["val_max_overlap"]  # as the older code wrote it
    torch.save(ckpt, out / "last.ckpt")
    assert_one_line_error(invoke(*args, "--resume", "--set", "train.max_steps=2", "--set", "train.val_max_overlap=0.05"),
                          "cannot resume with a different configuration (train.val_max_overlap: None -> 0.05)")
    res = invoke(*args, "--resume", "--set", "train.max_steps=2")  # the preset's 1.0: the old behaviour
    assert res.exit_code == 0, res.output
    assert torch.load(out / "last.ckpt", weights_only=True)["dbff"]["step"] == 2


def test_several_nodes_without_a_cluster_is_an_error(tiny_store, tmp_path, monkeypatch):
    for k in ("MASTER_ADDR", "NODE_RANK", "SLURM_JOB_ID", "TORCHELASTIC_RUN_ID", "LSB_JOBID", "OMPI_COMM_WORLD_SIZE",
              "KUBERNETES_SERVICE_HOST"):
        monkeypatch.delenv(k, raising=False)
    t0 = time.perf_counter()
    assert_one_line_error(invoke("train", "--data", tiny_store, "--out", tmp_path / "t", "--num-nodes", 2),
                          "--num-nodes 2: set MASTER_ADDR and NODE_RANK")
    assert time.perf_counter() - t0 < 30
    assert not (tmp_path / "t").exists()


@pytest.mark.slow
def test_ctrl_c_during_training_says_how_to_resume(tiny_store, tiny_train_preset, tmp_path):
    out = tmp_path / "t"
    args = [sys.executable, "-m", "dbff", "train", "--model", "unet", "--data", str(tiny_store), "--out", str(out),
            "--preset", str(tiny_train_preset), "--set", "train.max_steps=100000", "--set", "train.ckpt_every_steps=2"]
    # The child gets the default SIGINT action back: a shell that starts this suite in the
    # background hands its children SIGINT ignored, and Python then installs no KeyboardInterrupt.
    # Its output goes to a file, so a long log cannot fill a pipe that nobody reads while we wait.
    log_path = tmp_path / "stderr.txt"
    with open(log_path, "w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.time() + 300
        while not (out / "last.ckpt").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    stderr = log_path.read_text()
    assert proc.returncode == 130, stderr[-2000:]
    assert "interrupted; rerun the same command with --resume to go on from the last checkpoint" in stderr
    assert "Traceback" not in stderr
