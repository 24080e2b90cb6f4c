"""Test helpers of the service: a deterministic stand-in for :class:`echotrack.engine.Engine` (same
contract; for tests and for measuring the service's own overhead with ``scripts/load_test.py --fake``;
not a model), and :func:`serve_in_thread`, a real uvicorn server on loopback in a background thread.

A spoken query "refers to" one colour: channel ``(round(10 * duration_s) - 10) % 3`` (0 red, 1 green,
2 blue: 1.0 s red, 1.1 s green, 1.2 s blue); a written one (a fake engine in text mode,
``FakeEngine(query_kind="text")``) to the first colour word in it, or to nothing. In each
frame the referred object is the bounding box of the pixels that are saturated in that channel
(> 200) and dark in the other two (< 80); it keeps its track ID while it stays visible, and a new
one comes from the stream's ID counter when it reappears. ``delay_s`` makes each step that slow;
``grow`` widens each box by that share of its size on every side (a box near the frame's edge then reaches
beyond it, as a real model's boxes can).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np
import soundfile as sf

from echotrack import text
from echotrack.config import EchoTrackConfig, load_config
from echotrack.tracking import ReferredTrack

RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)
COLOUR_WORDS = ("red", "green", "blue")  # channel 0, 1, 2


class EngineError(ValueError):
    pass


@dataclass
class EncodedQuery:
    features: np.ndarray  # [1, M, d]
    padding_mask: np.ndarray  # [1, M] bool, True at padding
    duration_s: float | None  # None for a written query


@dataclass
class FrameResult:
    frame_index: int
    results: dict[str, list[ReferredTrack]]
    timings_ms: dict[str, float] = field(default_factory=dict)


def query_channel(duration_s: float) -> int:
    """The colour channel a fake query of this duration refers to."""
    return (int(round(10 * duration_s)) - 10) % 3


def text_channel(sentence: str) -> int:
    """The colour channel a fake written query refers to: its first colour word's, else -1 (none)."""
    words = [w.strip(".,;!?") for w in sentence.lower().split()]
    return next((COLOUR_WORDS.index(w) for w in words if w in COLOUR_WORDS), -1)


class FakeStreamSession:
    def __init__(self, delay_s: float, grow: float = 0.0) -> None:
        self._delay_s = delay_s
        self._grow = grow
        self._queries: dict[str, EncodedQuery] = {}
        self._live: dict[str, int] = {}  # query key -> track id seen in the previous frame
        self._ids = itertools.count(1)
        self._frame = 0

    @property
    def query_keys(self) -> list[str]:
        return list(self._queries)

    def add_query(self, key: str, query: EncodedQuery) -> None:
        self._queries[key] = query

    def remove_query(self, key: str) -> None:
        self._queries.pop(key, None)
        self._live.pop(key, None)

    def reset(self) -> None:
        self._live.clear()
        self._ids = itertools.count(1)
        self._frame = 0

    def step(self, rgb: np.ndarray) -> FrameResult:
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise EngineError(f"expected an RGB frame [h, w, 3], got {rgb.shape}")
        start = time.perf_counter()
        if self._delay_s:
            time.sleep(self._delay_s)
        height, width = rgb.shape[:2]
        results: dict[str, list[ReferredTrack]] = {}
        for key, query in self._queries.items():
            c = int(query.features[0, 0, 0])  # the channel, as the fake encoders wrote it
            if c < 0:
                results[key] = []
                continue
            others = [i for i in range(3) if i != c]
            mask = (rgb[..., c] > 200) & (rgb[..., others[0]] < 80) & (rgb[..., others[1]] < 80)  # [h, w]
            if not mask.any():
                self._live.pop(key, None)
                results[key] = []
                continue
            ys, xs = np.nonzero(mask)
            x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            scale = 1 + 2 * self._grow
            box = np.array([(x0 + x1) / 2 / width, (y0 + y1) / 2 / height, scale * (x1 - x0) / width,
                            scale * (y1 - y0) / height], dtype=np.float32)
            track_id = self._live.get(key) or next(self._ids)
            self._live[key] = track_id
            results[key] = [ReferredTrack(track_id, box, 0.9, 0.8)]
        total_ms = (time.perf_counter() - start) * 1000
        result = FrameResult(self._frame, results, {s: total_ms / 5 for s in
                                                    ("preprocess", "backbone", "fusion", "decoder", "lifecycle")})
        self._frame += 1
        return result


