"""``echotrack demo``: the bundled model on the bundled demo clip (or ``--clip DIR``); writes ``demo.mp4`` (the
tracks drawn, the sentence as caption; H.264) and ``tracks.json`` (:class:`echotrack.wire.TracksFile`, the
file ``echotrack-client --json`` writes) and says where they are. Torch-free (ONNX Runtime).

The clip is found and tracked by the core (``echotrack.demo``); drawing and writing happen here.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clients.render import VideoWriter, draw_tracks
from echotrack.demo import ClipTracking, default_clip_dir, find_clip, load_engine


@dataclass
class DemoResult:
    video_path: Path
    tracks_path: Path
    num_frames: int
    sentence: str


def run_demo(model_dir: str | Path | None = None, clip_dir: str | Path | None = None,
             out_dir: str | Path = "echotrack-demo", engine: Any = None, threads: int = 2,
             fps: float = 10.0) -> DemoResult:
    """Track the clip's referred objects with ``engine`` (default: the model in ``model_dir``, else the bundled
    one); write ``demo.mp4`` and ``tracks.json`` into ``out_dir``."""
    clip = find_clip(clip_dir if clip_dir is not None else default_clip_dir())
    tracking = ClipTracking(clip, engine if engine is not None else load_engine(model_dir, threads))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    video_path, tracks_path = out / "demo.mp4", out / "tracks.json"
    query_id = tracking.query.query_id
    with VideoWriter(video_path, fps) as writer:
        for frame in tracking:
            writer.write(draw_tracks(frame.rgb, {query_id: frame.tracks}, caption=clip.sentence or None))
    tracks_path.write_text(tracking.tracks_file().model_dump_json(indent=1), encoding="utf-8")
    return DemoResult(video_path, tracks_path, len(tracking.frames), clip.sentence)


def run_from_args(args: argparse.Namespace) -> int:
    """``echotrack demo``: run it with the parsed arguments and say where the outputs are."""
    result = run_demo(args.model, args.clip, args.out, threads=args.threads)
    if result.sentence:
        print(f"query: \"{result.sentence}\"")
    print(f"annotated video ({result.num_frames} frames): {result.video_path}")
    print(f"tracks JSON: {result.tracks_path}")
    return 0
