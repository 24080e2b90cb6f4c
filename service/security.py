"""Browser origins and log hygiene.

:class:`OriginCheck` refuses (403 ``origin_not_allowed``; on a WebSocket before it is accepted) an HTTP or
WebSocket request whose ``Origin`` header names neither the service itself (the ``Host`` header's origin)
nor one of ``ECHOTRACK_ALLOWED_ORIGINS``; a request without ``Origin`` is not a browser's (curl, the Python
client) and passes. A browser page elsewhere therefore cannot drive the service, with or without an API
key (cross-site WebSocket hijacking, cross-site form posts). The same list is CORS's
(:func:`cors_options`).

:class:`RedactQueryStrings` is a logging filter that replaces the values of query-string parameters in
log records (uvicorn's access and WebSocket lines print the path with its query string), so nothing sent
in a URL is written to a log.
"""

from __future__ import annotations

import logging
import re
from typing import Any
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Receive, Scope, Send

from service.limits import ServiceError

REDACTED_LOGGERS = ("uvicorn.access", "uvicorn.error")  # uvicorn's HTTP access lines, WebSocket accept lines
_QUERY_VALUE = re.compile(r"([?&][^=&#\s\"]+=)[^&#\s\"]*")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def origin_allowed(origin: str, host: str | None, allowed: list[str]) -> bool:
    """``origin`` is the service's own (its host and port are the ``Host`` header's), or listed, or the
    list holds ``*``."""
    if "*" in allowed or origin.rstrip("/") in allowed:
        return True
    try:
        netloc = urlsplit(origin).netloc
    except ValueError:
        return False
    return bool(host) and bool(netloc) and netloc.lower() == host.lower()


class OriginCheck:
    """ASGI middleware: requests from a browser origin that is not allowed get 403 (see the module
    docstring)."""

    def __init__(self, app: ASGIApp, allowed: list[str]) -> None:
        self.app, self.allowed = app, allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            origin = _header(scope, b"origin")
            if origin is not None and not origin_allowed(origin, _header(scope, b"host"), self.allowed):
                await self._refuse(scope, receive, send, origin)
                return
        await self.app(scope, receive, send)

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, origin: str) -> None:
        shown = origin if len(origin) <= 100 else origin[:100] + "..."
        error = ServiceError(403, "origin_not_allowed", f"requests from the browser origin {shown!r} are not "
                                                        "allowed (the service's settings: allowed_origins)")
        if scope["type"] == "http" or "websocket.http.response" in scope.get("extensions", {}):
            await error.response()(scope, receive, send)  # a WebSocket denial is an HTTP response too
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": "origin_not_allowed"})


def cors_options(allowed: list[str]) -> dict[str, Any] | None:
    """Starlette ``CORSMiddleware`` options for the allowed origins; None when only the service's own
    origin is allowed (same-origin requests need no CORS)."""
    if not allowed:
        return None
    return {"allow_origins": allowed, "allow_methods": ["GET", "POST", "DELETE"],
            "allow_headers": ["X-API-Key", "Content-Type"], "max_age": 600}


def redact(text: str) -> str:
    """``text`` with the value of every ``?name=value`` / ``&name=value`` replaced by ``<redacted>``."""
    return _QUERY_VALUE.sub(r"\1<redacted>", text) if "?" in text else text


class RedactQueryStrings(logging.Filter):
    """Redacts query-string values in a record's message and arguments (see :func:`redact`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def install_log_redaction() -> None:
    """Add :class:`RedactQueryStrings` to uvicorn's loggers (once)."""
    for name in REDACTED_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactQueryStrings) for f in logger.filters):
            logger.addFilter(RedactQueryStrings())
