"""Pretrained weight files: where to find them, how to fetch them, and how to load them with every
key and shape checked.

The perceptual net (VGG16) and the FID feature extractor (InceptionV3) read the published files
under their standard names from an explicit path or the torch hub cache (the places ``torch.hub``
saves them). A file that is in neither is downloaded once from its published address
(:data:`PUBLISHED`) into the first cache folder, checked against the published checksum (the
sha256 prefix in its name, as torch.hub checks it) and renamed into place only then. Setting
``DBFF_OFFLINE=1`` (``dbff --offline``) refuses downloads; the messages say where to put the file.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

from dbff.errors import InputError

log = logging.getLogger(__name__)


def search_dirs() -> list[Path]:
    """Folders searched for a weight file by name, in order (see :func:`find_weights`)."""
    homes = []
    if os.environ.get("TORCH_HOME"):
        homes.append(Path(os.environ["TORCH_HOME"]).expanduser())
    if os.environ.get("XDG_CACHE_HOME"):  # torch.hub's own default when TORCH_HOME is unset
        homes.append(Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "torch")
    homes.append(Path.home() / ".cache" / "torch")
    dirs: list[Path] = []
    for home in homes:
        if home / "hub" / "checkpoints" not in dirs:
            dirs.append(home / "hub" / "checkpoints")
    return dirs


def find_weights(filename: str, explicit: str | os.PathLike | None = None) -> Path | None:
    """The weight file to load, or ``None`` when it is nowhere to be found.

    ``explicit`` (a file, or a folder holding ``filename``) wins and must exist; otherwise
    ``$TORCH_HOME/hub/checkpoints/<filename>``, then ``$XDG_CACHE_HOME/torch/hub/checkpoints/``,
    then ``~/.cache/torch/hub/checkpoints/<filename>``.
    """
    if explicit is not None:
        path = Path(explicit).expanduser()
        if path.is_dir():
            path = path / filename
        if not path.is_file():
            raise InputError(f"weights file {path}: not found (expected the published {filename})")
        return path
    for folder in search_dirs():
        path = folder / filename
        if path.is_file():
            return path
    return None


PUBLISHED = {
    "vgg16-397923af.pth": "https://download.pytorch.org/models/vgg16-397923af.pth",
    "weights-inception-2015-12-05-6726825d.pth":
        "https://github.com/toshas/torch-fidelity/releases/download/v0.2.0/weights-inception-2015-12-05-6726825d.pth",
    "pt_inception-2015-12-05-6726825d.pth":
        "https://github.com/mseitzer/pytorch-fid/releases/download/fid_weights/pt_inception-2015-12-05-6726825d.pth",
}
"""Where each weight file is published (torchvision; torch-fidelity and pytorch-fid for the FID
Inception, the same weights)."""
OFFLINE_ENV = "DBFF_OFFLINE"
DOWNLOAD_TIMEOUT_S = 30.0


def offline() -> bool:
    """Whether downloads are refused (``DBFF_OFFLINE`` set to 1 / true / yes)."""
    return os.environ.get(OFFLINE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def published_hash(filename: str) -> str:
    """The checksum a published file's name carries: the leading hex digits of its sha256
    (``vgg16-397923af.pth`` -> ``397923af``)."""
    m = re.search(r"-([0-9a-f]{6,})\.[a-z0-9]+$", filename)
    if not m:
        raise ValueError(f"{filename}: no published checksum in the name")
    return m.group(1)


def fetch(filename: str, url: str, folder: Path | None = None) -> Path:
    """Download ``url`` to ``folder/filename`` (default: the first cache folder) and keep it only if
    its sha256 starts with the checksum in ``filename``; a partial or wrong download leaves nothing.
    ``file://`` URLs work too (a local mirror)."""
    import hashlib
    import tempfile
    import urllib.request

    want = published_hash(filename)
    folder = folder or search_dirs()[0]
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / filename
    fd, tmp = tempfile.mkstemp(prefix=f".{filename}.", suffix=".part", dir=folder)
    digest = hashlib.sha256()
    try:
        log.info("downloading %s to %s", url, dst)
        with os.fdopen(fd, "wb") as f, urllib.request.urlopen(url, timeout=DOWNLOAD_TIMEOUT_S) as r:  # noqa: S310
            while chunk := r.read(1 << 20):
                digest.update(chunk)
                f.write(chunk)
        got = digest.hexdigest()
        if not got.startswith(want):
            raise InputError(f"weights file {filename}: the download from {url} has sha256 {got[:16]}..., not the "
                             f"published {want}...; it was not kept (a damaged download or another file)")
        os.replace(tmp, dst)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return dst


