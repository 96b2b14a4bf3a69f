"""The simulated vehicle off the trail: the route's geometry, the ground it rolls on, the speeds
the ground allows and its stops."""

from __future__ import annotations

import numpy as np
import pytest

from dbff.config import from_dict
from dbff.sources.sim import SimConfig
from dbff.sources.sim.config import VehicleConfig, WorldConfig
from dbff.sources.sim.route import Excursion, RoutePath, ground_speed_caps, plan_route
from dbff.sources.sim.vehicle import simulate_drive, speed_profile
from dbff.sources.sim.world import BUSHES, GRAVEL, LOW_GRASS, MEDIUM_VEG, ROCKS, TRAIL, Terrain, build_terrain, make_trail


def _trail(seed: int = 0):
    return make_trail(np.random.default_rng([seed, 0]), WorldConfig(), 300.0, -20.0)


def test_an_excursion_is_a_smooth_bump_and_a_zero_offset_route_is_the_trail():
    e = Excursion(x_c=50.0, half_m=10.0, offset_m=4.0)
    x = np.array([30.0, 40.0, 45.0, 50.0, 55.0, 60.0, 70.0])
    assert e(x) == pytest.approx([0.0, 0.0, 2.0, 4.0, 2.0, 0.0, 0.0])  # raised cosine, by hand
    trail = _trail()
    route = RoutePath.around(trail, lambda xs: np.zeros_like(xs), -10.0, 250.0)
    xs = np.linspace(0.0, 200.0, 101)
    assert route.y(xs) == pytest.approx(trail.y(xs), abs=1e-9)
    assert route.heading(xs) == pytest.approx(trail.heading(xs), abs=1e-5)
    assert route.curvature(xs) == pytest.approx(trail.curvature(xs), abs=1e-4)
    assert route.x_of_s(np.array([0.0, 100.0])) == pytest.approx(trail.x_of_s(np.array([0.0, 100.0])), abs=1e-3)
    bent = RoutePath.around(trail, e, -10.0, 250.0)
    assert bent.y(np.array([50.0]))[0] - trail.y(np.array([50.0]))[0] == pytest.approx(4.0, abs=1e-6)
    # Curvature of the bump at its crest: -A (pi / h)^2 / 2 on top of the trail's.
    want = trail.curvature(np.array([50.0]))[0] - 4.0 * (np.pi / 10.0) ** 2 / 2
    assert bent.curvature(np.array([50.0]))[0] == pytest.approx(want, rel=0.05)


def test_plan_route_trail_and_roam():
    trail = _trail()
    cfg = VehicleConfig(stop_at_m=30.0, stop_every_m=40.0)
    r = plan_route(cfg, trail, 200.0, 28.0, np.random.default_rng(1))
    assert r.path is trail and not r.excursions
    assert r.stops_m[0] == pytest.approx(3.0, abs=40) and 30.0 in r.stops_m and all(0 <= s < 200 for s in r.stops_m)
    roam = VehicleConfig(route="roam", roam_offset_m=(10.0, 30.0))
    r2 = plan_route(roam, trail, 200.0, 12.0, np.random.default_rng(1))
    again = plan_route(roam, trail, 200.0, 12.0, np.random.default_rng(1))
    assert r2.excursions and r2.excursions == again.excursions
    assert all(abs(e.offset_m) <= 12.0 - 4.0 for e in r2.excursions)  # kept 4 m inside the corridor
    xs = np.linspace(0.0, 200.0, 2001)
    assert np.abs(r2.path.y(xs) - trail.y(xs)).max() > 4.0


def test_tyres_roll_on_the_ground_under_the_canopy():
    world = WorldConfig(half_width_m=8.0, ahead_m=10.0)
    trail = _trail()
    t = build_terrain(world, trail, 0.0, 30.0, seed=2)
    assert t.ground_m is not None and (t.ground_m <= t.height_m + 1e-6).all()
    bare = np.isin(t.cls, [TRAIL, GRAVEL])
    assert np.array_equal(t.ground_m[bare], t.height_m[bare])
    veg = t.cls == MEDIUM_VEG
    assert veg.any() and (t.height_m[veg] - t.ground_m[veg]).mean() > 0.3  # 0.45 m of canopy
    rocks = t.cls == ROCKS
    if rocks.any():
        assert np.array_equal(t.ground_m[rocks], t.height_m[rocks])  # a tyre climbs a rock


