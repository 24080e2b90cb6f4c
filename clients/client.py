"""Python client of the EchoTrack service, sync (:class:`EchoTrackClient`) and async
(:class:`AsyncEchoTrackClient`), for the HTTP API (httpx) and the WebSocket stream (websockets).

    with EchoTrackClient("http://127.0.0.1:8000") as client:
        query_id = client.create_query("query.wav").query_id
        # a model trained in text mode takes the sentence instead:
        # query_id = client.create_text_query("the red cars turning left").query_id
        with client.stream([query_id]) as stream:
            for jpeg in frames:
                stream.send_frame(jpeg)
                print(stream.receive())      # {"type": "tracks", "frame": ..., "results": {...}}
            for message in stream.end():     # the remaining results, then the "end" totals
                print(message)

Frames are encoded bytes (JPEG / PNG, sent as they are) or RGB uint8 arrays (encoded here as JPEG). Server
errors come back as :class:`ServiceError` (HTTP) or as ``{"type": "error"}`` messages (stream; it goes on); a
server that cannot be reached at all raises :class:`UnreachableError`, a stream whose connection is lost
:class:`StreamLost` (``stream.reconnect()``, or ``client.stream(..., reconnect=N)``, reopens it with backoff and
re-sends its queries). The messages are those of ``echotrack.wire`` (docs/protocol.md).
"""

from __future__ import annotations

import asyncio
import base64
import json
import time
from collections.abc import AsyncIterator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed, ConnectionClosedError

from echotrack import wire


