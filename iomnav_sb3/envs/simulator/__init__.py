"""The embedded procedural AI2-THOR-like simulator (the default backend; no download, no GPU)."""

from iomnav_sb3.envs.simulator.build import compile_layout, load_scene
from iomnav_sb3.envs.simulator.config import SimulatorConfig

__all__ = ["SimulatorConfig", "compile_layout", "load_scene"]