def _canopy_world(n: int = 2000, res: float = 0.05) -> Terrain:
    """Flat ground at z = 0 under a rough 0.5 m canopy of medium vegetation (x in [-5, 95) m)."""
    rng = np.random.default_rng(0)
    canopy = (0.5 + 0.15 * rng.standard_normal((n, n))).astype(np.float32)
    return Terrain(canopy, np.full((n, n, 3), 90, np.uint8), np.full((n, n), MEDIUM_VEG, np.uint8), -5.0, -n * res / 2, res,
                   ground_m=np.zeros((n, n), np.float32))


def test_the_imu_feels_the_ground_not_the_leaves():
    terrain = _canopy_world()
    trail = _trail()
    cfg = VehicleConfig(v_max_mps=4.0, class_speed_mps={})
    drive = simulate_drive(cfg, trail, terrain, 60.0, np.random.default_rng(0))
    moving = drive.imu[:, 0] > cfg.rest_s + 2.0
    # Flat ground: vertical specific force is gravity plus sensor noise (0.03 m/s^2), though the
    # canopy's top is 15 cm rough.
    assert np.std(drive.imu[moving, 6]) < 0.1
    leaves = Terrain(terrain.height_m, terrain.rgb_u8, terrain.cls, terrain.x0, terrain.y0, terrain.res_m)
    shaken = simulate_drive(cfg, trail, leaves, 60.0, np.random.default_rng(0))
    assert np.std(shaken.imu[moving, 6]) > 5 * np.std(drive.imu[moving, 6])  # the check can fail


def test_the_ground_caps_the_speed_and_the_vehicle_stops_where_planned():
    n, res = 1600, 0.05
    cls = np.full((n, n), TRAIL, np.uint8)
    x = -5.0 + (np.arange(n) + 0.5) * res
    cls[:, (x > 40) & (x < 50)] = BUSHES  # a band of bushes across the path, 40-50 m
    cls[:, (x > 60) & (x < 62)] = LOW_GRASS
    terrain = Terrain(np.zeros((n, n), np.float32), np.zeros((n, n, 3), np.uint8), cls, -5.0, -n * res / 2, res)
    trail = _trail()
    cfg = VehicleConfig(route="roam", class_speed_mps={"bushes": 2.0}, stop_s=3.0)
    s_grid = np.arange(0.0, 70.0, 0.5)
    caps = ground_speed_caps(cfg, terrain, trail, s_grid)
    xs = trail.x_of_s(s_grid)
    # The front tyres reach the band 1 m before the centre does, the rear ones leave it 1 m after.
    assert (caps[(xs > 39.5) & (xs < 50.5)] == 2.0).all() and (caps[xs < 38.0] == cfg.v_max_mps).all()
    assert (caps[(xs > 52) & (xs < 58)] == cfg.v_max_mps).all()  # grass is not capped in this config
    v, s = speed_profile(cfg, trail, 100.0, 1e-3, stops_m=[80.0], caps=lambda sg: ground_speed_caps(cfg, terrain, trail, sg))
    x_at = trail.x_of_s(s)
    assert v[(x_at > 40.5) & (x_at < 49.5)].max() <= 2.0 + 1e-6
    assert v[(x_at > 25) & (x_at < 38)].max() > 4.0  # fast before it, slowing in time (braking pass)
    stopped = (v < 0.05) & (s > 75) & (s < 85)
    assert stopped.sum() * 1e-3 > 0.8 * cfg.stop_s


def test_a_roaming_simulation_leaves_the_trail_and_drives_through_vegetation():
    from dbff.sources.sim.simulator import World

    cfg = from_dict(SimConfig, {"seed": 2, "length_m": 200.0, "world": {"ahead_m": 10.0},
                                "vehicle": {"route": "roam", "stop_every_m": 80.0}}, "sim")
    w = World(cfg)
    d = w.drive
    off = np.abs(d.xyz[:, 1] - w.trail.y(d.xyz[:, 0]))
    assert off.max() > 3.0
    i, j, _ = w.terrain.cell_of(d.xyz[:, 0], d.xyz[:, 1])
    under = w.terrain.cls[i, j]
    assert np.isin(under, [LOW_GRASS, MEDIUM_VEG, BUSHES]).mean() > 0.05
    assert ((d.speed > 0.1) & (d.speed < 4.0)).mean() > 0.1 and len(w.route.stops_m) >= 1
