"""Limits that protect the service: stream slots (503 + Retry-After beyond them), request body size
(413 before a byte more than the limit is read), and frame dimensions read from the JPEG / PNG header
before decoding (a small file that decodes to gigabytes is refused unread)."""

from __future__ import annotations

import struct
import threading

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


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


def image_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG or JPEG header without decoding; None if not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
                i += 2
                continue
            length = struct.unpack(">H", data[i + 2 : i + 4])[0]
            # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC) carry the frame size.
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                height, width = struct.unpack(">HH", data[i + 5 : i + 9])
                return width, height
            i += 2 + length
    return None


def check_frame_bytes(data: bytes, max_bytes: int, max_pixels: int) -> None:
    """Raise :class:`ServiceError` for an empty, oversized or too-many-pixel frame (header check)."""
    if len(data) == 0:
        raise ServiceError(422, "frame_empty", "frame is empty (0 bytes); send an encoded JPEG or PNG image")
    if len(data) > max_bytes:
        raise ServiceError(413, "frame_too_large", f"frame of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    size = image_size(data)
    if size is not None:
        width, height = size
        if width == 0 or height == 0:
            raise ServiceError(422, "frame_zero_size", f"frame header declares a zero-size image ({width}x{height})")
        if width * height > max_pixels:
            raise ServiceError(413, "frame_too_many_pixels",
                               f"frame of {width}x{height} pixels exceeds the limit of {max_pixels} pixels")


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
