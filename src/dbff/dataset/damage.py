"""Damage checks of a dataset store (:class:`StoreChecks`, a part of
:class:`~dbff.dataset.store.DatasetStore`): chunk files a complete sample lacks, samples whose
chunks do not decode, and marking both for regeneration."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dbff.errors import InputError

log = logging.getLogger("dbff.dataset.store")


class StoreChecks:
    """What :class:`~dbff.dataset.store.DatasetStore` does about damage (it provides ``path``,
    ``attrs``, ``with_truth``, :meth:`array`, :meth:`array_names`, :meth:`complete_indices`,
    :meth:`read_layers` and :meth:`read_meta`)."""

    path: Any
    attrs: dict[str, Any]
    with_truth: bool

    def missing_chunks(self, slots: Sequence[int] | np.ndarray | None = None) -> dict[int, list[str]]:
        """Chunk files (``<array>/c.<slot>...``) that samples ``slots`` (default: every complete one)
        should have and lack. Only a local store written with every chunk (the
        ``every_chunk_written`` attribute) can tell; elsewhere this is always empty."""
        if not isinstance(self.path, Path) or not self.attrs.get("every_chunk_written"):
            return {}
        slots = self.complete_indices() if slots is None else np.asarray(slots, dtype=np.int64)
        missing: dict[int, list[str]] = {}
        for name in self.array_names():
            a = self.array(name)
            try:
                present = {e.name for e in os.scandir(self.path / name)}
            except FileNotFoundError:
                present = set()
            per_sample = [range((n + c - 1) // c) for n, c in zip(a.shape[1:], a.chunks[1:])]
            tails = [".".join(str(i) for i in idx) for idx in np.ndindex(*[len(r) for r in per_sample])] if per_sample else [""]
            for slot in slots.tolist():
                for tail in tails:
                    key = f"c.{slot}.{tail}" if tail else f"c.{slot}"
                    if key not in present:
                        missing.setdefault(int(slot), []).append(f"{name}/{key}")
        return missing

    def check_chunks(self, slots: Sequence[int] | np.ndarray | None = None) -> None:
        """Raise a one-line :class:`InputError` naming the first damaged sample among ``slots``."""
        missing = self.missing_chunks(slots)
        if missing:
            slot = min(missing)
            files = missing[slot]
            more = f" and {len(files) - 1} more" if len(files) > 1 else ""
            others = f"; {len(missing) - 1} other sample(s) too" if len(missing) > 1 else ""
            raise InputError(f"{self.path}: damaged store: sample {slot} lacks chunk file {files[0]}{more}{others}; "
                             "rerun `dbff generate` with the same arguments to repair it")

    def verify(self, progress: bool = False) -> list[int]:
        """Read every complete sample back (each chunk decoded, checksums checked); mark those that
        fail incomplete, so generation rewrites them; returns their slots."""
        from rich.progress import track

        bad = []
        for slot in track(self.complete_indices().tolist(), description="verify", disable=not progress):
            try:
                for section in ("input", "label", *(("truth",) if self.with_truth else ())):
                    self.read_layers(section, slot)
                self.read_meta(slot)
            except InputError as e:
                log.warning("%s", e)
                bad.append(slot)
        for slot in bad:
            self.array("complete")[slot] = False
        return bad

    def repair(self) -> list[int]:
        """Mark complete samples with missing chunk files incomplete, so generation rewrites them;
        returns their slots."""
        bad = sorted(self.missing_chunks())
        if bad:
            log.warning("%s: %d complete sample(s) lack chunk files (e.g. %s); they will be generated again",
                        self.path, len(bad), self.missing_chunks([bad[0]])[bad[0]][0])
            complete = self.array("complete")
            for slot in bad:
                complete[slot] = False
        return bad
