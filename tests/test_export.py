"""Exported models (``dbff export``): onnxruntime and torch.export run the exported file, and their
outputs match the PyTorch model's on maps the check never saw; the written convention is the
one the model is fed by."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from conftest import fake_checkpoint, run_dbff
from dbff.dataset.tensors import model_input
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.layers import BevLayers
from dbff.models import create_model, proximal_px_for

# Exports are shared between tests (the `exported` fixture): one test worker runs them all.
pytestmark = pytest.mark.xdist_group("export")

ort = pytest.importorskip("onnxruntime", reason="the export extra is not installed")

# 64 x 96 cells at 25 cm: a 16 m forward by 24 m lateral map; Bayes-UNet/e2's proximal 6 m is 24 columns.
GRID = BevGrid(length_m=24.0, width_m=16.0, res_m=0.25, proximal_m=6.0)


def _model(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    kw = {"proximal_px": proximal_px_for(GRID.proximal_cols)} if name.startswith("bayes") else {}
    return create_model(name, base_channels=4, **kw).eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``exported(name)``: (model, checkpoint, export result) of one ONNX export per model, shared
    by the tests that only read the files (exporting Bayes-UNet/e2 takes half a minute on 2 cores)."""
    from dbff.inference.export import export_model

    done: dict[str, tuple] = {}

    def get(name: str) -> tuple:
        if name not in done:
            d = tmp_path_factory.mktemp(f"export-{name}")
            model = _model(name)
            ckpt = fake_checkpoint(d / "m.ckpt", model, GRID)
            done[name] = (model, ckpt, export_model(ckpt, d / "out"))
        return done[name]

    return get


def _unseen_map() -> tuple[BevLayers, torch.Tensor]:
    """A map unlike the exporter's check input: uniform noise, random masks, seed 99."""
    g = torch.Generator().manual_seed(99)
    rows, cols = GRID.shape
    layers = BevLayers(torch.rand(3, rows, cols, generator=g), torch.randn(rows, cols, generator=g) * 0.8,
                       torch.rand(rows, cols, generator=g) < 0.4, torch.rand(rows, cols, generator=g) < 0.6)
    return layers, model_input(layers)


@pytest.mark.parametrize("name", ["unet", "unet-e2", "bayes-unet-e2"])
def test_onnx_export_runs_in_onnxruntime_like_pytorch(name, exported):
    model, _, done = exported(name)
    out = done.path.parent
    assert done.path.name == "model.onnx" and out.name == "out"
    layers, x = _unseen_map()
    sess = ort.InferenceSession(str(done.path), providers=["CPUExecutionProvider"])
    (y,) = sess.run(None, {"x": x.numpy()})
    with torch.no_grad():
        ref = model(x).numpy()
    assert y.shape == ref.shape == (1, 4, *GRID.shape)
    assert 0.01 < np.abs(ref).max() < 100  # a sane model, so 1e-4 means something
    assert np.abs(y - ref).max() <= 1e-4, np.abs(y - ref).max()
    c = json.loads((out / "model.json").read_text())
    assert c == json.loads(json.dumps(done.convention))
    assert c["input"]["shape"] == [1, 6, *GRID.shape] and c["output"]["shape"] == [1, 4, *GRID.shape]
    assert c["sha256"] == hashlib.sha256(done.path.read_bytes()).hexdigest()
    assert c["model"] == name and c["check"]["passed"] and c["check"]["max_abs_diff"] <= 1e-4
    assert [i.name for i in sess.get_inputs()] == ["x"] and [o.name for o in sess.get_outputs()] == ["y"]
    assert "float32 [1, 6, 64, 96]" in (out / "README.md").read_text()


