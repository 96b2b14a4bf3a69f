"""Typed configuration of the built-in off-road world (``sim:`` section of a preset).

Units are in the field names or docstrings: metres, seconds, m/s, degrees for mount angles.
Sensor constants follow TartanDrive 2.0's rig (MultiSense S21 stereo, two Velodyne VLP-32C, a Livox
Mid-70, as TartanDrive 2.0 describes it). Mounts are ``(x, y, z)`` metres and
``(roll, pitch, yaw)`` degrees in the vehicle frame (x forward, y left, z up, origin on the ground
under the vehicle centre at static ride height), rotations applied as intrinsic z-y-x
(yaw, then pitch, then roll); positive pitch tilts the sensor's x axis downwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

CLASS_NAMES: tuple[str, ...] = (
    "trail", "gravel", "low_grass", "medium_vegetation", "bushes", "rocks", "puddles", "mud",
)
"""The terrain classes of the built-in world, by id (the truth layer's ``cls``)."""

# VLP-32C beam elevations (deg), from Velodyne's VLP-32C user manual (non-uniform: dense near the
# horizon, sparse towards -25 and +15).
VLP32C_ELEVATIONS_DEG: tuple[float, ...] = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667,
    -4.0, -3.667, -3.333, -3.0, -2.667, -2.333, -2.0, -1.667,
    -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0,
    1.333, 1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)


@dataclass
class WorldConfig:
    """Procedural terrain: a trail through a corridor of mixed off-road classes."""

    res_m: float = 0.02
    """Truth raster cell size (m)."""
    half_width_m: float = 28.0
    """Corridor half-width (m) each side of the trail centreline; sensors see nothing beyond."""
    ahead_m: float = 55.0
    """Terrain built beyond the end of the drive (m of trail), so the last frames see ground."""
    behind_m: float = 12.0
    """Terrain built behind the start (m)."""
    flat: bool = False
    """Flat ground: no undulation, no trail bumps or ruts (objects and vegetation still stand)."""
    roughness: float = 1.0
    """Scale of the small-scale relief of the ground (trail bumps, ruts, gravel, mud); 0 is smooth."""
    undulation_m: float = 0.4
    """Standard deviation (m) of the large-scale ground undulation (wavelengths of tens of m)."""
    trail_half_width_m: float = 1.7
    """Half-width (m) of the drivable trail."""
    trail_wiggle_m: float = 7.0
    """Peak lateral excursion (m) of the trail centreline (sum of three sinusoids)."""
    two_track: bool = True
    """Two-track ruts along the trail where the wheels run."""
    gravel_weight: float = 0.8
    """Relative area weight of gravel patches off the trail."""
    low_grass_weight: float = 1.0
    """Relative area weight of low grass."""
    medium_vegetation_weight: float = 0.7
    """Relative area weight of medium vegetation (0.3-0.6 m)."""
    mud_weight: float = 0.35
    """Relative area weight of mud."""
    puddle_fraction: float = 0.025
    """Approximate fraction of the corridor covered by puddles (favouring the trail and low ground)."""
    rock_density_per_m2: float = 0.012
    """Rocks (0.2-1.0 m tall) per square metre off the trail."""
    bush_density_per_m2: float = 0.02
    """Bushes (0.4-1.0 m tall) per square metre off the trail."""
    trail_rock_density_per_m2: float = 0.02
    """Small rocks (3-8 cm) per square metre on the trail (what the tyres feel)."""


