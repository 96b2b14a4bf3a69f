"""The dataset store: (input, label) BEV pairs in a zarr v3 group, idempotent and resumable.

Layout (``N`` samples, maps ``H x W`` = ``(lateral rows, forward cols)``, see :mod:`dbff.grid`;
the layers, their units and their stored names are the schema of :mod:`dbff.layers`)::

    input/rgb           (N, 3, H, W) uint8    field rgb_u8
    input/height_mm     (N, H, W)    int16    field height_m in millimetres relative to the ego z; 0 where unobserved
    input/count_stereo  (N, H, W)    uint16   points per cell, saturated at 65535 (field mask_stereo: count > 0)
    input/count_lidar   (N, H, W)    uint16   (field mask_lidar: count > 0)
    label/...           the same four arrays
    truth/rgb, truth/height_mm, truth/cls     simulated runs only (cls uint8; height -32768 = NaN)
    meta/time (N,) float64 s, meta/pose (N, 7) float64 x y z qx qy qz qw (estimated),
    meta/pose_true (N, 7) (NaN without truth), meta/yaw (N,) float64 rad, meta/speed (N,) float32
    m/s, meta/frame_index (N,) int64 (clock index), meta/run_index (N,) int32
    complete            (N,) bool     written LAST for each sample

Formats 2 and 3 (the default: each chunk's observed colour and height packed first) store these
arrays; format 1 (``store.format: 1``, every store written before format 2) stores ``height`` as
float32 metres and the masks as bool arrays. :mod:`dbff.dataset.layout` says what each format
stores and what the height's fixed point costs (at most 0.5 mm); all read back as the same fields.

Root attributes hold the grid, the mapper, fusion and store configs, the run names (``runs``; a
sample's run is ``runs[meta/run_index]``), a fingerprint of the sample plan, the dbff version and
the format version. The effective config is also written as YAML inside the store folder,
``<store>/config.yaml``, so it travels with the data.

Chunks (flat file names, ``<array>/c.<i>.<j>...``): one sample per chunk along N, so separate
writers (zarr 3 has no synchronizers) never share a chunk; map layers are chunked by
``rows_per_chunk`` lateral rows x the full forward width, so a strip (all 30 m forward, a few
metres lateral) reads only a few chunks. Completeness is the ``complete`` flag, written last.
Every chunk of a sample is written, even one that holds only the fill value (root attribute
``every_chunk_written``), so a missing chunk file of a complete sample means damage, never "all
zeros": on a local store, readers (:meth:`DatasetStore.check_chunks`) refuse such samples by name
and ``dbff generate`` rewrites them (:meth:`DatasetStore.repair`). Chunk files are written
atomically by zarr (temporary file + rename), so a killed writer leaves no torn chunk; a sample
without its flag is rewritten in full on the next run. A chunk that cannot be decoded is reported
with its store, sample and array.

Paths: a local folder, a ``file://`` URL (taken as the local folder), or any other fsspec URL
(``s3://bucket/data.zarr``, ``gs://...``, ``memory://...``) when fsspec and the backend for that
protocol (s3fs, gcsfs, ...) are installed; credentials come from the backend's usual environment
and config files. Object stores write each chunk as one PUT, so a killed writer leaves no torn
chunk there either.

Several writers: each sample's arrays (maps, metadata, flag) live in chunks of their own, so
processes writing distinct slots never touch the same file. zarr's local store writes each chunk to
``<chunk>.<uuid4>.partial`` and renames it, so temporary names never collide either; a killed
writer leaves its ``*.partial`` files behind, and :meth:`DatasetStore.remove_partials` deletes
them. It must only run while no writer is active (it cannot tell a live writer's temporary file
from a dead one's): :meth:`DatasetStore.open_or_create` calls it before generation starts, and the
Ray driver (:mod:`dbff.fusion.distributed`) calls it again after every worker has stopped; workers open
the store with :meth:`DatasetStore.open`, which never deletes anything.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NoReturn, Protocol

import numpy as np
import yaml

import dbff
from dbff.config import to_dict
from dbff.dataset.damage import StoreChecks
from dbff.dataset.layout import (  # noqa: F401 (StoreConfig: re-exported)
    DERIVED,
    FORMAT_VERSION,
    FORMAT_VERSIONS,
    META,
    StoreConfig,
    StoredLayer,
    block_rows,
    clear_for_create,
    create_arrays,
    is_unfinished,
    layer_arrays,
    pack,
    plan_fingerprint,
    refuse_difference,
    stored_layers,
    unpack,
)
from dbff.dataset.location import store_path, where_of
from dbff.errors import InputError
from dbff.grid import BevGrid
from dbff.layers import MAP_LAYERS, TRUTH_LAYERS, Layer, check_layers

if TYPE_CHECKING:
    import zarr

    from dbff.sections import FusionConfig, MapperConfig

log = logging.getLogger(__name__)


@dataclass
class SampleMeta:
    """Per-sample metadata."""

    run_index: int
    frame_index: int
    """Clock index of the sample in its run (its id together with the run name)."""
    time: float
    """Sample time (s)."""
    pose: np.ndarray
    """``(7,)`` estimated pose at ``time``: x y z (m) qx qy qz qw."""
    yaw: float
    """Ego-frame heading (rad)."""
    speed: float
    """Estimated speed (m/s)."""
    pose_true: np.ndarray
    """``(7,)`` true pose (NaN without truth)."""


@dataclass
class SampleRecord:
    """Everything written for one sample: layers as numpy arrays keyed by field name (:mod:`dbff.layers`)."""

    slot: int
    input: dict[str, np.ndarray]
    label: dict[str, np.ndarray]
    truth: dict[str, np.ndarray] | None
    meta: SampleMeta


class PlannedSample(Protocol):
    """What the store needs of a planned sample (:class:`dbff.fusion.plan.SamplePlan` is one): its
    slot and identity, for the plan's fingerprint."""

    slot: int
    run_name: str
    index: int
    """Clock index in its run."""
    t: float
    t_start: float
    t_end: float


