"""The procedural off-road world: a trail through a corridor of terrain classes, as 2 cm rasters.

The raster is world-aligned: cell ``(i, j)`` covers ``x in [x0 + j res, x0 + (j + 1) res)`` and
``y in [y0 + i res, y0 + (i + 1) res)``; its value holds at the cell centre. ``height_m`` is the top
surface a sensor sees (ground, or the top of vegetation and rocks), ``rgb_u8`` its colour, ``cls``
its class id (:data:`CLASS_NAMES`).

The trail is a function ``y = y_c(x)`` (a sum of three sinusoids), so the corridor's bounding box
stays narrow and the vehicle path is a smooth spline. Everything is built row-tile by row-tile from
global coarse noise grids (bilinearly upsampled) plus per-cell white noise from a per-tile seeded
generator, so memory stays at a few bytes per cell and the result is seamless and deterministic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from dbff.sources.sim.config import CLASS_NAMES, WorldConfig

log = logging.getLogger(__name__)

TRAIL, GRAVEL, LOW_GRASS, MEDIUM_VEG, BUSHES, ROCKS, PUDDLES, MUD = range(8)

# Per-class colour palettes (two end colours mixed by a coarse noise) and texture amplitudes.
_PALETTE_A = np.array([
    [150, 122, 90],   # trail: dry dirt
    [152, 148, 140],  # gravel: grey
    [112, 138, 62],   # low grass: green
    [78, 110, 48],    # medium vegetation
    [48, 82, 38],     # bushes
    [128, 122, 114],  # rocks
    [58, 64, 70],     # puddles: dark water
    [92, 70, 48],     # mud
], dtype=np.float32)
_PALETTE_B = np.array([
    [128, 100, 72],
    [120, 112, 100],
    [150, 150, 80],   # yellowing grass
    [104, 118, 58],
    [62, 96, 44],
    [150, 140, 120],  # lichen / beige
    [70, 74, 78],
    [72, 54, 38],
], dtype=np.float32)
# Relative brightness modulation: (mid-scale 8 cm, fine per-cell) amplitudes per class.
_TEX_MID = np.array([0.10, 0.12, 0.14, 0.16, 0.18, 0.12, 0.01, 0.06], dtype=np.float32)
_TEX_FINE = np.array([0.06, 0.22, 0.18, 0.16, 0.20, 0.08, 0.004, 0.03], dtype=np.float32)
_TEX_BLADE = np.array([0, 0, 0.12, 0.12, 0, 0, 0, 0], dtype=np.float32)
# Ground relief (m per unit noise, scaled by ``roughness``): trail bumps and potholes, gravel grit.
#                    trail  gravel lowgr  medveg bushes rocks  puddle mud
_REL_MID = np.array([0.012, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02], dtype=np.float32)
_REL_MID2 = np.array([0.0, 0.008, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_REL_WHITE = np.array([0.0, 0.006, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_REL_BUMP = np.array([0.025, 0.01, 0.008, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
# Canopy over the ground (m): low grass ~5 cm, medium vegetation 0.3-0.6 m with rough tops.
_CANOPY = np.array([0.0, 0.0, 0.05, 0.45, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_CAN_VEG = np.array([0.0, 0.0, 0.0, 0.08, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_CAN_MID = np.array([0.0, 0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_CAN_MID2 = np.array([0.0, 0.0, 0.015, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
_CAN_WHITE = np.array([0.0, 0.0, 0.01, 0.025, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)


@dataclass
class Terrain:
    """True terrain rasters (``(ny, nx)``) and their placement in the world frame."""

    height_m: np.ndarray
    """``float32`` top-surface height (m)."""
    rgb_u8: np.ndarray
    """``(ny, nx, 3)`` uint8 colour."""
    cls: np.ndarray
    """``uint8`` class ids, see :data:`CLASS_NAMES`."""
    x0: float
    """World x (m) of the raster's first column edge."""
    y0: float
    """World y (m) of the raster's first row edge."""
    res_m: float
    class_names: tuple[str, ...] = CLASS_NAMES
    ground_m: np.ndarray | None = None
    """``float32`` height (m) of what a tyre rolls on: the ground under grass, vegetation and
    bushes (their canopy gives way), the top of rocks; None: the top surface everywhere."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_m.shape

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column (int64) and inside-mask of world points (m)."""
        j = np.floor((np.asarray(x, dtype=np.float64) - self.x0) / self.res_m)
        i = np.floor((np.asarray(y, dtype=np.float64) - self.y0) / self.res_m)
        ny, nx = self.shape
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        return np.where(inside, i, 0).astype(np.int64), np.where(inside, j, 0).astype(np.int64), inside

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear top-surface height (m) at world points; edge-clamped outside the raster."""
        return self._bilinear(self.height_m, x, y)

    def ground_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height (m) of what a tyre rolls on (:attr:`ground_m`) at world points."""
        return self._bilinear(self.height_m if self.ground_m is None else self.ground_m, x, y)

    def _bilinear(self, h: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        fx = (np.asarray(x, dtype=np.float64) - self.x0) / self.res_m - 0.5
        fy = (np.asarray(y, dtype=np.float64) - self.y0) / self.res_m - 0.5
        ny, nx = self.shape
        j0 = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
        i0 = np.clip(np.floor(fy).astype(np.int64), 0, ny - 2)
        wx = np.clip(fx - j0, 0.0, 1.0)
        wy = np.clip(fy - i0, 0.0, 1.0)
        top = h[i0, j0] * (1 - wx) + h[i0, j0 + 1] * wx
        bot = h[i0 + 1, j0] * (1 - wx) + h[i0 + 1, j0 + 1] * wx
        return top * (1 - wy) + bot * wy


@dataclass
class TrailPath:
    """The trail centreline ``y = y_c(x)`` and its arc-length parametrisation."""

    amps_m: np.ndarray
    wavelengths_m: np.ndarray
    phases: np.ndarray
    s_table: np.ndarray
    """Arc length (m) at ``x_table``."""
    x_table: np.ndarray

    def y(self, x: np.ndarray) -> np.ndarray:
        """Centreline lateral position (m); zero at x = 0 by construction."""
        x = np.asarray(x, dtype=np.float64)[..., None]
        k = 2 * np.pi / self.wavelengths_m
        return (self.amps_m * (np.sin(k * x + self.phases) - np.sin(self.phases))).sum(-1)

    def dy(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)[..., None]
        k = 2 * np.pi / self.wavelengths_m
        return (self.amps_m * k * np.cos(k * x + self.phases)).sum(-1)

    def ddy(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)[..., None]
        k = 2 * np.pi / self.wavelengths_m
        return (-self.amps_m * k * k * np.sin(k * x + self.phases)).sum(-1)

    def x_of_s(self, s: np.ndarray) -> np.ndarray:
        """x (m) of the point at arc length ``s`` (m) from x = 0 (negative s lies behind)."""
        return np.interp(s, self.s_table, self.x_table)

    def curvature(self, x: np.ndarray) -> np.ndarray:
        """Signed curvature (1/m) of the centreline (positive: turning left)."""
        d1, d2 = self.dy(x), self.ddy(x)
        return d2 / (1 + d1 * d1) ** 1.5

    def heading(self, x: np.ndarray) -> np.ndarray:
        """Tangent heading (rad) from world +x."""
        return np.arctan(self.dy(x))


def make_trail(rng: np.random.Generator, cfg: WorldConfig, s_end: float, s_start: float) -> TrailPath:
    """Random centreline whose peak excursion is about ``trail_wiggle_m``; arc length tabulated
    over ``[s_start, s_end]`` m."""
    # Curvature peaks near 0.025 1/m (40 m radius) for the default wiggle: curves to slow for,
    # straights long enough to reach top speed.
    wl = np.array([rng.uniform(140, 220), rng.uniform(80, 120), rng.uniform(50, 70)])
    amps = np.array([0.55, 0.33, 0.12]) * cfg.trail_wiggle_m * rng.uniform(0.7, 1.0, 3)
    phases = rng.uniform(0, 2 * np.pi, 3)
    # Tabulate s(x) on a fine x grid; the centreline has |dy/dx| < 1, so x spans at most s.
    x = np.arange(s_start - 1.0, s_end + 1.0, 0.01)
    path = TrailPath(amps, wl, phases, np.zeros(1), np.zeros(1))
    ds = np.sqrt(1 + path.dy(x) ** 2) * 0.01
    s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]))])
    s -= np.interp(0.0, x, s)
    path.s_table, path.x_table = s, x
    return path


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian-filtered white noise with unit standard deviation, float32."""
    g = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma, mode="wrap")
    return (g / max(float(g.std()), 1e-6)).astype(np.float32)


class _CoarseField:
    """A noise grid at ``factor`` truth cells per coarse cell, upsampled bilinearly on demand."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], factor: int, sigma: float):
        self.factor = factor
        cshape = (shape[0] // factor + 3, shape[1] // factor + 3)
        self.grid = _smooth_noise(rng, cshape, sigma)

    def rows(self, r0: int, r1: int, nx: int) -> np.ndarray:
        """Bilinearly upsampled values for truth rows ``r0:r1`` and all ``nx`` columns."""
        return self.at(np.arange(r0, r1), np.arange(nx))

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Bilinear values on the outer grid of truth ``rows`` x ``cols`` (cell indices)."""
        f = self.factor
        u = (rows + 0.5) / f
        v = (cols + 0.5) / f
        i0 = np.floor(u).astype(np.int64)
        j0 = np.floor(v).astype(np.int64)
        wy = (u - i0).astype(np.float32)[:, None]
        wx = (v - j0).astype(np.float32)[None, :]
        # Interpolate along columns on the few coarse rows involved, then gather whole rows.
        ia = int(i0.min())
        band = self.grid[ia:int(i0.max()) + 2]
        cols_i = band[:, j0] * (1 - wx) + band[:, j0 + 1] * wx
        return cols_i[i0 - ia] * (1 - wy) + cols_i[i0 + 1 - ia] * wy


def _class_scores(cfg: WorldConfig, dist: np.ndarray, fields: dict[str, np.ndarray]) -> np.ndarray:
    """Per-cell class ids from smooth class noise and the distance (m) to the trail centreline."""
    hw = cfg.trail_half_width_m
    ad = np.abs(dist)
    near = np.clip(1.0 - (ad - hw) / 4.0, 0.0, 1.0)       # 1 next to the trail, 0 beyond 4 m
    far = np.clip((ad - hw - 2.0) / 8.0, 0.0, 1.0)        # grows into the corridor
    w = {
        GRAVEL: np.log(max(cfg.gravel_weight, 1e-6)),
        LOW_GRASS: np.log(max(cfg.low_grass_weight, 1e-6)),
        MEDIUM_VEG: np.log(max(cfg.medium_vegetation_weight, 1e-6)),
        MUD: np.log(max(cfg.mud_weight, 1e-6)),
    }
    s_gravel = w[GRAVEL] + 0.9 * fields["gravel"] + 0.4 * near
    s_grass = w[LOW_GRASS] + 0.9 * fields["grass"] + 0.8 * near
    s_med = w[MEDIUM_VEG] + 0.9 * fields["medveg"] + 1.2 * far - 0.6 * near
    s_mud = w[MUD] + 0.9 * fields["mud"] - 0.5 * far
    stack = np.stack([s_gravel, s_grass, s_med, s_mud])
    ids = np.array([GRAVEL, LOW_GRASS, MEDIUM_VEG, MUD], dtype=np.uint8)
    cls = ids[np.argmax(stack, axis=0)]
    edge = hw + 0.25 * fields["edge"]
    on_trail = ad < edge
    cls = np.where(on_trail, np.uint8(TRAIL), cls)
    # Mud and gravel patches also cross the trail.
    cls = np.where(on_trail & (fields["mud"] > 1.6), np.uint8(MUD), cls)
    cls = np.where(on_trail & (fields["gravel"] > 1.8), np.uint8(GRAVEL), cls)
    # Puddles sit in low ground, preferably on and by the trail.
    pud_thr = _normal_quantile(1.0 - cfg.puddle_fraction * 1.5) - 0.8 * near
    cls = np.where(fields["puddle"] > pud_thr, np.uint8(PUDDLES), cls)
    return cls


def _normal_quantile(p: float) -> float:
    from scipy.stats import norm

    return float(norm.ppf(min(max(p, 1e-6), 1 - 1e-6)))


def build_terrain(cfg: WorldConfig, trail: TrailPath, s_start: float, s_end: float, seed: int,
                  tile_rows: int = 256) -> Terrain:
    """Rasterise the world over the corridor around the trail from ``s_start`` to ``s_end`` (m)."""
    res = cfg.res_m
    x0, y0, ny, nx = _raster_extent(cfg, trail, s_start, s_end)
    log.info("terrain raster %d x %d cells (%.0f x %.0f m at %.0f cm)", ny, nx, ny * res, nx * res, res * 100)
    rough = 0.0 if cfg.flat else cfg.roughness
    fields = _TerrainFields.draw(np.random.default_rng([seed, 1]), (ny, nx))
    height = np.empty((ny, nx), np.float32)
    ground = np.empty((ny, nx), np.float32)
    rgb = np.empty((ny, nx, 3), np.uint8)
    cls = np.empty((ny, nx), np.uint8)
    lattice = _ClassLattice.build(cfg, trail, fields, x0, y0, res, ny, nx)
    und_c = _centre_profile(fields.und, trail, x0, y0, res, nx) * (0.0 if cfg.flat else cfg.undulation_m)
    for r0 in range(0, ny, tile_rows):
        tile = _Tile(cfg, trail, fields, lattice, x0, y0, res, nx, r0, min(r0 + tile_rows, ny), seed)
        height[tile.r0:tile.r1], cls[tile.r0:tile.r1] = tile.height(und_c, rough), tile.c
        ground[tile.r0:tile.r1] = height[tile.r0:tile.r1] - np.maximum(tile.canopy, 0.0)  # never above the top
        rgb[tile.r0:tile.r1] = tile.colour()
    terrain = Terrain(height, rgb, cls, float(x0), float(y0), res, ground_m=ground)
    _place_objects(terrain, cfg, trail, np.random.default_rng([seed, 3]), rough)
    return terrain


def _raster_extent(cfg: WorldConfig, trail: TrailPath, s_start: float, s_end: float) -> tuple[float, float, int, int]:
    """``(x0, y0, ny, nx)``: the raster's corner and size, covering the corridor (2 m more in x)."""
    res = cfg.res_m
    x_lo, x_hi = float(trail.x_of_s(s_start)), float(trail.x_of_s(s_end))
    yc = trail.y(np.linspace(x_lo, x_hi, 2000))
    x0 = np.floor((x_lo - 2.0) / res) * res
    y0 = np.floor((yc.min() - cfg.half_width_m) / res) * res
    nx = int(np.ceil((x_hi + 2.0 - x0) / res))
    ny = int(np.ceil((yc.max() + cfg.half_width_m - y0) / res))
    return x0, y0, ny, nx


@dataclass
class _TerrainFields:
    """The world's smooth random fields (drawn in this order from one generator, so a seed gives
    the same world); factor = truth cells per coarse cell, sigma in coarse cells."""

    und: _CoarseField
    """1 m grid, ~30-50 m features."""
    cls: dict[str, _CoarseField]
    jit_y: _CoarseField
    """Ragged class borders (~4-8 cm)."""
    jit_x: _CoarseField
    hue: _CoarseField
    """Colour mix, ~1-2 m blotches."""
    mid: _CoarseField
    """8 cm texture and relief."""
    mid2: _CoarseField
    """4 cm detail."""
    bump: _CoarseField
    """30-60 cm bumps and potholes."""
    veg: _CoarseField
    """Vegetation top roughness (16-30 cm)."""

    @classmethod
    def draw(cls, rng: np.random.Generator, shape: tuple[int, int]) -> _TerrainFields:
        und = _CoarseField(rng, shape, 50, 16.0)
        f_cls = {k: _CoarseField(rng, shape, 10, 12.0) for k in ("gravel", "grass", "medveg", "mud")}
        f_cls["puddle"] = _CoarseField(rng, shape, 10, 8.0)
        f_cls["edge"] = _CoarseField(rng, shape, 5, 4.0)
        return cls(und, f_cls, *(_CoarseField(rng, shape, f, s) for f, s in
                                 ((2, 1.5), (2, 1.5), (25, 3.0), (4, 1.0), (2, 0.8), (15, 1.5), (8, 1.5))))


@dataclass
class _ClassLattice:
    """The class map decided on a 10 cm lattice (``cf`` cells), then looked up at jittered 2 cm
    positions: ragged borders at full resolution for the cost of one gather per cell."""

    classes: np.ndarray
    cf: int = 5

    @classmethod
    def build(cls, cfg: WorldConfig, trail: TrailPath, fields: _TerrainFields, x0: float, y0: float, res: float,
              ny: int, nx: int, cf: int = 5) -> _ClassLattice:
        crow = np.arange(0, ny + cf, cf) + cf // 2
        ccol = np.arange(0, nx + cf, cf) + cf // 2
        cx = x0 + (ccol + 0.5) * res
        cdist = ((y0 + (crow[:, None] + 0.5) * res) - trail.y(cx)[None, :]) * np.cos(trail.heading(cx))[None, :]
        return cls(_class_scores(cfg, cdist.astype(np.float32), {k: f.at(crow, ccol) for k, f in fields.cls.items()}), cf)


class _Tile:
    """Rows ``r0:r1`` of the raster: their classes, then their height and colour."""

    def __init__(self, cfg: WorldConfig, trail: TrailPath, fields: _TerrainFields, lattice: _ClassLattice, x0: float,
                 y0: float, res: float, nx: int, r0: int, r1: int, seed: int) -> None:
        self.cfg, self.fields, self.nx, self.r0, self.r1 = cfg, fields, nx, r0, r1
        self.rng = np.random.default_rng([seed, 2, r0])
        xcol = x0 + (np.arange(nx) + 0.5) * res
        yrow = (y0 + (np.arange(r0, r1) + 0.5) * res).astype(np.float32)[:, None]
        self.dist = (yrow - trail.y(xcol).astype(np.float32)[None, :]) * np.cos(trail.heading(xcol)).astype(np.float32)[None, :]
        jy = fields.jit_y.rows(r0, r1, nx) * (0.06 / res)
        jx = fields.jit_x.rows(r0, r1, nx) * (0.06 / res)
        cf, grid = lattice.cf, lattice.classes
        ci = np.clip(((np.arange(r0, r1)[:, None] + jy) / cf).astype(np.int64), 0, grid.shape[0] - 1)
        cj = np.clip(((np.arange(nx)[None, :] + jx) / cf).astype(np.int64), 0, grid.shape[1] - 1)
        self.c = grid[ci, cj]
        self.mid = fields.mid.rows(r0, r1, nx)
        self.white = None

    def height(self, und_c: np.ndarray, rough: float) -> np.ndarray:
        """Ground (large-scale undulation, flattened across the trail: a graded track), per-class
        relief and canopy, ruts, mud ripples, flat water."""
        cfg, f, c, dist, mid = self.cfg, self.fields, self.c, self.dist, self.mid
        r0, r1, nx = self.r0, self.r1, self.nx
        und = f.und.rows(r0, r1, nx) * (0.0 if cfg.flat else cfg.undulation_m)
        wt = np.clip(1.0 - (np.abs(dist) - cfg.trail_half_width_m) / 3.0, 0.0, 1.0) * 0.85
        g = und * (1 - wt) + und_c[None, :] * wt
        mid2 = f.mid2.rows(r0, r1, nx)
        self.white = white = self.rng.standard_normal((r1 - r0, nx), dtype=np.float32)
        bump = f.bump.rows(r0, r1, nx)
        veg = f.veg.rows(r0, r1, nx)
        # Per-class relief and canopy as look-up tables of coefficients (one gather per term).
        h = g + rough * (_REL_MID[c] * mid + _REL_MID2[c] * mid2 + _REL_WHITE[c] * white + _REL_BUMP[c] * bump)
        self.canopy = _CANOPY[c] + _CAN_VEG[c] * veg + _CAN_MID[c] * mid + _CAN_MID2[c] * mid2 + _CAN_WHITE[c] * white
        h += self.canopy
        trail_m = c == TRAIL
        if cfg.two_track and rough > 0:
            # Two-track ruts where the wheels run (|d| = track / 2 = 0.65 m).
            rut = np.exp(-0.5 * ((np.abs(dist[trail_m]) - 0.65) / 0.14) ** 2)
            h[trail_m] -= rough * 0.035 * rut
        mud_m = c == MUD
        h[mud_m] += rough * (0.02 * np.sin(dist[mud_m] * 9.0 + 2.0 * mid[mud_m]) - 0.03)
        # Water is flat: the puddle surface sits a few cm below the smoothed ground.
        pud_m = c == PUDDLES
        h[pud_m] = g[pud_m] - 0.05
        return h

    def colour(self) -> np.ndarray:
        """Two-colour mix, then mid and fine brightness texture per class (after :meth:`height`,
        whose white noise it reuses and whose generator it continues)."""
        c, mid, white, dist = self.c, self.mid, self.white, self.dist
        hue = np.clip(0.5 + 0.35 * self.fields.hue.rows(self.r0, self.r1, self.nx) + 0.15 * mid, 0.0, 1.0)[..., None]
        base = _PALETTE_A[c] * (1 - hue) + _PALETTE_B[c] * hue
        # Grass blades: white noise smeared along x (within a tile row, so no seams).
        blades = ndimage.gaussian_filter1d(self.rng.standard_normal((self.r1 - self.r0, self.nx), dtype=np.float32), 2.5, axis=1)
        blades *= 1.0 / max(float(blades.std()), 1e-6)
        bright = 1.0 + _TEX_MID[c] * mid + _TEX_FINE[c] * white + _TEX_BLADE[c] * blades
        if self.cfg.two_track:
            trail_m = c == TRAIL
            bright[trail_m] -= 0.12 * np.exp(-0.5 * ((np.abs(dist[trail_m]) - 0.65) / 0.14) ** 2)
        return np.clip(base * bright[..., None], 0, 255).astype(np.uint8)


def _centre_profile(f_und: _CoarseField, trail: TrailPath, x0: float, y0: float, res: float,
                    nx: int) -> np.ndarray:
    """Undulation along the trail centreline at every raster column (unit amplitude)."""
    xcol = x0 + (np.arange(nx) + 0.5) * res
    rows = (trail.y(xcol) - y0) / res - 0.5
    # Same coarse coordinates as _CoarseField.rows: truth row r sits at (r + 0.5) / factor.
    u = (rows + 0.5) / f_und.factor
    v = (np.arange(nx) + 0.5) / f_und.factor
    return ndimage.map_coordinates(f_und.grid, [u, v], order=1, mode="nearest").astype(np.float32)


def _place_objects(t: Terrain, cfg: WorldConfig, trail: TrailPath, rng: np.random.Generator,
                   rough: float) -> None:
    """Stamp rocks and bushes (off the trail) and small rocks on the trail into the rasters."""
    ny, nx = t.shape
    area = ny * nx * t.res_m ** 2
    specs = [
        (ROCKS, cfg.rock_density_per_m2, False),
        (BUSHES, cfg.bush_density_per_m2, False),
        (ROCKS, cfg.trail_rock_density_per_m2 * rough, True),
    ]
    for cls_id, density, on_trail in specs:
        n = rng.poisson(density * area)
        xs = rng.uniform(t.x0, t.x0 + nx * t.res_m, n)
        ys = rng.uniform(t.y0, t.y0 + ny * t.res_m, n)
        d = (ys - trail.y(xs)) * np.cos(trail.heading(xs))
        hw = cfg.trail_half_width_m
        for x, y, dd in zip(xs, ys, d):
            if on_trail:
                # Small rocks between and in the wheel tracks: what the suspension feels.
                radius, top = rng.uniform(0.05, 0.15), rng.uniform(0.03, 0.08)
                if abs(dd) < hw - 0.2:
                    _stamp(t, rng, x, y, ROCKS, radius=radius, top=top)
                continue
            if cls_id == ROCKS:
                top = rng.uniform(0.2, 1.0)
                radius = top * rng.uniform(0.6, 1.2)
            else:
                top, radius = rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.4)
            # Objects may overhang the trail edge (occluders by the track) but not the wheel tracks.
            if abs(dd) - 1.35 * radius > hw - 0.3:
                _stamp(t, rng, x, y, cls_id, radius=radius, top=top)


