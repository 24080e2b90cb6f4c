"""Video uploads of ``POST /v1/track``, decoded with PyAV (FFmpeg) frame by frame.

A video is checked from its container's header before a frame is decoded: the frame size (width x height
at most ``max_frame_pixels``), the frame count and the duration (``max_video_frames``, ``max_video_s``), so
a small file of a few huge frames or of hours of empty ones is refused unread. The same pixel limit is given
to FFmpeg's decoder (its ``max_pixels`` option, also while the container is probed), which then refuses a
frame larger than the header said instead of allocating it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from service.limits import ServiceError

AV_TIME_BASE = 1_000_000  # FFmpeg's unit of a container's duration (microseconds)


def _undecodable(detail: str) -> ServiceError:
    return ServiceError(415, "video_decode", f"video: {detail} (try MP4 / AVI)")


class Video:
    """An opened upload: its first video stream, checked against the limits (see the module docstring).
    Use as a context manager; iterate for RGB uint8 frames ``[h, w, 3]``."""

    def __init__(self, path: str | Path, max_pixels: int, max_frames: int, max_s: float) -> None:
        self.max_pixels, self.max_frames, self.max_s = max_pixels, max_frames, max_s
        limit = {"max_pixels": str(max_pixels)}
        try:
            self.container = av.open(str(path), options=limit)
        except (av.FFmpegError, ValueError, OSError):
            raise _undecodable("could not open the upload as a video") from None
        try:
            if not self.container.streams.video:
                raise _undecodable("the upload has no video stream")
            self.stream = self.container.streams.video[0]
            self._check_header()
            self.stream.codec_context.options = limit
        except BaseException:
            self.container.close()
            raise

    @property
    def fps(self) -> float:
        return float(self.stream.average_rate or 0.0)

    def _check_header(self) -> None:
        width, height = self.stream.codec_context.width, self.stream.codec_context.height
        if width * height > self.max_pixels:
            raise ServiceError(413, "video_too_many_pixels", f"video: frames of {width}x{height} pixels exceed the "
                                                             f"limit of {self.max_pixels} pixels")
        if self.stream.frames > self.max_frames:
            raise ServiceError(413, "video_too_long", f"video: {self.stream.frames} frames by its header, more than "
                                                      f"the limit of {self.max_frames} frames")
        seconds = self.duration_s()
        if seconds is not None and seconds > self.max_s:
            raise ServiceError(413, "video_too_long", f"video: {seconds:.1f} s long by its header, longer than the "
                                                      f"limit of {self.max_s} s")

    def duration_s(self) -> float | None:
        """The stream's duration by the header (else the container's); None if neither says."""
        if self.stream.duration is not None and self.stream.time_base is not None:
            return float(self.stream.duration * self.stream.time_base)
        if self.container.duration is not None:
            return self.container.duration / AV_TIME_BASE
        return None

    def __enter__(self) -> Video:
        return self

    def __exit__(self, *exc) -> None:
        self.container.close()

    def __iter__(self) -> Iterator[np.ndarray]:
        """RGB uint8 frames ``[h, w, 3]``; decoding stops at the first undecodable packet, as a player would
        (none decoded at all: 415); a frame over the pixel limit is a 413."""
        decoded = 0
        frames = self.container.decode(self.stream)
        while True:
            try:
                frame = next(frames)
            except StopIteration:
                break
            except (av.FFmpegError, ValueError) as exc:
                if decoded:
                    break
                if "max_pixels" in str(exc):  # the decoder's own limit: a frame larger than the header said
                    raise ServiceError(413, "video_too_many_pixels", f"video: frames over the limit of "
                                                                     f"{self.max_pixels} pixels") from None
                raise _undecodable("no frame could be decoded from the upload") from None
            if frame.width * frame.height > self.max_pixels:
                raise ServiceError(413, "video_too_many_pixels", f"video: a frame of {frame.width}x{frame.height} "
                                                                 f"pixels exceeds the limit of {self.max_pixels}")
            decoded += 1
            yield frame.to_ndarray(format="rgb24")
        if decoded == 0:
            raise _undecodable("no frame could be decoded from the upload")
