"""Typed configs: presets, overrides, clear errors for unknown keys and wrong types."""

from dataclasses import dataclass, field
from typing import Literal

import pytest
import yaml

from dbff.config import apply_overrides, from_dict, load_config, to_dict, write_config
from dbff.errors import InputError
from dbff.grid import BevGrid


@dataclass
class Inner:
    rate_hz: float = 10.0
    mode: Literal["a", "b"] = "a"


@dataclass
class Outer:
    name: str = "x"
    n: int = 3
    inner: Inner = field(default_factory=Inner)
    shape: tuple[int, int] = (2, 4)
    maybe: float | None = None


def test_round_trip_and_overrides(tmp_path):
    cfg = from_dict(Outer, apply_overrides({"inner": {"rate_hz": 5}}, ["inner.mode=b", "n=7", "maybe=0.5"]))
    assert cfg == Outer(n=7, inner=Inner(rate_hz=5.0, mode="b"), maybe=0.5)
    path = write_config(cfg, tmp_path / "config.yaml", extra={"command": "test"})
    data = yaml.safe_load(path.read_text())
    assert data["command"] == "test"
    data.pop("command")
    assert from_dict(Outer, data) == cfg
    assert to_dict(cfg)["shape"] == [2, 4]


@pytest.mark.parametrize(
    "data, message",
    [
        ({"nope": 1}, r"unknown key nope"),
        ({"inner": {"rate": 1}}, r"unknown key inner\.rate"),
        ({"n": "three"}, r"n: expected an integer"),
        ({"inner": {"mode": "c"}}, r"inner\.mode: 'c' is not one of"),
        ({"shape": [1, 2, 3]}, r"shape: expected 2 values"),
    ],
)
def test_bad_config_names_the_key(data, message):
    with pytest.raises(InputError, match=message):
        from_dict(Outer, data)


def test_presets_and_grid_section(tmp_path):
    grid = load_config(BevGrid, "paper", section="grid")
    assert grid.shape == (1500, 1500) and grid.res_m == 0.02
    f = tmp_path / "mine.yaml"
    f.write_text("grid:\n  res_m: 0.04\n")
    assert load_config(BevGrid, f, section="grid").shape == (750, 750)
    with pytest.raises(InputError, match="--preset nope: unknown preset; presets: demo, paper"):
        load_config(BevGrid, "nope")
    with pytest.raises(InputError, match=r"not a whole number of cells of res_m=0.07"):
        load_config(BevGrid, f, ["res_m=0.07"], section="grid")


def test_atomic_writes_get_normal_permissions(tmp_path):
    import os

    from dbff.config import atomic_write_text

    atomic_write_text(tmp_path / "a.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~mask
    assert not list(tmp_path.glob(".a.txt.*")), "no temporary file left behind"


def test_a_shipped_preset_name_wins_over_the_working_directory(tmp_path, monkeypatch):
    """A folder or a file named like a preset does not replace it; a path is a path only if it is
    a file; a folder is a one-line error."""
    from dbff.config import PRESET_DIR, load_yaml

    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()  # e.g. the output of `dbff demo --out demo`
    (tmp_path / "small").write_text("grid: {res_m: 0.5}\n")
    shipped = {name: yaml.safe_load((PRESET_DIR / f"{name}.yaml").read_text()) for name in ("demo", "small")}
    assert load_yaml("demo") == shipped["demo"]
    assert load_yaml("small") == shipped["small"]
    assert load_yaml("./small") == {"grid": {"res_m": 0.5}}  # a path names the local file
    with pytest.raises(InputError, match=r"--preset \./demo: is a folder, not a YAML file"):
        load_yaml("./demo")
    (tmp_path / "store.zarr").mkdir()
    with pytest.raises(InputError, match=r"--preset store.zarr: is a folder"):
        load_yaml("store.zarr")
    with pytest.raises(InputError, match=r"--preset nope/x.yaml: config file not found"):
        load_yaml("nope/x.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1,\n")
    with pytest.raises(InputError, match=r"bad.yaml: not valid YAML"):
        load_yaml("bad.yaml")


@dataclass
class Scalars:
    precision: Literal["auto", "32", "bf16-mixed"] = "auto"
    name: str = "x"
    lr: float = 2e-4


def test_yaml_scalars_are_read_as_meant():
    """``--set train.precision=32`` (YAML: the integer 32) and ``lr=1e-3`` (YAML 1.1: a string)."""
    cfg = from_dict(Scalars, apply_overrides({}, ["precision=32", "name=7", "lr=1e-3"]))
    assert cfg == Scalars(precision="32", name="7", lr=0.001)
    assert from_dict(Scalars, {"lr": "2.5E-2"}).lr == 0.025
    with pytest.raises(InputError, match=r"precision: 16 is not one of \['auto', '32', 'bf16-mixed'\]"):
        from_dict(Scalars, {"precision": 16})
    with pytest.raises(InputError, match=r"lr: expected a number, got 'fast'"):
        from_dict(Scalars, {"lr": "fast"})
    with pytest.raises(InputError, match=r"name: expected a string, got True"):
        from_dict(Scalars, {"name": True})


def test_an_override_that_is_not_yaml_is_one_line():
    with pytest.raises(InputError, match=r"override 'train.crop=\[strip': the value is not valid YAML"):
        apply_overrides({}, ["train.crop=[strip"])
