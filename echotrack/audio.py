"""Decoding and resampling of spoken queries to the 16 kHz mono waveform HuBERT expects.

The paper encodes each spoken expression with HuBERT (Sec. 3.1, the audio feature A of Eq. 1), which
takes a 16 kHz mono waveform. This module turns whatever the user sends (wav / flac / ogg / mp3, any
rate, any channel count) into ``waveform_16k``: float32, mono, in ``[-1, 1]``.

Torch-free and scipy-free on purpose: the ONNX service (base install: numpy + soundfile) and the
PyTorch data pipeline share it, so both see the same samples for the same file.

Resampling is a windowed-sinc polyphase filter (the same construction as torchaudio's
``sinc_interp_kaiser``): the rate ratio is reduced to ``new / orig`` by their gcd; each of the ``new``
output phases has its own Kaiser-windowed sinc kernel, low-passed at ``rolloff * min(orig, new) / 2``
to stop aliasing; the output is one matrix product of those kernels with strided windows of the
padded input. Unlike FFT resampling it does not assume the signal is periodic, so nothing wraps
around from the end of a clip to its start.
"""

from __future__ import annotations

import io
import math
from fractions import Fraction
from functools import lru_cache
from pathlib import Path
from typing import BinaryIO

import numpy as np
import soundfile as sf

__all__ = ["AudioError", "AudioEmptyError", "AudioDecodeError", "AudioDurationError", "load_audio", "resample",
           "duration_s", "check_duration", "MAX_SAMPLE_RATE_HZ"]

# Filter design: resampy's "kaiser_best" (64 zero crossings either side, Kaiser beta 14.77, cut-off at
# 0.9476 of the lower Nyquist frequency). Resampling 44.1 kHz to 16 kHz, the pass band is flat to 0.1 %
# up to about 7 kHz, and tones above the new 8 kHz Nyquist frequency are suppressed (aliasing).
_ZERO_CROSSINGS = 64
_KAISER_BETA = 14.769656459379492
_ROLLOFF = 0.9475937167399596
# Largest reduced rate (orig / gcd or new / gcd) the polyphase table is built for; odd rates such as
# 44101 Hz have their ratio approximated within a few ppm (an inaudible time stretch) instead.
_MAX_REDUCED_RATE = 2000


class AudioError(ValueError):
    """The audio input cannot be used: empty, undecodable, silent of samples or non-finite. ``code`` names
    the problem for the service's error responses; the subclasses below narrow it."""

    code = "audio_invalid"


class AudioEmptyError(AudioError):
    """The input has no bytes at all."""

    code = "audio_empty"


class AudioDecodeError(AudioError):
    """soundfile cannot decode the input (not audio, or a codec it does not know)."""

    code = "audio_decode"


class AudioDurationError(AudioError):
    """The audio is shorter or longer than the bounds checked (:func:`check_duration`, or ``load_audio``'s
    ``max_duration_s``)."""

    code = "audio_duration"


class AudioFileNotFoundError(AudioError, FileNotFoundError):
    """The audio path does not exist (an ``AudioError`` and a ``FileNotFoundError``)."""


def load_audio(source: str | Path | bytes | bytearray | BinaryIO, target_rate: int = 16000, *,
               max_duration_s: float | None = None) -> np.ndarray:
    """Decode ``source`` and return a float32 mono waveform ``[S]`` at ``target_rate`` in ``[-1, 1]``.

    ``source`` is a path, the encoded bytes, or a binary file object. Multi-channel audio is mixed
    down by the mean over channels; the result is resampled with :func:`resample` and clipped to
    ``[-1, 1]`` (float files and the resampler's ringing may overshoot slightly).

    The audio is decoded in blocks. With ``max_duration_s`` a file longer than that is refused by the
    duration its header declares, before decoding, and otherwise as soon as the decoded blocks pass it, so
    a small file that decodes to hours of samples never takes more memory than ``max_duration_s`` of them.

    Raises :class:`AudioError` for an empty input, data soundfile cannot decode, a sample rate above
    ``MAX_SAMPLE_RATE_HZ``, zero decoded samples or non-finite samples, :class:`AudioDurationError` past
    ``max_duration_s``, and :class:`AudioFileNotFoundError` (also a ``FileNotFoundError``) for a
    missing path. Every message names the input.
    """
    if not isinstance(target_rate, int) or isinstance(target_rate, bool) or target_rate <= 0:
        raise ValueError(f"target_rate must be a positive integer, got {target_rate!r}")
    name, data = _read_bytes(source)
    try:
        mono, rate = _decode_mono(data, name, max_duration_s)  # [S] float64
    except AudioError:
        raise
    except (sf.SoundFileError, RuntimeError, TypeError, ValueError, EOFError) as exc:
        reason = getattr(exc, "error_string", None) or str(exc)  # libsndfile's own words, if any
        raise AudioDecodeError(f"could not decode audio from {name}: {reason}") from None
    mono = resample(mono, int(rate), target_rate)
    return np.clip(mono, -1.0, 1.0).astype(np.float32)


