"""Request and response bodies of the HTTP API (documented in the OpenAPI schema at /docs). A track is the
wire format's :class:`echotrack.wire.Track`; the WebSocket messages are in ``echotrack.wire`` too
(docs/protocol.md)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from echotrack.wire import Track


class ErrorBody(BaseModel):
    code: str = Field(description="machine-readable problem, e.g. audio_decode, unknown_query")
    message: str = Field(description="what was wrong with which input")


class ErrorResponse(BaseModel):
    error: ErrorBody


class QueryCreated(BaseModel):
    query_id: str = Field(description="keyed hash (HMAC-SHA256 with the server's secret) of the caller's API key, "
                                      "the kind ('audio' or 'text') and the uploaded audio file's bytes or the "
                                      "sentence's UTF-8: the same upload by the same caller gets the same id; valid "
                                      "in every worker sharing the store, for that caller only")
    duration_s: float | None = Field(description="seconds of a spoken query; null for a written one")


class FrameTracks(BaseModel):
    frame: int = Field(description="0-based frame index")
    tracks: list[Track]


class VideoTracks(BaseModel):
    query_id: str
    duration_s: float | None = Field(description="seconds of a spoken query; null for a written one")
    width: int
    height: int
    fps: float
    num_frames: int
    frames: list[FrameTracks]


class ModelInfo(BaseModel):
    config_name: str
    query_kind: Literal["hubert", "text"] = Field(
        description="hubert: the model takes spoken queries (file 'audio'); text: written ones (field 'text')")
    max_text_tokens: int | None = Field(
        None, description="text mode: a sentence's UTF-8 bytes are cut to this many tokens, [CLS] and [SEP] "
                          "included; null for spoken queries")
    image_hw: list[int]
    sample_rate_hz: int
    tracker: dict[str, float | int | None]  # None: a setting left to its default rule (report_threshold)
    manifest: dict


class Status(BaseModel):
    status: str
