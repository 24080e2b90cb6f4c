"""``echotrack demo``: the bundled model on the bundled short Echo-Synth clip with its spoken query (a
model trained in text mode gets the clip's sentence instead); writes an annotated MP4 and the tracks
JSON and says where they are. Torch-free (ONNX Runtime).

A clip directory is either the demo layout (``frames/*.png``, ``query.wav`` (or .flac / .ogg / .mp3),
optional ``query.txt`` with the sentence) or an Echo-Synth / Echo-KITTI root, of which the first video
and its first spoken expression are used.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from echotrack.audio import load_audio
from echotrack.preprocess import read_image
from service.deps import tracks_json

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3")
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class DemoClip:
    frame_paths: list[Path]
    audio_path: Path
    sentence: str


@dataclass
class DemoResult:
    video_path: Path
    tracks_path: Path
    num_frames: int
    sentence: str


def default_clip_dir() -> Path:
    from echotrack.models import DEFAULT_DIR

    return Path(DEFAULT_DIR) / "demo"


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


def run_demo(model_dir: str | Path | None = None, clip_dir: str | Path | None = None,
             out_dir: str | Path = "echotrack-demo", engine: Any = None, threads: int = 2,
             fps: float = 10.0) -> DemoResult:
    """Track the clip's referred objects; write ``demo.mp4`` (tracks drawn) and ``tracks.json``."""
    from clients.render import VideoWriter, draw_tracks

    clip = find_clip(clip_dir if clip_dir is not None else default_clip_dir())
    if engine is None:
        from echotrack.engine import Engine
        from service.app import resolve_model_dir

        engine = Engine(resolve_model_dir(model_dir), threads=threads)
    if getattr(engine, "query_kind", "hubert") == "text":  # a model trained on written queries
        query = engine.encode_text(clip.sentence)
    else:
        query = engine.encode_query(load_audio(clip.audio_path, 16000))
    session = engine.new_stream()
    session.add_query("query", query)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    video_path, tracks_path = out / "demo.mp4", out / "tracks.json"
    frames_out = []
    with VideoWriter(video_path, fps) as writer:
        for index, path in enumerate(clip.frame_paths):
            rgb = read_image(path)
            result = session.step(rgb)
            tracks = tracks_json(result.results.get("query", []), (rgb.shape[1], rgb.shape[0]))
            frames_out.append({"frame": index, "file": path.name, "tracks": tracks})
            writer.write(draw_tracks(rgb, {"query": tracks}, caption=clip.sentence or None))
    duration_s = None if query.duration_s is None else round(float(query.duration_s), 3)  # None: text query
    tracks_path.write_text(json.dumps({"sentence": clip.sentence, "audio": str(clip.audio_path),
                                       "duration_s": duration_s, "frames": frames_out}, indent=1))
    return DemoResult(video_path, tracks_path, len(frames_out), clip.sentence)
