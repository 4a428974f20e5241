"""The embedded procedural AI2-THOR-like simulator (the default backend; no download, no GPU)."""

from iomnav_sb3.envs.simulator.build import load_scene
from iomnav_sb3.envs.simulator.config import SimulatorConfig

__all__ = ["SimulatorConfig", "load_scene"]
