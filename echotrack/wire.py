"""The wire format: what goes over the WebSocket ``/v1/stream`` in both directions, and the ``tracks.json``
file that ``echotrack demo`` and ``echotrack-client`` write. pydantic models only; this module imports
nothing else of the project, so the clients can depend on it alone. docs/protocol.md describes the
protocol step by step; docs/protocol.schema.json is :func:`protocol_schema` (``python -m echotrack.wire``
writes it).

A referred object in a frame is a :class:`Track`: its ID, its box in pixels of the frame as sent (clipped
to the frame) and two scores. Client -> server text messages are the :data:`ClientMessage` union (frames go
as binary messages: the encoded JPEG or PNG bytes); server -> client messages are :data:`ServerMessage`.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Iterable
from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_serializer, model_validator

QUERY_KINDS = ("audio", "text")  # what a query's bytes are (a spoken query's file, a sentence's UTF-8)
BOX_DECIMALS, SCORE_DECIMALS = 2, 4


def query_id_of(kind: str, data: bytes) -> str:
    """The plain content id of a query, as ``echotrack demo`` names it: hex sha256 of its kind (``"audio"`` or
    ``"text"``), a NUL byte and its bytes (the audio file as uploaded, or the sentence's UTF-8). A server names
    queries by a keyed hash of the caller and the same bytes instead (service/store.py)."""
    if kind not in QUERY_KINDS:
        raise ValueError(f"query kind must be one of {list(QUERY_KINDS)}, got {kind!r}")
    return hashlib.sha256(kind.encode() + b"\0" + data).hexdigest()


# ---- tracks ---------------------------------------------------------------------------------------
class Track(BaseModel):
    """One referred object in one frame."""

    model_config = ConfigDict(extra="forbid")
    track_id: int = Field(description="stable across the frames of one stream while the object is tracked")
    box_xyxy: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="[x0, y0, x1, y1] in pixels of the frame as sent, clipped to it (0 <= x <= width, "
                    "0 <= y <= height)")
    score: float = Field(description="class score of the object")
    refer_score: float = Field(description="how surely the query refers to it (the score that decided)")


class ReferredLike(Protocol):
    """What :func:`tracks_in_pixels` reads of a tracked object (``echotrack.tracking.ReferredTrack``)."""

    track_id: int
    box_cxcywh: Any  # 4 numbers normalised to the frame
    score: float
    refer_score: float


def track_in_pixels(track: ReferredLike, image_wh: tuple[int, int]) -> Track:
    """A tracked object with a normalised ``cxcywh`` box as a :class:`Track`: the box in pixels of a
    ``(width, height)`` frame, clipped to it, rounded."""
    width, height = image_wh
    cx, cy, w, h = (float(v) for v in track.box_cxcywh)
    box = [(cx - 0.5 * w) * width, (cy - 0.5 * h) * height, (cx + 0.5 * w) * width, (cy + 0.5 * h) * height]
    limits = (width, height, width, height)
    return Track(track_id=int(track.track_id),
                 box_xyxy=[round(min(max(v, 0.0), float(limit)), BOX_DECIMALS) for v, limit in zip(box, limits)],
                 score=round(float(track.score), SCORE_DECIMALS),
                 refer_score=round(float(track.refer_score), SCORE_DECIMALS))


def tracks_in_pixels(tracks: Iterable[ReferredLike], image_wh: tuple[int, int]) -> list[Track]:
    """:func:`track_in_pixels` of each track of one query in one ``(width, height)`` frame."""
    return [track_in_pixels(t, image_wh) for t in tracks]


# ---- client -> server (text messages; frames are binary) ------------------------------------------
def _type_required(schema: dict[str, Any]) -> None:
    """Every message carries its `type` (the model's default is there for building messages)."""
    schema["required"] = ["type", *(name for name in schema.get("required", []) if name != "type")]


class _Message(BaseModel):
    """A WebSocket message; unknown fields are ignored, so either side may add some."""

    model_config = ConfigDict(extra="ignore", json_schema_extra=_type_required)


class AddQuery(_Message):
    """Add a stored query (`POST /v1/queries`' `query_id`) to the stream; answered by `query_added`."""

    type: Literal["add_query"] = "add_query"
    query_id: str


class RemoveQuery(_Message):
    """Stop tracking a query on this stream; answered by `query_removed`."""

    type: Literal["remove_query"] = "remove_query"
    query_id: str


class QueryMessage(_Message):
    """The query itself, in-band: exactly one of `audio_b64` (the spoken query's file, base64) and `text`
    (the written query, for a model trained in text mode). Stored as `POST /v1/queries` stores it and
    added to the stream; answered by `query_added`."""

    type: Literal["query"] = "query"
    audio_b64: str | None = Field(None, description="the audio file (wav / flac / ogg / mp3), base64-encoded")
    text: str | None = Field(None, description="the written query")

    @model_validator(mode="after")
    def _exactly_one(self) -> QueryMessage:
        if ("audio_b64" in self.model_fields_set) == ("text" in self.model_fields_set):
            raise ValueError("query needs exactly one of 'audio_b64' (the audio file, base64-encoded) and 'text' "
                             "(the written query)")
        if "text" in self.model_fields_set and self.text is None:
            raise ValueError("query 'text' must be a string (the written query)")
        return self

    @model_serializer(mode="wrap")
    def _only_the_given_field(self, handler) -> dict[str, Any]:
        body = handler(self)
        for name in ("audio_b64", "text"):
            if name not in self.model_fields_set:
                body.pop(name, None)
        return body


class Reset(_Message):
    """Forget the stream's tracks (IDs start again at 1), keep its queries; answered by `reset`."""

    type: Literal["reset"] = "reset"


class End(_Message):
    """No more frames: the server answers the frame still pending, then `end`, then closes (1000)."""

    type: Literal["end"] = "end"


ClientMessage = Annotated[AddQuery | RemoveQuery | QueryMessage | Reset | End, Field(discriminator="type")]
CLIENT_MESSAGE_TYPES = ("add_query", "remove_query", "query", "reset", "end")
_CLIENT_ADAPTER: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)


class MessageError(ValueError):
    """A client message that is not one of :data:`ClientMessage`; the message says what is wrong."""


def parse_client_message(body: Any) -> AddQuery | RemoveQuery | QueryMessage | Reset | End:
    """A decoded JSON control object as its model; :class:`MessageError` naming the problem otherwise."""
    try:
        return _CLIENT_ADAPTER.validate_python(body)
    except ValidationError as exc:
        raise MessageError(describe_errors(exc)) from None


def describe_errors(exc: ValidationError) -> str:
    """A pydantic validation error as one line: ``type 'field': problem; ...``."""
    problems = []
    for error in exc.errors(include_url=False):
        loc = [str(p) for p in error.get("loc", ())]
        if error.get("type") == "value_error":
            problems.append(str(error["ctx"]["error"]))
        elif len(loc) >= 2:
            problems.append(f"{loc[0]} '{'.'.join(loc[1:])}': {error['msg']}")
        else:
            problems.append(f"{'.'.join(loc) or 'message'}: {error['msg']}")
    return "; ".join(problems)


# ---- server -> client -----------------------------------------------------------------------------
class Ready(_Message):
    """The stream is open; the `query_id` parameters of the URL were resolved (each `query_added` or
    `error` came before this)."""

    type: Literal["ready"] = "ready"
    query_ids: list[str] = Field(description="the queries the stream tracks")
    max_queries: int = Field(description="the most queries one stream takes")


class QueryAdded(_Message):
    type: Literal["query_added"] = "query_added"
    query_id: str
    duration_s: float | None = Field(description="seconds of a spoken query; null for a written one")


class QueryRemoved(_Message):
    type: Literal["query_removed"] = "query_removed"
    query_id: str


class TracksMessage(_Message):
    """The result of one frame."""

    type: Literal["tracks"] = "tracks"
    frame: int = Field(description="0-based index of the frame in arrival order")
    results: dict[str, list[Track]] = Field(description="the referred tracks, by query_id")
    latency_ms: float = Field(description="from the frame's arrival to this message, in the server")
    timings_ms: dict[str, float] = Field(description="engine stages: preprocess, backbone, fusion, decoder, lifecycle")
    dropped: list[int] = Field(description="frames overwritten by newer ones since the last message (backpressure)")


class ErrorMessage(_Message):
    """A problem with one frame or message; the stream goes on (`idle_timeout` excepted)."""

    type: Literal["error"] = "error"
    frame: int | None = Field(description="the frame's index, or null for a problem with a text message")
    code: str = Field(description="machine-readable problem, e.g. frame_decode, unknown_query, bad_message")
    message: str = Field(description="what was wrong")
    dropped: list[int] | None = Field(None, description="as in tracks; only present when frames were dropped")

    @model_serializer(mode="wrap")
    def _omit_no_drops(self, handler) -> dict[str, Any]:
        body = handler(self)
        if not body.get("dropped"):
            body.pop("dropped", None)
        return body


class ResetDone(_Message):
    """The answer to `reset`."""

    type: Literal["reset"] = "reset"


class EndMessage(_Message):
    """The stream's totals; the server then closes with 1000."""

    type: Literal["end"] = "end"
    frames: int = Field(description="frames received")
    processed: int = Field(description="frames tracked")
    dropped: int = Field(description="frames overwritten before they were tracked")


ServerMessage = Annotated[Ready | QueryAdded | QueryRemoved | TracksMessage | ErrorMessage | ResetDone | EndMessage,
                          Field(discriminator="type")]
_SERVER_ADAPTER: TypeAdapter[ServerMessage] = TypeAdapter(ServerMessage)


def parse_server_message(body: Any) -> Ready | QueryAdded | QueryRemoved | TracksMessage | ErrorMessage | \
        ResetDone | EndMessage:
    """A decoded server message (a dict, or the JSON text) as its model; :class:`MessageError` otherwise."""
    try:
        if isinstance(body, (str, bytes)):
            return _SERVER_ADAPTER.validate_json(body)
        return _SERVER_ADAPTER.validate_python(body)
    except ValidationError as exc:
        raise MessageError(describe_errors(exc)) from None


def to_json(message: BaseModel) -> str:
    """A message as the JSON text sent (ASCII: non-ASCII characters are ``\\u`` escapes)."""
    return json.dumps(message.model_dump(mode="json"))


# ---- tracks.json ------------------------------------------------------------------------------------
class QueryRecord(BaseModel):
    """One query of a tracks file."""

    model_config = ConfigDict(extra="forbid")
    query_id: str = Field(description="the query's id (the service's; the demo's: query_id_of), the key of results")
    kind: Literal["audio", "text"] | None = Field(description="spoken or written; null when only the id was given")
    sentence: str | None = Field(description="the sentence, where known (a written query, the demo clip's)")
    audio: str | None = Field(description="the spoken query's file, as given")
    duration_s: float | None = Field(description="seconds of a spoken query; null for a written one or unknown")


class FrameRecord(BaseModel):
    """The tracks of one frame."""

    model_config = ConfigDict(extra="forbid")
    frame: int = Field(description="0-based frame index")
    file: str | None = Field(description="the frame's file name, for frames read from a folder; else null")
    results: dict[str, list[Track]] = Field(description="the referred tracks, by query_id")


class TracksFile(BaseModel):
    """`tracks.json`: what `echotrack demo` and `echotrack-client --json` write."""

    model_config = ConfigDict(extra="forbid")
    queries: list[QueryRecord]
    frames: list[FrameRecord]


# ---- the schema ---------------------------------------------------------------------------------------
def protocol_schema() -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of every WebSocket message and of the tracks file, one ``$defs`` shared by
    all: docs/protocol.schema.json (a test keeps the two equal)."""
    adapters = {"ClientMessage": _CLIENT_ADAPTER, "ServerMessage": _SERVER_ADAPTER,
                "TracksFile": TypeAdapter(TracksFile)}
    keyed, schema = TypeAdapter.json_schemas([(name, "validation", a) for name, a in adapters.items()],
                                             ref_template="#/$defs/{model}")
    defs = dict(schema.get("$defs", {}))
    for (name, _), entry in keyed.items():
        if "$ref" not in entry:  # the unions: named definitions of their own
            defs[name] = entry
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "EchoTrack wire format",
        "description": "Text messages of WS /v1/stream, client -> server (ClientMessage; frames go as binary "
                       "JPEG or PNG messages) and server -> client (ServerMessage), and tracks.json (TracksFile). "
                       "See docs/protocol.md.",
        "$defs": dict(sorted(defs.items())),
        "oneOf": [{"$ref": f"#/$defs/{name}"} for name in adapters],
    }


if __name__ == "__main__":  # python -m echotrack.wire > docs/protocol.schema.json
    sys.stdout.write(json.dumps(protocol_schema(), indent=2) + "\n")
