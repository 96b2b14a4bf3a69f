"""The command line as a user meets it: fast help, one-line errors that name the problem."""

import subprocess
import sys
import time


def dbff(*args, cwd=None, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "dbff", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout
    )


def test_help_is_fast_and_lists_commands():
    t0 = time.perf_counter()
    res = dbff("--help")
    elapsed = time.perf_counter() - t0
    assert res.returncode == 0
    for cmd in ("simulate", "generate", "show"):
        assert cmd in res.stdout
    # The interpreter alone takes ~0.1 s; the CLI must not import torch or zarr for --help.
    assert elapsed < 5.0
    res = subprocess.run(
        [sys.executable, "-c", "import sys, dbff.cli; print('torch' in sys.modules, 'zarr' in sys.modules)"],
        capture_output=True, text=True,
    )
    assert res.stdout.strip() == "False False"


def assert_user_error(res, *fragments):
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    for f in fragments:
        assert f in res.stderr, res.stderr


def test_unknown_source_lists_the_known_ones(tmp_path):
    res = dbff("generate", tmp_path, "--source", "nope", "--out", tmp_path / "x.zarr")
    assert_user_error(res, "unknown source 'nope'", "sim")


def test_missing_path_is_named(tmp_path):
    missing = tmp_path / "no_such_run"
    res = dbff("generate", missing, "--out", tmp_path / "x.zarr")
    assert_user_error(res, str(missing), "no such file")


def test_unrecognised_folder_asks_for_source(tmp_path):
    (tmp_path / "junk.txt").write_text("hello")
    res = dbff("generate", tmp_path, "--out", tmp_path / "x.zarr")
    assert_user_error(res, "cannot tell which format", "--source")


def test_bad_override_and_unknown_preset(tmp_path):
    assert_user_error(dbff("simulate", "--out", tmp_path / "r", "--preset", "nope"), "--preset nope: unknown preset")
    assert_user_error(dbff("simulate", "--out", tmp_path / "r", "--set", "sim.nope=1"), "unknown key sim.nope")
    assert_user_error(dbff("simulate", "--out", tmp_path / "r", "--set", "grid"), "expected KEY=VALUE")


def test_commands_record_the_whole_root_config_next_to_their_outputs(tiny_preset, tiny_run, tiny_store,
                                                                      tiny_train_preset, tiny_ckpt):
    """`settings.yaml` holds every section the command ran with (its own options applied) and
    loads back as a preset to the same config."""
    from dbff.settings import load_settings

    cases = [(tiny_run, "simulate", load_settings(tiny_preset)), (tiny_store, "generate", load_settings(tiny_preset)),
             (tiny_ckpt.parent, "train", load_settings(tiny_train_preset, ["model.name=unet"]))]
    for folder, command, want in cases:
        text = (folder / "settings.yaml").read_text()
        assert text.startswith(f"# written by `dbff {command}`"), text[:80]
        got = load_settings(folder / "settings.yaml")
        assert got == want, command
        assert {"grid", "mapper", "fusion", "model", "train", "evaluate", "costmap"} <= set(got.sections())
