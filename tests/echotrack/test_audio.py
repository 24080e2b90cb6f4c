"""Decoding and resampling of spoken queries (echotrack/audio.py)."""

import io

import numpy as np
import pytest
import soundfile as sf

from echotrack.audio import AudioError, check_duration, duration_s, load_audio, resample


def _sine(freq_hz: float, rate: int, seconds: float = 1.0, amplitude: float = 0.5) -> np.ndarray:
    t = np.arange(int(rate * seconds)) / rate
    return (amplitude * np.sin(2 * np.pi * freq_hz * t)).astype(np.float32)


def _fit_tone(wave: np.ndarray, rate: int, freq_hz: float) -> tuple[float, float]:
    """Least-squares amplitude of a ``freq_hz`` tone in ``wave`` and the relative residual of the fit."""
    t = np.arange(len(wave)) / rate
    basis = np.stack([np.sin(2 * np.pi * freq_hz * t), np.cos(2 * np.pi * freq_hz * t)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, wave.astype(np.float64), rcond=None)
    residual = np.linalg.norm(wave - basis @ coef) / np.linalg.norm(wave)
    return float(np.hypot(*coef)), float(residual)


def _peak_hz(wave: np.ndarray, rate: int) -> float:
    spectrum = np.abs(np.fft.rfft(wave * np.hanning(len(wave)), n=8 * len(wave)))
    return float(np.fft.rfftfreq(8 * len(wave), 1 / rate)[np.argmax(spectrum)])


@pytest.mark.parametrize("orig_rate", [44100, 22050, 8000, 48000])
def test_resampled_sine_keeps_frequency_and_amplitude(orig_rate):
    out = resample(_sine(1000.0, orig_rate), orig_rate, 16000)
    assert out.dtype == np.float32 and out.shape == (16000,)
    interior = out[800:-800]  # away from the zero padding at both ends
    amplitude, residual = _fit_tone(interior, 16000, 1000.0)
    assert amplitude == pytest.approx(0.5, rel=0.01)
    assert residual < 0.01  # nothing but the 1 kHz tone is left
    assert _peak_hz(interior, 16000) == pytest.approx(1000.0, rel=0.01)


def test_resample_suppresses_tones_above_the_new_nyquist_frequency():
    # 11 kHz at 44.1 kHz would alias to 5 kHz at 16 kHz without the low-pass filter.
    out = resample(_sine(11000.0, 44100), 44100, 16000)
    assert np.abs(out[800:-800]).max() < 1e-3


def test_resample_matches_scipy_on_band_limited_signal():
    scipy_signal = pytest.importorskip("scipy.signal")
    rng = np.random.default_rng(0)
    rate = 44100
    t = np.arange(rate) / rate
    freqs = rng.uniform(100, 6000, size=8)
    wave = sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 6)) for f in freqs) / 8
    ours = resample(wave, rate, 16000)
    reference = scipy_signal.resample_poly(wave, 160, 441)
    assert ours.shape == reference.shape
    np.testing.assert_allclose(ours[1000:-1000], reference[1000:-1000], atol=2e-3)


def test_resample_identity_and_odd_rates():
    wave = _sine(440.0, 16000, 0.1)
    same = resample(wave, 16000, 16000)
    np.testing.assert_array_equal(same, wave)
    assert same is not wave
    odd = resample(_sine(1000.0, 44101), 44101, 16000)  # ratio approximated, still accurate
    assert odd.shape == (16000,)
    assert _fit_tone(odd[800:-800], 16000, 1000.0)[0] == pytest.approx(0.5, rel=0.01)
    with pytest.raises(ValueError, match="orig_rate"):
        resample(wave, 0, 16000)
    with pytest.raises(ValueError, match="mono"):
        resample(np.zeros((2, 10)), 16000, 8000)


@pytest.mark.parametrize(
    ("fmt", "subtype", "suffix"),
    [
        ("WAV", "PCM_16", ".wav"),
        ("FLAC", "PCM_16", ".flac"),
        ("OGG", "VORBIS", ".ogg"),
        ("MP3", "MPEG_LAYER_III", ".mp3"),
    ],
)
def test_load_audio_formats(tmp_path, fmt, subtype, suffix):
    if fmt not in sf.available_formats() or subtype not in sf.available_subtypes(fmt):
        pytest.skip(f"this libsndfile ({sf.__libsndfile_version__}) cannot write {fmt}/{subtype}")
    path = tmp_path / f"tone{suffix}"
    sf.write(path, _sine(1000.0, 22050), 22050, format=fmt, subtype=subtype)
    for source in (path, str(path), path.read_bytes(), io.BytesIO(path.read_bytes())):
        wave = load_audio(source)
        assert wave.dtype == np.float32 and wave.ndim == 1
        assert np.abs(wave).max() <= 1.0
        # Lossy codecs add encoder delay / padding: allow a few frames of length difference.
        assert abs(len(wave) - 16000) < 2000
        amplitude, _ = _fit_tone(wave[2000:-2000], 16000, 1000.0)
        assert amplitude == pytest.approx(0.5, rel=0.05 if fmt in ("OGG", "MP3") else 0.01)


