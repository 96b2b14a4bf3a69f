"""dbff's built-in off-road world: a procedural trail, an ATV with suspension, and TartanDrive-2.0-like
sensors (stereo, two spinning LiDARs, a Livox), written as a run folder that
:mod:`dbff.sources.sim.reader` opens as a :class:`dbff.sources.base.Run`.

    from dbff.sources.sim import SimConfig, simulate
    simulate(SimConfig(seed=0, length_m=150), "runs/sim0")
"""

from dbff.sources.sim.config import SimConfig
from dbff.sources.sim.simulate import simulate

__all__ = ["SimConfig", "simulate"]
