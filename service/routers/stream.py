"""``WS /v1/stream``: live frames in, referred tracks out, with backpressure.

The protocol is docs/protocol.md; its messages are the models of ``echotrack.wire``, through which this
module parses what the client sends (:func:`echotrack.wire.parse_client_message`) and builds what it sends
back. In short: binary messages are encoded frames (JPEG, PNG or WebP), numbered 0, 1, ... in arrival order;
text messages are JSON control objects (``add_query``, ``remove_query``, ``query`` with the spoken or
written query in-band, ``reset``, ``end``). The server answers ``ready``, ``query_added``,
``query_removed``, one ``tracks`` per processed frame, ``error`` (the stream goes on), ``reset`` and
``end`` (totals; then it closes with 1000).

This module is the handshake: the API key (header ``X-API-Key`` or subprotocol ``key.<key>``; never the
URL), readiness and a stream slot; the Origin of browsers is checked before (``service.security``). The
connection is then served by :class:`service.stream_session.StreamHandler`: backpressure, bounded text
messages, send deadlines.
"""

from __future__ import annotations

from fastapi import APIRouter, WebSocket

from echotrack import wire
from service.deps import caller_of, stream_api_key, stream_subprotocol
from service.limits import ServiceError
from service.stream_session import StreamHandler

router = APIRouter(tags=["stream"])


async def deny(websocket: WebSocket, error: ServiceError, close_code: int) -> None:
    """Refuse a handshake: an HTTP response where the server supports it (503 + Retry-After), else
    accept, send the error and close with ``close_code``."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(error.response())
        return
    await websocket.accept(subprotocol=stream_subprotocol(websocket))
    await websocket.send_text(wire.to_json(wire.ErrorMessage(frame=None, code=error.code, message=error.message)))
    await websocket.close(code=close_code, reason=error.code)


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    app = websocket.app
    settings, metrics = app.state.settings, app.state.metrics
    owner = caller_of(settings, stream_api_key(websocket))
    if owner is None:
        await deny(websocket, ServiceError(401, "unauthorized", "missing or wrong API key (header X-API-Key "
                                           "or subprotocol key.<key>)"), 1008)
        return
    if getattr(app.state, "engine", None) is None:
        await deny(websocket, ServiceError(503, "not_ready", "the model is not loaded yet",
                                           {"Retry-After": "1"}), 1013)
        return
    if not app.state.slots.try_acquire():
        metrics.streams.inc(outcome="refused")
        await deny(websocket, ServiceError(503, "too_many_streams",
                                           f"all {settings.max_streams} stream slots are busy; retry later",
                                           {"Retry-After": str(settings.retry_after_s)}), 1013)
        return
    metrics.streams.inc(outcome="opened")
    metrics.active_streams.inc()
    try:
        await websocket.accept(subprotocol=stream_subprotocol(websocket))
        await StreamHandler(websocket, app.state.engine, app.state.store, settings, metrics, owner).run(
            websocket.query_params.getlist("query_id"))
    finally:
        metrics.active_streams.dec()
        app.state.slots.release()
