"""``echotrack-client``: stream a video file, a folder of frames or a camera, with a spoken query (or a
written one, for a model trained in text mode), to an EchoTrack server; print per-frame tracks; write
``tracks.json`` (``echotrack.wire.TracksFile``, as ``echotrack demo`` writes it), MOT text and an annotated
MP4 where asked.

Frames read from a folder are sent as their files' own bytes (a PNG as PNG, a JPEG as JPEG); frames of a
video or a camera are decoded, so they are sent as JPEG. Frames are sent one at a time and each result is
awaited (lock-step), so a file is processed whole, never dropped; a camera is live (``--camera 0``), and the
server's backpressure applies.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from clients.client import EchoTrackClient, ServiceError, Stream, UnreachableError, encode_frame
from clients.render import VideoWriter, draw_tracks, to_mot_lines
from echotrack import wire

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
SENT_AS_IS = (".jpg", ".jpeg", ".png")  # what the server decodes; other images are re-encoded as PNG (lossless)
DESCRIPTION = """\
Stream a video file, a folder of frames or a camera to an EchoTrack server
with a spoken query (or, for a model trained in text mode, a written one),
and print the tracks of the objects it refers to, frame by frame. Nothing is
written unless --json, --mot or --mp4 names a file."""
EPILOG = """\
examples:
  echotrack-client --audio query.wav --frames clip/frames --json tracks.json
  echotrack-client --text "the red cars turning left" --video drive.mp4
  echotrack-client --query-id ID --camera 0 --server http://10.0.0.5:8000

