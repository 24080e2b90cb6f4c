"""``WS /v1/stream``: live frames in, referred tracks out, with backpressure.

The protocol is docs/protocol.md; its messages are the models of ``echotrack.wire``, through which this
module parses what the client sends (:func:`echotrack.wire.parse_client_message`) and builds what it sends
back. In short: binary messages are encoded frames (JPEG or PNG), numbered 0, 1, ... in arrival order;
text messages are JSON control objects (``add_query``, ``remove_query``, ``query`` with the spoken or
written query in-band, ``reset``, ``end``). The server answers ``ready``, ``query_added``,
``query_removed``, one ``tracks`` per processed frame, ``error`` (the stream goes on), ``reset`` and
``end`` (totals; then it closes with 1000).

Backpressure: a reader task receives messages as fast as they come; it keeps only the newest pending
frame and a frame it overwrites is reported in the next ``dropped`` list, so memory never grows
with the backlog. A processor task applies the queued control messages, then decodes and runs the
pending frame in a worker thread (the event loop keeps serving every other stream). Control messages
take effect before the next frame processed.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import collections
import json
import logging
import time
from typing import Any

import anyio
from fastapi import APIRouter, WebSocket
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect

from echotrack import wire
from echotrack.preprocess import ImageError, decode_image
from service.deps import api_key_ok, query_service_error, text_bytes
from service.limits import ServiceError, check_frame_bytes
from service.store import UnknownQueryError

log = logging.getLogger("echotrack.service")
router = APIRouter(tags=["stream"])
CONTROL_TYPES = wire.CLIENT_MESSAGE_TYPES
READY = {"type": "_ready"}  # queued by the server itself: send ``ready`` once the URL's queries are in


async def deny(websocket: WebSocket, error: ServiceError, close_code: int) -> None:
    """Refuse a handshake: an HTTP response where the server supports it (503 + Retry-After), else
    accept, send the error and close with ``close_code``."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(error.response())
        return
    await websocket.accept()
    await websocket.send_text(wire.to_json(wire.ErrorMessage(frame=None, code=error.code, message=error.message)))
    await websocket.close(code=close_code, reason=error.code)


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    app = websocket.app
    settings, metrics = app.state.settings, app.state.metrics
    supplied = websocket.headers.get("x-api-key") or websocket.query_params.get("api_key")
    if not api_key_ok(settings, supplied):
        await deny(websocket, ServiceError(401, "unauthorized", "missing or wrong API key (header X-API-Key "
                                           "or query parameter api_key)"), 1008)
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
        await websocket.accept()
        await StreamHandler(websocket, app.state.engine, app.state.store, settings, metrics).run(
            websocket.query_params.getlist("query_id"))
    finally:
        metrics.active_streams.dec()
        app.state.slots.release()


