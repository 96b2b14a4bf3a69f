"""Sample planning: which pose times of a run become samples, and each one's slot in the store.

A sample needs ``past_s`` of past and ``future_m`` of path ahead; :func:`plan_run` finds the pose times
that have both (every ``k`` clock ticks or every ``d`` metres driven), :func:`join_plans` numbers them
across runs in run order, so workers can build any subset in any order."""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dbff.errors import InputError
from dbff.geometry import Trajectory, time_at_arc
from dbff.grid import BevGrid
from dbff.sections import FusionConfig
from dbff.sources.base import Run

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SamplePlan:
    """One planned (input, label) pair: which pose, which time windows, which store slot."""

    slot: int
    """Position along the store's sample axis."""
    run_index: int
    """Index of the run in the list given to :func:`plan_runs` (0 for a single run)."""
    run_name: str
    index: int
    """Clock index (pose index, or stereo frame index with ``clock="stereo"``): the sample id
    within its run."""
    t: float
    """Sample time (s)."""
    t_start: float
    """Start of the past window (s), ``t - past_s``."""
    t_end: float
    """End of the label window (s): when the vehicle has driven ``future_m`` past ``t``."""

    @property
    def sample_id(self) -> str:
        """Order-independent id ``"<run>:<index>"``."""
        return f"{self.run_name}:{self.index}"


def _clock(run: Run, cfg: FusionConfig) -> np.ndarray:
    """Candidate sample times (s) on the configured clock."""
    if cfg.clock == "poses":
        return run.poses.t
    stereo = run.streams_of("stereo")
    if not stereo:
        raise InputError(f"run {run.name!r}: fusion.clock='stereo' but the run has no stereo stream")
    return np.asarray(stereo[0].times, dtype=np.float64)


def _arc_length_at(traj: Trajectory, times: np.ndarray) -> np.ndarray:
    """Distance driven (m) from the trajectory start at the given times (piecewise linear)."""
    return np.interp(times, traj.t, traj.arc_length())


@dataclass
class Plan:
    """The sample axis of a store, and how many candidate poses were left out and why."""

    samples: list[SamplePlan]
    skipped_no_past: int = 0
    skipped_no_future: int = 0


def _plan_one(run: Run, run_index: int, cfg: FusionConfig, slot0: int) -> Plan:
    """Plan one run, slots numbered from ``slot0``."""
    traj = run.poses
    clock = _clock(run, cfg)
    covered = traj.covers(clock)
    s_clock = np.where(covered, _arc_length_at(traj, clock), np.nan)
    if cfg.sample_every_m is not None:
        # First covered tick at or past each multiple of d metres driven.
        picks: list[int] = []
        next_s = -np.inf
        for i in np.flatnonzero(covered):
            if s_clock[i] >= next_s:
                picks.append(int(i))
                next_s = (math.floor(s_clock[i] / cfg.sample_every_m) + 1) * cfg.sample_every_m
        candidates = np.asarray(picks, dtype=np.int64)
    else:
        ticks = np.arange(0, len(clock), cfg.sample_every_frames)
        candidates = ticks[covered[ticks]]
    t = clock[candidates]
    has_past = (t - cfg.past_s >= traj.t[0] - 1e-9) if cfg.require_full_past else np.ones(t.shape, bool)
    # max(): with future_m = 0 a vehicle standing still would otherwise map to the stop's start.
    t_end = np.maximum(time_at_arc(traj.t, traj.arc_length(), s_clock[candidates] + cfg.future_m), t)  # NaN: no future
    has_future = np.isfinite(t_end) & (t_end - t <= cfg.future_s_max)
    ok = has_past & has_future
    samples = [
        SamplePlan(
            slot=slot0 + n,
            run_index=run_index,
            run_name=run.name,
            index=int(i),
            t=float(ti),
            t_start=float(ti - cfg.past_s),
            t_end=float(te),
        )
        for n, (i, ti, te) in enumerate(zip(candidates[ok], t[ok], t_end[ok]))
    ]
    return Plan(samples, int((~has_past).sum()), int((has_past & ~has_future).sum()))


def plan_run(run: Run, cfg: FusionConfig) -> Plan:
    """Plan one run on its own (slots from 0, run index 0); :func:`join_plans` puts several on one
    sample axis. Depends on nothing but the run and ``cfg``, so a worker can plan its run."""
    return _plan_one(run, 0, cfg, 0)


def join_plans(run_names: Sequence[str], plans: Sequence[Plan], cfg: FusionConfig, grid: BevGrid) -> Plan:
    """One sample axis from per-run plans (:func:`plan_run`), given in run order: slots run after
    run, then in time order, and each sample's run index is its run's position. The result depends
    only on the runs' order, not on where or in which order they were planned.

    Run names must be unique: with the clock index they are the sample ids.
    """
    names = list(run_names)
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"run names must be unique within a store; repeated: {', '.join(dupes)} (give each run its "
                         "own name: sim.name for simulated runs, whose default is the run folder's name)")
    if cfg.future_m < grid.length_m:
        log.warning(
            "fusion.future_m=%.1f m is shorter than the grid's %.1f m: the label's far end will "
            "not have been driven through", cfg.future_m, grid.length_m,
        )
    plan = Plan([])
    for k, one in enumerate(plans):
        base = len(plan.samples)
        plan.samples.extend(dataclasses.replace(p, slot=base + n, run_index=k) for n, p in enumerate(one.samples))
        plan.skipped_no_past += one.skipped_no_past
        plan.skipped_no_future += one.skipped_no_future
    return plan


def plan_runs(runs: Sequence[Run], cfg: FusionConfig, grid: BevGrid) -> Plan:
    """Plan several runs into one sample axis (slots in run order, then time order)."""
    return join_plans([r.name for r in runs], [plan_run(r, cfg) for r in runs], cfg, grid)


def plan_samples(run: Run, fusion_cfg: FusionConfig, grid: BevGrid) -> list[SamplePlan]:
    """The samples :func:`dbff.fusion.generate.generate` will write for one run (known before writing, to preallocate)."""
    return plan_runs([run], fusion_cfg, grid).samples


def check_plan(names: Sequence[str], planned: Plan, fusion_cfg: FusionConfig) -> None:
    """Refuse a plan without samples, saying which window left the poses out."""
    if not planned.samples:
        raise InputError(
            f"{', '.join(names)}: no pose to sample: {planned.skipped_no_past} candidate "
            f"poses lack fusion.past_s={fusion_cfg.past_s} s of history and {planned.skipped_no_future} "
            f"lack fusion.future_m={fusion_cfg.future_m} m of path ahead (within fusion.future_s_max="
            f"{fusion_cfg.future_s_max} s); use longer runs or shorter windows"
        )
