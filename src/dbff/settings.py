"""The root config: one typed section per stage, checked whole before any command does work.

A preset (``dbff/configs/<name>.yaml``) or a YAML file, plus ``--set section.key=value``
overrides, becomes one :class:`DbffConfig`: ``grid``, ``sim``, ``mapper``, ``fusion``, ``store``,
``model`` / ``loss`` / ``train`` (one :class:`TrainConfig`), ``evaluate``, ``demo``, ``costs``,
``costmap``, ``cluster``, and each reader's own section (``folder:``, ``kitti:``, ...). Every
command builds it first (:func:`load_settings`), so an unknown key, a wrong type or a bad value
is a one-line error naming the field before any data is read or written, and writes it whole next
to its outputs. Constructors still take explicit arguments: the config stops at the factories.

This module and everything it imports are free of torch, so checking a config takes a fraction
of a second. That is why the sections of the torch-heavy stages (fusion, mapper, loss, training,
evaluation, costmap, clustering, demo) are defined in :mod:`dbff.sections`, and their modules
import them from there. The sections of light modules stay beside their code
(:class:`~dbff.grid.BevGrid`, :class:`~dbff.dataset.store.StoreConfig`,
:class:`~dbff.downstream.bandpower.CostConfig`, :class:`~dbff.sources.sim.SimConfig`, the readers' configs).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dbff.config import apply_overrides, from_dict, load_yaml, to_dict
from dbff.dataset.store import StoreConfig
from dbff.downstream.bandpower import CostConfig
from dbff.downstream.sections import ClusterConfig, CostmapConfig
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.sections import DemoConfig, EvalConfig, FusionConfig, MapperConfig, TrainConfig
from dbff.sources.sim.config import SimConfig

SECTIONS = ("grid", "sim", "mapper", "fusion", "store", "model", "loss", "train", "evaluate", "demo", "costs",
            "costmap", "cluster")
"""Pipeline sections of a preset; each registered reader may also have a section of its own
(``tartandrive:``, ``kitti:``, ``folder:``...) with its options. ``sim`` configures the
simulator, not its reader."""


@dataclass
class DbffConfig:
    """Every section of a preset, typed and checked (see the module docstring)."""

    grid: BevGrid = field(default_factory=BevGrid)
    sim: SimConfig = field(default_factory=SimConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    """The ``model:``, ``loss:`` and ``train:`` sections together."""
    evaluate: EvalConfig = field(default_factory=EvalConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    costs: CostConfig = field(default_factory=CostConfig)
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    readers: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Each reader's section (``folder:``, ``kitti:``, ...) as given; checked against the reader's
    config class, passed to it as options."""

    @classmethod
    def from_sections(cls, data: dict[str, Any]) -> DbffConfig:
        """Check and build every section of ``data`` (a loaded preset with overrides applied)."""
        from dbff.sources import sources

        readers = {n: s for n, s in sources().items() if n not in SECTIONS}
        known = [*SECTIONS, *sorted(readers)]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise InputError(f"config: unknown section {unknown[0]!r} (known: {', '.join(known)})")

        def section(name: str) -> dict[str, Any]:
            value = data.get(name)
            if value is None:
                return {}
            if not isinstance(value, dict):
                raise InputError(f"config: section {name!r} must be a mapping, got {value!r}")
            return dict(value)

        kw: dict[str, Any] = {
            name: from_dict(tp, section(name), name)
            for name, tp in (("grid", BevGrid), ("sim", SimConfig), ("mapper", MapperConfig), ("fusion", FusionConfig),
                             ("store", StoreConfig), ("evaluate", EvalConfig), ("demo", DemoConfig),
                             ("costs", CostConfig), ("costmap", CostmapConfig), ("cluster", ClusterConfig))
        }
        kw["train"] = TrainConfig.from_sections(section("model"), section("loss"), section("train"))
        kw["readers"] = {}
        for name, src in readers.items():
            options = section(name)
            if src.config:
                module, _, cls_name = src.config.partition(":")
                from_dict(getattr(importlib.import_module(module), cls_name), options, name)
            kw["readers"][name] = options
        return cls(**kw)

    def reader_options(self, name: str) -> dict[str, Any]:
        """The options of reader ``name`` (its own section; {} for ``sim``, whose section is the simulator's)."""
        return {} if name in SECTIONS else dict(self.readers.get(name, {}))

    def sections(self) -> dict[str, Any]:
        """Plain YAML-able data, one key per section (usable again as a preset)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "train":
                out.update(self.train.sections())
            elif f.name == "readers":
                out.update({k: to_dict(v) for k, v in self.readers.items() if v})
            else:
                out[f.name] = to_dict(getattr(self, f.name))
        return out


def load_settings(preset: str | Path | None = None, overrides: list[str] | None = None) -> DbffConfig:
    """The root config of a preset name or YAML file plus ``section.key=value`` overrides, checked
    whole (one-line :class:`InputError` for the first problem)."""
    return DbffConfig.from_sections(apply_overrides(load_yaml(preset), overrides))
