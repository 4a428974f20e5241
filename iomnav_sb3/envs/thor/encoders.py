"""Image features of live AI2-THOR frames: ResNet18 (optional torchvision, local weights) or a cheap fallback."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from iomnav_sb3.envs.offline.tables import RESNET_FEATURE_HIGH, image_shape
from iomnav_sb3.envs.thor.runtime import ThorConfig, ThorSetupError

ENCODERS = ("fallback", "resnet18")
FALLBACK_GRID = 8
_IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
_IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class FrameEncoder(Protocol):
    shape: tuple[int, ...]
    high: float  # upper bound of the features (the lower one is 0)

    def __call__(self, frame: np.ndarray) -> np.ndarray: ...


class MeanColourEncoder:
    """The fallback: mean R, G, B (scaled to [0, 1]) of an 8 x 8 grid of frame cells, 192 values."""

    shape = (FALLBACK_GRID * FALLBACK_GRID * 3,)
    high = 1.0

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame, dtype=np.float32)
        rows = np.linspace(0, frame.shape[0], FALLBACK_GRID + 1).astype(int)
        cols = np.linspace(0, frame.shape[1], FALLBACK_GRID + 1).astype(int)
        sums = np.add.reduceat(np.add.reduceat(frame, rows[:-1], axis=0), cols[:-1], axis=1)
        counts = np.diff(rows)[:, None, None] * np.diff(cols)[None, :, None]
        return (sums / counts / 255.0).astype(np.float32).ravel()


class ResNet18Encoder:
    """ImageNet ResNet18 up to its last convolution (512 x 7 x 7 for a 224 x 224 input), pooled or flattened."""

    def __init__(self, weights: str | Path, image: str = "pooled"):
        try:
            import torch
            import torchvision
        except ImportError as error:
            raise ThorSetupError(
                "encoder='resnet18' needs torchvision (pip install torchvision); use encoder='fallback' without it."
            ) from error
        path = Path(weights).expanduser()
        if not path.is_file():
            raise ThorSetupError(
                f"ResNet18 weights {path} do not exist; pass resnet_weights=<local resnet18 state-dict file> (never downloaded)."
            )
        model = torchvision.models.resnet18(weights=None)
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self._torch = torch
        self._body = torch.nn.Sequential(*list(model.children())[:-2]).eval()
        self.image = image
        self.shape = image_shape(image)
        self.high = RESNET_FEATURE_HIGH

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        torch = self._torch
        pixels = (np.asarray(frame, dtype=np.float32) / 255.0 - _IMAGENET_MEAN) / _IMAGENET_STD
        batch = torch.from_numpy(pixels.transpose(2, 0, 1).copy())[None]
        batch = torch.nn.functional.interpolate(batch, size=(224, 224), mode="bilinear", align_corners=False)
        with torch.no_grad():
            feature_map = self._body(batch)[0]
        out = feature_map.mean(dim=(1, 2)) if self.image == "pooled" else feature_map.flatten()
        return out.numpy().astype(np.float32)


def make_encoder(config: ThorConfig) -> FrameEncoder:
    """The encoder ``config`` names; ``resnet18`` needs ``resnet_weights``."""
    if config.encoder == "fallback":
        return MeanColourEncoder()
    if config.encoder == "resnet18":
        if config.resnet_weights is None:
            raise ThorSetupError(
                "encoder='resnet18' needs resnet_weights=<local resnet18 state-dict file>; it is never downloaded."
            )
        return ResNet18Encoder(config.resnet_weights, config.image)
    raise ValueError(f"Unknown encoder {config.encoder!r}; choose from {ENCODERS}.")
