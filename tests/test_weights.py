"""Weight files: finding them, and loading the published VGG16 layout with keys and shapes checked."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from dbff.errors import InputError
from dbff.models.perceptual import VGG16_FILE, VGG16_RELU, VGG16Features, load_vgg16
from dbff.models.weights import find_weights, load_checked

# The keys and shapes of torchvision's vgg16-397923af.pth, written out by hand from the VGG16
# architecture (configuration D: 13 3x3 convs in 5 blocks of 2, 2, 3, 3, 3, max pools between, then
# three fully connected layers on the 512 x 7 x 7 pooled map), independent of dbff's module.
_CONVS = {  # features index: (out, in)
    0: (64, 3), 2: (64, 64),
    5: (128, 64), 7: (128, 128),
    10: (256, 128), 12: (256, 256), 14: (256, 256),
    17: (512, 256), 19: (512, 512), 21: (512, 512),
    24: (512, 512), 26: (512, 512), 28: (512, 512),
}
VGG16_PUBLISHED: dict[str, tuple[int, ...]] = {}
for _i, (_out, _in) in _CONVS.items():
    VGG16_PUBLISHED[f"features.{_i}.weight"] = (_out, _in, 3, 3)
    VGG16_PUBLISHED[f"features.{_i}.bias"] = (_out,)
VGG16_PUBLISHED.update({
    "classifier.0.weight": (4096, 25088), "classifier.0.bias": (4096,),
    "classifier.3.weight": (4096, 4096), "classifier.3.bias": (4096,),
    "classifier.6.weight": (1000, 4096), "classifier.6.bias": (1000,),
})


def write_published_vgg16(path: Path, seed: int = 0, drop: str | None = None,
                          reshape: tuple[str, tuple[int, ...]] | None = None) -> dict[str, torch.Tensor]:
    """Write a file with exactly the published VGG16 keys and shapes (random conv weights) and return
    its tensors. The classifier tensors are stride-0 views of one number, so the file holds only the
    convs' 14.7 M values (59 MB) instead of 528 MB; ``torch.load`` gives them back at full shape."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in VGG16_PUBLISHED.items():
        if reshape is not None and key == reshape[0]:
            shape = reshape[1]
        if key.startswith("classifier."):
            state[key] = torch.zeros(1).expand(*shape)
        else:
            state[key] = torch.randn(*shape, generator=gen) * 0.05
    if drop is not None:
        del state[drop]
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return state


@pytest.fixture
def torch_home(tmp_path, monkeypatch) -> Path:
    """An empty TORCH_HOME and HOME, so no real cache on this machine is seen."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    return tmp_path / "torch_home"


def test_vgg16_module_matches_published_layout():
    module = {k: tuple(v.shape) for k, v in VGG16Features().state_dict().items()}
    published_features = {k: v for k, v in VGG16_PUBLISHED.items() if k.startswith("features.")}
    assert module == published_features
    assert len(module) == 26  # 13 convs, weight + bias; no buffer leaks into the state_dict


def test_vgg16_relu_taps_have_vgg_widths_and_strides():
    net = VGG16Features(tuple(VGG16_RELU))
    feats = net(torch.rand(1, 3, 32, 48))
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 32, 48), (128, 16, 24), (256, 8, 12), (512, 4, 6), (512, 2, 3)]
    assert all(isinstance(net.features[i], nn.ReLU) for i in VGG16_RELU.values())
    assert not any(p.requires_grad for p in net.parameters())


def test_published_file_in_torch_home_loads(torch_home):
    path = torch_home / "hub" / "checkpoints" / VGG16_FILE
    state = write_published_vgg16(path)
    assert path.stat().st_size < 70e6  # the classifier views did not get materialised
    assert find_weights(VGG16_FILE) == path
    net = load_vgg16(find_weights(VGG16_FILE))
    loaded = net.state_dict()
    for key, tensor in loaded.items():
        assert torch.equal(tensor, state[key]), key


def test_wrong_shape_names_file_and_key(torch_home):
    path = torch_home / "hub" / "checkpoints" / VGG16_FILE
    write_published_vgg16(path, reshape=("features.7.weight", (128, 64, 3, 3)))
    with pytest.raises(InputError) as err:
        load_vgg16(path)
    msg = str(err.value)
    assert str(path) in msg and "features.7.weight" in msg
    assert "(128, 64, 3, 3)" in msg and "(128, 128, 3, 3)" in msg


def test_missing_key_names_file_and_key(torch_home):
    path = torch_home / "hub" / "checkpoints" / VGG16_FILE
    write_published_vgg16(path, drop="features.28.bias")
    with pytest.raises(InputError) as err:
        load_vgg16(path)
    assert str(path) in str(err.value) and "features.28.bias" in str(err.value)


def _tiny() -> nn.Module:
    return nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.Linear(4, 2))


def test_load_checked_strict_prefix_and_key_map(tmp_path):
    src = _tiny()
    path = tmp_path / "w.pth"
    torch.save({**{f"net.{k}": v for k, v in src.state_dict().items()}, "head.weight": torch.zeros(3)}, path)
    dst = _tiny()
    with pytest.raises(InputError, match="missing key '0.weight'"):
        load_checked(dst, path)
    rename = lambda k: k.removeprefix("net.") if k.startswith("net.") else None  # noqa: E731
    assert load_checked(dst, path, key_map=rename) == ["head.weight"]
    for key, tensor in dst.state_dict().items():
        assert torch.equal(tensor, src.state_dict()[key])
    with pytest.raises(InputError, match="unexpected key 'head.weight'"):
        load_checked(dst, path, key_map={f"net.{k}": k for k in src.state_dict()})  # head.* passes through
    assert load_checked(dst, path, prefix="net.", key_map=lambda k: k[4:]) == ["head.weight"]


def test_load_checked_refuses_what_is_not_a_state_dict(tmp_path):
    path = tmp_path / "bad.pth"
    torch.save({"a": 1}, path)
    with pytest.raises(InputError, match=str(path)):
        load_checked(_tiny(), path)
    path.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="cannot be read"):
        load_checked(_tiny(), path)


def test_find_weights_order_and_explicit_paths(torch_home, tmp_path, monkeypatch):
    assert find_weights(VGG16_FILE) is None
    home_file = tmp_path / "home" / ".cache" / "torch" / "hub" / "checkpoints" / VGG16_FILE
    home_file.parent.mkdir(parents=True)
    home_file.write_bytes(b"x")
    assert find_weights(VGG16_FILE) == home_file
    xdg_file = tmp_path / "xdg" / "torch" / "hub" / "checkpoints" / VGG16_FILE
    xdg_file.parent.mkdir(parents=True)
    xdg_file.write_bytes(b"x")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert find_weights(VGG16_FILE) == xdg_file
    hub_file = torch_home / "hub" / "checkpoints" / VGG16_FILE
    hub_file.parent.mkdir(parents=True)
    hub_file.write_bytes(b"x")
    assert find_weights(VGG16_FILE) == hub_file  # $TORCH_HOME first
    explicit = tmp_path / "elsewhere.pth"
    explicit.write_bytes(b"x")
    assert find_weights(VGG16_FILE, explicit) == explicit
    assert find_weights(VGG16_FILE, hub_file.parent) == hub_file  # a folder holding the file
    with pytest.raises(InputError, match="nowhere.pth"):
        find_weights(VGG16_FILE, tmp_path / "nowhere.pth")


# ---------------------------------------------------------------------- download where allowed


def _published(tmp_path: Path, name_stem: str, content: bytes) -> tuple[str, str]:
    """A "published" file on a local mirror: its name carries its real sha256 prefix, as the
    published files' names do; returns (file name, file:// URL)."""
    import hashlib

    name = f"{name_stem}-{hashlib.sha256(content).hexdigest()[:8]}.pth"
    mirror = tmp_path / "mirror"
    mirror.mkdir(exist_ok=True)
    (mirror / name).write_bytes(content)
    return name, (mirror / name).as_uri()


