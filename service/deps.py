"""Shared pieces of the routers: dependencies (settings, engine, store, metrics, API key), the
audio-to-query encoder and its error mapping, and the JSON form of referred tracks."""

from __future__ import annotations

import hmac
from typing import Any

import numpy as np
from fastapi import Request
from starlette.requests import HTTPConnection

from echotrack.audio import AudioError, check_duration, load_audio
from echotrack.tracking import ReferredTrack, box_cxcywh_to_xyxy_px
from service.limits import ServiceError
from service.metrics import ServiceMetrics
from service.settings import Settings
from service.store import QueryStore

SAMPLE_RATE_HZ = 16000
SUPPORTED_AUDIO = "wav, flac, ogg or mp3"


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


def api_key_ok(settings: Settings, supplied: str | None) -> bool:
    """Constant-time comparison with the configured key; True when no key is configured."""
    if settings.api_key is None:
        return True
    if supplied is None:
        return False
    return hmac.compare_digest(supplied.encode(), settings.api_key.get_secret_value().encode())


def require_api_key(request: Request) -> None:
    """Dependency of every endpoint but /healthz: header ``X-API-Key`` (or ``?api_key=``)."""
    settings = get_settings(request)
    supplied = request.headers.get("x-api-key") or request.query_params.get("api_key")
    if not api_key_ok(settings, supplied):
        raise ServiceError(401, "unauthorized", "missing or wrong API key (send header X-API-Key)")


def make_encoder(engine: Any, settings: Settings):
    """Raw audio bytes -> the engine's encoded query, after decoding and the duration limits."""

    def encode(data: bytes) -> Any:
        waveform_16k = load_audio(data, SAMPLE_RATE_HZ)  # [S]
        check_duration(waveform_16k, SAMPLE_RATE_HZ, settings.min_audio_s, settings.max_audio_s)
        return engine.encode_query(waveform_16k)

    return encode


def audio_service_error(exc: Exception, field: str = "audio") -> ServiceError:
    """An ``AudioError`` / engine ``ValueError`` as a 4xx naming the field and the problem."""
    message = f"{field}: {exc}"
    text = str(exc)
    if isinstance(exc, AudioError):
        if "empty" in text:
            return ServiceError(422, "audio_empty", message)
        if "could not decode" in text:
            return ServiceError(415, "audio_decode", f"{message} (supported: {SUPPORTED_AUDIO})")
        if "shorter" in text or "longer" in text:
            return ServiceError(422, "audio_duration", message)
        return ServiceError(422, "audio_invalid", message)
    return ServiceError(422, "query_invalid", message)


def tracks_json(tracks: list[ReferredTrack], image_wh: tuple[int, int]) -> list[dict[str, Any]]:
    """Referred tracks of one query in one frame, boxes in pixels of the frame as sent."""
    if not tracks:
        return []
    boxes = box_cxcywh_to_xyxy_px(np.stack([t.box_cxcywh for t in tracks]), image_wh)  # [T, 4]
    return [
        {"track_id": int(t.track_id), "box_xyxy": [round(float(v), 2) for v in box],
         "score": round(float(t.score), 4), "refer_score": round(float(t.refer_score), 4)}
        for t, box in zip(tracks, boxes)
    ]
