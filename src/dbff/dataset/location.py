"""Where a store lives: a local folder, a ``file://`` URL, or any fsspec URL (``s3://``, ``gs://``,
``memory://``, ...), behind one small interface for the files the store keeps beside its arrays."""

from __future__ import annotations

import json
import os
import re
import shutil
import urllib.parse
import urllib.request
from pathlib import Path
from typing import TYPE_CHECKING

from dbff.config import atomic_write_text
from dbff.errors import InputError, MissingDependencyError

if TYPE_CHECKING:

    pass


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(path: str | Path) -> bool:
    """True for ``scheme://...`` strings (a :class:`~pathlib.Path` is always local)."""
    return isinstance(path, str) and bool(_URL.match(path))


def store_path(path: str | Path) -> Path | str:
    """A store path as the store uses it: a local :class:`~pathlib.Path`, or an fsspec URL string.

    ``file://`` URLs become local paths, so they get zarr's local store (atomic chunk writes) and
    need no fsspec; any other ``scheme://`` string stays a URL. Trailing slashes are dropped.
    """
    if not is_url(path):
        return Path(path)
    url = str(path).rstrip("/")
    parts = urllib.parse.urlsplit(url)
    if parts.scheme.lower() == "file":
        if parts.netloc not in ("", "localhost"):
            raise InputError(f"{url}: a file:// URL must name a local path (file:///abs/path), got host {parts.netloc!r}")
        return Path(urllib.request.url2pathname(parts.path))
    return url


class _LocalDir:
    """File operations on a local store folder."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def exists(self) -> bool:
        return self.path.exists()

    def is_file(self) -> bool:
        return self.path.exists() and not self.path.is_dir()

    def is_empty(self) -> bool:
        return self.path.is_dir() and not any(self.path.iterdir())

    def has(self, name: str) -> bool:
        return (self.path / name).exists()

    def read_text(self, name: str) -> str:
        return (self.path / name).read_text()

    def write_text(self, name: str, text: str) -> None:
        atomic_write_text(self.path / name, text)

    def remove(self) -> None:
        # Move it aside first (atomic), so a kill during the deletion never leaves a
        # half-deleted store at ``path`` that looks initialised.
        trash = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
        os.replace(self.path, trash)
        shutil.rmtree(trash)

    def remove_partials(self) -> int:
        n = 0
        for p in self.path.rglob("*.partial"):
            p.unlink(missing_ok=True)
            n += 1
        return n


class _RemoteDir:
    """File operations on a store behind an fsspec URL (object storage, memory://, ...)."""

    def __init__(self, url: str) -> None:
        try:
            import fsspec
        except ImportError as exc:
            raise MissingDependencyError(
                f"{url}: a store URL needs fsspec and the backend for its protocol "
                "(pip install fsspec s3fs for s3://, gcsfs for gs://, adlfs for az://)"
            ) from exc
        self.url = url
        try:
            self.fs, self.root = fsspec.core.url_to_fs(url)
        except (ImportError, ValueError) as exc:  # fsspec names the missing backend package
            raise MissingDependencyError(f"{url}: {exc}") from exc

    def _key(self, name: str) -> str:
        return f"{self.root}/{name}"

    def exists(self) -> bool:
        return bool(self.fs.exists(self.root))

    def is_file(self) -> bool:
        return bool(self.fs.isfile(self.root))

    def is_empty(self) -> bool:
        return self.fs.isdir(self.root) and not self.fs.ls(self.root, detail=False)

    def has(self, name: str) -> bool:
        return bool(self.fs.exists(self._key(name)))

    def read_text(self, name: str) -> str:
        return self.fs.cat_file(self._key(name)).decode()

    def write_text(self, name: str, text: str) -> None:
        self.fs.pipe_file(self._key(name), text.encode())  # one PUT: atomic on object stores

    def remove(self) -> None:
        # No atomic rename on object stores: first mark the store unfinished (so a kill during
        # the deletion leaves a store that the next run recreates), then delete everything.
        if self.has("zarr.json"):
            meta = json.loads(self.read_text("zarr.json"))
            meta.get("attributes", {}).pop("initialized", None)
            self.write_text("zarr.json", json.dumps(meta))
        self.fs.rm(self.root, recursive=True)

    def remove_partials(self) -> int:
        return 0  # fsspec writes each object whole: no temporary files


def where_of(path: Path | str) -> _LocalDir | _RemoteDir:
    return _RemoteDir(path) if isinstance(path, str) else _LocalDir(path)