def test_load_audio_downmixes_stereo_by_mean(tmp_path):
    left = _sine(1000.0, 16000, 0.5, amplitude=0.8)
    right = np.zeros_like(left)
    path = tmp_path / "stereo.wav"
    sf.write(path, np.stack([left, right], axis=1), 16000, subtype="FLOAT")
    wave = load_audio(path)
    np.testing.assert_allclose(wave, left / 2, atol=1e-6)


def test_load_audio_target_rate(tmp_path):
    path = tmp_path / "tone.wav"
    sf.write(path, _sine(1000.0, 44100), 44100)
    wave = load_audio(path, target_rate=8000)
    assert wave.shape == (8000,)
    assert duration_s(wave, 8000) == pytest.approx(1.0)


def test_load_audio_errors_are_clear(tmp_path):
    with pytest.raises(AudioError, match="empty"):
        load_audio(b"")
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    with pytest.raises(AudioError, match="is empty"):
        load_audio(empty)
    with pytest.raises(AudioError, match="could not decode audio"):
        load_audio(b"RIFF\x00\x01garbage-not-a-wave-file" * 10)
    text = tmp_path / "notes.txt"
    text.write_text("this is not audio\n" * 20)
    with pytest.raises(AudioError, match=f"could not decode audio from file {text}"):
        load_audio(text)
    missing = tmp_path / "missing.mp3"
    with pytest.raises(FileNotFoundError, match="missing.mp3") as info:
        load_audio(missing)
    assert isinstance(info.value, AudioError)
    # A valid header with no samples.
    silent = io.BytesIO()
    sf.write(silent, np.zeros((0, 1), np.float32), 16000, format="WAV")
    with pytest.raises(AudioError, match="zero samples"):
        load_audio(silent.getvalue())
    # Float WAV with a NaN.
    bad = io.BytesIO()
    samples = np.zeros(100, np.float32)
    samples[10] = np.nan
    sf.write(bad, samples, 16000, format="WAV", subtype="FLOAT")
    with pytest.raises(AudioError, match="non-finite"):
        load_audio(bad.getvalue())
    # Truncated file: header says more data than there is, or the data is cut mid-frame.
    good = io.BytesIO()
    sf.write(good, _sine(1000.0, 16000, 0.1), 16000, format="FLAC")
    with pytest.raises(AudioError):
        load_audio(good.getvalue()[:40])


def test_check_duration_names_bounds():
    wave = np.zeros(8000, np.float32)
    check_duration(wave, 16000, 0.2, 30.0)
    with pytest.raises(AudioError, match="minimum of 1.0 s"):
        check_duration(wave, 16000, min_s=1.0)
    with pytest.raises(AudioError, match="maximum of 0.25 s"):
        check_duration(wave, 16000, max_s=0.25)


def test_max_duration_refuses_by_the_header_or_while_decoding():
    from echotrack.audio import AudioDurationError

    buf = io.BytesIO()
    sf.write(buf, _sine(440.0, 16000, 3.0), 16000, format="FLAC")
    with pytest.raises(AudioDurationError, match="by its header"):
        load_audio(buf.getvalue(), max_duration_s=2.0)
    assert load_audio(buf.getvalue(), max_duration_s=3.0).shape == (48000,)
    buf = io.BytesIO()
    sf.write(buf, _sine(440.0, 16000, 30.0), 16000, format="FLAC")
    hidden = bytearray(buf.getvalue())  # STREAMINFO's total sample count zeroed: "unknown"
    hidden[21] &= 0xF0
    hidden[22:26] = bytes(4)
    with pytest.raises(AudioDurationError, match="decodes to more than"):
        load_audio(bytes(hidden), max_duration_s=2.0)


def test_sample_rates_above_the_maximum_are_refused():
    from echotrack.audio import MAX_SAMPLE_RATE_HZ

    buf = io.BytesIO()
    sf.write(buf, np.zeros(1000, np.float32), 384000, format="WAV")
    with pytest.raises(AudioError, match=f"at most {MAX_SAMPLE_RATE_HZ} Hz"):
        load_audio(buf.getvalue())
