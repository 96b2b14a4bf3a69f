"""dbff's built-in off-road world: a procedural trail, an ATV with suspension, and TartanDrive-2.0-like
sensors, written as a run folder that :mod:`dbff.sources.sim.reader` opens as a
:class:`dbff.sources.base.Run`.

    from dbff.sources.sim import SimConfig, simulate
    simulate(SimConfig(seed=0, length_m=150), "runs/sim0")

Pieces (each deterministic from ``SimConfig.seed``):

* :mod:`.world`: trail centreline and the 2 cm truth rasters (height, colour, class) of the corridor,
  and the ground the tyres roll on under the canopy;
* :mod:`.route`: where the vehicle drives (the trail, or ``vehicle.route: roam`` off it now and then)
  and the speeds the ground allows;
* :mod:`.vehicle`: speed profile, four-corner quarter-car suspension at 1 kHz, IMU (200 Hz), shock
  travel and wheel speed (50 Hz), 10 Hz true poses and drifted odometry;
* :mod:`.render`, :mod:`.stereo`, :mod:`.lidar`: z-buffer splatting of terrain samples into the
  stereo image, the VLP-32C range images (per-point firing times) and the Livox rosette;
* :mod:`.simulator`: :func:`simulate`, which drives them all and writes a run;
* :mod:`.writer`, :mod:`.reader`: the run folder.

Frames. Vehicle: x forward, y left, z up, origin on the ground under the vehicle centre at static
ride height (heights near the vehicle read about 0 in the ego frame). Default mounts
(``T_vehicle_sensor`` in ``run.json``): stereo at (0.6, 0, 1.6) m pitched 12 deg down, points in
its optical frame (z forward, x right, y down); VLP-32C heads at (0.2, +/-0.45, 1.8) m, level;
Livox at (1.1, 0, 1.3) m pitched 20 deg down (x forward). Sensors capture with the *true* poses
(with suspension roll and pitch; per firing time for sweeps); ``Run.poses`` is the drifted
odometry and ``Run.true_poses`` the truth.
"""

from dbff.sources.sim.config import SimConfig

__all__ = ["SimConfig", "simulate"]


def __getattr__(name: str):
    # The simulator imports torch; its config must load without it (dbff.settings).
    if name == "simulate":
        from dbff.sources.sim.simulator import simulate

        return simulate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
