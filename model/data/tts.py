"""Speech synthesis for the synthetic Echo-Synth benchmark: espeak-ng through ctypes, plus additive noise.

EchoTrack's expressions are spoken sentences (paper, Sec. "Established Benchmarks": the AR-MOT audio
varies speaker gender, speaking speed and noise level). This module reproduces that recipe with the
espeak-ng library shipped by the PyPI package ``espeakng-loader``: no network and no model weights.

espeak-ng is one global C library with hidden state: its wave generator keeps function-static counters
(pitch flutter phase, AGC...) that carry over from one sentence to the next and are never reset, so the
same sentence synthesised twice in one process gives different samples. To keep the benchmark
byte-reproducible, synthesis runs in a small helper process (this file run as a script) that
initialises espeak once, in ``AUDIO_OUTPUT_SYNCHRONOUS`` mode, and never synthesises itself: each sentence
is spoken by a ``fork()`` of it, i.e. by a library in its pristine just-initialised state, with
espeak's random generator (``espeak_ng_SetRandSeed``) and libc's ``rand()`` reseeded. Requests are
serialised by a process-wide lock. The 22050 Hz int16 samples are resampled to 16 kHz with
``scipy.signal.resample_poly(x, 320, 441)``. (POSIX only: the helper needs ``os.fork``.)

A second engine, flite (CMU's small synthesizer, the Debian package ``flite``), runs as a command per
sentence; it is deterministic by itself. Both sit behind one interface, :class:`Synthesizer`, in the
registry :data:`SYNTHESIZERS` (``"espeak"``, ``"flite"``): a further engine is one more subclass there.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import wave
from abc import ABC, abstractmethod
from math import gcd

import numpy as np
from scipy.signal import resample_poly

SAMPLE_RATE_HZ = 16_000
ESPEAK_RATE_HZ = 22_050
BASE_WORDS_PER_MIN = 175
MIN_WORDS_PER_MIN, MAX_WORDS_PER_MIN = 80, 450
NOISE_KINDS = ("pink", "white", "road")

# espeak-ng's speak_lib.h constants.
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_ESPEAK_RATE = 1
_POS_CHARACTER = 1
_ESPEAK_CHARS_UTF8 = 1
_ESPEAK_ENDPAUSE = 0x1000
_EE_OK = 0

# Helper-process reply: status byte, payload length (uint64), payload (int16 samples or a message).
_REPLY_HEADER = struct.Struct("<BQ")
_OK, _UNKNOWN_VOICE, _FAILED = 0, 1, 2

# int callback(short *samples, int num_samples, espeak_EVENT *events)
_SYNTH_CALLBACK = ctypes.CFUNCTYPE(
    ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.c_void_p
)


class _Espeak:
    """The loaded and initialised espeak-ng library; lives in the helper process only."""

    def __init__(self) -> None:
        import espeakng_loader

        self.lib = ctypes.CDLL(espeakng_loader.get_library_path())
        self.lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        self.lib.espeak_Initialize.restype = ctypes.c_int
        self.lib.espeak_SetSynthCallback.argtypes = [_SYNTH_CALLBACK]
        self.lib.espeak_SetSynthCallback.restype = None
        self.lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        self.lib.espeak_SetVoiceByName.restype = ctypes.c_int
        self.lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        self.lib.espeak_SetParameter.restype = ctypes.c_int
        self.lib.espeak_Synth.argtypes = [
            ctypes.c_char_p,
            ctypes.c_size_t,
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.c_uint,
            ctypes.c_uint,
            ctypes.c_void_p,
            ctypes.c_void_p,
        ]
        self.lib.espeak_Synth.restype = ctypes.c_int
        self.lib.espeak_Synchronize.restype = ctypes.c_int
        self._set_rand_seed = getattr(self.lib, "espeak_ng_SetRandSeed", None)
        if self._set_rand_seed is not None:
            self._set_rand_seed.argtypes = [ctypes.c_long]
            self._set_rand_seed.restype = ctypes.c_int
        libc_name = ctypes.util.find_library("c")
        self._libc = ctypes.CDLL(libc_name) if libc_name else None

        data_path = espeakng_loader.get_data_path().encode()
        rate = self.lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 500, data_path, 0)
        if rate != ESPEAK_RATE_HZ:
            raise RuntimeError(f"espeak_Initialize failed or returned an unexpected sample rate: {rate}")
        self._chunks: list[bytes] = []
        # Kept as an attribute so that the C side never calls a garbage-collected function.
        self._callback = _SYNTH_CALLBACK(self._on_samples)
        self.lib.espeak_SetSynthCallback(self._callback)

    def _on_samples(self, samples, num_samples: int, events) -> int:
        if num_samples > 0:
            self._chunks.append(ctypes.string_at(samples, 2 * num_samples))
        return 0  # 0 = continue synthesis

    def set_voice(self, voice: str) -> bool:
        return self.lib.espeak_SetVoiceByName(voice.encode()) == _EE_OK

    def synthesize_22k(self, text: str, words_per_min: int) -> bytes:
        """int16 little-endian samples at 22050 Hz for ``text`` in the current voice."""
        self.lib.espeak_SetParameter(_ESPEAK_RATE, words_per_min, 0)
        if self._set_rand_seed is not None:
            self._set_rand_seed(0)  # espeak-ng's own generator (breath, roughness of some variants)
        if self._libc is not None:
            self._libc.srand(0)  # code paths that still call the C library's rand()
        self._chunks = []
        encoded = text.encode("utf-8")
        flags = _ESPEAK_CHARS_UTF8 | _ESPEAK_ENDPAUSE
        err = self.lib.espeak_Synth(encoded, len(encoded) + 1, 0, _POS_CHARACTER, 0, flags, None, None)
        self.lib.espeak_Synchronize()
        if err != _EE_OK:
            raise RuntimeError(f"espeak_Synth failed with error {err} for text {text!r}")
        return b"".join(self._chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _serve() -> None:
    """Helper-process loop: one JSON request per stdin line, each answered by a fresh fork (see above)."""
    engine = _Espeak()
    out_fd = sys.stdout.fileno()
    for line in sys.stdin.buffer:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:  # child: pristine espeak state; reply, then exit without Python clean-up
            status, payload = _OK, b""
            try:
                if engine.set_voice(request["voice"]):
                    payload = engine.synthesize_22k(request["text"], request["words_per_min"])
                else:
                    status = _UNKNOWN_VOICE
            except Exception as exc:  # reported to the caller, which raises
                status, payload = _FAILED, repr(exc).encode()
            _write_all(out_fd, _REPLY_HEADER.pack(status, len(payload)) + payload)
            os._exit(0)
        os.waitpid(pid, 0)


class _SpeechServer:
    """Client side of the helper process; restarted after a ``fork`` of the caller or a crash."""

    def __init__(self) -> None:
        self.owner_pid = os.getpid()
        # -I: isolated mode, so that this file's folder (model/data/) is not put on the helper's sys.path.
        command = [sys.executable, "-I", os.path.abspath(__file__), "--serve"]
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def alive(self) -> bool:
        return self.owner_pid == os.getpid() and self.process.poll() is None

    def request(self, text: str, voice: str, words_per_min: int) -> bytes:
        message = {"text": text, "voice": voice, "words_per_min": words_per_min}
        self.process.stdin.write(json.dumps(message).encode() + b"\n")
        self.process.stdin.flush()
        header = self.process.stdout.read(_REPLY_HEADER.size)
        if len(header) != _REPLY_HEADER.size:
            raise RuntimeError("the espeak-ng helper process exited unexpectedly")
        status, length = _REPLY_HEADER.unpack(header)
        payload = self.process.stdout.read(length)
        if status == _UNKNOWN_VOICE:
            raise ValueError(f"voice {voice!r}: not an espeak-ng voice (expected e.g. 'en-US', 'en-US+f3')")
        if status != _OK:
            raise RuntimeError(f"espeak-ng failed on {text!r}: {payload.decode(errors='replace')}")
        return payload

    def close(self) -> None:
        if self.owner_pid == os.getpid() and self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait(timeout=10)


_LOCK = threading.Lock()
_SERVER: _SpeechServer | None = None


@atexit.register
def _close_server() -> None:
    if _SERVER is not None:
        _SERVER.close()


def synthesize(text: str, voice: str = "en-US", speed: float = 1.0) -> np.ndarray:
    """Speak ``text`` with an espeak-ng ``voice`` (``"en-US"``, ``"en-US+f3"``, ``"en-GB-x-rp+m3"``...).

    ``speed`` scales espeak's default 175 words per minute (clamped to espeak's 80..450). The same
    arguments always give the same samples. Returns ``waveform_16k``: float32 ``[S]`` in ``[-1, 1]``.
    """
    global _SERVER
    _check_request(text, speed)
    words_per_min = int(np.clip(round(BASE_WORDS_PER_MIN * speed), MIN_WORDS_PER_MIN, MAX_WORDS_PER_MIN))
    with _LOCK:
        if _SERVER is None or not _SERVER.alive():
            _SERVER = _SpeechServer()
        samples_22k = np.frombuffer(_SERVER.request(text, voice, words_per_min), dtype="<i2")
    waveform_22k = samples_22k.astype(np.float32) / 32768.0
    waveform_16k = resample_poly(waveform_22k, 320, 441).astype(np.float32)  # 22050 * 320 / 441 = 16000
    return np.clip(waveform_16k, -1.0, 1.0)


def voice_gender(voice: str) -> str:
    """``"female"`` or ``"male"``: the ``gender`` line of the voice's espeak variant file (``+Annie``,
    ``+f3``, ...), or, for a variant without one or not installed, ``"female"`` for an ``+f*`` variant and
    ``"male"`` otherwise (espeak's default voices are male)."""
    _, _, variant = voice.partition("+")
    if variant:
        try:
            import espeakng_loader

            variant_file = os.path.join(espeakng_loader.get_data_path(), "voices", "!v", variant)
            with open(variant_file, encoding="utf-8", errors="replace") as f:
                for line in f:
                    words = line.split()
                    if len(words) >= 2 and words[0].lower() == "gender" and words[1].lower() in ("female", "male"):
                        return words[1].lower()
        except (ImportError, OSError):
            pass
    return "female" if variant.lower().startswith("f") else "male"


# ----------------------------------------------------------------------------- the engines


class SynthesizerUnavailableError(FileNotFoundError):
    """A speech engine is not installed here; the message says how to install it."""


class Synthesizer(ABC):
    """One speech engine. ``speak`` is deterministic: the same arguments always give the same samples."""

    name: str
    default_voices: tuple[str, ...]

    @abstractmethod
    def check(self) -> None:
        """Raise :class:`SynthesizerUnavailableError` (saying how to install it) if the engine cannot run here."""

    @abstractmethod
    def voices(self) -> list[str]:
        """The voice names this engine can speak with here (the candidates of a fresh evaluation draw)."""

    @abstractmethod
    def speak(self, text: str, voice: str, speed: float = 1.0, pitch: float | None = None) -> tuple[np.ndarray, int]:
        """``(waveform, sample_rate)``: ``text`` spoken by ``voice`` at ``speed`` times the normal rate, with a mean
        F0 of ``pitch`` Hz (None: the voice's own); float32 ``[S]`` in ``[-1, 1]`` at ``SAMPLE_RATE_HZ``. An
        unknown voice raises a ``ValueError`` naming it."""

    @abstractmethod
    def gender(self, voice: str) -> str:
        """``"female"``, ``"male"`` or ``"unknown"``."""

    def speaker(self, voice: str) -> str:
        """The part of a voice name that identifies the speaker (two voices of one speaker sound alike)."""
        return voice

    def pitches(self, voice: str) -> tuple[float, ...]:
        """The mean F0 values (Hz) a draw of ``voice`` picks one of; empty: its pitch is not drawn."""
        return ()


def _check_request(text: str, speed: float) -> None:
    if not text.strip():
        raise ValueError("text: expected a non-empty sentence")
    if not speed > 0:
        raise ValueError(f"speed: expected a positive factor, got {speed}")


class EspeakSynthesizer(Synthesizer):
    """espeak-ng (module docstring). A voice is a language with an optional variant, ``"en-GB-x-rp+m3"``; the
    variant sets the pitch, so ``pitch`` must be None."""

    name = "espeak"
    default_voices = ("en-US", "en-US+f3", "en-GB-x-rp+m3", "en+f4")

    def check(self) -> None:
        try:
            import espeakng_loader  # noqa: F401  (the training extra)
        except ImportError:
            raise SynthesizerUnavailableError(
                "espeak-ng is not installed: pip install espeakng-loader (part of the training extra)") from None

    def voices(self) -> list[str]:
        """Every English language espeak-ng ships (``lang/gmw/en*``; not ``en-Shaw``, which reads Shavian
        script), bare and with every variant of ``voices/!v``."""
        import espeakng_loader

        data = espeakng_loader.get_data_path()
        languages = sorted(n for n in os.listdir(os.path.join(data, "lang", "gmw"))
                           if n.startswith("en") and n != "en-Shaw")
        variants = sorted(os.listdir(os.path.join(data, "voices", "!v")))
        return [f"{lang}{'+' + v if v else ''}" for lang in languages for v in ("", *variants)]

    def speak(self, text: str, voice: str, speed: float = 1.0, pitch: float | None = None) -> tuple[np.ndarray, int]:
        if pitch is not None:
            raise ValueError("pitch: espeak-ng voices take their pitch from the variant (+f3, +m3, ...)")
        return synthesize(text, voice, speed), SAMPLE_RATE_HZ

    def gender(self, voice: str) -> str:
        return voice_gender(voice)

    def speaker(self, voice: str) -> str:
        """The variant (``"f3"``; ``""``: espeak's default voice), whatever the language."""
        return voice.partition("+")[2]


# Mean F0 (Hz) of flite's voices as they ship (int_f0_target_mean); rms does not follow the feature.
_FLITE_F0_HZ = {"slt": 173.0, "awb": 132.0, "kal": 95.0, "kal16": 95.0}
_FLITE_GENDERS = {"slt": "female", "awb": "male", "rms": "male", "kal": "male", "kal16": "male"}
_FLITE_LIMITED_DOMAIN = ("awb_time",)  # speaks clock times only
_FLITE_SPEAKERS = {"kal16": "kal"}  # one speaker's diphones at 16 and 8 kHz
FLITE_PITCH_FACTORS = (0.85, 0.925, 1.0, 1.075, 1.15)
FLITE_INSTALL_HINT = "install it with `apt-get install flite` (Debian/Ubuntu; `brew install flite` on macOS)"


class FliteSynthesizer(Synthesizer):
    """flite, run as ``flite -voice V --setf duration_stretch=1/speed [--setf int_f0_target_mean=P]`` per
    sentence; its 16 kHz (``kal``: 8 kHz) int16 output is resampled to ``SAMPLE_RATE_HZ`` where needed. A draw
    of a voice picks its mean F0 from ``FLITE_PITCH_FACTORS`` times the voice's own (not for ``rms``)."""

    name = "flite"
    default_voices = ("slt", "awb", "rms", "kal16")

    def __init__(self) -> None:
        self._voices: list[str] | None = None

    def _executable(self) -> str:
        path = shutil.which("flite")
        if path is None:
            raise SynthesizerUnavailableError(f"flite is not installed (no `flite` on PATH): {FLITE_INSTALL_HINT}")
        return path

    def check(self) -> None:
        self._executable()

    def voices(self) -> list[str]:
        """The voices ``flite -lv`` lists, but the limited-domain ``awb_time``."""
        if self._voices is None:
            listing = subprocess.run([self._executable(), "-lv"], capture_output=True, text=True, check=True).stdout
            names = listing.partition(":")[2].split()
            self._voices = [n for n in names if n not in _FLITE_LIMITED_DOMAIN]
        return list(self._voices)

    def speak(self, text: str, voice: str, speed: float = 1.0, pitch: float | None = None) -> tuple[np.ndarray, int]:
        _check_request(text, speed)
        command = [self._executable(), "-voice", voice, "--setf", f"duration_stretch={1.0 / speed:.6g}"]
        if voice not in self.voices():  # flite itself falls back to its default voice
            raise ValueError(f"voice {voice!r}: not a flite voice (installed: {', '.join(self.voices())})")
        if pitch is not None:
            command += ["--setf", f"int_f0_target_mean={pitch:.6g}"]
        with tempfile.TemporaryDirectory(prefix="flite-") as folder:
            path = os.path.join(folder, "speech.wav")
            done = subprocess.run([*command, "-t", text, "-o", path], capture_output=True, text=True, check=False)
            if done.returncode != 0 or not os.path.isfile(path):
                raise RuntimeError(f"flite failed on {text!r} (exit {done.returncode}): {done.stderr.strip()}")
            with wave.open(path, "rb") as f:
                rate, width, channels = f.getframerate(), f.getsampwidth(), f.getnchannels()
                raw = f.readframes(f.getnframes())
        if width != 2 or channels != 1:
            raise RuntimeError(f"flite wrote {channels}-channel {8 * width}-bit audio; expected mono 16-bit")
        waveform = np.frombuffer(raw, dtype="<i2").astype(np.float32) / 32768.0
        if rate != SAMPLE_RATE_HZ:
            common = gcd(rate, SAMPLE_RATE_HZ)
            waveform = resample_poly(waveform, SAMPLE_RATE_HZ // common, rate // common).astype(np.float32)
        return np.clip(waveform, -1.0, 1.0), SAMPLE_RATE_HZ

    def gender(self, voice: str) -> str:
        return _FLITE_GENDERS.get(voice, "unknown")

    def speaker(self, voice: str) -> str:
        return _FLITE_SPEAKERS.get(voice, voice)

    def pitches(self, voice: str) -> tuple[float, ...]:
        base = _FLITE_F0_HZ.get(voice)
        return () if base is None else tuple(round(base * f, 1) for f in FLITE_PITCH_FACTORS)


SYNTHESIZERS: dict[str, Synthesizer] = {s.name: s for s in (EspeakSynthesizer(), FliteSynthesizer())}


def get_synthesizer(name: str) -> Synthesizer:
    """The engine ``name`` of :data:`SYNTHESIZERS`; an unknown name raises a ``ValueError`` listing them."""
    if name not in SYNTHESIZERS:
        raise ValueError(f"speech engine {name!r}: expected one of {', '.join(SYNTHESIZERS)}")
    return SYNTHESIZERS[name]


# ----------------------------------------------------------------------------- noise


def _noise(kind: str, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    white = rng.standard_normal(num_samples)
    if kind == "white":
        return white
    spectrum = np.fft.rfft(white)
    freqs_hz = np.fft.rfftfreq(num_samples, d=1.0 / SAMPLE_RATE_HZ)
    freqs_hz[0] = freqs_hz[1] if num_samples > 1 else 1.0
    if kind == "pink":
        shaping = 1.0 / np.sqrt(freqs_hz)  # power ~ 1/f
    else:  # "road": tyre/engine rumble, energy concentrated below ~500 Hz
        shaping = 1.0 / (1.0 + (freqs_hz / 300.0) ** 2)
    return np.fft.irfft(spectrum * shaping, n=num_samples)


def add_noise(
    waveform_16k: np.ndarray, snr_db: float | None, rng: np.random.Generator, kind: str = "pink"
) -> np.ndarray:
    """Add ``kind`` noise (``"pink"``, ``"white"``, ``"road"``) at ``snr_db`` = 10 log10(P_signal / P_noise).

    ``snr_db`` None or infinite returns the waveform unchanged. Returns float32 ``[S]`` (not clipped, so
    the SNR is exact; callers writing 16-bit files should rescale if the peak exceeds 1).
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"kind: expected one of {NOISE_KINDS}, got {kind!r}")
    waveform = np.asarray(waveform_16k, dtype=np.float64)
    if snr_db is None or np.isinf(snr_db):
        return waveform.astype(np.float32)
    signal_power = float(np.mean(waveform**2)) if waveform.size else 0.0
    if signal_power == 0.0:
        raise ValueError("waveform_16k: cannot add noise at a given SNR to a silent waveform")
    noise = _noise(kind, waveform.size, rng)
    noise *= np.sqrt(signal_power / (10.0 ** (snr_db / 10.0)) / np.mean(noise**2))
    return (waveform + noise).astype(np.float32)


if __name__ == "__main__" and sys.argv[1:] == ["--serve"]:
    _serve()