class ServiceError(RuntimeError):
    """A 4xx / 5xx from the service: ``status``, ``code`` and the server's message."""

    def __init__(self, status: int, code: str, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status, self.code, self.message, self.retry_after_s = status, code, message, retry_after_s


class UnreachableError(ConnectionError):
    """No connection to the server could be made (refused, timed out, unknown host): ``url`` and ``reason``."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(f"cannot reach {url}: {reason}")
        self.url, self.reason = url, reason


def _reason(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


CONNECT_ERRORS = (httpx.ConnectError, httpx.ConnectTimeout, OSError, TimeoutError)  # no connection made


@dataclass
class QueryInfo:
    query_id: str
    duration_s: float | None  # None for a written query

    @classmethod
    def from_json(cls, body: dict) -> QueryInfo:
        return cls(query_id=body["query_id"], duration_s=body.get("duration_s"))


def encode_frame(frame: bytes | np.ndarray, quality: int = 90) -> bytes:
    """Encoded bytes as they are; an RGB uint8 array ``[h, w, 3]`` as JPEG."""
    if isinstance(frame, (bytes, bytearray, memoryview)):
        return bytes(frame)
    import cv2

    rgb = np.asarray(frame)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"frame must be encoded bytes or an RGB uint8 array [h, w, 3], got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("could not encode the frame as JPEG")
    return buf.tobytes()


def _audio_part(audio: str | Path | bytes) -> tuple[str, bytes, str]:
    if isinstance(audio, (bytes, bytearray)):
        return "query.audio", bytes(audio), "application/octet-stream"
    path = Path(audio)
    if not path.is_file():
        raise FileNotFoundError(f"audio file not found: {path}")
    return path.name, path.read_bytes(), "application/octet-stream"


def _check(response: httpx.Response) -> httpx.Response:
    if response.status_code < 400:
        return response
    try:
        error = response.json()["error"]
        code, message = error["code"], error["message"]
    except (ValueError, KeyError, TypeError):
        code, message = "http_error", response.text[:500]
    retry = response.headers.get("retry-after")
    raise ServiceError(response.status_code, code, message, float(retry) if retry else None)


def _ws_url(base_url: str, query_ids: Iterable[str]) -> str:
    """The stream's URL with its ``query_id`` parameters (the API key goes in a header, never in the URL)."""
    params = [("query_id", q) for q in query_ids]
    url = base_url.rstrip("/").replace("https://", "wss://", 1).replace("http://", "ws://", 1) + "/v1/stream"
    return url + ("?" + urlencode(params) if params else "")


class StreamLost(ConnectionError):
    """The stream's connection ended before the server's ``end``: its worker died, the network dropped, or the
    server closed it (``code`` and ``reason`` of the close frame; 1006 when there was none). Frames sent and
    not answered are lost, and the stream's tracks with them. ``reconnected``: the stream (``reconnect=N``)
    is open again, with its queries, and takes frames as before (track IDs start again at 1)."""

    def __init__(self, code: int, reason: str, reconnected: bool = False) -> None:
        super().__init__(f"stream lost (close code {code}{': ' + reason if reason else ''})"
                         + ("; reconnected" if reconnected else ""))
        self.code, self.reason, self.reconnected = code, reason, reconnected


def _lost(exc) -> StreamLost:
    """websockets' ``ConnectionClosed`` as a :class:`StreamLost`."""
    frame = exc.rcvd
    return StreamLost(frame.code if frame is not None else 1006, frame.reason if frame is not None else "")


RETRY_STATUSES = (503,)  # a refused handshake worth retrying: no slot free, model not loaded yet
MAX_BACKOFF_S = 8.0


def _retry_wait(exc: BaseException, attempt: int, attempts: int, backoff_s: float) -> float:
    """Seconds to wait before the next attempt to reopen a stream, or re-raise ``exc`` (the last attempt, or
    a refusal that waiting does not cure: a wrong key, a bad query)."""
    if attempt + 1 >= attempts or (isinstance(exc, ServiceError) and exc.status not in RETRY_STATUSES):
        raise exc
    wait = min(MAX_BACKOFF_S, backoff_s * 2 ** attempt)
    retry_after = getattr(exc, "retry_after_s", None)
    return max(wait, retry_after) if retry_after else wait


def _refused(exc) -> ServiceError:
    """A refused WebSocket handshake (websockets' ``InvalidStatus``) as a :class:`ServiceError`."""
    response = exc.response
    try:
        error = json.loads(bytes(response.body or b"").decode())["error"]
        code, message = error["code"], error["message"]
    except (ValueError, KeyError, TypeError):
        code, message = "handshake_refused", str(exc)
    retry = response.headers.get("Retry-After")
    return ServiceError(response.status_code, code, message, float(retry) if retry else None)


def _query_message(audio: str | Path | bytes | None = None, text: str | None = None) -> str | None:
    """The in-band ``query`` message of a stream: the spoken query's file, or the written query."""
    if audio is not None and text is not None:
        raise ValueError("give the stream's query as audio or as text, not both")
    if text is not None:
        return wire.to_json(wire.QueryMessage(text=text))
    if audio is not None:
        return wire.to_json(wire.QueryMessage(audio_b64=base64.b64encode(_audio_part(audio)[1]).decode()))
    return None


def _added(message: dict) -> str:
    """The ``query_id`` of the answer to an in-band query; :class:`ServiceError` if it was an error."""
    if message["type"] != "query_added":
        raise ServiceError(400, message.get("code", "query_failed"), message.get("message", str(message)))
    return message["query_id"]


# ---- sync ----------------------------------------------------------------------------------------
class EchoTrackClient:
    """Blocking client. ``api_key`` goes in the ``X-API-Key`` header, on the stream too."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout_s: float = 60.0) -> None:
        self.base_url, self.api_key = base_url.rstrip("/"), api_key
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)

    def __enter__(self) -> EchoTrackClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        try:
            return self._http.request(method, url, **kwargs)
        except CONNECT_ERRORS as exc:
            raise UnreachableError(self.base_url, _reason(exc)) from None

    def health(self) -> dict:
        return _check(self._request("GET", "/healthz")).json()

    def ready(self) -> bool:
        return self._request("GET", "/readyz").status_code == 200

    def model(self) -> dict:
        return _check(self._request("GET", "/v1/model")).json()

    def metrics(self) -> str:
        return _check(self._request("GET", "/metrics")).text

    def create_query(self, audio: str | Path | bytes) -> QueryInfo:
        """Upload a spoken query (a path or the file's bytes)."""
        r = _check(self._request("POST", "/v1/queries", files={"audio": _audio_part(audio)}))
        return QueryInfo.from_json(r.json())

    def create_text_query(self, text: str) -> QueryInfo:
        """Create a written query (for a model trained in text mode; ``duration_s`` is None)."""
        return QueryInfo.from_json(_check(self._request("POST", "/v1/queries", data={"text": text})).json())

    def delete_query(self, query_id: str) -> None:
        _check(self._request("DELETE", f"/v1/queries/{query_id}"))

    def track_video(self, video: str | Path, audio: str | Path | bytes | None = None, query_id: str | None = None,
                    format: str = "json", text: str | None = None) -> dict | str:
        """``POST /v1/track``: per-frame tracks of a whole video file (dict), or MOT text. The query is
        ``audio``, ``text`` (a text-mode model) or an existing ``query_id``."""
        path = Path(video)
        if not path.is_file():
            raise FileNotFoundError(f"video file not found: {path}")
        form = {name: value for name, value in (("query_id", query_id), ("text", text)) if value is not None}
        with path.open("rb") as f:
            files: dict[str, Any] = {"video": (path.name, f, "application/octet-stream")}
            if audio is not None:
                files["audio"] = _audio_part(audio)
            r = _check(self._request("POST", "/v1/track", files=files, params={"format": format}, data=form or None))
        return r.text if format == "mot" else r.json()

    def stream(self, query_ids: Iterable[str] = (), audio: str | Path | bytes | None = None,
               open_timeout_s: float = 10.0, text: str | None = None, reconnect: int = 0,
               backoff_s: float = 0.5) -> Stream:
        """Open ``WS /v1/stream`` with these queries (and the spoken query ``audio``, or the written query
        ``text`` for a text-mode model, sent in-band); returns once the server's ``ready`` (and
        ``query_added`` for ``audio`` / ``text``) arrived. With ``reconnect=N`` a lost connection is
        reopened (:meth:`Stream.reconnect`, up to N attempts) before :class:`StreamLost` is raised."""
        query_ids = list(query_ids)
        ws = self._open_ws(query_ids, open_timeout_s)
        try:
            return Stream(ws, _query_message(audio, text), lambda: self._open_ws(query_ids, open_timeout_s),
                          reconnect, backoff_s)
        except BaseException:  # e.g. the in-band query was refused: do not leave the stream open
            ws.close()
            raise

    def _open_ws(self, query_ids: list[str], open_timeout_s: float):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {"X-API-Key": self.api_key} if self.api_key else None
        try:
            return connect(_ws_url(self.base_url, query_ids), additional_headers=headers, open_timeout=open_timeout_s,
                           max_size=None).__enter__()  # Stream closes it
        except InvalidStatus as exc:
            raise _refused(exc) from None
        except CONNECT_ERRORS as exc:
            raise UnreachableError(self.base_url, _reason(exc)) from None


class Stream:
    """A live stream (sync). ``receive`` returns the next server message as a dict. A lost connection raises
    :class:`StreamLost`; :meth:`reconnect` (or ``reconnect=N``) opens it again with the same queries."""

    def __init__(self, ws, query_message: str | None = None, opener=None, reconnect: int = 0,
                 backoff_s: float = 0.5) -> None:
        self._ws, self._query_message, self._opener = ws, query_message, opener
        self.reconnect_attempts, self.backoff_s, self.reconnects = reconnect, backoff_s, 0
        self._setup()

    def _setup(self) -> None:
        self.setup: list[dict] = []  # messages up to and including "ready" (query_added, errors)
        self.query_ids: list[str] = []
        try:
            while True:
                message = json.loads(self._ws.recv())
                self.setup.append(message)
                if message["type"] == "ready":
                    self.query_ids = list(message["query_ids"])
                    break
            if self._query_message is not None:
                self._ws.send(self._query_message)
                message = json.loads(self._ws.recv())
                self.setup.append(message)
                self.query_ids.append(_added(message))
        except ConnectionClosed as exc:
            raise _lost(exc) from None

    def _guard(self, action):
        """Run ``action`` on the connection; a lost connection raises :class:`StreamLost`, after reopening
        the stream when ``reconnect`` is set."""
        try:
            return action()
        except ConnectionClosedError as exc:
            lost = _lost(exc)
        if self.reconnect_attempts and self._opener is not None:
            self.reconnect()
            lost.reconnected = True
        raise lost

    def reconnect(self, attempts: int | None = None) -> None:
        """Open the stream again and re-send its queries (the URL's ids and the in-band query), retrying
        with exponential backoff (``backoff_s``, doubling, at most 8 s; at least a 503's Retry-After)
        while the server cannot be reached or refuses with 503. Raises the last error after ``attempts``."""
        attempts = attempts or max(1, self.reconnect_attempts)
        for attempt in range(attempts):
            self._ws.close()
            try:
                self._ws = self._opener()
                self._setup()
                self.reconnects += 1
                return
            except (ServiceError, UnreachableError, StreamLost) as exc:
                if attempt + 1 == attempts:
                    self._ws.close()
                time.sleep(_retry_wait(exc, attempt, attempts, self.backoff_s))

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send_frame(self, frame: bytes | np.ndarray) -> None:
        data = encode_frame(frame)
        self._guard(lambda: self._ws.send(data))

    def send_control(self, message: dict) -> None:
        self._guard(lambda: self._ws.send(json.dumps(message)))

    def add_query(self, query_id: str) -> None:
        self._guard(lambda: self._ws.send(wire.to_json(wire.AddQuery(query_id=query_id))))

    def remove_query(self, query_id: str) -> None:
        self._guard(lambda: self._ws.send(wire.to_json(wire.RemoveQuery(query_id=query_id))))

    def receive(self, timeout_s: float | None = None) -> dict:
        return json.loads(self._guard(lambda: self._ws.recv(timeout=timeout_s)))

    def end(self, timeout_s: float | None = 60.0) -> Iterator[dict]:
        """Send ``end``; yields the remaining messages, the last being ``{"type": "end", ...}``."""
        self._guard(lambda: self._ws.send(wire.to_json(wire.End())))
        while True:
            message = self.receive(timeout_s)
            yield message
            if message["type"] == "end":
                return

    def close(self) -> None:
        self._ws.close()


# ---- async ---------------------------------------------------------------------------------------
class AsyncEchoTrackClient:
    """The same API as :class:`EchoTrackClient`, with ``await``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout_s: float = 60.0) -> None:
        self.base_url, self.api_key = base_url.rstrip("/"), api_key
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=headers, timeout=timeout_s)

    async def __aenter__(self) -> AsyncEchoTrackClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        try:
            return await self._http.request(method, url, **kwargs)
        except CONNECT_ERRORS as exc:
            raise UnreachableError(self.base_url, _reason(exc)) from None

    async def health(self) -> dict:
        return _check(await self._request("GET", "/healthz")).json()

    async def model(self) -> dict:
        return _check(await self._request("GET", "/v1/model")).json()

    async def create_query(self, audio: str | Path | bytes) -> QueryInfo:
        r = _check(await self._request("POST", "/v1/queries", files={"audio": _audio_part(audio)}))
        return QueryInfo.from_json(r.json())

    async def create_text_query(self, text: str) -> QueryInfo:
        return QueryInfo.from_json(_check(await self._request("POST", "/v1/queries", data={"text": text})).json())

    async def delete_query(self, query_id: str) -> None:
        _check(await self._request("DELETE", f"/v1/queries/{query_id}"))

    async def stream(self, query_ids: Iterable[str] = (), audio: str | Path | bytes | None = None,
                     open_timeout_s: float = 10.0, text: str | None = None) -> AsyncStream:
        query_ids = list(query_ids)
        stream = AsyncStream(lambda: self._open_ws(query_ids, open_timeout_s), _query_message(audio, text))
        await stream.reconnect(1)
        return stream

    async def _open_ws(self, query_ids: list[str], open_timeout_s: float):
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        headers = {"X-API-Key": self.api_key} if self.api_key else None
        try:
            return await connect(_ws_url(self.base_url, query_ids), additional_headers=headers,
                                 open_timeout=open_timeout_s, max_size=None)
        except InvalidStatus as exc:
            raise _refused(exc) from None
        except CONNECT_ERRORS as exc:
            raise UnreachableError(self.base_url, _reason(exc)) from None


class AsyncStream:
    """A live stream (async): as :class:`Stream`, a lost connection raises :class:`StreamLost`, and
    ``await reconnect(attempts)`` opens it again with its queries (no automatic reconnection)."""

    def __init__(self, opener, query_message: str | None = None, backoff_s: float = 0.5) -> None:
        self._opener, self._query_message, self.backoff_s = opener, query_message, backoff_s
        self._ws = None
        self.reconnects = -1  # the first opening is not a reconnection

    async def reconnect(self, attempts: int = 5) -> None:
        """As :meth:`Stream.reconnect`."""
        for attempt in range(attempts):
            if self._ws is not None:
                await self._ws.close()
            try:
                self._ws = await self._opener()
                await self._setup()
                self.reconnects += 1
                return
            except (ServiceError, UnreachableError, StreamLost) as exc:
                if self._ws is not None and attempt + 1 == attempts:  # e.g. the in-band query was refused
                    await self._ws.close()
                await asyncio.sleep(_retry_wait(exc, attempt, attempts, self.backoff_s))

    async def _setup(self) -> None:
        self.setup: list[dict] = []
        self.query_ids: list[str] = []
        while True:
            message = await self.receive()
            self.setup.append(message)
            if message["type"] == "ready":
                self.query_ids = list(message["query_ids"])
                break
        if self._query_message is not None:
            await self._send(self._query_message)
            message = await self.receive()
            self.setup.append(message)
            self.query_ids.append(_added(message))

    async def _send(self, data: str | bytes) -> None:
        try:
            await self._ws.send(data)
        except ConnectionClosedError as exc:
            raise _lost(exc) from None

    async def __aenter__(self) -> AsyncStream:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def send_frame(self, frame: bytes | np.ndarray) -> None:
        await self._send(encode_frame(frame))

    async def send_control(self, message: dict) -> None:
        await self._send(json.dumps(message))

    async def receive(self) -> dict:
        try:
            return json.loads(await self._ws.recv())
        except ConnectionClosedError as exc:
            raise _lost(exc) from None

    async def end(self) -> AsyncIterator[dict]:
        await self._send(wire.to_json(wire.End()))
        while True:
            message = await self.receive()
            yield message
            if message["type"] == "end":
                return

    async def close(self) -> None:
        await self._ws.close()