class StreamHandler:
    """One stream's state: its engine session (own tracks and ID counter), the pending frame, the
    control queue. Nothing here is shared with another stream."""

    def __init__(self, websocket: WebSocket, engine: Any, store: Any, settings: Any, metrics: Any) -> None:
        self.ws, self.store, self.settings, self.metrics = websocket, store, settings, metrics
        self.session = engine.new_stream()
        self.pending: tuple[int, bytes, float] | None = None  # (frame index, bytes, arrival time)
        self.dropped: list[int] = []  # overwritten since the last message that reported drops
        self.controls: collections.deque[dict] = collections.deque()
        self.wake = asyncio.Event()
        self.ended = False
        self.closed = False
        self.next_frame = 0
        self.processed = 0
        self.total_dropped = 0
        self.send_lock = asyncio.Lock()

    async def run(self, initial_query_ids: list[str]) -> None:
        for query_id in initial_query_ids:
            self.controls.append(wire.AddQuery(query_id=query_id).model_dump())
        self.controls.append(READY)
        self.wake.set()
        async with anyio.create_task_group() as tg:
            tg.start_soon(self._processor)
            why = await self._reader()
            if why != "end":
                tg.cancel_scope.cancel()
        if why == "idle":
            await self._close(1001, "idle timeout")

    # ---- receiving ------------------------------------------------------------------------------
    async def _reader(self) -> str:
        while True:
            try:
                with anyio.fail_after(self.settings.idle_timeout_s):
                    message = await self.ws.receive()
            except TimeoutError:
                await self._error(None, "idle_timeout",
                                  f"no message for {self.settings.idle_timeout_s} s; closing the stream")
                return "idle"
            if message["type"] == "websocket.disconnect":
                self.closed = True
                return "disconnect"
            if message.get("bytes") is not None:
                self._on_frame(message["bytes"])
            elif message.get("text") is not None and await self._on_text(message["text"]):
                self.ended = True
                self.wake.set()
                return "end"

    def _on_frame(self, data: bytes) -> None:
        index = self.next_frame
        self.next_frame += 1
        if self.pending is not None:  # the processor is behind: keep only the newest frame
            self.dropped.append(self.pending[0])
            self.total_dropped += 1
            self.metrics.dropped.inc()
            self.metrics.frames.inc(outcome="dropped")
        self.pending = (index, data, time.perf_counter())
        self.wake.set()

    async def _on_text(self, text: str) -> bool:
        """Parse a control message and queue it; True for ``end``."""
        try:
            message = json.loads(text)
        except json.JSONDecodeError as exc:
            if text.lstrip().startswith(("{", "[")):
                await self._error(None, "malformed_json", f"text message is not valid JSON: {exc}")
            else:
                await self._error(None, "text_not_binary",
                                  "text messages must be JSON control objects; send frames as binary messages "
                                  "(JPEG or PNG bytes)")
            return False
        if not isinstance(message, dict) or message.get("type") not in CONTROL_TYPES:
            kind = message.get("type") if isinstance(message, dict) else type(message).__name__
            await self._error(None, "unknown_message_type",
                              f"unknown control message type {kind!r}; expected one of {list(CONTROL_TYPES)}")
            return False
        if message["type"] == "end":
            return True
        if len(self.controls) >= self.settings.max_pending_controls:
            await self._error(None, "too_many_controls",
                              f"more than {self.settings.max_pending_controls} control messages pending")
            return False
        self.controls.append(message)
        self.wake.set()
        return False

    # ---- processing -----------------------------------------------------------------------------
    async def _processor(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.controls or self.pending is not None:
                while self.controls:
                    await self._control(self.controls.popleft())
                if self.pending is not None:
                    item, self.pending = self.pending, None
                    dropped, self.dropped = self.dropped, []
                    await self._frame(item, dropped)
            if self.ended:
                await self._send(wire.EndMessage(frames=self.next_frame, processed=self.processed,
                                                 dropped=self.total_dropped))
                await self._close(1000, "end")
                return

    async def _control(self, raw: dict) -> None:
        if raw is READY:
            await self._send(wire.Ready(query_ids=self.session.query_keys,
                                        max_queries=self.settings.max_queries_per_stream))
            return
        try:
            message = wire.parse_client_message(raw)
        except wire.MessageError as exc:
            await self._error(None, "bad_message", str(exc))
            return
        if isinstance(message, wire.AddQuery):
            await self._add_stored(message.query_id)
        elif isinstance(message, wire.RemoveQuery):
            if message.query_id not in self.session.query_keys:
                await self._error(None, "unknown_query", f"query_id {message.query_id!r} is not on this stream")
                return
            self.session.remove_query(message.query_id)
            await self._send(wire.QueryRemoved(query_id=message.query_id))
        elif isinstance(message, wire.QueryMessage):
            await self._add_in_band(message)
        elif isinstance(message, wire.Reset):
            self.session.reset()
            await self._send(wire.ResetDone())

    async def _add_stored(self, query_id: str) -> None:
        try:
            query = await anyio.to_thread.run_sync(self.store.get, query_id)
        except UnknownQueryError as exc:
            await self._error(None, "unknown_query", str(exc))
            return
        except ValueError as exc:
            err = query_service_error(exc, f"query {query_id}")
            await self._error(None, err.code, err.message)
            return
        await self._add(query_id, query)

    async def _add_in_band(self, message: wire.QueryMessage) -> None:
        parsed = self._query_payload(message)
        if isinstance(parsed, str):
            await self._error(None, "bad_message", parsed)
            return
        field, data, query_kind = parsed
        try:
            query_id, query = await anyio.to_thread.run_sync(self.store.put, data, query_kind)
        except ValueError as exc:
            err = query_service_error(exc, field)
            await self._error(None, err.code, err.message)
            return
        await self._add(query_id, query)

    @staticmethod
    def _query_payload(message: wire.QueryMessage) -> tuple[str, bytes, str] | str:
        """``(field, bytes, store kind)`` of an in-band ``query`` message, or what is wrong with it."""
        if message.text is not None:
            try:
                return "text", text_bytes(message.text), "text"
            except ValueError as exc:
                return f"query 'text': {exc}"
        try:
            return "audio_b64", base64.b64decode(message.audio_b64 or "", validate=True), "audio"
        except (binascii.Error, ValueError):
            return "query needs 'audio_b64': the audio file, base64-encoded"

    async def _add(self, query_id: str, query: Any) -> None:
        if query_id not in self.session.query_keys:
            if len(self.session.query_keys) >= self.settings.max_queries_per_stream:
                await self._error(None, "too_many_queries",
                                  f"a stream takes at most {self.settings.max_queries_per_stream} queries")
                return
            self.session.add_query(query_id, query)
        duration_s = None if query.duration_s is None else round(float(query.duration_s), 4)
        await self._send(wire.QueryAdded(query_id=query_id, duration_s=duration_s))

    def _decode_and_step(self, data: bytes):
        check_frame_bytes(data, self.settings.max_frame_bytes, self.settings.max_frame_pixels)
        rgb = decode_image(data, self.settings.max_frame_pixels)  # [h, w, 3] uint8
        return self.session.step(rgb), (rgb.shape[1], rgb.shape[0])

    async def _frame(self, item: tuple[int, bytes, float], dropped: list[int]) -> None:
        index, data, arrived = item
        try:
            result, image_wh = await anyio.to_thread.run_sync(self._decode_and_step, data)
        except ServiceError as exc:
            await self._error(index, exc.code, f"frame {index}: {exc.message}", dropped)
            return
        except ImageError as exc:
            await self._error(index, "frame_decode", f"frame {index}: {exc}", dropped)
            return
        except ValueError as exc:
            await self._error(index, "frame_invalid", f"frame {index}: {exc}", dropped)
            return
        except Exception:  # a bug must not end the stream, nor touch another: reset this one's tracks
            log.exception("stream frame %d failed", index)
            self.session.reset()
            await self._error(index, "internal_error", f"frame {index}: internal error; tracks were reset", dropped)
            return
        self.processed += 1
        self.metrics.frames.inc(outcome="processed")
        for stage, ms in result.timings_ms.items():
            self.metrics.stage_latency.observe(ms / 1000, stage=stage)
        results = {key: wire.tracks_in_pixels(tracks, image_wh) for key, tracks in result.results.items()}
        latency_s = time.perf_counter() - arrived
        self.metrics.frame_latency.observe(latency_s)
        await self._send(wire.TracksMessage(frame=index, results=results, latency_ms=round(latency_s * 1000, 3),
                                            timings_ms={k: round(float(v), 3) for k, v in result.timings_ms.items()},
                                            dropped=dropped))

    # ---- sending --------------------------------------------------------------------------------
    async def _error(self, frame: int | None, code: str, message: str, dropped: list[int] | None = None) -> None:
        self.metrics.stream_errors.inc(code=code)
        if frame is not None:
            self.metrics.frames.inc(outcome="error")
        await self._send(wire.ErrorMessage(frame=frame, code=code, message=message, dropped=dropped or None))

    async def _send(self, message: BaseModel) -> None:
        if self.closed:
            return
        async with self.send_lock:
            try:
                await self.ws.send_text(wire.to_json(message))
            except (WebSocketDisconnect, RuntimeError, OSError):
                self.closed = True

    async def _close(self, code: int, reason: str) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            await self.ws.close(code=code, reason=reason)
        except (RuntimeError, OSError):
            pass
