"""Source registry: each format registers a name, a ``guess(path) -> bool`` and an
``open(path, **options) -> Run``. ``open_run(path)`` picks the reader from the path; an unknown name
fails with the list of known ones."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from dbff.errors import InputError
from dbff.sources.base import PointFrame, Run, SensorStream, TimeSeries

__all__ = ["PointFrame", "Run", "SensorStream", "TimeSeries", "Source", "register", "sources", "open_run", "guess_source"]


@dataclass(frozen=True)
class Source:
    """A registered reader."""

    name: str
    description: str
    module: str
    """Module holding ``guess(path)`` and ``open_run(path, **options)``; imported on use."""
    config: str | None = None
    """``module:Class`` of the options dataclass (the reader's preset section), checked up front."""

    def _mod(self):
        return importlib.import_module(self.module)

    def guess(self, path: Path) -> bool:
        return bool(self._mod().guess(path))

    def open(self, path: Path, **options) -> Run:
        return self._mod().open_run(path, **options)


_REGISTRY: dict[str, Source] = {}


def register(name: str, description: str, module: str, config: str | None = None) -> None:
    """Register a reader module under ``name`` (``config``: its options class, ``module:Class``)."""
    _REGISTRY[name] = Source(name, description, module, config)


def sources() -> dict[str, Source]:
    """All registered readers by name."""
    return dict(_REGISTRY)


def guess_source(path: str | Path) -> Source:
    """The reader whose ``guess`` accepts ``path``; a clear error if none or the path is missing."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    for src in _REGISTRY.values():
        if src.guess(path):
            return src
    known = ", ".join(sorted(_REGISTRY))
    raise InputError(f"{path}: cannot tell which format this is; pass --source NAME (known: {known})")


def get_source(name: str) -> Source:
    """The reader registered as ``name``; an unknown name lists the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise InputError(f"unknown source {name!r}; known sources: {known}") from None


def open_run(path: str | Path, source: str | None = None, **options) -> Run:
    """Open a log as a :class:`Run`, with ``source`` forced or guessed from the path."""
    path = Path(path)
    src = get_source(source) if source else guess_source(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    return src.open(path, **options)


register("sim", "dbff's built-in off-road world (a folder written by `dbff simulate`)", "dbff.sources.sim.reader")
register("tartandrive", "TartanDrive 2.0 processed run folder (kitti/all_topics/<run>/)", "dbff.sources.tartandrive",
         "dbff.sources.tartandrive:TartanDriveConfig")
register("kitti", "KITTI odometry sequence folder (sequences/NN/ with velodyne/, calib.txt, times.txt)",
         "dbff.sources.kitti", "dbff.sources.kitti:KittiConfig")
register("folder", "plain folder: poses.txt/.csv + clouds/ with .npy/.ply/.pcd per frame", "dbff.sources.folder",
         "dbff.sources.folder:FolderConfig")
register("rosbag", "ROS log: a .bag, a folder of .bag files, a ROS2 bag folder, a .mcap or .db3 (pip install 'dbff[ros]')",
         "dbff.sources.rosbag", "dbff.sources.rosbag:RosbagConfig")
