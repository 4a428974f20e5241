"""Settings of the embedded simulator: camera, visibility and the simulated detector."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from iomnav_sb3.constants import DEFAULT_HORIZONS, VISIBILITY_DISTANCE
from iomnav_sb3.envs.options import checked_horizons, from_options


@dataclass(frozen=True)
class SimulatorConfig:
    """Perception settings; a scene is a pure function of its name and this config.

    :param visibility_distance: AI2-THOR visibility range (m): in view, unoccluded and this close.
    :param horizons: camera horizons (degrees, positive looks down), consecutive ``HORIZON_STEP`` apart.
    :param camera_height: metres above the floor.
    :param field_of_view: horizontal and vertical field of view (degrees), AI2-THOR's default 90.
    :param image_rays: rays across the field of view in the ``image`` features.
    :param max_depth: metres; a ray that hits nothing closer reads 1.0.
    :param detection_range: metres; the simulated detector sees no farther.
    :param miss_rate: probability that the detector misses a detectable instance (fixed per state).
    :param false_positive_rate: per state and absent category, probability of a spurious box.
    :param confidence_noise: standard deviation of the (per state fixed) confidence noise.
    """

    visibility_distance: float = VISIBILITY_DISTANCE
    horizons: tuple[int, ...] = DEFAULT_HORIZONS
    camera_height: float = 1.5
    field_of_view: float = 90.0
    image_rays: int = 24
    max_depth: float = 5.0
    detection_range: float = 5.0
    miss_rate: float = 0.1
    false_positive_rate: float = 0.02
    confidence_noise: float = 0.08

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizons", checked_horizons(self.horizons))
        positive = ("visibility_distance", "camera_height", "field_of_view", "max_depth", "detection_range")
        for name in positive:
            if not 0 < getattr(self, name) < float("inf"):
                raise ValueError(f"{name} must be a positive finite number, got {getattr(self, name)!r}.")
        if (
            isinstance(self.image_rays, bool)
            or not isinstance(self.image_rays, (int, np.integer))
            or self.image_rays < 1
        ):
            raise ValueError(f"image_rays must be a whole number of at least 1, got {self.image_rays!r}.")
        if not self.confidence_noise >= 0.0:
            raise ValueError(
                f"confidence_noise is a standard deviation and must be >= 0, got {self.confidence_noise!r}."
            )
        for name in ("miss_rate", "false_positive_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)!r}.")

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> SimulatorConfig:
        """Build from keyword options, rejecting unknown names with the list of known ones."""
        return from_options(cls, options, "simulator")
