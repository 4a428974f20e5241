"""Where scenes come from: one loader per backend, each returning a :class:`Scene` by name."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from iomnav_sb3.envs.scene_graph import Scene

BACKENDS = ("procedural", "offline", "thor")

SceneLoader = Callable[[str], Scene]


def make_scene_loader(backend: str | SceneLoader, **options: Any) -> SceneLoader:
    """A function from scene name to :class:`Scene` for ``backend`` with its ``options``.

    ``backend`` may also be such a function already (a user's own scene source); it takes no options.
    """
    if callable(backend):
        if options:
            raise ValueError(f"Options {sorted(options)} are for named backends; a callable backend takes none.")
        return backend
    if backend == "procedural":
        from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene

        return partial(load_scene, config=SimulatorConfig.from_options(options))
    if backend == "offline":
        from iomnav_sb3.envs.offline import make_offline_loader

        return make_offline_loader(**options)
    if backend == "thor":
        from iomnav_sb3.envs.thor import make_thor_loader

        return make_thor_loader(**options)
    raise ValueError(f"Unknown backend {backend!r}; choose from {BACKENDS}.")
