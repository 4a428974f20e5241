"""On-disk cache of compiled procedural scenes, so each machine compiles a scene once.

Files live in ``$IOMNAV_CACHE_DIR`` (default ``~/.cache/iomnav_sb3/scenes``; set it to ``off`` to
disable), in a folder named after a digest of the simulator's source code and the
``SimulatorConfig``: changing either starts a fresh folder, so a stale scene is never read.
Each file carries a checksum of its scene name, folder and tables: a file that is damaged (cut
short, zero length, flipped bytes), holds other content (another scene's tables, edited arrays), or
holds NaN or infinite poses, images or detections under a checksum its writer recomputed, is reported
in a warning, compiled again and rewritten.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from iomnav_sb3.envs.simulator.config import SimulatorConfig
from iomnav_sb3.files import atomic_path

CACHE_ENV_VAR = "IOMNAV_CACHE_DIR"
TABLES = ("poses", "next_state", "image", "detections", "visible", "target_distance")
DIGEST_KEY = "digest"
FINITE_TABLES = ("poses", "image", "detections")  # observations: never NaN (target_distance is inf where unreachable)
_SOURCES = ("build.py", "cache.py", "config.py", "geometry.py", "layout.py", "perception.py")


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
    return Path(root).expanduser() / f"{_CODE_DIGEST}-{config_digest}"


def _digest(folder: Path, name: str, tables: dict[str, np.ndarray]) -> str:
    """Checksum of what a cache file must hold: its folder (code and config), scene name and tables."""
    digest = hashlib.sha256(f"{folder.name}/{name}".encode())
    for key in TABLES:
        array = np.ascontiguousarray(tables[key])
        digest.update(f"{key}:{array.dtype.str}:{array.shape}".encode())
        digest.update(array.data)
    return digest.hexdigest()


def read_tables(name: str, config: SimulatorConfig) -> dict[str, np.ndarray] | None:
    """The cached tables of scene ``name``, or None: not cached, caching off, or a file that is
    unreadable or fails its checksum (then a ``RuntimeWarning`` names it; the caller recompiles).

    :param name: scene name.
    :param config: the simulator settings the scene was compiled with.
    """
    folder = cache_folder(config)
    path = None if folder is None else folder / f"{name}.npz"
    if path is None or not path.exists():
        return None
    try:
        with path.open("rb") as handle, np.load(handle, allow_pickle=False) as data:
            tables = {key: data[key] for key in TABLES}
            stored = str(data[DIGEST_KEY])
    except Exception as error:  # whatever damage raises: BadZipFile, EOFError, bad CRC, missing key, ...
        reason = f"{type(error).__name__}: {error}"
    else:
        non_finite = [key for key in FINITE_TABLES if not np.isfinite(tables[key]).all()]
        if stored != _digest(folder, name, tables):
            reason = "its content does not match its checksum (another scene's tables, or edited)"
        elif non_finite:  # a checksum its writer recomputed proves nothing about the values
            reason = f"its {non_finite} tables hold NaN or infinite values"
        else:
            return tables
    warnings.warn(
        f"Scene cache file {path} is unusable ({reason}); compiling {name} again and rewriting it.",
        RuntimeWarning,
        stacklevel=2,
    )
    return None


def write_tables(name: str, config: SimulatorConfig, tables: dict[str, np.ndarray]) -> None:
    """Store the tables with their checksum, atomically (a reader never sees half a file); quietly
    skipped if the folder cannot be written.

    :param name: scene name.
    :param config: the simulator settings the scene was compiled with.
    :param tables: the compiled tables (``TABLES``).
    """
    folder = cache_folder(config)
    if folder is None:
        return
    try:
        with atomic_path(folder / f"{name}.npz") as partial:
            np.savez(
                partial, **{key: tables[key] for key in TABLES}, **{DIGEST_KEY: np.array(_digest(folder, name, tables))}
            )
    except OSError:
        return
