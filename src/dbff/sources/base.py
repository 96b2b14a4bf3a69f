"""The Run interface every source yields: what the rest of dbff knows about a log.

A :class:`Run` holds an estimated trajectory (what the mapper uses: odometry, with its drift), one
:class:`SensorStream` per point sensor with points in that sensor's own frame, and optional
proprioception (IMU, shock travel, wheel speed). Points are registered into the world by
:mod:`dbff.fusion.pairs` with the trajectory, per point when a sweep carries per-point time offsets, so
readers never do their own registration. Frames load lazily: a reader can wrap a large log without
reading it all into memory.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from dbff.errors import InputError
from dbff.geometry import EgoFrame, Trajectory
from dbff.grid import BevGrid

SensorKind = Literal["stereo", "lidar"]


@dataclass
class PointFrame:
    """One cloud from one sensor, in the sensor's own frame."""

    t: float
    """Frame stamp (s); per-point times are ``t + dt_s``."""
    xyz: np.ndarray
    """``(P, 3)`` float32 points (m) in the sensor frame."""
    rgb_u8: np.ndarray | None = None
    """``(P, 3)`` uint8 colours, or None for an uncoloured sensor."""
    dt_s: np.ndarray | None = None
    """``(P,)`` float32 per-point time offsets (s) from ``t`` (spinning LiDAR sweeps), or None."""

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class SensorStream:
    """A time-ordered sequence of clouds from one sensor, with its extrinsic."""

    name: str
    """E.g. ``"stereo"``, ``"velodyne_0"``, ``"livox"``."""
    kind: SensorKind
    """``"stereo"`` clouds carry RGB and feed RGB layers; ``"lidar"`` clouds feed height layers."""
    T_vehicle_sensor: np.ndarray
    """``(4, 4)`` sensor-to-vehicle transform."""
    times: np.ndarray
    """``(F,)`` frame stamps (s), strictly increasing."""
    loader: Callable[[int], PointFrame] = field(repr=False)
    """Loads frame ``i`` on demand."""

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def frame(self, i: int) -> PointFrame:
        """Frame ``i`` (lazy load)."""
        if not 0 <= i < len(self):
            raise IndexError(f"stream {self.name!r}: frame {i} out of range [0, {len(self)})")
        return self.loader(i)


@dataclass
class TimeSeries:
    """Regularly or irregularly sampled signal: ``t`` ``(N,)`` s, ``values`` ``(N, K)``."""

    t: np.ndarray
    values: np.ndarray
    columns: tuple[str, ...]
    unit: str


class TerrainTruth(Protocol):
    """Ground truth of a simulated world, sampled in the ego frame of a (true) pose."""

    class_names: tuple[str, ...]

    def sample_bev(self, grid: BevGrid, ego: EgoFrame) -> dict[str, np.ndarray]:
        """``{"rgb_u8": (3, H, W) uint8, "height_m": (H, W) float32 (relative to ego z),
        "cls": (H, W) uint8}`` at the grid's cell centres."""
        ...


@dataclass
class Run:
    """One log: estimated poses, point streams, optional proprioception and optional truth."""

    name: str
    poses: Trajectory
    """Estimated ``T_world_vehicle`` (odometry); the mapper uses these."""
    streams: list[SensorStream]
    imu: TimeSeries | None = None
    """Vehicle-frame gyro (rad/s) and specific force (m/s^2): columns wx wy wz ax ay az."""
    shock: TimeSeries | None = None
    """Shock travel (m): columns FL FR RL RR."""
    wheel_speed: TimeSeries | None = None
    """Wheel speed (m/s): columns FL FR RL RR."""
    true_poses: Trajectory | None = None
    """True trajectory, for simulated runs."""
    truth: TerrainTruth | None = None
    """True terrain, for simulated runs."""
    meta: dict = field(default_factory=dict)

    def streams_of(self, kind: SensorKind) -> list[SensorStream]:
        """The streams of one kind."""
        return [s for s in self.streams if s.kind == kind]

    def require(self, attr: str) -> object:
        """An optional field, or a clear error naming the field and the run."""
        value = getattr(self, attr)
        if value is None:
            raise InputError(f"run {self.name!r} has no {attr!r} data, which this step needs")
        return value
