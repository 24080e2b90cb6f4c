"""Test helpers of the service: a deterministic stand-in for :class:`echotrack.engine.Engine` (same
contract; for tests and for measuring the service's own overhead with ``scripts/load_test.py --fake``;
not a model), :func:`serve_in_thread`, a real uvicorn server on loopback in a background thread, and
:class:`RawWebSocket`, a client that can misbehave (never read, send what it likes), and decompression
bombs (small files that decode to gigabytes: :func:`silent_flac`, :func:`jpeg_with_junk`, ...).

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

import base64
import contextlib
import io
import itertools
import os
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import av
import cv2
import numpy as np
import soundfile as sf

from echotrack import text
from echotrack.config import EchoTrackConfig, load_config
from echotrack.tracking import ReferredTrack
from service.app import create_app
from service.settings import Settings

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
    config = uvicorn.Config(app, host=host, port=port, **{"log_level": "warning", **uvicorn_kwargs})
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


class RawWebSocket:
    """A bare WebSocket client on a plain socket, for tests of hostile clients: it sends masked frames and
    reads only when asked (nothing reads in the background), so it can leave the server's replies unread.
    ``rcvbuf`` shrinks the socket's receive buffer, so that the server's send buffer fills sooner."""

    def __init__(self, base_url: str, path: str = "/v1/stream", headers: dict[str, str] | None = None,
                 rcvbuf: int | None = 4096, timeout_s: float = 10.0) -> None:
        address = urlsplit(base_url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout_s)
        self.sock.connect((address.hostname, address.port))
        lines = [f"GET {path} HTTP/1.1", f"Host: {address.netloc}", "Upgrade: websocket", "Connection: Upgrade",
                 f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}", "Sec-WebSocket-Version: 13",
                 *(f"{k}: {v}" for k, v in (headers or {}).items())]
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        response = b""
        while b"\r\n\r\n" not in response:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            response += chunk
        head, _, self.buffer = response.partition(b"\r\n\r\n")
        self.status = int(head.split(b" ", 2)[1]) if head.startswith(b"HTTP/") else 0

    @staticmethod
    def frame(payload: bytes, opcode: int = 0x1) -> bytes:
        """One final, masked client frame (0x1 text, 0x2 binary, 0x8 close)."""
        n = len(payload)
        length = bytes([0x80 | n]) if n < 126 else (bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536
                                                    else bytes([0x80 | 127]) + struct.pack(">Q", n))
        mask = os.urandom(4)
        masked = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
        return bytes([0x80 | opcode]) + length + mask + masked

    def send_text(self, text: str) -> None:
        self.sock.sendall(self.frame(text.encode()))

    def flood(self, text: str, max_bytes: int = 64 << 20, block_timeout_s: float = 1.0) -> int:
        """Send ``text`` over and over, never reading, until the server stops taking them (a send blocks for
        ``block_timeout_s``, or the server dropped the connection) or ``max_bytes`` went out; returns the
        bytes sent."""
        batch = self.frame(text.encode()) * 64
        self.sock.settimeout(block_timeout_s)
        sent = 0
        try:
            while sent < max_bytes:
                self.sock.sendall(batch)
                sent += len(batch)
        except (TimeoutError, ConnectionResetError, BrokenPipeError):
            pass
        return sent

    def closed_by_server(self, timeout_s: float = 10.0) -> bool:
        """Read (and drop) what the server sent until it closes the connection (True) or ``timeout_s`` passes."""
        self.sock.settimeout(timeout_s)
        try:
            while self.sock.recv(1 << 16):
                pass
        except (ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            return False
        return True

    def close(self) -> None:
        self.sock.close()


def fake_app():
    """The service on a :class:`FakeEngine`, its settings from ``ECHOTRACK_*`` as ``service.app:app``'s are
    (``ECHOTRACK_FAKE_QUERY_KIND=text`` for a text-mode model): ``uvicorn --factory service.testing:fake_app``,
    as scripts/soak.py and scripts/schemathesis_check.sh serve it."""
    return create_app(Settings(), engine=FakeEngine(query_kind=os.environ.get("ECHOTRACK_FAKE_QUERY_KIND")))


# ---- decompression bombs (tests/service/test_hardening_bombs.py, scripts/soak.py) ----------------------
def silent_flac(seconds: int, rate: int = 16000) -> bytes:
    """Silence as FLAC: an hour is under 200 kB, and 230 MB of float32 samples decoded."""
    buf = io.BytesIO()
    with sf.SoundFile(buf, "w", rate, 1, format="FLAC") as f:
        block = np.zeros(rate * 60, np.int16)
        for _ in range(seconds // 60):
            f.write(block)
    return buf.getvalue()


def jpeg_with_junk(width: int, height: int) -> bytes:
    """A real width x height JPEG (black) with a junk byte between two segments: libjpeg skips it with a
    warning and decodes the whole frame; a header check that stops at the junk never sees the size."""
    ok, buf = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 50])
    if not ok:
        raise ValueError(f"could not encode a {width}x{height} JPEG")
    data = buf.tobytes()
    app0_end = 4 + struct.unpack(">H", data[4:6])[0]
    return data[:app0_end] + b"\x42" + data[app0_end:]


def deflate_tiff(width: int, height: int) -> bytes:
    """A width x height RGB TIFF, one deflate strip of zeros (about 400 kB for 12000 x 12000)."""
    packer, row = zlib.compressobj(9), bytes(width * 3)
    strip = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    tags = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (259, 3, 1, 8), (262, 3, 1, 2),
            (273, 4, 1, 0), (277, 3, 1, 3), (278, 4, 1, height), (279, 4, 1, len(strip))]
    ifd_offset = 8 + len(strip)
    header = b"II*\x00" + struct.pack("<I", ifd_offset)
    entries = b"".join(struct.pack("<HHII", tag, kind, count, 8 if tag == 273 else value)
                       for tag, kind, count, value in tags)
    return header + strip + struct.pack("<H", len(tags)) + entries + struct.pack("<I", 0)


def webp_header(width: int, height: int) -> bytes:
    """A lossless WebP declaring width x height (VP8L header), its pixel data cut short."""
    bits = (width - 1) | ((height - 1) << 14)
    payload = b"\x2f" + struct.pack("<I", bits) + b"\x00" * 2000
    chunk = b"VP8L" + struct.pack("<I", len(payload)) + payload
    return b"RIFF" + struct.pack("<I", 4 + len(chunk)) + b"WEBP" + chunk


def h264_video(path: Path, width: int, height: int, frames: int) -> bytes:
    """An H.264 MP4 of black frames."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10, options={"preset": "ultrafast"})
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        yuv = np.zeros((height * 3 // 2, width), np.uint8)
        yuv[height:] = 128
        frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        for _ in range(frames):
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return path.read_bytes()
