"""Shared pieces of the routers: dependencies (settings, engine, store, metrics, API key), the
query encoder (audio or text, as the model was trained) and its error mapping. The JSON form of referred
tracks is the wire format's (``echotrack.wire.tracks_in_pixels``)."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated, Any

from fastapi import Request, Security
from fastapi.security import APIKeyHeader
from starlette.requests import HTTPConnection

from echotrack.audio import check_duration, load_audio
from echotrack.text import TextError, check_sentence
from service.limits import ServiceError
from service.metrics import ServiceMetrics
from service.settings import Settings
from service.store import QueryStore

SAMPLE_RATE_HZ = 16000
SUPPORTED_AUDIO = "wav, flac, ogg or mp3"
QUERY_KIND_OF_MODEL = {"hubert": "audio", "text": "text"}  # query_encoder.kind -> the queries it takes


class QueryKindError(ValueError):
    """An audio query for a model trained on written queries, or text for one trained on speech."""

    code = "wrong_query_kind"


def model_query_kind(engine: Any) -> str:
    """``"audio"`` or ``"text"``: the queries the served model takes (``Engine.query_kind``)."""
    return QUERY_KIND_OF_MODEL[engine.query_kind]


def get_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


def get_metrics(conn: HTTPConnection) -> ServiceMetrics:
    return conn.app.state.metrics


def get_engine(conn: HTTPConnection) -> Any:
    engine = getattr(conn.app.state, "engine", None)
    if engine is None:
        raise ServiceError(503, "not_ready", "the model is not loaded yet", headers={"Retry-After": "1"})
    return engine


def get_store(conn: HTTPConnection) -> QueryStore:
    get_engine(conn)
    return conn.app.state.store


def caller_of(settings: Settings, supplied: str | None) -> str | None:
    """Who a supplied API key says the caller is: ``""`` when no key is configured (one anonymous caller),
    a digest of the matching key when one is (each key is a caller of its own: ``service.store`` scopes
    query ids to it), None for a missing or wrong key. Every configured key is compared, in constant time."""
    keys = settings.api_keys()
    if not keys:
        return ""
    if not supplied:
        return None
    match = None
    for key in keys:
        if hmac.compare_digest(supplied.encode(), key.encode()):
            match = key
    return None if match is None else hashlib.sha256(match.encode()).hexdigest()[:32]


def api_key_ok(settings: Settings, supplied: str | None) -> bool:
    """The supplied key is one of the configured keys; True when no key is configured."""
    return caller_of(settings, supplied) is not None


API_KEY_HEADER = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="APIKey",
                              description="the service's API key, when one is set (ECHOTRACK_API_KEY)")


def get_caller(request: Request, supplied: Annotated[str | None, Security(API_KEY_HEADER)] = None) -> str:
    """The caller of an HTTP request (:func:`caller_of` of header ``X-API-Key``; never the URL, which would be
    logged); 401 for a missing or wrong key."""
    owner = caller_of(get_settings(request), supplied)
    if owner is None:
        raise ServiceError(401, "unauthorized", "missing or wrong API key (send header X-API-Key)")
    return owner


def require_api_key(request: Request, supplied: Annotated[str | None, Security(API_KEY_HEADER)] = None) -> None:
    """Dependency of every endpoint but /healthz (and the page): :func:`get_caller`'s check."""
    get_caller(request, supplied)


STREAM_SUBPROTOCOL = "echotrack"  # what a browser offers on /v1/stream (it cannot set headers)
KEY_SUBPROTOCOL = "key."  # the API key as a subprotocol entry: ``key.<key>``, never echoed back


def stream_api_key(websocket: HTTPConnection) -> str | None:
    """The API key of a WebSocket handshake: header ``X-API-Key``, or a ``key.<key>`` entry of
    ``Sec-WebSocket-Protocol`` (the page's ``new WebSocket(url, ["echotrack", "key." + key])``)."""
    supplied = websocket.headers.get("x-api-key")
    if supplied:
        return supplied
    offered = websocket.scope.get("subprotocols", ())
    return next((p[len(KEY_SUBPROTOCOL):] for p in offered if p.startswith(KEY_SUBPROTOCOL)), None)


def stream_subprotocol(websocket: HTTPConnection) -> str | None:
    """``"echotrack"`` when the client offered it: the subprotocol to accept with (a browser that offered
    subprotocols fails a handshake whose answer selects none); else None."""
    return STREAM_SUBPROTOCOL if STREAM_SUBPROTOCOL in websocket.scope.get("subprotocols", ()) else None


def text_bytes(sentence: str) -> bytes:
    """A written query as the UTF-8 bytes the store hashes and keeps; ``TextError`` if it has none (lone
    surrogates, e.g. from a JSON ``"\\ud800"`` escape)."""
    try:
        return sentence.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise TextError(f"the text query is not valid Unicode: {exc}") from None


def make_encoder(engine: Any, settings: Settings):
    """``(kind, raw bytes) -> the engine's encoded query``: audio after decoding and the duration limits,
    text (UTF-8) after :func:`echotrack.text.check_sentence`. A kind the model was not trained on raises
    :class:`QueryKindError` before anything is decoded."""
    expected = model_query_kind(engine)

    def encode(kind: str, data: bytes) -> Any:
        if kind != expected:
            trained = "written (text)" if expected == "text" else "spoken (audio)"
            raise QueryKindError(f"this model was trained on {trained} queries "
                                 f"(query_encoder.kind {engine.query_kind!r}); send the query as {expected}, "
                                 f"not {kind}")
        if kind == "text":
            try:
                sentence = data.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise TextError(f"the text query is not valid UTF-8: {exc}") from None
            return engine.encode_text(check_sentence(sentence))
        waveform_16k = load_audio(data, SAMPLE_RATE_HZ, max_duration_s=settings.max_audio_s)  # [S], decoded in blocks
        check_duration(waveform_16k, SAMPLE_RATE_HZ, settings.min_audio_s, settings.max_audio_s)
        return engine.encode_query(waveform_16k)

    return encode


QUERY_ERROR_STATUS = {"audio_decode": 415}  # every other query problem is a 422


def query_service_error(exc: Exception, field: str = "audio") -> ServiceError:
    """A query's error as a 4xx naming the field and the problem. The code is the error's own ``code``
    (``AudioError``, ``TextError``, :class:`QueryKindError` and the engine's ``QueryError`` carry one);
    ``query_invalid`` for any other ``ValueError``."""
    code = getattr(exc, "code", None)
    code = code if isinstance(code, str) else "query_invalid"
    message = f"{field}: {exc}"
    if code == "audio_decode":
        message += f" (supported: {SUPPORTED_AUDIO})"
    return ServiceError(QUERY_ERROR_STATUS.get(code, 422), code, message)
