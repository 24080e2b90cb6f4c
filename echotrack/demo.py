"""The demo clip: the bundled short Echo-Synth clip with its spoken query (a model trained in text mode gets
the clip's sentence instead), found on disk and tracked with the torch-free engine. ``echotrack demo``
(``echotrack/cli/demo.py``) draws the tracks onto an MP4 and writes ``tracks.json`` (the wire format's
:class:`echotrack.wire.TracksFile`).

A clip directory is either the demo layout (``frames/*.png``, ``query.wav`` (or .flac / .ogg / .mp3),
optional ``query.txt`` with the sentence) or an Echo-Synth / Echo-KITTI root, of which the first video
and its first spoken expression are used.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from echotrack import wire
from echotrack.audio import load_audio
from echotrack.engine import Engine
from echotrack.models import DEFAULT_DIR, resolve_model_dir
from echotrack.preprocess import read_image

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3")
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")


SAMPLE_RATE_HZ = 16000


@dataclass
class DemoClip:
    frame_paths: list[Path]
    audio_path: Path
    sentence: str


@dataclass
class TrackedFrame:
    """One frame of a clip and the tracks of its query."""

    index: int
    path: Path
    rgb: np.ndarray  # [h, w, 3] uint8
    tracks: list[wire.Track]


def default_clip_dir() -> Path:
    return DEFAULT_DIR / "demo"


def find_clip(clip_dir: str | Path) -> DemoClip:
    """The frames, spoken query and sentence of a clip directory (see the module docstring)."""
    root = Path(clip_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"demo clip directory not found: {root}")
    if (root / "frames").is_dir():
        frames = sorted(p for p in (root / "frames").iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
        audio = [root / f"query{s}" for s in AUDIO_SUFFIXES if (root / f"query{s}").is_file()]
        sentence_file = root / "query.txt"
        sentence = sentence_file.read_text().strip() if sentence_file.is_file() else ""
    elif (root / "KITTI" / "training" / "image_02").is_dir():
        videos = sorted(p for p in (root / "KITTI" / "training" / "image_02").iterdir() if p.is_dir())
        if not videos:
            raise FileNotFoundError(f"no videos under {root / 'KITTI/training/image_02'}")
        video = videos[0]
        frames = sorted(p for p in video.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
        audio_dir = root / "audio-expression" / video.name
        audio = sorted(p for p in audio_dir.glob("*") if p.suffix.lower() in AUDIO_SUFFIXES)
        expression = root / "expression" / video.name / (audio[0].stem + ".json") if audio else None
        sentence = json.loads(expression.read_text()).get("sentence", "") if expression and expression.is_file() else ""
    else:
        raise FileNotFoundError(f"{root} holds neither frames/ + query.wav nor an Echo-KITTI layout (KITTI/training)")
    if not frames:
        raise FileNotFoundError(f"no frames ({'/'.join(FRAME_SUFFIXES)}) found in {root}")
    if not audio:
        raise FileNotFoundError(f"no spoken query ({'/'.join(AUDIO_SUFFIXES)}) found in {root}")
    return DemoClip(frames, audio[0], sentence)


def load_engine(model_dir: str | Path | None = None, threads: int = 2) -> Engine:
    """The engine of an exported model directory (None: the bundled model)."""
    return Engine(resolve_model_dir(model_dir), threads=threads)


@dataclass
class ClipTracking:
    """A clip's query encoded by ``engine``; iterating tracks the frames one by one (:class:`TrackedFrame`)
    and records them, so that :meth:`tracks_file` is the clip's ``tracks.json`` afterwards, in the schema
    ``echotrack-client`` writes. The query's key is its content id (:func:`echotrack.wire.query_id_of`); a
    server names the same query by a caller-scoped id instead."""

    clip: DemoClip
    engine: Any
    query: wire.QueryRecord = field(init=False)
    frames: list[wire.FrameRecord] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        if getattr(self.engine, "query_kind", "hubert") == "text":  # a model trained on written queries
            data = self.clip.sentence.encode("utf-8")
            self._encoded = self.engine.encode_text(self.clip.sentence)
            kind, audio = "text", None
        else:
            data = self.clip.audio_path.read_bytes()
            self._encoded = self.engine.encode_query(load_audio(data, SAMPLE_RATE_HZ))
            kind, audio = "audio", str(self.clip.audio_path)
        duration = self._encoded.duration_s
        self.query = wire.QueryRecord(query_id=wire.query_id_of(kind, data), kind=kind,
                                      sentence=self.clip.sentence or None, audio=audio,
                                      duration_s=None if duration is None else round(float(duration), 4))

    def __iter__(self) -> Iterator[TrackedFrame]:
        session = self.engine.new_stream()
        session.add_query(self.query.query_id, self._encoded)
        self.frames.clear()
        for index, path in enumerate(self.clip.frame_paths):
            rgb = read_image(path)
            result = session.step(rgb)
            tracks = wire.tracks_in_pixels(result.results.get(self.query.query_id, []), (rgb.shape[1], rgb.shape[0]))
            self.frames.append(wire.FrameRecord(frame=index, file=path.name, results={self.query.query_id: tracks}))
            yield TrackedFrame(index, path, rgb, tracks)

    def tracks_file(self) -> wire.TracksFile:
        return wire.TracksFile(queries=[self.query], frames=list(self.frames))