MAX_SAMPLE_RATE_HZ = 192000  # higher rates are refused: they would let max_duration_s hold more samples
_BLOCK_VALUES = 1 << 18  # samples of all channels together decoded per block
_UNKNOWN_FRAMES = 1 << 62  # libsndfile's frame count of a header that does not say (SF_COUNT_MAX)


def _decode_mono(data: bytes, name: str, max_duration_s: float | None) -> tuple[np.ndarray, int]:
    """``(mono float64 [S], rate)`` of encoded audio, decoded block by block (see :func:`load_audio`)."""
    with sf.SoundFile(io.BytesIO(data)) as f:
        rate, channels, declared = int(f.samplerate), int(f.channels), int(f.frames)
        if channels == 0:
            raise AudioError(f"audio from {name} has zero samples")
        if not 0 < rate <= MAX_SAMPLE_RATE_HZ:
            raise AudioError(f"audio from {name} has a sample rate of {rate} Hz; at most {MAX_SAMPLE_RATE_HZ} Hz "
                             "is supported")
        limit = None if max_duration_s is None else int(math.floor(max_duration_s * rate))
        if limit is not None and _UNKNOWN_FRAMES > declared > limit:
            raise AudioDurationError(f"audio is {declared / rate:.3f} s long by its header, longer than the maximum "
                                     f"of {max_duration_s} s")
        blocks, total = [], 0
        while True:
            block = f.read(max(1, _BLOCK_VALUES // channels), dtype="float32", always_2d=True)  # [n, C]
            if block.shape[0] == 0:
                break
            if not np.isfinite(block).all():
                raise AudioError(f"audio from {name} contains non-finite samples (NaN or inf)")
            total += block.shape[0]
            if limit is not None and total > limit:
                raise AudioDurationError(f"audio from {name} decodes to more than the maximum of {max_duration_s} s")
            blocks.append(block.mean(axis=1, dtype=np.float64))  # [n]
    if total == 0:
        raise AudioError(f"audio from {name} has zero samples")
    return np.concatenate(blocks), rate


def _read_bytes(source: str | Path | bytes | bytearray | BinaryIO) -> tuple[str, bytes]:
    """``(description for messages, encoded bytes)`` of any accepted source."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise AudioFileNotFoundError(f"audio file not found: {path}")
        data = path.read_bytes()
        name = f"file {path}"
    elif isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        name = "bytes input"
    elif hasattr(source, "read"):
        data = source.read()
        if not isinstance(data, (bytes, bytearray)):
            raise AudioError(
                f"audio stream {source!r} must be opened in binary mode, it returned {type(data)}"
            )
        data = bytes(data)
        name = f"stream {getattr(source, 'name', type(source).__name__)}"
    else:
        raise AudioError(f"audio source must be a path, bytes or a binary file object, got {type(source)}")
    if not data:
        raise AudioEmptyError(f"audio from {name} is empty (0 bytes)")
    return name, data


def resample(wave: np.ndarray, orig_rate: int, target_rate: int) -> np.ndarray:
    """Band-limited resampling of a mono waveform ``[S]`` from ``orig_rate`` to ``target_rate`` Hz.

    Returns float32 ``[ceil(S * target_rate / orig_rate)]``; equal rates return a float32 copy.
    Windowed-sinc polyphase filtering, see the module docstring. A ratio whose reduced terms exceed
    ``_MAX_REDUCED_RATE`` is replaced by the nearest ratio with smaller terms.
    """
    wave = np.asarray(wave)
    if wave.ndim != 1:
        raise ValueError(f"resample expects a mono waveform [S], got shape {wave.shape}")
    for label, rate in (("orig_rate", orig_rate), ("target_rate", target_rate)):
        if not isinstance(rate, (int, np.integer)) or isinstance(rate, bool) or rate <= 0:
            raise ValueError(f"{label} must be a positive integer, got {rate!r}")
    if orig_rate == target_rate or wave.shape[0] == 0:
        return wave.astype(np.float32, copy=True)
    ratio = Fraction(int(target_rate), int(orig_rate))
    if max(ratio.numerator, ratio.denominator) > _MAX_REDUCED_RATE:
        limit = max(1, _MAX_REDUCED_RATE * ratio.denominator // max(ratio.numerator, ratio.denominator))
        ratio = ratio.limit_denominator(limit)
    orig, new = ratio.denominator, ratio.numerator
    kernels, width = _sinc_kernels(orig, new)  # [new, K], K = 2 * width + orig
    num_samples = wave.shape[0]
    num_out = -(-num_samples * new // orig)  # ceil
    # Enough blocks of `orig` input samples to produce num_out outputs (each block gives `new`).
    num_blocks = -(-num_out // new)
    padded = np.zeros(num_blocks * orig + kernels.shape[1], dtype=np.float64)
    padded[width : width + num_samples] = wave
    windows = np.lib.stride_tricks.sliding_window_view(padded, kernels.shape[1])[::orig][:num_blocks]
    # windows: [num_blocks, K] -> out: [num_blocks, new] -> [num_blocks * new]
    out = (windows @ kernels.T).reshape(-1)
    return out[:num_out].astype(np.float32)


@lru_cache(maxsize=16)
def _sinc_kernels(orig: int, new: int) -> tuple[np.ndarray, int]:
    """Polyphase Kaiser-windowed sinc kernels ``[new, 2 * width + orig]`` and the padding ``width``.

    Output sample ``j * new + p`` sits at input time ``j * orig + p * orig / new`` (in input samples);
    kernel ``p`` weighs input samples ``j * orig - width ... j * orig + width + orig - 1`` around it.
    """
    base = min(orig, new) * _ROLLOFF  # cut-off, in cycles per `orig * new` samples
    width = math.ceil(_ZERO_CROSSINGS * orig / base)
    offsets = np.arange(-width, width + orig, dtype=np.float64) / orig  # [K], in units of orig blocks
    phases = -np.arange(new, dtype=np.float64)[:, None] / new  # [new, 1]
    t = (phases + offsets[None, :]) * base  # [new, K], in zero crossings of the low-pass sinc
    t = np.clip(t, -_ZERO_CROSSINGS, _ZERO_CROSSINGS)
    window = np.i0(_KAISER_BETA * np.sqrt(1.0 - (t / _ZERO_CROSSINGS) ** 2)) / np.i0(_KAISER_BETA)
    return np.sinc(t) * window * (base / orig), width


def duration_s(wave: np.ndarray, rate: int) -> float:
    """Duration in seconds of a waveform ``[S]`` sampled at ``rate`` Hz."""
    if rate <= 0:
        raise ValueError(f"rate must be positive, got {rate!r}")
    return float(np.asarray(wave).shape[-1]) / float(rate)


def check_duration(
    wave: np.ndarray, rate: int, min_s: float | None = None, max_s: float | None = None
) -> None:
    """Raise :class:`AudioDurationError` unless ``min_s <= duration <= max_s`` (a ``None`` bound is not
    checked)."""
    seconds = duration_s(wave, rate)
    if min_s is not None and seconds < min_s:
        raise AudioDurationError(f"audio is {seconds:.3f} s long, shorter than the minimum of {min_s} s")
    if max_s is not None and seconds > max_s:
        raise AudioDurationError(f"audio is {seconds:.3f} s long, longer than the maximum of {max_s} s")
