"""MOT text files: what the trackers write and the metrics read.

One box a line, ``frame,id,x,y,w,h,1,1,1`` in pixels with 1-based frames (frame = 0-based frame index + 1).
Rows in memory are float64 ``[R, 6]``: ``frame, id, x, y, w, h``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from echotrack.tracking import ReferredTrack, box_cxcywh_to_xyxy_px
from model.data.layouts import read_number_rows


def as_rows(rows: Any, name: str) -> np.ndarray:
    """``rows`` (an array or an iterable of rows of 6 or more numbers) as float64 ``[R, 6]``; ``name`` (a file
    or a sequence) is named in the error when they are not rows."""
    array = np.asarray(rows if isinstance(rows, np.ndarray) else list(rows), dtype=np.float64)
    if array.size == 0:
        return np.zeros((0, 6), dtype=np.float64)
    if array.ndim != 2 or array.shape[1] < 6:
        raise ValueError(f"{name}: rows must be [R, >=6] (frame, id, x, y, w, h), got shape {array.shape}")
    return array[:, :6]


def write_mot(path: str | Path, rows: np.ndarray | Iterable[Iterable[float]]) -> None:
    """Write rows ``[R, >=6]`` (``frame, id, x, y, w, h`` in pixels, 1-based frames) as a MOT text file."""
    rows = as_rows(rows, str(path))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"{int(f)},{int(i)},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,1,1\n" for f, i, x, y, w, h in rows]
    path.write_text("".join(lines))


def read_mot(path: str | Path) -> np.ndarray:
    """A MOT text file as float64 ``[R, 6]`` rows ``frame, id, x, y, w, h``; extra columns are ignored."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MOT file not found: {path}")
    return read_number_rows(path, 6, "'frame,id,x,y,w,h,...'", sep=",", extra_columns=True)


def mot_rows(frame: int, referred: list[ReferredTrack], image_wh: tuple[int, int]) -> list[list]:
    """MOT rows (``frame,id,x,y,w,h,1,1,1``, pixels, 1-based ``frame``) of one frame's referred tracks."""
    rows = []
    for r in referred:
        x0, y0, x1, y1 = box_cxcywh_to_xyxy_px(r.box_cxcywh, image_wh)[0].tolist()
        rows.append([frame, r.track_id, x0, y0, x1 - x0, y1 - y0, 1, 1, 1])
    return rows
