"""Drawing referred tracks onto frames (OpenCV), shared by the command-line client and ``echotrack
demo``: one colour per track ID, the ID and refer score above each box (outlined, readable on any
background), an optional caption on a dark band, and an H.264 MP4 writer (PyAV) whose files browsers play."""

from __future__ import annotations

import colorsys
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from echotrack.wire import Track

FONT = cv2.FONT_HERSHEY_SIMPLEX
CAPTION_BAND_RGB = (16, 16, 16)  # behind the white caption text
CAPTION_TEXT_RGB = (255, 255, 255)


def track_colour(track_id: int) -> tuple[int, int, int]:
    """A distinct, stable RGB colour per ID (golden-ratio hue steps)."""
    hue = (int(track_id) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 1.0)
    return int(255 * r), int(255 * g), int(255 * b)


def _track(track: Track | Mapping[str, Any]) -> Track:
    return track if isinstance(track, Track) else Track.model_validate(track)


def draw_tracks(rgb: np.ndarray, results: Mapping[str, Sequence[Track | Mapping[str, Any]]],
                labels: dict[str, str] | None = None, caption: str | None = None) -> np.ndarray:
    """A copy of the RGB frame ``[h, w, 3]`` with every track of ``results`` (``{query_id: [track]}``, each a
    :class:`echotrack.wire.Track` or its JSON form) drawn, and ``caption`` along the bottom edge."""
    out = np.ascontiguousarray(rgb).copy()
    height, width = out.shape[:2]
    thickness = max(1, round(min(height, width) / 240))
    scale = max(0.35, min(height, width) / 720)
    for query_id, tracks in results.items():
        name = (labels or {}).get(query_id, "")
        for t in map(_track, tracks):
            x0, y0, x1, y1 = (int(round(v)) for v in t.box_xyxy)
            colour = track_colour(t.track_id)
            cv2.rectangle(out, (x0, y0), (x1, y1), colour, thickness)
            text = f"#{t.track_id} {t.refer_score:.2f}" + (f" {name}" if name else "")
            origin = (x0, max(y0 - 3, 10))
            cv2.putText(out, text, origin, FONT, scale, (0, 0, 0), thickness + 1, cv2.LINE_AA)  # the outline
            cv2.putText(out, text, origin, FONT, scale, colour, thickness, cv2.LINE_AA)
    if caption:
        draw_caption(out, caption, scale, thickness)
    return out


def _wrap(text: str, max_width: int, scale: float, thickness: int) -> list[str]:
    """``text`` broken at spaces into lines no wider than ``max_width`` pixels (a longer word stays whole)."""
    lines: list[str] = []
    for word in text.split():
        candidate = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(candidate, FONT, scale, thickness)[0][0] <= max_width:
            lines[-1] = candidate
        else:
            lines.append(word)
    return lines


def draw_caption(out: np.ndarray, caption: str, scale: float, thickness: int) -> None:
    """White ``caption`` (wrapped to the frame's width) on a dark band along the bottom of ``out``, in place."""
    height, width = out.shape[:2]
    margin = 4
    lines = _wrap(caption, width - 2 * margin, scale, thickness)
    (_, text_h), baseline = cv2.getTextSize("Ag", FONT, scale, thickness)
    line_h = text_h + baseline + 2
    top = max(height - len(lines) * line_h - 2 * margin, 0)
    cv2.rectangle(out, (0, top), (width - 1, height - 1), CAPTION_BAND_RGB, cv2.FILLED)
    for i, line in enumerate(lines):
        y = top + margin + text_h + i * line_h
        cv2.putText(out, line, (margin, y), FONT, scale, CAPTION_TEXT_RGB, thickness, cv2.LINE_AA)


class VideoWriter:
    """RGB frames to an H.264 MP4 (yuv420p, ``faststart``: plays in browsers). The size is the first frame's,
    padded to even numbers (the edge pixels repeated); a later frame of another size is resized to it."""

    def __init__(self, path: str | Path, fps: float = 10.0) -> None:
        self.path, self.fps = Path(path), float(fps) if fps and fps > 0 else 10.0
        self._container: Any = None
        self._stream: Any = None
        self._size_hw = (0, 0)  # the first frame's
        self.frames = 0

    def _open(self, height: int, width: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._container = av.open(str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"})
        except OSError as exc:
            raise ValueError(f"could not open {self.path} for writing an MP4: {exc}") from None
        self._stream = self._container.add_stream("h264", rate=Fraction(self.fps).limit_denominator(1001))
        self._stream.width, self._stream.height = width + width % 2, height + height % 2  # yuv420p: even sizes
        self._stream.pix_fmt = "yuv420p"
        self._size_hw = (height, width)

    def write(self, rgb: np.ndarray) -> None:
        """Append an RGB uint8 frame ``[h, w, 3]``."""
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if self._container is None:
            self._open(*rgb.shape[:2])
        height, width = self._size_hw
        if rgb.shape[:2] != (height, width):
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        if (self._stream.height, self._stream.width) != (height, width):
            rgb = np.pad(rgb, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
        self._container.mux(self._stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")))
        self.frames += 1

    def close(self) -> None:
        if self._container is not None:
            self._container.mux(self._stream.encode())  # flush the encoder
            self._container.close()
            self._container = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def to_mot_lines(frame_index: int, results: Mapping[str, Sequence[Track | Mapping[str, Any]]]) -> list[str]:
    """MOT text rows ``frame,id,x,y,w,h,1,1,1`` (1-based frame) of one frame's tracks, all queries."""
    lines = []
    for tracks in results.values():
        for t in map(_track, tracks):
            x0, y0, x1, y1 = t.box_xyxy
            lines.append(f"{frame_index + 1},{t.track_id},{x0:.2f},{y0:.2f},{x1 - x0:.2f},{y1 - y0:.2f},1,1,1")
    return lines
