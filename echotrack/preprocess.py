"""Frame pre-processing shared by training, the PyTorch evaluation and the ONNX engine. Torch-free.

One function, so every backend feeds the network the same numbers (ARCHITECTURE.md, invariant 2).

Encoded frames from the network (:func:`decode_image`) are JPEG, PNG or WebP only, and their size is read
from the format's own header before anything is decoded (:func:`image_header`), so a small file that
declares gigapixels is refused unread and a format with a decoder of its own (TIFF, BMP, ...) never
reaches it.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

IMAGE_FORMATS = ("jpeg", "png", "webp")  # what decode_image accepts


class ImageError(ValueError):
    """A frame that cannot be used: undecodable, empty, wrong shape or too large. ``code`` names the problem
    for the service's error messages; the subclasses below narrow it."""

    code = "frame_decode"


class ImageFormatError(ImageError):
    """Encoded bytes that are not JPEG, PNG or WebP (the service's code stays ``frame_decode``: other formats
    are not decoded)."""


class ImageSizeError(ImageError):
    """A frame whose header declares more pixels than allowed (or none)."""

    code = "frame_too_many_pixels"


class ImageZeroSizeError(ImageError):
    """A frame whose header declares a width or height of 0."""

    code = "frame_zero_size"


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


def image_format(data: bytes) -> str | None:
    """``"jpeg"``, ``"png"`` or ``"webp"`` from the file's signature; None for anything else."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return None


def image_header(data: bytes) -> tuple[str, int, int]:
    """``(format, width, height)`` read from a JPEG, PNG or WebP header without decoding any pixel.

    Raises :class:`ImageFormatError` for another format and :class:`ImageError` when the header of one of
    the three cannot be read (the decoder would refuse the file too)."""
    fmt = image_format(data)
    if fmt is None:
        raise ImageFormatError(f"unsupported image format (signature {bytes(data[:8])!r}); send JPEG, PNG or WebP")
    size = {"jpeg": _jpeg_size, "png": _png_size, "webp": _webp_size}[fmt](data)
    if size is None:
        raise ImageError(f"could not decode image (no {fmt.upper()} frame size in its header)")
    return fmt, size[0], size[1]


def _png_size(data: bytes) -> tuple[int, int] | None:
    """The IHDR chunk, which the PNG specification puts first."""
    if len(data) < 24 or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """The first start-of-frame marker before the scan, found the way libjpeg finds markers: bytes other
    than 0xFF between segments are skipped (libjpeg skips them with a warning), as are 0xFF fill bytes and
    stuffed ``FF 00`` pairs, so a junk byte cannot hide the frame size from this check but not from the
    decoder."""
    i = 2
    while True:
        i = data.find(b"\xff", i)
        if i < 0:
            return None
        while i < len(data) and data[i] == 0xFF:
            i += 1
        if i >= len(data):
            return None
        marker = data[i]
        i += 1
        if marker == 0x00 or marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stuffed zero or no length field
            continue
        if marker in (0xD9, 0xDA) or i + 2 > len(data):  # end of image or start of scan: no frame header
            return None
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC) carry the frame size: length, precision, height, width
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 7 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 3 : i + 7])
            return width, height
        i += struct.unpack(">H", data[i : i + 2])[0]


def _webp_size(data: bytes) -> tuple[int, int] | None:
    """The canvas of an extended file (``VP8X``), else the lossy (``VP8 ``) or lossless (``VP8L``) frame's."""
    chunk, payload = data[12:16], data[20:30]
    if chunk == b"VP8X" and len(payload) >= 10:
        return int.from_bytes(payload[4:7], "little") + 1, int.from_bytes(payload[7:10], "little") + 1
    if chunk == b"VP8 " and len(payload) >= 10 and payload[3:6] == b"\x9d\x01\x2a":
        width, height = struct.unpack("<HH", payload[6:10])
        return width & 0x3FFF, height & 0x3FFF
    if chunk == b"VP8L" and len(payload) >= 5 and payload[0] == 0x2F:
        bits = int.from_bytes(payload[1:5], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    return None


def check_image_header(data: bytes, max_pixels: int | None = None) -> tuple[int, int]:
    """``(width, height)`` of an encoded JPEG / PNG / WebP frame from its header; :class:`ImageZeroSizeError`
    if it declares no pixels, :class:`ImageSizeError` if more than ``max_pixels``, the other :class:`ImageError` of
    :func:`image_header` if it is not one of the three or its header is unreadable."""
    if not data:
        raise ImageError("empty image")
    _, width, height = image_header(data)
    if width == 0 or height == 0:
        raise ImageZeroSizeError(f"frame header declares a zero-size image ({width}x{height})")
    if max_pixels is not None and width * height > max_pixels:
        raise ImageSizeError(f"frame of {width}x{height} pixels exceeds the limit of {max_pixels} pixels")
    return width, height


def decode_image(data: bytes, max_pixels: int | None = None) -> np.ndarray:
    """Encoded JPEG / PNG / WebP bytes -> RGB uint8 ``[h, w, 3]``. The format and the size are checked from
    the header first (:func:`check_image_header`: other formats and more than ``max_pixels`` pixels are
    refused before decoding), and the decoded size again after."""
    check_image_header(data, max_pixels)
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError("could not decode image (expected JPEG, PNG or WebP)")
    if bgr.shape[0] == 0 or bgr.shape[1] == 0:
        raise ImageError("zero-size image")
    if max_pixels is not None and bgr.shape[0] * bgr.shape[1] > max_pixels:
        raise ImageSizeError(f"image of {bgr.shape[1]}x{bgr.shape[0]} exceeds the limit of {max_pixels} pixels")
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