Frames of a folder are sent as their files' own bytes, those of a video or a
camera as JPEG. Each frame's result is awaited before the next is sent, so no
frame of a file is dropped."""


@dataclass
class Frame:
    """One frame to send: its encoded bytes (``None``: encode ``rgb``), the decoded RGB ``[h, w, 3]`` (``None``:
    decode ``data`` when needed), and its file name when read from a folder."""

    data: bytes | None
    rgb: np.ndarray | None
    name: str | None = None

    def payload(self) -> bytes:
        return self.data if self.data is not None else encode_frame(self.rgb)

    def pixels(self) -> np.ndarray:
        if self.rgb is None:
            bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"could not decode image {self.name}")
            self.rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return self.rgb


def _folder_frames(folder: Path) -> Iterator[Frame]:
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ValueError(f"no {'/'.join(IMAGE_SUFFIXES)} images in {folder}")
    for path in paths:
        if path.suffix.lower() in SENT_AS_IS:
            yield Frame(path.read_bytes(), None, path.name)
            continue
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"could not decode image {path}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        yield Frame(cv2.imencode(".png", bgr)[1].tobytes(), rgb, path.name)


def frames_from(video: str | None = None, frames_dir: str | None = None,
                camera: int | None = None) -> tuple[Iterator[Frame], float]:
    """The frames of a video file, an image folder (sorted by name) or a camera, and their fps."""
    if frames_dir is not None:
        folder = Path(frames_dir)
        if not folder.is_dir():
            raise FileNotFoundError(f"frame folder not found: {folder}")
        frames = _folder_frames(folder)
        first = next(frames)  # an empty folder fails here, before anything is sent
        return _prepend(first, frames), 10.0
    if video is not None and not Path(video).is_file():
        raise FileNotFoundError(f"video file not found: {video}")
    capture = cv2.VideoCapture(video if video is not None else int(camera or 0))
    if not capture.isOpened():
        raise ValueError(f"could not open {'video ' + video if video else f'camera {camera}'}")
    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0) or 10.0

    def read_capture() -> Iterator[Frame]:
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    return
                yield Frame(None, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        finally:
            capture.release()

    return read_capture(), fps


def _prepend(first: Frame, rest: Iterator[Frame]) -> Iterator[Frame]:
    yield first
    yield from rest


def _queries(client: EchoTrackClient, args: argparse.Namespace) -> list[wire.QueryRecord]:
    """The queries the arguments name, created on the server where given as audio or text."""
    records = [wire.QueryRecord(query_id=q, kind=None, sentence=None, audio=None, duration_s=None)
               for q in args.query_id or []]
    if args.audio:
        created = client.create_query(args.audio)
        records.append(wire.QueryRecord(query_id=created.query_id, kind="audio", sentence=None, audio=args.audio,
                                        duration_s=created.duration_s))
    if args.text is not None:
        created = client.create_text_query(args.text)
        records.append(wire.QueryRecord(query_id=created.query_id, kind="text", sentence=args.text, audio=None,
                                        duration_s=None))
    if not records:
        raise ValueError("give a query with --audio FILE, --text SENTENCE or --query-id ID")
    return records


def _result(stream: Stream) -> wire.TracksMessage | wire.ErrorMessage:
    """The next message about a frame; errors about anything else are printed on the way."""
    while True:
        message = wire.parse_server_message(stream.receive())
        if isinstance(message, (wire.TracksMessage, wire.ErrorMessage)) and message.frame is not None:
            return message
        if isinstance(message, wire.ErrorMessage):
            print(f"server: {message.code}: {message.message}", file=sys.stderr)


def _track_frames(stream: Stream, frames: Iterator[Frame], args: argparse.Namespace,
                  writer: VideoWriter | None) -> list[wire.FrameRecord]:
    records = []
    for i, frame in enumerate(frames):
        if args.max_frames is not None and i >= args.max_frames:
            break
        stream.send_frame(frame.payload())
        message = _result(stream)
        if isinstance(message, wire.ErrorMessage):
            print(f"frame {i}: error {message.code}: {message.message}", file=sys.stderr)
            continue
        if not args.quiet:
            summary = {q[:8]: [(t.track_id, [round(v) for v in t.box_xyxy]) for t in ts]
                       for q, ts in message.results.items()}
            print(f"frame {message.frame}: {summary}  ({message.latency_ms:.1f} ms)")
        records.append(wire.FrameRecord(frame=message.frame, file=frame.name, results=message.results))
        if writer is not None:
            writer.write(draw_tracks(frame.pixels(), message.results))
    return records


def run(args: argparse.Namespace) -> int:
    frames, fps = frames_from(args.video, args.frames, args.camera)
    writer = VideoWriter(args.mp4, fps) if args.mp4 else None
    with EchoTrackClient(args.server, api_key=args.api_key) as client:
        queries = _queries(client, args)
        with client.stream([q.query_id for q in queries]) as stream:
            for message in stream.setup:
                if message["type"] == "error":
                    print(f"server: {message['code']}: {message['message']}", file=sys.stderr)
            queries = [q for q in queries if q.query_id in stream.query_ids]
            records = _track_frames(stream, frames, args, writer)
            list(stream.end())
    if writer is not None:
        writer.close()
        print(f"annotated video: {args.mp4}")
    if args.json:
        Path(args.json).write_text(wire.TracksFile(queries=queries, frames=records).model_dump_json(indent=1),
                                   encoding="utf-8")
        print(f"tracks JSON: {args.json}")
    if args.mot:
        mot_lines = [line for r in records for line in to_mot_lines(r.frame, r.results)]
        Path(args.mot).write_text("\n".join(mot_lines) + ("\n" if mot_lines else ""))
        print(f"MOT tracks: {args.mot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="echotrack-client", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="http://127.0.0.1:8000", metavar="URL",
                   help="the server's base URL (default: %(default)s)")
    p.add_argument("--api-key", default=None, metavar="KEY", help="the server's API key, if it has one")
    query = p.add_mutually_exclusive_group()
    query.add_argument("--audio", default=None, metavar="FILE", help="spoken query file (wav / flac / ogg / mp3)")
    query.add_argument("--text", default=None, metavar="SENTENCE",
                       help="written query, for a model trained in text mode")
    p.add_argument("--query-id", action="append", metavar="ID", help="an existing query id (repeatable)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", metavar="FILE", help="video file")
    src.add_argument("--frames", metavar="DIR", help="folder of JPEG / PNG frames, in name order")
    src.add_argument("--camera", type=int, metavar="INDEX", help="camera index")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after this many frames")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="write the tracks here (the tracks.json format of echotrack demo)")
    p.add_argument("--mot", default=None, metavar="FILE", help="write MOT text (frame,id,x,y,w,h,1,1,1) here")
    p.add_argument("--mp4", default=None, metavar="FILE", help="write the frames with the tracks drawn here (H.264)")
    p.add_argument("--quiet", action="store_true", help="do not print per-frame tracks")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except UnreachableError as exc:
        print(f"echotrack-client: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, ServiceError) as exc:
        print(f"echotrack-client: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
