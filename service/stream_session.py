"""One ``WS /v1/stream`` connection after its handshake (service/routers/stream.py accepts it):
:class:`StreamHandler` receives, queues, processes and answers. The protocol is docs/protocol.md.

Backpressure: a reader task receives messages as fast as they come; it keeps only the newest pending
frame and a frame it overwrites is reported in the next ``dropped`` list, so memory never grows
with the backlog. A processor task applies the queued control messages, then decodes and runs the
pending frame in a worker thread (the event loop keeps serving every other stream). Control messages
take effect before the next frame processed; those queued hold at most ``max_pending_controls`` messages
and ``max_text_message_bytes`` characters together.

Text messages are bounded and parsed by ``service.stream_text``, a large one (an in-band query) in a
worker thread, as is decoding its base64.

A client that stops reading must not keep its slot: every message sent (and the closing handshake) has
``send_timeout_s``; one not taken by then ends the stream: a close with 1008 if that frame is taken within a
second, else the connection is dropped under it (the ``service.limits.TransportAbort`` hook), which also
ends a reader that was itself waiting to answer a bad message.
"""

from __future__ import annotations

import asyncio
import collections
import gc
import logging
import time
from typing import Any

import anyio
import anyio.lowlevel
from fastapi import WebSocket
from pydantic import BaseModel
from starlette.websockets import WebSocketDisconnect

from echotrack import wire
from echotrack.preprocess import ImageError, decode_image
from service import stream_text
from service.deps import query_service_error, text_bytes
from service.limits import ABORT_KEY, ServiceError, check_frame_bytes
from service.store import UnknownQueryError

log = logging.getLogger("echotrack.service")
READY = {"type": "_ready"}  # queued by the server itself: send ``ready`` once the URL's queries are in
MESSAGE_TOO_BIG = 1009  # the close code of a message past the server's ws_max_size
CLOSE_GRACE_S = 1.0  # a stalled stream's close frame gets this long before the connection is dropped
RECLAIM_AFTER_S = 0.5
_reclaim_scheduled = [False]


def reclaim_oversized() -> None:
    """Run the cyclic garbage collector shortly (once for all the streams that end so meanwhile). The
    WebSocket protocol under uvicorn keeps what it had read of a message past ``ws_max_size`` (megabytes) in
    a reference cycle (its parser) that only the cyclic collector frees, once the connection is gone; without
    this, connections that end so pile up in memory until a full collection happens to run."""
    if _reclaim_scheduled[0]:
        return
    _reclaim_scheduled[0] = True

    def collect() -> None:
        _reclaim_scheduled[0] = False
        gc.collect()

    asyncio.get_running_loop().call_later(RECLAIM_AFTER_S, collect)