def _stamp(t: Terrain, rng: np.random.Generator, x: float, y: float, cls_id: int, radius: float,
           top: float) -> None:
    """One object: an irregular dome (rock: smooth cap; bush: rough, leafy) over the ground."""
    res = t.res_m
    r_cells = int(np.ceil(radius * 1.35 / res)) + 1
    ci, cj = int((y - t.y0) / res), int((x - t.x0) / res)
    i0, i1 = max(ci - r_cells, 0), min(ci + r_cells + 1, t.shape[0])
    j0, j1 = max(cj - r_cells, 0), min(cj + r_cells + 1, t.shape[1])
    if i0 >= i1 or j0 >= j1:
        return
    yy = (t.y0 + (np.arange(i0, i1) + 0.5) * res)[:, None] - y
    xx = (t.x0 + (np.arange(j0, j1) + 0.5) * res)[None, :] - x
    ang = np.arctan2(yy, xx)
    k = rng.uniform(0, 2 * np.pi, 3)
    r_eff = radius * (1 + 0.18 * np.sin(2 * ang + k[0]) + 0.1 * np.sin(3 * ang + k[1]) + 0.06 * np.sin(5 * ang + k[2]))
    rho = np.sqrt(xx * xx + yy * yy) / r_eff
    inside = rho < 1.0
    ground = t.height_m[i0:i1, j0:j1]
    base = float(np.median(ground))
    shape_ = np.sqrt(np.clip(1 - rho * rho, 0, 1))
    n = inside.sum()
    if cls_id == ROCKS:
        prof = top * shape_ ** 0.7 * (1 + 0.05 * rng.standard_normal(inside.shape))
        col_a, col_b = _PALETTE_A[ROCKS], _PALETTE_B[ROCKS]
        tex = 0.08
    else:
        leaf = ndimage.gaussian_filter(rng.standard_normal(inside.shape), 1.5)
        leaf /= max(leaf.std(), 1e-6)
        prof = top * shape_ ** 0.5 * (1 + 0.12 * leaf) + 0.03 * rng.standard_normal(inside.shape)
        col_a, col_b = _PALETTE_A[BUSHES], _PALETTE_B[BUSHES]
        tex = 0.22
    surf = (base + prof).astype(np.float32)
    sel = inside & (surf > ground + 0.01)
    if n == 0 or not sel.any():
        return
    ground[sel] = surf[sel]
    if cls_id == ROCKS and t.ground_m is not None:  # a tyre climbs a rock; a bush gives way
        t.ground_m[i0:i1, j0:j1][sel] = surf[sel]
    t.cls[i0:i1, j0:j1][sel] = cls_id
    mix = rng.uniform(0, 1)
    # Rocks darken towards their base and brighten on top; bushes are speckled leaves.
    shade = 0.75 + 0.35 * np.clip(prof / max(top, 1e-3), 0, 1)
    col = (col_a * (1 - mix) + col_b * mix)[None, None, :] * (shade * (1 + tex * rng.standard_normal(inside.shape)))[..., None]
    t.rgb_u8[i0:i1, j0:j1][sel] = np.clip(col[sel], 0, 255).astype(np.uint8)