def _jsonable(x: Any) -> Any:
    """Config data as plain JSON (tuples to lists), for comparing with stored attributes."""
    return json.loads(json.dumps(to_dict(x)))


RUN_PATHS_ATTR = "run_paths"
"""Root attribute listing the source path of each run (written by ``dbff generate``)."""


class DatasetStore(StoreChecks):
    """A zarr v3 group of (input, label) pairs; see the module docstring for the layout."""

    def __init__(self, path: Path | str, group: zarr.Group) -> None:
        self.path = store_path(path)
        """Local folder, or fsspec URL (see :func:`store_path`)."""
        self.group = group
        attrs = dict(group.attrs)
        self.attrs = attrs
        self.grid = BevGrid(**attrs["grid"])
        self.run_names: list[str] = list(attrs["runs"])
        self.n = int(attrs["n_samples"])
        self.with_truth = bool(attrs["with_truth"])
        self.format = int(attrs.get("format_version", 1))
        """Format version (:mod:`dbff.dataset.layout`): how the layers lie on disk."""
        sources = dict(attrs.get("mapper", {}))
        self._stored = {"input": stored_layers(self.format, MAP_LAYERS, sources),
                        "label": stored_layers(self.format, MAP_LAYERS, sources),
                        "truth": stored_layers(self.format, TRUTH_LAYERS)}
        # Format 3 packs its layers in blocks of one chunk's rows.
        self._block = min(StoreConfig(**attrs["store"]).rows_per_chunk if self.format >= 3 else 1, self.grid.shape[0])
        self._arrays: dict[str, zarr.Array] = {}

    @property
    def identity(self) -> str:
        """This store's own id (made at creation, so a store regenerated at the same path has another
        one); stores from before it use their plan's fingerprint and run names."""
        uid = self.attrs.get("store_uid")
        if uid:
            return str(uid)
        return hashlib.sha256(json.dumps([self.attrs.get("plan_sha256"), self.run_names]).encode()).hexdigest()[:32]

    @property
    def run_paths(self) -> list[str]:
        """Where each run was read from (``dbff generate`` records it; empty when not recorded)."""
        return list(self.attrs.get(RUN_PATHS_ATTR, []))

    def record_run_paths(self, paths: Sequence[str | Path]) -> None:
        """Record where each run came from (one per run, in store order), so figures and cost
        labels can go back to the raw points. The store must be open for writing."""
        if len(paths) != len(self.run_names):
            raise InputError(f"{self.path}: {len(paths)} run paths for {len(self.run_names)} runs")
        value = [str(Path(p).resolve()) for p in paths]
        self.group.attrs[RUN_PATHS_ATTR] = value
        self.attrs[RUN_PATHS_ATTR] = value

    def array(self, name: str) -> zarr.Array:
        """One array by path (e.g. ``input/rgb``), opened once per store object."""
        a = self._arrays.get(name)
        if a is None:
            a = self.group[name]
            if self.attrs.get("every_chunk_written"):
                # Runtime setting, not stored in the array's metadata: set it on every open.
                a = a.with_config({"write_empty_chunks": True})
            self._arrays[name] = a
        return a

    # ------------------------------------------------------------------------------ create / open

    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        plan: Sequence[PlannedSample],
        run_names: Sequence[str],
        grid: BevGrid,
        mapper_cfg: MapperConfig,
        fusion_cfg: FusionConfig,
        store_cfg: StoreConfig = StoreConfig(),
        with_truth: bool = False,
        overwrite: bool = False,
    ) -> DatasetStore:
        """Create an empty store with the sample axis preallocated for ``plan``.

        ``path``: a local folder or an fsspec URL (module docstring). An existing dbff store is
        replaced only with ``overwrite``; any other existing, non-empty path is refused.
        """
        import zarr

        path = store_path(path)
        where = where_of(path)
        clear_for_create(path, where, overwrite)
        n = len(plan)
        H, W = grid.shape
        # The format version goes in with the group's first write: a store killed from here on is
        # recognisably a dbff store still being created (``initialized`` comes last) and is recreated.
        root = zarr.open_group(str(path), mode="w", zarr_format=3, attributes={"format_version": store_cfg.format})
        create_arrays(root, n, grid, store_cfg, with_truth, _jsonable(mapper_cfg))
        attrs = {
            "format_version": store_cfg.format,
            "dbff_version": dbff.__version__,
            "grid": grid.to_dict(),
            "mapper": _jsonable(mapper_cfg),
            "fusion": _jsonable(fusion_cfg),
            "store": _jsonable(store_cfg),
            "runs": list(run_names),
            "n_samples": n,
            "with_truth": bool(with_truth),
            "plan_sha256": plan_fingerprint(plan),
            "every_chunk_written": True,
            "store_uid": uuid.uuid4().hex,
        }
        root.attrs.update(attrs)
        # Only the config sections, so the file doubles as a preset (``--preset <store>/config.yaml``);
        # versions and run names are in the root attributes.
        sections = {"grid": grid, "mapper": mapper_cfg, "fusion": fusion_cfg, "store": store_cfg}
        where.write_text("config.yaml", yaml.safe_dump(to_dict(sections), sort_keys=False))
        # Set last: a store killed while being created is recognisably unfinished and recreated.
        root.attrs["initialized"] = True
        log.info("%s: created for %d samples of %d x %d", path, n, H, W)
        return cls(path, zarr.open_group(str(path), mode="r+"))

    @classmethod
    def open(cls, path: str | Path, mode: Literal["r", "r+"] = "r") -> DatasetStore:
        """Open an existing store (read-only by default)."""
        import zarr

        path = store_path(path)
        if not where_of(path).has("zarr.json"):
            raise InputError(f"{path}: not a dataset store (no zarr.json)")
        try:
            group = zarr.open_group(str(path), mode=mode)
        except Exception as exc:  # zarr raises several types for a damaged group
            raise InputError(f"{path}: cannot open as a zarr v3 group: {exc}") from exc
        attrs = dict(group.attrs)
        if attrs.get("format_version") not in FORMAT_VERSIONS or not attrs.get("initialized"):
            versions = " or ".join(map(str, FORMAT_VERSIONS))
            raise InputError(
                f"{path}: not a complete dbff dataset store (format_version "
                f"{attrs.get('format_version')!r}, expected {versions})"
            )
        store = cls(path, group)
        where = where_of(path)
        missing = [n for n in store.array_names() if not where.has(f"{n}/zarr.json")]
        if missing:
            raise InputError(f"{path}: damaged store: array {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''} "
                             "is missing; regenerate it (`dbff generate ... --overwrite`)")
        return store

    @classmethod
    def open_or_create(cls, path: str | Path, *, plan: Sequence[PlannedSample], run_names: Sequence[str], grid: BevGrid,
                       mapper_cfg: MapperConfig, fusion_cfg: FusionConfig, store_cfg: StoreConfig = StoreConfig(),
                       with_truth: bool = False, overwrite: bool = False) -> DatasetStore:
        """Resume an existing store with the same plan and configs (in the format it was made in), or create one.

        A store with a different grid, config or plan is refused (naming what differs) unless
        ``overwrite``, which replaces it.
        """
        path = store_path(path)
        kwargs = dict(plan=plan, run_names=run_names, grid=grid, mapper_cfg=mapper_cfg,
                      fusion_cfg=fusion_cfg, store_cfg=store_cfg, with_truth=with_truth)
        if overwrite or not where_of(path).exists() or is_unfinished(path):
            return cls.create(path, overwrite=True, **kwargs)
        store = cls.open(path, mode="r+")
        want = {
            "grid": grid.to_dict(),
            "mapper": _jsonable(mapper_cfg),
            "fusion": _jsonable(fusion_cfg),
            "store": _jsonable(store_cfg),
            "runs": list(run_names),
            "n_samples": len(plan),
            "with_truth": bool(with_truth),
            "plan_sha256": plan_fingerprint(plan),
        }
        # A store from before an option: its arrays decide. Formats 2 and 3 hold the same values: each resumes in its own.
        same = {store.format, store_cfg.format} <= {2, 3}
        stored = {**store.attrs, "store": {k: v for k, v in store.attrs.get("store", {}).items() if not (same and k == "format")}}
        want["store"] = {k: v for k, v in want["store"].items() if k in stored["store"]}
        if same and store.format != store_cfg.format:
            log.info("%s: resumes in its own format %d (store.format %d is for new stores)", path, store.format, store_cfg.format)
        refuse_difference(path, stored, want)
        store.remove_partials()
        store.repair()
        return store

    def remove_partials(self) -> int:
        """Delete the temporary chunk files (``*.partial``) that killed writers left behind;
        returns how many. Only while no writer is active: a live writer's temporary file would be
        deleted under it (its rename then fails). See the module docstring."""
        n = where_of(self.path).remove_partials()
        if n:
            log.info("%s: removed %d temporary files left by an interrupted writer", self.path, n)
        return n

    # ------------------------------------------------------------------------------- read / write

    def complete_mask(self) -> np.ndarray:
        """``(N,)`` bool: which samples are completely written."""
        return np.asarray(self.array("complete")[:], dtype=bool)

    def warn_if_unfinished(self, what: str) -> int:
        """Log that ``what`` (e.g. "training") uses only the complete samples of a store whose
        generation did not finish; returns how many samples are missing."""
        missing = int(self.n - self.complete_mask().sum())
        if missing:
            log.warning("%s: %d of %d samples are not generated (an unfinished `dbff generate`; rerun it to complete "
                        "the store); %s uses the %d complete ones", self.path, missing, self.n, what, self.n - missing)
        return missing

    def complete_indices(self) -> np.ndarray:
        """Slots of the complete samples, ascending."""
        return np.flatnonzero(self.complete_mask())

    def write_sample(self, rec: SampleRecord) -> None:
        """Write every array of one sample, then (last) set its complete flag."""
        from zarr.core.sync import sync

        if not 0 <= rec.slot < self.n:
            raise IndexError(f"{self.path}: slot {rec.slot} out of range [0, {self.n})")
        H, W = self.grid.shape
        values: dict[str, Any] = {}
        sections = [("input", rec.input, MAP_LAYERS), ("label", rec.label, MAP_LAYERS)]
        if self.with_truth:
            if rec.truth is None:
                raise ValueError(f"{self.path}: store has truth layers but sample {rec.slot} has none")
            sections.append(("truth", rec.truth, TRUTH_LAYERS))
        for section, arrays, layers in sections:
            where = f"{self.path}: sample {rec.slot}: {section}"
            checked = check_layers(arrays, layers, H, W, where)
            for sl in self._stored[section]:
                if sl.array is not None:
                    value = sl.encode(checked[sl.layer.name], f"{where}/{sl.layer.name}")
                    if sl.packed_by:
                        value = pack(value, sl.cells(checked), self._block, f"{where}/{sl.layer.name}")
                    values[f"{section}/{sl.array}"] = value
                else:  # derived on reading: refuse a mask the count would not give back
                    count = DERIVED[sl.layer.name]
                    differ = int(np.count_nonzero(checked[sl.layer.name] != (checked[count] > 0)))
                    if differ:
                        raise ValueError(f"{where}/{sl.layer.name}: differs from {count} > 0 in {differ} cell(s); a "
                                         f"format-{self.format} store derives it from the count (store.format: 1 stores both)")
        m = rec.meta
        meta = {
            "time": m.time, "pose": np.asarray(m.pose, np.float64), "pose_true": np.asarray(m.pose_true, np.float64),
            "yaw": m.yaw, "speed": m.speed, "frame_index": m.frame_index, "run_index": m.run_index,
        }
        values.update({f"meta/{k}": v for k, v in meta.items()})
        # All arrays concurrently on zarr's event loop (chunks compress and write in parallel);
        # the flag only after every one of them has landed.
        targets = [(self.array(k).async_array, v) for k, v in values.items()]

        async def write_all() -> None:
            await asyncio.gather(*(a.setitem(rec.slot, v) for a, v in targets))

        sync(write_all())
        self.array("complete")[rec.slot] = True

    def read_layers(self, section: str, slot: int, rows: slice = slice(None), cols: slice = slice(None)) -> dict[str, np.ndarray]:
        """The layers of ``section`` (input, label, truth) of one sample, cropped, keyed by field name."""
        return self.read_sections((section,), slot, rows, cols)[section]

    def read_sections(self, sections: Sequence[str], slot: int, rows: slice = slice(None),
                      cols: slice = slice(None)) -> dict[str, dict[str, np.ndarray]]:
        """:meth:`read_layers` of several sections of one sample at once: every array is read
        concurrently on zarr's event loop (one round trip instead of one per array, which is what a
        training strip spends most of its time on), then decoded. A chunk that cannot be read names
        the store, sample and array."""
        from zarr.core.sync import sync

        wanted = [(section, sl) for section in sections for sl in self._stored[section] if sl.array is not None]
        # A packed section is read in whole chunks (full width), unpacked, then cropped.
        packed = {section for section, sl in wanted if sl.packed_by}
        blocks, inside = block_rows(rows, self.grid.shape[0], self._block)
        where = {s: (blocks, slice(None)) if s in packed else (rows, cols) for s in sections}
        selections = [(slot, slice(None), *where[s]) if sl.layer.channels else (slot, *where[s]) for s, sl in wanted]
        arrays = [self.array(f"{section}/{sl.array}").async_array for section, sl in wanted]

        async def read_all() -> list[Any]:
            return await asyncio.gather(*(a.getitem(sel) for a, sel in zip(arrays, selections)), return_exceptions=True)

        got = sync(read_all())
        out: dict[str, dict[str, np.ndarray]] = {section: {} for section in sections}
        for (section, sl), value in zip(wanted, got):
            if isinstance(value, BaseException):
                if not isinstance(value, Exception):
                    raise value
                self._read_error(f"{section}/{sl.array}", slot, value)
            out[section][sl.layer.name] = np.asarray(value)
        cells = {(section, sl.array): sl.cells(out[section]) for section, sl in wanted if sl.packed_by}
        for section, sl in wanted:  # packed: unpack the wanted rows of the whole blocks, then crop
            a = out[section][sl.layer.name]
            if section in packed:
                a = unpack(a, cells[section, sl.array], self._block, inside) if sl.packed_by else a[..., inside, :]
                a = a[..., cols]
            out[section][sl.layer.name] = sl.decode(a)
        return {section: {sl.layer.name: out[section][sl.layer.name] if sl.array is not None
                          else out[section][DERIVED[sl.layer.name]] > 0 for sl in self._stored[section]}
                for section in sections}

    def read_meta(self, slot: int | slice | np.ndarray = slice(None)) -> dict[str, np.ndarray]:
        """Metadata arrays (all samples by default)."""
        return {name: self._read(f"meta/{name}", slot, slot) for name in META}

    def _read(self, name: str, selection: Any, slot: Any) -> np.ndarray:
        """``array(name)[selection]``; a chunk that cannot be read names the store, sample and array."""
        try:
            return self.array(name)[selection]
        except Exception as exc:  # zarr and the codecs raise many types for a damaged chunk
            self._read_error(name, slot, exc)

    def _read_error(self, name: str, slot: Any, exc: Exception) -> NoReturn:
        which = f"sample {slot}" if isinstance(slot, (int, np.integer)) else "samples"
        raise InputError(f"{self.path}: {which}: cannot read {name} ({type(exc).__name__}: {exc}); the store "
                         "is damaged: regenerate it (`dbff generate ... --overwrite`)") from exc

    def create_sample_group(self, name: str, layers: Sequence[Layer], attrs: dict[str, Any], fill_value: float = 0,
                            write_empty_chunks: bool = True) -> zarr.Group:
        """A group of per-sample map layers beside the store's own (e.g. ``costs/``), laid out like
        them: one sample and ``rows_per_chunk`` rows per chunk, the store's codec, flat chunk names;
        plus its own ``complete`` flags. ``attrs`` are set, then ``initialized`` (last: a group
        killed while being created is recognisably unfinished). ``write_empty_chunks=False`` for
        sparse layers (a missing chunk then means the fill value, not damage)."""
        g = self.group.require_group(name)
        layer_arrays(g, layers, self.n, self.grid, StoreConfig(**self.attrs.get("store", {})), fill_value, write_empty_chunks,
                      flags=True)
        g.attrs.update(attrs)
        g.attrs["initialized"] = True
        return self.group[name]

    def remove_group(self, name: str) -> None:
        """Delete an extra group (:meth:`create_sample_group`); a local folder is moved aside first,
        so a kill never leaves half of it."""
        if isinstance(self.path, Path):
            trash = self.path / f".{name}.old-{os.getpid()}"
            os.replace(self.path / name, trash)
            shutil.rmtree(trash)
        else:
            del self.group[name]

    def array_names(self) -> list[str]:
        """Paths of every array in the store (e.g. ``input/rgb``), sorted."""
        sections = ("input", "label", "truth") if self.with_truth else ("input", "label")
        names = [f"{s}/{sl.array}" for s in sections for sl in self._stored[s] if sl.array is not None]
        names += [f"meta/{n}" for n in META] + ["complete"]
        return sorted(names)