class StreamHandler:
    """One stream's state: its engine session (own tracks and ID counter), the pending frame, the
    control queue. Nothing here is shared with another stream. ``owner`` scopes the stream's query ids to
    its caller (``service.store``)."""

    def __init__(self, websocket: WebSocket, engine: Any, store: Any, settings: Any, metrics: Any,
                 owner: str = "") -> None:
        self.ws, self.store, self.settings, self.metrics, self.owner = websocket, store, settings, metrics, owner
        self.session = engine.new_stream()
        self.pending: tuple[int, bytes, float] | None = None  # (frame index, bytes, arrival time)
        self.dropped: list[int] = []  # overwritten since the last message that reported drops
        self.controls: collections.deque[tuple[dict, int]] = collections.deque()  # (message, its characters)
        self.pending_chars = 0  # characters of the control messages queued
        self.wake = asyncio.Event()
        self.ended = False
        self.closed = False
        self.stalled = False  # a send passed its deadline: the stream is being dropped
        self.next_frame = 0
        self.processed = 0
        self.total_dropped = 0
        self.send_lock = asyncio.Lock()
        self._scope: anyio.CancelScope | None = None

    async def run(self, initial_query_ids: list[str]) -> None:
        for query_id in initial_query_ids:
            self.controls.append((wire.AddQuery(query_id=query_id).model_dump(), 0))
        self.controls.append((READY, 0))
        self.wake.set()
        why = "stalled"  # unless the reader returns first
        async with anyio.create_task_group() as tg:
            self._scope = tg.cancel_scope
            tg.start_soon(self._processor)
            why = await self._reader()
            if why != "end":
                tg.cancel_scope.cancel()
        if why == "idle":
            await self._close(1001, "idle timeout")

    # ---- receiving ------------------------------------------------------------------------------
    async def _reader(self) -> str:
        while not self.closed:
            # Messages already received come back without suspending: yield once per message, so that a
            # client flooding cheap messages cannot hold the event loop (and a cancellation lands).
            await anyio.lowlevel.checkpoint()
            try:
                with anyio.fail_after(self.settings.idle_timeout_s):
                    message = await self.ws.receive()
            except TimeoutError:
                await self._error(None, "idle_timeout",
                                  f"no message for {self.settings.idle_timeout_s} s; closing the stream")
                return "idle"
            if message["type"] == "websocket.disconnect":
                self.closed = True
                if message.get("code") == MESSAGE_TOO_BIG:
                    reclaim_oversized()
                return "disconnect"
            data, text = message.get("bytes"), message.get("text")
            message = None  # not held while waiting for the next one: a text message may be megabytes
            if data is not None:
                self._on_frame(data)
            elif text is not None and await self._on_text(text):
                self.ended = True
                self.wake.set()
                return "end"
            data = text = None
        return "closed"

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
        """Bound, parse and queue a control message; True for ``end``."""
        limits = (text, self.settings.max_text_message_bytes, self.settings.max_json_depth)
        try:
            if stream_text.INLINE_CHARS < len(text) <= self.settings.max_text_message_bytes:
                message = await anyio.to_thread.run_sync(stream_text.decode_control, *limits)
            else:
                message = stream_text.decode_control(*limits)
        except stream_text.TextMessageError as exc:
            await self._error(None, exc.code, exc.message)
            return False
        if message["type"] == "end":
            return True
        if len(self.controls) >= self.settings.max_pending_controls or (
                self.pending_chars and self.pending_chars + len(text) > self.settings.max_text_message_bytes):
            await self._error(None, "too_many_controls",
                              f"more than {self.settings.max_pending_controls} control messages or "
                              f"{self.settings.max_text_message_bytes} characters of them pending")
            return False
        self.controls.append((message, len(text)))
        self.pending_chars += len(text)
        self.wake.set()
        return False

    # ---- processing -----------------------------------------------------------------------------
    async def _processor(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.controls or self.pending is not None:
                while self.controls:
                    raw, chars = self.controls.popleft()
                    self.pending_chars -= chars
                    await self._control(raw)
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
            query = await anyio.to_thread.run_sync(self.store.get, query_id, self.owner)
        except UnknownQueryError as exc:
            await self._error(None, "unknown_query", str(exc))
            return
        except ValueError as exc:
            err = query_service_error(exc, f"query {query_id}")
            await self._error(None, err.code, err.message)
            return
        await self._add(query_id, query)

    def _decode_and_put(self, message: wire.QueryMessage) -> tuple[str, Any]:
        """Decode an in-band query's payload (base64 or the sentence) and store it (blocking: a worker
        thread); :class:`stream_text.TextMessageError` or :class:`ServiceError` for a bad one."""
        field, data, kind = stream_text.query_payload(message, text_bytes)
        try:
            query_id, encoded, _ = self.store.put(data, kind, self.owner)
            return query_id, encoded
        except ValueError as exc:
            raise query_service_error(exc, field) from None

    async def _add_in_band(self, message: wire.QueryMessage) -> None:
        try:
            query_id, query = await anyio.to_thread.run_sync(self._decode_and_put, message)
        except stream_text.TextMessageError as exc:
            await self._error(None, exc.code, exc.message)
            return
        except ServiceError as exc:
            await self._error(None, exc.code, exc.message)
            return
        await self._add(query_id, query)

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
            await self._error(index, exc.code, f"frame {index}: {exc}", dropped)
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
        """Send one message within ``send_timeout_s`` (waiting for the lock included), else drop the stream."""
        if self.closed:
            return
        text = wire.to_json(message)
        with anyio.move_on_after(self.settings.send_timeout_s) as deadline:
            async with self.send_lock:
                try:
                    await self.ws.send_text(text)
                except (WebSocketDisconnect, RuntimeError, OSError):
                    self.closed = True
        if deadline.cancelled_caught:
            await self._stalled()

    async def _close(self, code: int, reason: str) -> None:
        if self.closed:
            return
        self.closed = True
        with anyio.move_on_after(self.settings.send_timeout_s) as deadline:
            try:
                await self.ws.close(code=code, reason=reason)
            except (RuntimeError, OSError):
                pass
        if deadline.cancelled_caught:
            self._abort()

    async def _stalled(self) -> None:
        """The client read nothing for ``send_timeout_s``: close with 1008 if even that close frame is taken
        within a second, else drop the connection; end both tasks."""
        if self.stalled:
            return
        self.stalled = self.closed = True
        self.metrics.streams.inc(outcome="send_timeout")
        log.warning("stream dropped: the client read nothing for %s s", self.settings.send_timeout_s)
        with anyio.move_on_after(min(CLOSE_GRACE_S, self.settings.send_timeout_s)) as deadline:
            try:
                await self.ws.close(code=1008, reason="send timeout")
            except (RuntimeError, OSError):
                pass
        if deadline.cancelled_caught:
            self._abort()
        if self._scope is not None:
            self._scope.cancel()

    def _abort(self) -> bool:
        """Drop the TCP connection (its unsent bytes with it); False where the server offers no way."""
        abort = self.ws.scope.get(ABORT_KEY)
        if abort is None:
            return False
        abort()
        return True