def test_stable_group_norm_is_group_norm():
    """The export's spelled-out GroupNorm against torch's, on a map-sized group with an offset
    (where a one-pass variance would cancel badly)."""
    from dbff.inference.export import StableGroupNorm, for_export

    gn = torch.nn.GroupNorm(2, 4)
    with torch.no_grad():
        gn.weight.copy_(torch.tensor([0.5, 1.0, 2.0, -1.0]))
        gn.bias.copy_(torch.tensor([0.1, 0.0, -0.2, 0.3]))
    x = torch.randn(1, 4, 300, 400, generator=torch.Generator().manual_seed(0)) * 0.1 + 20.0
    with torch.no_grad():
        want = torch.nn.functional.group_norm(x.double(), 2, gn.weight.double(), gn.bias.double(), gn.eps)
        assert (StableGroupNorm(gn)(x).double() - want).abs().max() < 2e-4
    model = for_export(_model("unet"))
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in model.modules())
    assert any(isinstance(m, StableGroupNorm) for m in model.modules())


def test_the_documented_encoding_is_the_models_input():
    """model.json's formulas, applied by hand in numpy, give exactly what the model is fed."""
    layers, x = _unseen_map()
    rgb, h = layers.rgb.numpy(), layers.height_m.numpy()
    ms, ml = layers.mask_stereo.numpy().astype(np.float32), layers.mask_lidar.numpy().astype(np.float32)
    by_hand = np.concatenate([(2 * rgb - 1) * ms, (h / 2.0 * ml)[None], ms[None], ml[None]])[None]
    assert np.array_equal(x.numpy(), by_hand.astype(np.float32))


def test_onnx_completer_completes_like_the_pytorch_completer(exported):
    from dbff.inference.export import OnnxCompleter
    from dbff.inference.predict import Completer

    _, ckpt, done = exported("bayes-unet-e2")
    layers, _ = _unseen_map()
    got, want = OnnxCompleter(done.path)(layers), Completer.from_checkpoint(ckpt, precision="32")(layers)
    assert got.rgb_u8.shape == want.rgb_u8.shape == (3, *GRID.shape)
    assert (got.rgb_u8.int() - want.rgb_u8.int()).abs().max() <= 1
    assert (got.height_m - want.height_m).abs().max() <= 2e-4
    assert OnnxCompleter(done.path).grid == GRID.to_dict()
    with pytest.raises(InputError, match="exported for input"):
        OnnxCompleter(done.path)(BevLayers(layers.rgb[:, :32], layers.height_m[:32], layers.mask_stereo[:32],
                                           layers.mask_lidar[:32]))


@pytest.mark.parametrize("name", ["bayes-unet-e2"])
def test_an_uncertainty_head_is_exported_as_a_second_output(name, tmp_path, exported):
    from dbff.inference.export import OnnxCompleter, export_model
    from dbff.inference.predict import Completer

    torch.manual_seed(0)
    kw = {"proximal_px": proximal_px_for(GRID.proximal_cols)} if name.startswith("bayes") else {}
    model = create_model(name, base_channels=4, uncertainty=True, **kw).eval()
    torch.nn.init.normal_(model.scale_head.out.weight, std=0.3)  # an untrained head's log-scale is one constant
    ckpt = fake_checkpoint(tmp_path / "m.ckpt", model, GRID)
    done = export_model(ckpt, tmp_path / "out")
    layers, x = _unseen_map()
    sess = ort.InferenceSession(str(done.path), providers=["CPUExecutionProvider"])
    y, log_b = sess.run(["y", "log_b"], {"x": x.numpy()})
    with torch.no_grad():
        ref_y, ref_lb = (t.numpy() for t in model.forward_with_scale(x))
    assert ref_lb.std() > 0.05  # the scale varies across cells, so matching it means something
    assert np.abs(y - ref_y).max() <= 1e-4 and np.abs(log_b - ref_lb).max() <= 1e-4
    c = done.convention
    assert c["uncertainty"]["name"] == "log_b" and c["uncertainty"]["shape"] == [1, 4, *GRID.shape]
    assert c["check"]["log_b"]["max_abs_diff"] <= 1e-4 and "log_b" in (tmp_path / "out" / "README.md").read_text()
    # The ONNX completer's uncertainty is the PyTorch completer's, and takes the same calibration.
    onnx, torch_c = OnnxCompleter(done.path), Completer.from_checkpoint(ckpt, precision="32")
    got, want = onnx(layers), torch_c(layers)
    assert onnx.has_uncertainty and got.uncertainty.shape == (4, *GRID.shape)
    assert torch.allclose(got.uncertainty, want.uncertainty, rtol=2e-4, atol=0)
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps({"scale": {"rgb": 2.0, "height": 0.5}}))
    again = onnx.load_calibration(cal)(layers)
    assert torch.allclose(again.uncertainty[:3], 2.0 * got.uncertainty[:3])
    assert torch.allclose(again.uncertainty[3], 0.5 * got.uncertainty[3])
    # A model without the head has no second output, and no calibration to take.
    plain = exported(name)[2]
    assert "uncertainty" not in plain.convention and not OnnxCompleter(plain.path).has_uncertainty
    with pytest.raises(InputError, match="no uncertainty head"):
        OnnxCompleter(plain.path).load_calibration(cal)
    # torch.export returns both outputs too.
    prog = torch.export.load(str(export_model(ckpt, tmp_path / "pt2", fmt="pt2").path)).module()
    with torch.no_grad():
        py, plb = prog(x)
    assert np.abs(plb.numpy() - ref_lb).max() <= 1e-5 and np.abs(py.numpy() - ref_y).max() <= 1e-5


