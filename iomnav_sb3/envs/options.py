"""Validation shared by the backends' option dataclasses."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import fields
from typing import Any, TypeVar

from iomnav_sb3.constants import HORIZON_STEP

T = TypeVar("T")


def checked_horizons(horizons: Iterable[int]) -> tuple[int, ...]:
    """Camera horizons as ints, increasing in steps of ``HORIZON_STEP`` degrees, or ``ValueError``."""
    values = tuple(int(h) for h in horizons)
    if not values or any(b - a != HORIZON_STEP for a, b in zip(values, values[1:])):
        raise ValueError(f"horizons must be increasing in steps of {HORIZON_STEP} degrees, got {values}.")
    return values


def from_options(cls: type[T], options: dict[str, Any], what: str) -> T:
    """``cls(**options)``, rejecting unknown names with the list of known ones."""
    known = {f.name for f in fields(cls)}
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"Unknown {what} option(s) {sorted(unknown)}; known: {sorted(known)}.")
    return cls(**options)
