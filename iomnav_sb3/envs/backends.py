"""Where scenes come from: one loader per backend, each returning a :class:`Scene` by name."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from iomnav_sb3.envs.scene_graph import Scene

BACKENDS = ("procedural",)

SceneLoader = Callable[[str], Scene]


def make_scene_loader(backend: str, **options: Any) -> SceneLoader:
    """A function from scene name to :class:`Scene` for ``backend`` with its ``options``."""
    if backend == "procedural":
        from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene

        config = SimulatorConfig.from_options(options)
        return lambda name: load_scene(name, config)
    raise ValueError(f"Unknown backend {backend!r}; choose from {BACKENDS}.")
