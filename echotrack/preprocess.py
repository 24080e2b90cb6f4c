"""Frame pre-processing shared by training, the PyTorch evaluation and the ONNX engine. Torch-free.

One function, so every backend feeds the network the same numbers (ARCHITECTURE.md, invariant 2).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """A frame that cannot be used: undecodable, empty, wrong shape or too large."""


def _normalise(values: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """``(values / 255 - mean) / std`` in float32, the channels last."""
    return (values / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)


@functools.lru_cache(maxsize=16)
def _normalisation_table(mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """``[1, 256, 3]`` float32: ``(v / 255 - mean_c) / std_c`` for every uint8 value ``v`` and channel ``c``,
    by the same float32 operations as the per-pixel formula, so that looking it up gives the same bits."""
    table = np.ascontiguousarray(_normalise(np.arange(256, dtype=np.float32)[:, None], mean, std)[None])
    table.flags.writeable = False  # shared by every call (cached)
    return table


def preprocess_rgb(
    rgb: np.ndarray, image_hw: tuple[int, int], mean: Sequence[float], std: Sequence[float]
) -> np.ndarray:
    """An RGB uint8 frame ``[h, w, 3]`` -> float32 ``[3, H, W]``: resized to ``image_hw`` (bilinear),
    scaled to [0, 1], normalised with ``mean`` / ``std`` (torchvision's ImageNet constants by default).

    A uint8 frame is normalised by a 256-entry table per channel (``cv2.LUT``): one pass instead of four
    array operations, bit-identical to them. Any other dtype takes the formula.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ImageError(f"expected an RGB image of shape [h, w, 3], got {rgb.shape}")
    height, width = image_hw
    resized = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)  # [H, W, 3]
    if resized.dtype == np.uint8:
        image = cv2.LUT(resized, _normalisation_table(tuple(map(float, mean)), tuple(map(float, std))))
    else:
        image = _normalise(resized.astype(np.float32), mean, std)
    return np.ascontiguousarray(image.transpose(2, 0, 1))  # [3, H, W]


def decode_image(data: bytes, max_pixels: int | None = None) -> np.ndarray:
    """Encoded JPEG / PNG bytes -> RGB uint8 ``[h, w, 3]``; ``max_pixels`` bounds the decoded size.
    (The service also checks the size in the PNG / JPEG header before calling this: ``service.limits``.)"""
    if not data:
        raise ImageError("empty image")
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError("could not decode image (expected JPEG or PNG)")
    if bgr.shape[0] == 0 or bgr.shape[1] == 0:
        raise ImageError("zero-size image")
    if max_pixels is not None and bgr.shape[0] * bgr.shape[1] > max_pixels:
        raise ImageError(f"image of {bgr.shape[1]}x{bgr.shape[0]} exceeds the limit of {max_pixels} pixels")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> RGB uint8 ``[h, w, 3]``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f"image file {path} could not be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
