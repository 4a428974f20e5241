"""Argument checks shared by the envs, memories and policies: errors that name the argument and the choices."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any


def check_choice(name: str, value: Any, choices: Collection[Any]) -> None:
    """Raise a ValueError naming ``name`` and ``choices`` unless ``value`` is one of them."""
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}; choose from {tuple(choices)}.")


CONVERSION = (  # what to do with a run folder or model of an older format
    "convert it once with `python scripts/convert_committed_runs.py FOLDER` in the iomnav-sb3 repository "
    "(FOLDER: the run folder or one above it)"
)


class OlderRunFormatError(ValueError):
    """A run folder or model written by an older version of iomnav, in a format this one does not read."""
