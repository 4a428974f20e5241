"""Argument checks shared by the envs, memories and policies: errors that name the argument and the choices."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any


def check_choice(name: str, value: Any, choices: Collection[Any]) -> None:
    """Raise a ValueError naming ``name`` and ``choices`` unless ``value`` is one of them."""
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}; choose from {tuple(choices)}.")