def test_a_missing_file_is_downloaded_once_checked_and_then_found(torch_home, tmp_path, monkeypatch):
    from dbff.models import weights

    monkeypatch.delenv("DBFF_OFFLINE")
    data = torch.zeros(3)
    buf = tmp_path / "w.pth"
    torch.save({"w": data}, buf)
    name, url = _published(tmp_path, "tiny", buf.read_bytes())
    got = weights.find_or_fetch(name, url=url)
    assert got == weights.search_dirs()[0] / name and got.read_bytes() == buf.read_bytes()
    assert not list(got.parent.glob("*.part"))
    (tmp_path / "mirror" / name).unlink()  # found in the cache from now on: no second download
    assert weights.find_or_fetch(name, url=url) == got


def test_a_download_with_the_wrong_checksum_is_refused_by_name_and_not_kept(torch_home, tmp_path, monkeypatch):
    from dbff.models import weights

    monkeypatch.delenv("DBFF_OFFLINE")
    name, url = _published(tmp_path, "tiny", b"the published bytes")
    (tmp_path / "mirror" / name).write_bytes(b"other bytes")  # the mirror now serves something else
    with pytest.raises(InputError, match=rf"weights file {name}: the download from file:.* not the published"):
        weights.find_or_fetch(name, url=url)
    assert not list(weights.search_dirs()[0].glob("*"))


def test_offline_or_unreachable_falls_back_saying_where_to_put_the_file(torch_home, tmp_path, monkeypatch, caplog):
    from dbff.models import weights

    name, url = _published(tmp_path, "tiny", b"bytes")
    with caplog.at_level("WARNING"):
        assert weights.find_or_fetch(name, url=url) is None  # DBFF_OFFLINE=1 (the suite's setting)
    assert "downloads are off" in caplog.text and str(weights.search_dirs()[0] / name) in caplog.text
    assert not (weights.search_dirs()[0] / name).exists()
    monkeypatch.delenv("DBFF_OFFLINE")
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert weights.find_or_fetch(name, url=(tmp_path / "nowhere.pth").as_uri()) is None
    assert "could not download" in caplog.text and "put the published file at" in caplog.text


def test_the_published_files_carry_their_checksums():
    from dbff.models import weights
    from dbff.models.inception import WEIGHT_FILES

    assert {VGG16_FILE, *WEIGHT_FILES} <= set(weights.PUBLISHED)
    assert weights.published_hash(VGG16_FILE) == "397923af"
    assert {weights.published_hash(f) for f in WEIGHT_FILES} == {"6726825d"}
    assert all(url.startswith("https://") and url.endswith(name) for name, url in weights.PUBLISHED.items())


def test_cli_offline_flag_sets_the_environment(monkeypatch):
    import os

    from typer.testing import CliRunner

    from dbff.cli import app

    monkeypatch.delenv("DBFF_OFFLINE")
    CliRunner().invoke(app, ["--offline", "show", "--help"])
    assert os.environ.get("DBFF_OFFLINE") == "1"
