"""Frame pre-processing: the lookup-table normalisation gives exactly the per-pixel formula's numbers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from echotrack.preprocess import ImageError, preprocess_rgb

IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


def _formula(rgb, image_hw, mean, std):
    """The definition: resize, scale to [0, 1], normalise per channel, channels first."""
    resized = cv2.resize(rgb, (image_hw[1], image_hw[0]), interpolation=cv2.INTER_LINEAR)
    image = (resized.astype(np.float32) / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return image.transpose(2, 0, 1)


@pytest.mark.parametrize("source_hw", [(192, 320), (720, 1280), (37, 53)])
@pytest.mark.parametrize("mean_std", [IMAGENET, ((0.5, 0.25, 0.0), (0.5, 2.0, 1.0)), ([0.1] * 3, [0.3] * 3)])
def test_uint8_frames_equal_the_formula_bit_for_bit(source_hw, mean_std):
    rng = np.random.default_rng(sum(source_hw))
    rgb = rng.integers(0, 256, (*source_hw, 3), dtype=np.uint8)
    rgb[0, 0] = (0, 0, 0)
    rgb[-1, -1] = (255, 255, 255)
    got = preprocess_rgb(rgb, (192, 320), *mean_std)
    expected = _formula(rgb, (192, 320), *mean_std)
    assert got.dtype == np.float32 and got.shape == (3, 192, 320) and got.flags.c_contiguous
    np.testing.assert_array_equal(got, expected)


def test_every_uint8_value_of_every_channel_maps_as_the_formula():
    values = np.arange(256, dtype=np.uint8)
    rgb = np.stack([values, values[::-1], np.roll(values, 7)], -1).reshape(16, 16, 3)
    np.testing.assert_array_equal(preprocess_rgb(rgb, (16, 16), *IMAGENET), _formula(rgb, (16, 16), *IMAGENET))


def test_other_dtypes_take_the_formula():
    rgb = np.random.default_rng(0).uniform(0, 255, (24, 40, 3)).astype(np.float32)
    np.testing.assert_array_equal(preprocess_rgb(rgb, (12, 20), *IMAGENET), _formula(rgb, (12, 20), *IMAGENET))


@pytest.mark.parametrize("shape", [(10, 10), (10, 10, 4), (0, 10, 3), (10, 0, 3)])
def test_bad_shapes_are_image_errors(shape):
    with pytest.raises(ImageError, match=r"\[h, w, 3\]"):
        preprocess_rgb(np.zeros(shape, np.uint8), (8, 8), *IMAGENET)


# ---- encoded frames: JPEG, PNG, WebP only, sizes from their headers -------------------------------------
def _encoded(ext: str, params: list[int] | None = None, shape=(37, 53, 3)) -> bytes:
    import cv2

    rgb = np.random.default_rng(1).integers(0, 255, shape, dtype=np.uint8)
    ok, buf = cv2.imencode(ext, rgb, params or [])
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("ext, params, fmt", [
    (".jpg", [], "jpeg"), (".jpg", [2, 1], "jpeg"),  # 2: IMWRITE_JPEG_PROGRESSIVE
    (".png", [], "png"), (".webp", [64, 80], "webp"), (".webp", [64, 101], "webp"),  # 64: IMWRITE_WEBP_QUALITY
])
def test_the_header_gives_the_size_and_the_frame_decodes(ext, params, fmt):
    from echotrack.preprocess import decode_image, image_header

    data = _encoded(ext, params)
    assert image_header(data) == (fmt, 53, 37)
    assert decode_image(data).shape == (37, 53, 3)


def test_a_junk_byte_does_not_hide_a_jpegs_size():
    """libjpeg skips bytes between segments; so does the header check, which then sees the real size."""
    from echotrack.preprocess import ImageSizeError, decode_image, image_header

    data = _encoded(".jpg")
    app0_end = 4 + int.from_bytes(data[4:6], "big")
    junk = data[:app0_end] + b"\x42\x42" + data[app0_end:]
    assert image_header(junk) == ("jpeg", 53, 37)
    with pytest.raises(ImageSizeError, match="53x37"):
        decode_image(junk, max_pixels=1000)


def test_other_formats_and_headerless_bytes_are_refused_before_decoding():
    from echotrack.preprocess import ImageError, ImageFormatError, ImageZeroSizeError, decode_image

    for ext in (".tiff", ".bmp"):
        with pytest.raises(ImageFormatError, match="JPEG, PNG or WebP"):
            decode_image(_encoded(ext))
    with pytest.raises(ImageError, match="no JPEG frame size"):
        decode_image(b"\xff\xd8\xff\xe0 no frame header here" * 4)
    png = bytearray(_encoded(".png"))
    png[16:24] = bytes(8)  # IHDR width and height 0
    with pytest.raises(ImageZeroSizeError):
        decode_image(bytes(png))