def test_pt2_export_loads_without_dbff_and_matches(tmp_path):
    from dbff.inference.export import export_model

    model = _model("bayes-unet-e2")
    done = export_model(fake_checkpoint(tmp_path / "m.ckpt", model, GRID), tmp_path / "out", fmt="pt2")
    prog = torch.export.load(str(done.path)).module()
    _, x = _unseen_map()
    with torch.no_grad():
        assert torch.allclose(prog(x), model(x), atol=1e-5, rtol=0)
    assert done.convention["format"] == "pt2" and "torch.export.load" in (tmp_path / "out" / "README.md").read_text()


def test_a_failed_check_writes_nothing(tmp_path, monkeypatch):
    from dbff.inference import export

    ckpt = fake_checkpoint(tmp_path / "m.ckpt", _model("unet"), GRID)
    real = export._run_exported
    monkeypatch.setattr(export, "_run_exported", lambda p, f, x, n: (lambda ys, t: ([ys[0] + 1e-3, *ys[1:]], t))(*real(p, f, x, n)))
    with pytest.raises(InputError, match="differs from PyTorch by 0.001"):
        export.export_model(ckpt, tmp_path / "out")
    assert not any((tmp_path / "out").iterdir())


def test_export_errors_name_the_problem(tmp_path, monkeypatch, exported):
    import builtins

    from dbff.inference.export import OnnxCompleter, export_model

    ckpt = fake_checkpoint(tmp_path / "m.ckpt", _model("unet"), GRID)
    with pytest.raises(InputError, match="unknown format 'tflite'"):
        export_model(ckpt, tmp_path / "o", fmt="tflite")
    with pytest.raises(InputError, match=r"shape must be two sizes"):
        export_model(ckpt, tmp_path / "o", shape=(4, 4))
    onnx_file = exported("unet")[2].path
    real_import = builtins.__import__

    def no_onnxruntime(name, *a, **k):
        if name == "onnxruntime":
            raise ImportError("No module named 'onnxruntime'", name="onnxruntime")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_onnxruntime)
    with pytest.raises(InputError, match=r"onnxruntime is missing\): pip install 'dbff\[export\]'"):
        export_model(ckpt, tmp_path / "o")
    with pytest.raises(InputError, match=r"running an ONNX model needs onnxruntime"):
        OnnxCompleter(onnx_file)


def test_export_command(tmp_path):
    ckpt = fake_checkpoint(tmp_path / "m.ckpt", _model("unet-e2"), GRID)
    res = run_dbff("export", ckpt, "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"model.onnx", "model.json", "README.md"}
    assert "largest difference from PyTorch" in " ".join((res.stderr + res.stdout).split())  # rich wraps lines
    bad = run_dbff("export", tmp_path / "missing.ckpt")
    assert bad.returncode == 2 and "missing.ckpt" in bad.stderr and "Traceback" not in bad.stderr