@dataclass
class VehicleConfig:
    """ATV kinematics along the trail and a four-corner quarter-car suspension."""

    v_max_mps: float = 12.0
    """Top speed on straights (m/s)."""
    a_accel_mps2: float = 1.6
    """Longitudinal acceleration (m/s^2)."""
    a_brake_mps2: float = 2.5
    """Longitudinal deceleration (m/s^2)."""
    a_lat_max_mps2: float = 2.5
    """Lateral acceleration limit (m/s^2) that sets the speed in curves."""
    rest_s: float = 1.0
    """Time at rest before moving off (s)."""
    stop_at_m: float = -1.0
    """Distance (m) along the drive of a full stop; negative: no stop."""
    stop_s: float = 2.0
    """Duration of each stop (s)."""
    stop_every_m: float = -1.0
    """Mean distance (m) between random stops (Poisson, besides ``stop_at_m``); negative: none."""
    route: Literal["trail", "roam"] = "trail"
    """``trail``: along the centreline; ``roam``: off the trail now and then (through vegetation,
    over rocks), at speeds the ground allows (:mod:`dbff.sources.sim.route`)."""
    roam_every_m: float = 50.0
    """``roam``: mean distance (m) on the trail between excursions."""
    roam_length_m: tuple[float, float] = (24.0, 50.0)
    """``roam``: range of an excursion's length along the trail (m)."""
    roam_offset_m: tuple[float, float] = (2.5, 7.0)
    """``roam``: range of an excursion's peak lateral offset from the centreline (m)."""
    class_speed_mps: dict[str, float] = field(default_factory=lambda: {
        "low_grass": 7.0, "medium_vegetation": 4.0, "bushes": 2.5, "rocks": 2.0, "mud": 4.0, "puddles": 4.5})
    """Speed caps (m/s) by the terrain class under any tyre (what a driver slows to); classes
    left out are capped only by ``v_max_mps``."""
    wheelbase_m: float = 2.0
    """Front-to-rear axle distance (m)."""
    track_m: float = 1.3
    """Left-to-right wheel distance (m)."""
    sprung_mass_kg: float = 175.0
    """Sprung mass per corner (kg)."""
    unsprung_mass_kg: float = 25.0
    """Unsprung (wheel) mass per corner (kg)."""
    spring_n_per_m: float = 2.0e4
    """Suspension spring rate per corner (N/m)."""
    damper_ns_per_m: float = 1.8e3
    """Suspension damping per corner (N s/m)."""
    tyre_n_per_m: float = 1.2e5
    """Tyre vertical stiffness (N/m)."""
    tyre_patch_m: float = 0.2
    """Tyre contact patch length (m): the ground height is averaged over it."""
    sim_hz: int = 1000
    """Integration rate of the suspension and body motion (Hz)."""
    imu_hz: int = 200
    """IMU output rate (Hz); TartanDrive's MultiSense IMU runs at 400 Hz, 200 Hz keeps files small
    and still covers HDIF's 1-30 Hz band (resample to 100 Hz for HDIF)."""
    shock_hz: int = 50
    """Shock travel rate (Hz), as TartanDrive's racepak sensors."""
    wheel_hz: int = 50
    """Wheel speed rate (Hz)."""
    accel_noise_mps2: float = 0.03
    """IMU specific-force white noise per sample (m/s^2)."""
    gyro_noise_rps: float = 0.002
    """IMU gyro white noise per sample (rad/s)."""
    shock_noise_m: float = 0.0005
    """Shock potentiometer noise (m)."""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.class_speed_mps) - set(CLASS_NAMES))
        if unknown:
            raise ValueError(f"vehicle.class_speed_mps: unknown class {unknown[0]!r}; known: {', '.join(CLASS_NAMES)}")
        for name in ("roam_length_m", "roam_offset_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"vehicle.{name}: expected 0 < low <= high, got {[lo, hi]}")


@dataclass
class DriftConfig:
    """Odometry drift of the poses handed to the mapper (Super-Odometry-class LIO, ~0.3 % of distance)."""

    enabled: bool = True
    """False: estimated poses equal the true poses."""
    yaw_rw_rad_per_sqrt_m: float = 3.0e-4
    """Heading random walk (rad per sqrt(m) travelled)."""
    tilt_rw_rad_per_sqrt_m: float = 5.0e-5
    """Roll and pitch random walk (rad per sqrt(m))."""
    scale_sigma: float = 0.002
    """Standard deviation of the run's odometry scale error (fraction of distance)."""
    xy_rw_m_per_sqrt_m: float = 0.003
    """Horizontal position random walk (m per sqrt(m))."""
    z_rw_m_per_sqrt_m: float = 0.003
    """Vertical position random walk (m per sqrt(m))."""


@dataclass
class StereoConfig:
    """Forward stereo camera (MultiSense S21-like) producing a coloured depth cloud."""

    enabled: bool = True
    full_width_px: int = 1024
    """Sensor width (px) the intrinsics refer to."""
    full_height_px: int = 544
    fx_px: float = 477.605
    """Focal length (px) at full resolution (square pixels)."""
    cx_px: float = 499.5
    cy_px: float = 252.0
    baseline_m: float = 0.2097
    decimation: int = 2
    """Render at full size / decimation (2: 512 x 272, fx 238.8); noise uses the full-size f."""
    sigma_disparity_px: float = 0.25
    """Disparity noise (px at full resolution): sigma_z = z^2 sigma_d / (f b)."""
    max_range_m: float = 38.0
    """Points farther than this (depth along the optical axis, m) are dropped."""
    dropout: float = 0.03
    """Random per-pixel dropout probability."""
    texture_min: float = 4.0
    """Local intensity contrast (grey levels, 5 x 5 std) under which matching fails..."""
    texture_dropout: float = 0.7
    """...with this probability (puddles, smooth mud)."""
    dark_level: float = 35.0
    """Mean grey level under which matching fails (probability ``texture_dropout``)."""
    flying_prob: float = 0.6
    """Probability that a pixel next to a depth edge becomes a flying pixel (depth in between)."""
    edge_jump_m: float = 0.5
    """Depth jump (m) between neighbouring pixels that counts as a depth edge."""
    mount_xyz_m: tuple[float, float, float] = (0.6, 0.0, 1.6)
    mount_rpy_deg: tuple[float, float, float] = (0.0, 12.0, 0.0)
    """Camera body (x forward) orientation; points are written in the optical frame (z forward,
    x right, y down)."""
    sample_rings_m: tuple[float, ...] = (6.0, 12.0, 24.0)
    """Range breaks (m) of terrain sampling: stride 1, 2, 4, 8 truth cells between them."""


@dataclass
class LidarMount:
    """One spinning LiDAR's pose on the vehicle."""

    xyz_m: tuple[float, float, float] = (0.2, 0.45, 1.8)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class VelodyneConfig:
    """Two VLP-32C-like spinning LiDARs (sweeps with per-point time offsets)."""

    enabled: bool = True
    elevations_deg: tuple[float, ...] = VLP32C_ELEVATIONS_DEG
    n_azimuth: int = 1800
    """Firings per revolution (0.2 deg at 10 Hz)."""
    sweep_s: float = 0.1
    """Revolution period (s); a frame at t covers [t - sweep_s / 2, t + sweep_s / 2)."""
    noise_m: float = 0.015
    """Range noise standard deviation (m): about +/-3 cm at two sigma."""
    max_range_m: float = 45.0
    min_range_m: float = 1.0
    water_dropout: float = 0.8
    """Return loss on puddles (specular water)."""
    sample_rings_m: tuple[float, ...] = (10.0, 20.0)
    """Range breaks (m): terrain sampled at stride 2, 4, 8 truth cells (4, 8, 16 cm at 2 cm)."""
    mounts: tuple[LidarMount, ...] = (
        LidarMount((0.2, 0.45, 1.8), (0.0, 0.0, 0.0)),
        LidarMount((0.2, -0.45, 1.8), (0.0, 0.0, 0.0)),
    )


@dataclass
class LivoxConfig:
    """Livox Mid-70-like forward LiDAR: circular FOV, non-repetitive rosette scan."""

    enabled: bool = True
    fov_deg: float = 70.4
    points_per_frame: int = 10000
    """Firings per 0.1 s frame (100 k points/s)."""
    noise_m: float = 0.02
    max_range_m: float = 45.0
    min_range_m: float = 0.5
    bin_deg: float = 0.4
    """Angular cell of the z-buffer (deg)."""
    water_dropout: float = 0.8
    mount_xyz_m: tuple[float, float, float] = (1.1, 0.0, 1.3)
    mount_rpy_deg: tuple[float, float, float] = (0.0, 20.0, 0.0)
    sample_rings_m: tuple[float, ...] = (10.0, 20.0)


@dataclass
class SimConfig:
    """The whole simulated run: world, drive, sensors and odometry drift."""

    seed: int = 0
    """Everything is a deterministic function of the config including this seed."""
    name: str = "sim"
    length_m: float = 150.0
    """Distance driven (m)."""
    poses_hz: float = 10.0
    """Pose and sensor frame rate (Hz)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    velodyne: VelodyneConfig = field(default_factory=VelodyneConfig)
    livox: LivoxConfig = field(default_factory=LivoxConfig)

    def __post_init__(self) -> None:
        if not self.length_m > 0:
            raise ValueError(f"length_m must be positive, got {self.length_m}")
        if not self.poses_hz > 0:
            raise ValueError(f"poses_hz must be positive, got {self.poses_hz}")
        w = self.world
        if not 0 < w.res_m <= min(0.5, w.half_width_m / 4):
            raise ValueError(f"world.res_m: the truth raster's cell must lie in (0, {min(0.5, w.half_width_m / 4):g}] m, "
                             f"got {w.res_m}")
        for key, value in (("stereo.decimation", self.stereo.decimation), ("velodyne.n_azimuth", self.velodyne.n_azimuth),
                           ("livox.points_per_frame", self.livox.points_per_frame)):
            if value < 1:
                raise ValueError(f"{key}: must be >= 1, got {value}")
        for key, sensor in (("velodyne", self.velodyne), ("livox", self.livox)):
            if not 0 <= sensor.min_range_m < sensor.max_range_m:
                raise ValueError(f"{key}: expected 0 <= min_range_m < max_range_m, got {sensor.min_range_m}, {sensor.max_range_m}")
        if not self.stereo.max_range_m > 0:
            raise ValueError(f"stereo.max_range_m: must be > 0, got {self.stereo.max_range_m}")
