"""Where the simulated vehicle drives and how fast: the trail, or a route that leaves it.

``vehicle.route: trail`` follows the trail centreline (the world's default drive). ``roam`` drives
the way off-road drivers do: now and then the route leaves the trail for a while, through grass,
medium vegetation and bushes and over rocks beside it, and comes back; the speed is capped by
the ground under the tyres (slower on rough or overgrown ground), and the vehicle stops now and
then. The tyres ride on the ground under the canopy (:attr:`Terrain.ground_m
<dbff.sources.sim.world.Terrain.ground_m>`): vegetation gives way, so the IMU and the shocks feel
the ground, not the leaves, while the cameras and LiDARs see the canopy.

An excursion is a raised-cosine lateral offset ``A (1 + cos(pi (x - x_c) / h)) / 2`` over
``|x - x_c| < h`` (smooth in heading and curvature), so the route stays a function ``y(x)`` like
the trail, with the same interface (:class:`RoutePath`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbff.sources.sim.config import VehicleConfig
from dbff.sources.sim.world import CLASS_NAMES, Terrain, TrailPath


@dataclass
class RoutePath:
    """A drivable path ``y = y(x)`` tabulated every ``dx`` m: position, heading, curvature, and
    its arc-length parametrisation (the :class:`~dbff.sources.sim.world.TrailPath` interface)."""

    x_table: np.ndarray
    y_table: np.ndarray
    dy_table: np.ndarray
    ddy_table: np.ndarray
    s_table: np.ndarray

    @classmethod
    def around(cls, trail: TrailPath, offset, x_lo: float, x_hi: float, dx: float = 0.01) -> RoutePath:
        """The trail plus ``offset(x)`` (m, +left), with its derivatives by finite differences."""
        x = np.arange(x_lo, x_hi + dx, dx)
        y = trail.y(x) + offset(x)
        dy = np.gradient(y, dx)
        ddy = np.gradient(dy, dx)
        ds = np.sqrt(1 + dy * dy) * dx
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]))])
        s -= np.interp(0.0, x, s)
        return cls(x, y, dy, ddy, s)

    def y(self, x: np.ndarray) -> np.ndarray:
        return np.interp(x, self.x_table, self.y_table)

    def dy(self, x: np.ndarray) -> np.ndarray:
        return np.interp(x, self.x_table, self.dy_table)

    def x_of_s(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s_table, self.x_table)

    def curvature(self, x: np.ndarray) -> np.ndarray:
        d1, d2 = self.dy(x), np.interp(x, self.x_table, self.ddy_table)
        return d2 / (1 + d1 * d1) ** 1.5

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.arctan(self.dy(x))


@dataclass(frozen=True)
class Excursion:
    """One departure from the trail: centre x (m), half-length h (m), peak offset (m, +left)."""

    x_c: float
    half_m: float
    offset_m: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        u = np.clip(np.abs(np.asarray(x, np.float64) - self.x_c) / self.half_m, 0.0, 1.0)
        return self.offset_m * 0.5 * (1.0 + np.cos(np.pi * u))


@dataclass
class Route:
    """The path the vehicle follows, its excursions and its stops (m along the path)."""

    path: TrailPath | RoutePath
    excursions: list[Excursion]
    stops_m: list[float]


def plan_route(cfg: VehicleConfig, trail: TrailPath, length_m: float, half_width_m: float,
               rng: np.random.Generator) -> Route:
    """``cfg.route``'s path over the first ``length_m`` (m): the trail itself, or the trail with
    excursions every ``roam_every_m`` on average (Poisson), each ``roam_length_m`` long and
    ``roam_offset_m`` to either side, kept ``4 m`` inside the simulated corridor; plus a stop
    every ``stop_every_m`` on average."""
    stops = [cfg.stop_at_m] if 0 <= cfg.stop_at_m < length_m else []
    if cfg.stop_every_m > 0:
        s, rest = 0.0, rng.exponential(cfg.stop_every_m)
        while s + rest < length_m:
            s += rest
            stops.append(float(s))
            rest = rng.exponential(cfg.stop_every_m)
    if cfg.route == "trail":
        return Route(trail, [], sorted(stops))
    excursions = []
    x_end = float(trail.x_of_s(length_m + 40.0))
    x = float(rng.exponential(cfg.roam_every_m))
    reach = max(0.0, half_width_m - 4.0)
    while x < x_end:
        half = 0.5 * rng.uniform(*cfg.roam_length_m)
        offset = min(rng.uniform(*cfg.roam_offset_m), reach) * rng.choice([-1.0, 1.0])
        excursions.append(Excursion(x + half, half, float(offset)))
        x += 2 * half + rng.exponential(cfg.roam_every_m)

    def offset(xs: np.ndarray) -> np.ndarray:
        return sum((e(xs) for e in excursions), np.zeros_like(np.asarray(xs, np.float64)))

    path = RoutePath.around(trail, offset, float(trail.x_table[0]), float(trail.x_table[-1]))
    return Route(path, excursions, sorted(stops))


def ground_speed_caps(cfg: VehicleConfig, terrain: Terrain, path, s_grid: np.ndarray) -> np.ndarray:
    """The highest speed (m/s) the ground allows at each ``s`` (m) along ``path``: the lowest cap of
    the classes under the four tyres (``class_speed_mps``; uncapped: ``v_max_mps``)."""
    caps = np.full(len(CLASS_NAMES), cfg.v_max_mps)
    for name, v in cfg.class_speed_mps.items():
        caps[CLASS_NAMES.index(name)] = min(v, cfg.v_max_mps)
    x = path.x_of_s(s_grid)
    y, yaw = path.y(x), path.heading(x)
    c, sn = np.cos(yaw), np.sin(yaw)
    out = np.full(s_grid.shape, cfg.v_max_mps)
    for cx in (cfg.wheelbase_m / 2, -cfg.wheelbase_m / 2):
        for cy in (cfg.track_m / 2, -cfg.track_m / 2):
            i, j, inside = terrain.cell_of(x + c * cx - sn * cy, y + sn * cx + c * cy)
            cls = np.where(inside, terrain.cls[i, j], 0)
            out = np.minimum(out, np.where(cls < len(caps), caps[np.minimum(cls, len(caps) - 1)], cfg.v_max_mps))
    return out

