"""Limits that protect the service: stream slots (503 + Retry-After beyond them), request body size
(413 before a byte more than the limit is read), and frames: JPEG, PNG or WebP only, their dimensions
read from the header before decoding (a small file that decodes to gigabytes is refused unread)."""

from __future__ import annotations

import ctypes
import os
import threading

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from echotrack.preprocess import ImageError, check_image_header


class ServiceError(HTTPException):
    """A user-triggerable problem: HTTP ``status``, a machine-readable ``code`` and a message naming
    the input. Rendered as ``{"error": {"code": ..., "message": ...}}``. An ``HTTPException`` so that
    FastAPI passes it through unchanged even when raised while it parses a request body."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(status_code=status, detail=message, headers=headers)
        self.status, self.code, self.message = status, code, message

    def response(self) -> JSONResponse:
        return JSONResponse({"error": {"code": self.code, "message": self.message}}, status_code=self.status,
                            headers=self.headers)


class StreamSlots:
    """At most ``capacity`` concurrent sessions (WebSocket streams and /v1/track jobs) per worker."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.active = 0
        self._lock = threading.Lock()

    def try_acquire(self) -> bool:
        with self._lock:
            if self.active >= self.capacity:
                return False
            self.active += 1
            return True

    def release(self) -> None:
        with self._lock:
            self.active = max(self.active - 1, 0)


FRAME_ERROR_STATUS = {"frame_too_many_pixels": 413}  # other frame problems: 422


def check_frame_bytes(data: bytes, max_bytes: int, max_pixels: int) -> tuple[int, int]:
    """``(width, height)`` of an encoded frame from its header; :class:`ServiceError` for an empty or oversized
    frame, a format other than JPEG / PNG / WebP, an unreadable header or too many pixels
    (:func:`echotrack.preprocess.check_image_header`), before anything is decoded."""
    if len(data) == 0:
        raise ServiceError(422, "frame_empty", "frame is empty (0 bytes); send an encoded JPEG, PNG or WebP image")
    if len(data) > max_bytes:
        raise ServiceError(413, "frame_too_large", f"frame of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        return check_image_header(data, max_pixels)
    except ImageError as exc:
        raise ServiceError(FRAME_ERROR_STATUS.get(exc.code, 422), exc.code, str(exc)) from None


class BodySizeLimit:
    """ASGI middleware: HTTP requests whose body exceeds ``max_bytes`` get 413, checked on the
    declared Content-Length and again while the body streams in (chunked uploads)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        too_large = ServiceError(413, "upload_too_large", f"request body exceeds the limit of {self.max_bytes} bytes")
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await too_large.response()(scope, receive, send)
                return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise too_large
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except ServiceError as exc:  # raised by limited_receive outside a route's exception handling
            if started or exc is not too_large:
                raise
            await too_large.response()(scope, receive, send)


ABORT_KEY = "echotrack.abort"  # a WebSocket scope's way to drop its TCP connection (TransportAbort)


class TransportAbort:
    """ASGI middleware: puts ``scope["echotrack.abort"]`` on WebSocket connections, a callable that drops the
    TCP connection under one (its unsent bytes too). A peer that stops reading blocks every send, the
    closing handshake included, so a stream that gives up on it needs a way out that sends nothing.
    Where the server's ``send`` is not a protocol object with a ``transport`` (uvicorn's are), nothing is
    added and the stream closes as usual."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            transport = getattr(getattr(send, "__self__", None), "transport", None)
            if callable(getattr(transport, "abort", None)):
                scope[ABORT_KEY] = transport.abort
        await self.app(scope, receive, send)


MALLOC_ARENAS = 2  # glibc malloc arenas of a serving process (MALLOC_ARENA_MAX)
M_ARENA_MAX = -8  # mallopt's parameter number for it (malloc.h)


def bound_allocator() -> None:
    """Keep glibc's allocator to ``MALLOC_ARENAS`` arenas (``MALLOC_ARENA_MAX``: exported, so that worker
    processes start with it, and set in this process with ``mallopt``). By default every thread that
    allocates gets an arena of its own, and the request buffers freed in one (a decoded upload, a long
    message) are kept there for that thread, so a worker's resident memory grows with its worker threads
    instead of with what its requests hold. Nothing happens where the C library is not glibc; a value the
    user set is kept."""
    os.environ.setdefault("MALLOC_ARENA_MAX", str(MALLOC_ARENAS))
    try:
        ctypes.CDLL("libc.so.6").mallopt(M_ARENA_MAX, int(os.environ["MALLOC_ARENA_MAX"]))
    except (OSError, AttributeError, ValueError):
        pass
