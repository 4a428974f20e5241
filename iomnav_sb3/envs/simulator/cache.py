"""On-disk cache of compiled procedural scenes, so each machine compiles a scene once.

Files live in ``$IOMNAV_CACHE_DIR`` (default ``~/.cache/iomnav_sb3/scenes``; set it to ``off`` to
disable), in a folder named after a digest of the simulator's source code and the
``SimulatorConfig``: changing either starts a fresh folder, so a stale scene is never read.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from iomnav_sb3.envs.simulator.config import SimulatorConfig

CACHE_ENV_VAR = "IOMNAV_CACHE_DIR"
TABLES = ("poses", "next_state", "image", "detections", "visible", "target_distance")
_SOURCES = ("build.py", "config.py", "geometry.py", "layout.py", "perception.py")


def _code_digest() -> str:
    folder = Path(__file__).parent
    digest = hashlib.sha256()
    for name in _SOURCES:
        digest.update((folder / name).read_bytes())
    return digest.hexdigest()[:12]


_CODE_DIGEST = _code_digest()


def cache_folder(config: SimulatorConfig) -> Path | None:
    """Where scenes compiled with ``config`` are kept, or None when caching is off."""
    root = os.environ.get(CACHE_ENV_VAR, str(Path.home() / ".cache" / "iomnav_sb3" / "scenes"))
    if root.lower() in ("", "off", "0", "none"):
        return None
    config_digest = hashlib.sha256(repr(sorted(asdict(config).items())).encode()).hexdigest()[:12]
    return Path(root) / f"{_CODE_DIGEST}-{config_digest}"


def read_tables(name: str, config: SimulatorConfig) -> dict[str, np.ndarray] | None:
    """The cached tables of scene ``name``, or None (not cached, caching off, or unreadable)."""
    folder = cache_folder(config)
    path = None if folder is None else folder / f"{name}.npz"
    if path is None or not path.exists():
        return None
    try:
        with np.load(path) as data:
            return {key: data[key] for key in TABLES}
    except (OSError, KeyError, ValueError):  # a damaged file is recompiled, and then rewritten
        return None


def write_tables(name: str, config: SimulatorConfig, tables: dict[str, np.ndarray]) -> None:
    """Store the tables atomically (a reader never sees half a file); quietly skipped if the
    folder cannot be written."""
    folder = cache_folder(config)
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, suffix=".npz.partial", delete=False) as handle:
            np.savez(handle, **{key: tables[key] for key in TABLES})
        os.replace(handle.name, folder / f"{name}.npz")
    except OSError:
        return
