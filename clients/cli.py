"""Command-line client: stream a video file, a folder of frames or a camera, with a spoken query (or a
written one, for a model trained in text mode), to an EchoTrack server; print per-frame tracks; write
JSON / MOT and optionally an annotated MP4.

    python -m clients.cli --audio query.wav --video drive.mp4 --json tracks.json --mp4 annotated.mp4
    python -m clients.cli --text "the red cars turning left" --video drive.mp4   # a text-mode model

Frames are sent one at a time and each result is awaited (lock-step), so a file is processed whole,
never dropped; a camera is live (``--camera 0``), and the server's backpressure applies.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from clients.client import EchoTrackClient, ServiceError
from clients.render import VideoWriter, draw_tracks, to_mot_lines

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def frames_from(video: str | None = None, frames_dir: str | None = None,
                camera: int | None = None) -> tuple[Iterator[np.ndarray], float]:
    """RGB frames of a video file, an image folder (sorted by name) or a camera, and their fps."""
    if frames_dir is not None:
        folder = Path(frames_dir)
        if not folder.is_dir():
            raise FileNotFoundError(f"frame folder not found: {folder}")
        paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise ValueError(f"no {'/'.join(IMAGE_SUFFIXES)} images in {folder}")

        def read_folder() -> Iterator[np.ndarray]:
            for path in paths:
                bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise ValueError(f"could not decode image {path}")
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

        return read_folder(), 10.0
    if video is not None and not Path(video).is_file():
        raise FileNotFoundError(f"video file not found: {video}")
    capture = cv2.VideoCapture(video if video is not None else int(camera or 0))
    if not capture.isOpened():
        raise ValueError(f"could not open {'video ' + video if video else f'camera {camera}'}")
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0) or 10.0

    def read_capture() -> Iterator[np.ndarray]:
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    return
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            capture.release()

    return read_capture(), fps


def run(args: argparse.Namespace) -> int:
    frames, fps = frames_from(args.video, args.frames, args.camera)
    json_frames: list[dict] = []
    mot_lines: list[str] = []
    writer = VideoWriter(args.mp4, fps) if args.mp4 else None
    with EchoTrackClient(args.server, api_key=args.api_key) as client:
        query_ids = list(args.query_id or [])
        if args.audio:
            query_ids.append(client.create_query(args.audio).query_id)
        if args.text is not None:
            query_ids.append(client.create_text_query(args.text).query_id)
        if not query_ids:
            raise ValueError("give a query with --audio FILE, --text SENTENCE or --query-id ID")
        with client.stream(query_ids) as stream:
            for message in stream.setup:
                if message["type"] == "error":
                    print(f"server: {message['code']}: {message['message']}", file=sys.stderr)
            for i, rgb in enumerate(frames):
                if args.max_frames is not None and i >= args.max_frames:
                    break
                stream.send_frame(rgb)
                message = stream.receive()
                while message["type"] not in ("tracks", "error") or message.get("frame") is None:
                    message = stream.receive()
                if message["type"] == "error":
                    print(f"frame {i}: error {message['code']}: {message['message']}", file=sys.stderr)
                    continue
                results = message["results"]
                if not args.quiet:
                    summary = {q[:8]: [(t["track_id"], [round(v) for v in t["box_xyxy"]]) for t in ts]
                               for q, ts in results.items()}
                    print(f"frame {message['frame']}: {summary}  ({message['latency_ms']:.1f} ms)")
                json_frames.append({"frame": message["frame"], "results": results})
                mot_lines.extend(to_mot_lines(message["frame"], results))
                if writer is not None:
                    writer.write(draw_tracks(rgb, results))
            list(stream.end())
    if writer is not None:
        writer.close()
        print(f"annotated video: {args.mp4}")
    if args.json:
        Path(args.json).write_text(json.dumps({"query_ids": query_ids, "frames": json_frames}, indent=1))
        print(f"tracks JSON: {args.json}")
    if args.mot:
        Path(args.mot).write_text("\n".join(mot_lines) + ("\n" if mot_lines else ""))
        print(f"MOT tracks: {args.mot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="echotrack-client", description=__doc__.splitlines()[0])
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.add_argument("--api-key", default=None)
    query = p.add_mutually_exclusive_group()
    query.add_argument("--audio", default=None, help="spoken query file (wav / flac / ogg / mp3)")
    query.add_argument("--text", default=None, help="written query, for a model trained in text mode")
    p.add_argument("--query-id", action="append", help="an existing query id (repeatable)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", help="video file")
    src.add_argument("--frames", help="folder of JPEG / PNG frames, in name order")
    src.add_argument("--camera", type=int, help="camera index")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--json", default=None, help="write per-frame tracks as JSON here")
    p.add_argument("--mot", default=None, help="write MOT text (frame,id,x,y,w,h,1,1,1) here")
    p.add_argument("--mp4", default=None, help="write the frames with the tracks drawn here")
    p.add_argument("--quiet", action="store_true", help="do not print per-frame tracks")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (ValueError, FileNotFoundError, ServiceError) as exc:
        print(f"echotrack-client: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