class FakeEngine:
    """Same interface as ``echotrack.engine.Engine``; ``query_kind="text"`` makes a text-mode model."""

    def __init__(self, config: EchoTrackConfig | None = None, delay_s: float = 0.0,
                 query_kind: str | None = None, grow: float = 0.0) -> None:
        config = config if config is not None else load_config("tiny")
        if query_kind is not None:
            config = config.replace(**{"query_encoder.kind": query_kind})
        self.config = config
        self.query_kind = config.query_encoder.kind
        self.tokenizer = ({"kind": text.TOKENIZER_KIND, "max_tokens": config.query_encoder.max_text_tokens}
                          if self.query_kind == "text" else None)
        self.manifest = {"format": "fake", "config": self.config.to_dict(), "graphs": {}}
        self.delay_s = delay_s
        self.grow = grow

    def encode_query(self, waveform_16k: np.ndarray) -> EncodedQuery:
        if self.query_kind != "hubert":
            raise EngineError("this model was trained on written queries (query_encoder.kind 'text')")
        duration_s = float(np.asarray(waveform_16k).shape[-1]) / 16000
        lo, hi = self.config.input.min_audio_s, self.config.input.max_audio_s
        if not lo <= duration_s <= hi:
            raise EngineError(f"query audio is {duration_s:.3f} s long, expected {lo}-{hi} s")
        channel = query_channel(duration_s)
        return EncodedQuery(np.full((1, 4, 8), channel, np.float32), np.zeros((1, 4), bool), duration_s)

    def encode_text(self, sentence: str) -> EncodedQuery:
        if self.query_kind != "text":
            raise EngineError("this model was trained on spoken queries (query_encoder.kind 'hubert')")
        try:
            sentence = text.check_sentence(sentence)
        except text.TextError as exc:
            raise EngineError(str(exc)) from None
        num_tokens = len(text.encode(sentence, self.tokenizer["max_tokens"]))
        return EncodedQuery(np.full((1, num_tokens, 8), text_channel(sentence), np.float32),
                            np.zeros((1, num_tokens), bool), None)

    def new_stream(self) -> FakeStreamSession:
        return FakeStreamSession(self.delay_s, self.grow)


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve_in_thread(app, host: str = "127.0.0.1", port: int | None = None, timeout_s: float = 20.0,
                    **uvicorn_kwargs) -> Iterator[str]:
    """Run ``app`` on uvicorn in a daemon thread; yields the base URL, stops the server on exit."""
    import uvicorn

    port = port or free_port(host)
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", **uvicorn_kwargs)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError(f"uvicorn did not start on {host}:{port}")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)


def wav_bytes(duration_s: float, rate: int = 22050, fmt: str = "WAV") -> bytes:
    """A 440 Hz tone of ``duration_s`` seconds encoded in ``fmt`` (soundfile format name). Fake queries
    of 1.0 s refer to red, 1.1 s to green, 1.2 s to blue (:func:`query_channel`)."""
    t = np.arange(int(round(duration_s * rate))) / rate
    buf = io.BytesIO()
    sf.write(buf, (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32), rate, format=fmt)
    return buf.getvalue()


def frame_bytes(boxes: dict[tuple[int, int, int], tuple[int, int, int, int]] | None = None, ext: str = ".png",
                size_hw: tuple[int, int] = (64, 96)) -> bytes:
    """An encoded grey frame with filled rectangles ``{rgb: (x0, y0, x1, y1)}``."""
    rgb = np.full((*size_hw, 3), 128, np.uint8)
    for colour, (x0, y0, x1, y1) in (boxes or {}).items():
        rgb[y0:y1, x0:x1] = colour
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode a frame as {ext}")
    return buf.tobytes()
