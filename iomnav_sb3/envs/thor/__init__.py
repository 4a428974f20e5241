"""Live AI2-THOR backend (``backend="thor"``): an ``ai2thor`` Controller behind the Scene protocol, and a crawler."""

from iomnav_sb3.envs.thor.runtime import ThorConfig, ThorSetupError
from iomnav_sb3.envs.thor.scene import ThorError, ThorScene, ThorSceneLoader, make_thor_loader, path_in_states

__all__ = [
    "ThorConfig",
    "ThorError",
    "ThorScene",
    "ThorSceneLoader",
    "ThorSetupError",
    "make_thor_loader",
    "path_in_states",
]
