"""Drawing referred tracks onto frames (OpenCV), shared by the command-line client and ``echotrack
demo``: one colour per track ID, the ID and scores above each box, an MP4 writer."""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Any

import cv2
import numpy as np


def track_colour(track_id: int) -> tuple[int, int, int]:
    """A distinct, stable RGB colour per ID (golden-ratio hue steps)."""
    hue = (int(track_id) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 1.0)
    return int(255 * r), int(255 * g), int(255 * b)


def draw_tracks(rgb: np.ndarray, results: dict[str, list[dict[str, Any]]], labels: dict[str, str] | None = None,
                caption: str | None = None) -> np.ndarray:
    """A copy of the RGB frame ``[h, w, 3]`` with every track of ``results`` (``{query_id: [track]}``, tracks
    as the service sends them: ``track_id``, ``box_xyxy`` pixels, ``score``, ``refer_score``) drawn."""
    out = np.ascontiguousarray(rgb).copy()
    height, width = out.shape[:2]
    thickness = max(1, round(min(height, width) / 240))
    scale = max(0.35, min(height, width) / 720)
    for query_id, tracks in results.items():
        name = (labels or {}).get(query_id, "")
        for t in tracks:
            x0, y0, x1, y1 = (int(round(v)) for v in t["box_xyxy"])
            colour = track_colour(t["track_id"])
            cv2.rectangle(out, (x0, y0), (x1, y1), colour, thickness)
            text = f"#{t['track_id']} {t['refer_score']:.2f}" + (f" {name}" if name else "")
            cv2.putText(out, text, (x0, max(y0 - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness,
                        cv2.LINE_AA)
    if caption:
        cv2.putText(out, caption, (4, height - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness,
                    cv2.LINE_AA)
    return out


class VideoWriter:
    """RGB frames to an MP4 (``mp4v``); the size is taken from the first frame."""

    def __init__(self, path: str | Path, fps: float = 10.0) -> None:
        self.path, self.fps = Path(path), float(fps) if fps and fps > 0 else 10.0
        self._writer: cv2.VideoWriter | None = None

    def write(self, rgb: np.ndarray) -> None:
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            height, width = rgb.shape[:2]
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height))
            if not self._writer.isOpened():
                raise ValueError(f"could not open {self.path} for writing an MP4")
        self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def to_mot_lines(frame_index: int, results: dict[str, list[dict[str, Any]]]) -> list[str]:
    """MOT text rows ``frame,id,x,y,w,h,1,1,1`` (1-based frame) of one frame's tracks, all queries."""
    lines = []
    for tracks in results.values():
        for t in tracks:
            x0, y0, x1, y1 = t["box_xyxy"]
            lines.append(f"{frame_index + 1},{t['track_id']},{x0:.2f},{y0:.2f},{x1 - x0:.2f},{y1 - y0:.2f},1,1,1")
    return lines