def find_or_fetch(filename: str, explicit: str | os.PathLike | None = None, url: str | None = None) -> Path | None:
    """:func:`find_weights`, then a download from the published address where downloads are
    allowed; ``None`` (with a warning saying where to put the file) when it is nowhere and cannot
    be fetched. A download whose checksum is wrong is an error."""
    path = find_weights(filename, explicit)
    if path is not None or explicit is not None:
        return path
    url = url or PUBLISHED.get(filename)
    if url is None:
        return None
    where = search_dirs()[0] / filename
    if offline():
        log.warning("%s not found and downloads are off (%s=1 / --offline): put the published file at %s", filename,
                    OFFLINE_ENV, where)
        return None
    import urllib.error

    try:
        return fetch(filename, url)
    except (urllib.error.URLError, OSError, TimeoutError) as e:
        log.warning("%s: could not download %s (%s); put the published file at %s", filename, url,
                    getattr(e, "reason", e), where)
        return None


def describe_search(filename: str) -> str:
    """Where :func:`find_weights` looked for ``filename``, for warnings and errors."""
    return f"{filename} in " + ", ".join(str(d) for d in search_dirs())


KeyMap = Callable[[str], str | None] | Mapping[str, str]


def load_checked(
    module: nn.Module,
    path: str | os.PathLike,
    *,
    prefix: str | None = None,
    key_map: KeyMap | None = None,
    strict: bool = True,
) -> list[str]:
    """Load ``path`` into ``module`` after checking that every key the module expects is present
    with the right shape; returns the file keys that were not used (sorted).

    ``prefix`` keeps only the file keys starting with it (e.g. ``"features."``, so a VGG16 file's
    ``classifier.*`` are left out); ``key_map`` renames file keys to module keys (a mapping, or a
    function returning ``None`` to drop a key). With ``strict``, file keys left after the filter and
    renaming that the module does not know are an error too. Loaded with
    ``torch.load(weights_only=True)``: a pickle with code in it is refused.
    """
    path = Path(path)
    raw = _read_state_dict(path)
    state, unused = _select(raw, prefix, key_map)
    expected = module.state_dict()
    extra = _check_keys(path, module, raw, state, expected)
    if extra and strict:
        raise InputError(
            f"weights file {path}: unexpected key {extra[0]!r} {tuple(state[extra[0]].shape)} "
            f"({len(extra)} in all) not in {type(module).__name__}"
        )
    module.load_state_dict({k: state[k] for k in expected}, strict=True)
    unused = sorted(unused + extra)
    log.info("loaded %s into %s (%d tensors, %d file keys unused)", path, type(module).__name__, len(expected), len(unused))
    return unused


def _read_state_dict(path: Path) -> Mapping[str, torch.Tensor]:
    """The tensors of a weight file (unwrapping a checkpoint's ``state_dict``), weights only."""
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise InputError(f"weights file {path}: not found") from exc
    except Exception as exc:  # unpickling errors come in many types; all mean "not a weight file"
        raise InputError(f"weights file {path}: cannot be read as a torch state_dict ({exc})") from exc
    if isinstance(raw, Mapping) and "state_dict" in raw and isinstance(raw["state_dict"], Mapping):
        raw = raw["state_dict"]  # checkpoints that wrap their weights (Lightning, some releases)
    if not isinstance(raw, Mapping) or not all(isinstance(v, torch.Tensor) for v in raw.values()):
        raise InputError(f"weights file {path}: expected a mapping of names to tensors, got {type(raw).__name__}")
    return raw


def _select(raw: Mapping[str, torch.Tensor], prefix: str | None, key_map: KeyMap | None) -> tuple[dict[str, torch.Tensor], list[str]]:
    """The file's tensors under the module's key names, and the file keys left out."""
    unused: list[str] = []
    state: dict[str, torch.Tensor] = {}
    for file_key, tensor in raw.items():
        key = None if prefix is not None and not file_key.startswith(prefix) else _rename(file_key, key_map)
        if key is None:
            unused.append(file_key)
        else:
            state[key] = tensor
    return state, unused


def _check_keys(path: Path, module: nn.Module, raw: Mapping[str, torch.Tensor], state: dict[str, torch.Tensor],
                expected: dict[str, torch.Tensor]) -> list[str]:
    """Every key the module expects is there with its shape; returns the file's extra keys (sorted)."""
    missing = [k for k in expected if k not in state]
    if missing:
        shown = ", ".join(f"{k!r} {tuple(expected[k].shape)}" for k in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise InputError(
            f"weights file {path}: missing key {shown}{more} expected by {type(module).__name__} "
            f"(the file has {len(raw)} keys, e.g. {', '.join(list(raw)[:3])})"
        )
    for key, want in expected.items():
        got = state[key]
        if tuple(got.shape) != tuple(want.shape):
            raise InputError(
                f"weights file {path}: key {key!r} has shape {tuple(got.shape)} in the file, "
                f"but {type(module).__name__} expects {tuple(want.shape)}"
            )
    return sorted(k for k in state if k not in expected)


def _rename(key: str, key_map: KeyMap | None) -> str | None:
    if key_map is None:
        return key
    if callable(key_map):
        return key_map(key)
    return key_map.get(key, key)
