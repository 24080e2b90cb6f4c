"""The FastAPI application: ``create_app`` wires settings, the engine (loaded in the lifespan onto
``app.state``), the query store, limits, metrics and the routers. ``service.app:app`` is the app that
``uvicorn --workers N`` imports (settings from ``ECHOTRACK_*``)."""

from __future__ import annotations

import logging
import os
import tempfile
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from echotrack.models import resolve_model_dir
from service.deps import make_encoder
from service.docs import add_docs
from service.limits import BodySizeLimit, ServiceError, StreamSlots, TransportAbort, bound_allocator
from service.metrics import ServiceMetrics, method_label
from service.routers import health, model, page, queries, stream, track
from service.security import OriginCheck, cors_options, install_log_redaction
from service.settings import Settings
from service.store import QueryStore

log = logging.getLogger("echotrack.service")

DESCRIPTION = """Auditory referring multi-object tracking: upload a spoken query (or, to a model trained in
text mode, a written one: `GET /v1/model` says which), stream frames, get back the boxes and track IDs of
exactly the objects the sentence refers to. The WebSocket protocol of `/v1/stream` is described in
`docs/protocol.md` (its JSON Schema: `docs/protocol.schema.json`)."""


def load_engine(settings: Settings) -> Any:
    from echotrack.engine import Engine  # onnxruntime; imported only when a real model is served

    return Engine(resolve_model_dir(settings.model_dir), threads=settings.threads, spin=settings.spin)


class _RequestMetrics:
    """Counts HTTP requests by method, route template and status, each label from a bounded set (a method
    outside the standard ones is "other", a path no route matched "unmatched"): no request creates a series."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.inc(method=method_label(scope["method"]), route=route, status=str(status["code"]))


def make_store(engine: Any, settings: Settings) -> QueryStore:
    """The worker's query store: ids keyed by ``query_secret`` (else the store directory's secret), files
    read back within the upload limit."""
    secret = settings.query_secret.get_secret_value().encode() if settings.query_secret is not None else None
    return QueryStore(make_encoder(engine, settings), settings.query_cache_size, settings.query_store_dir,
                      secret=secret, max_bytes=settings.max_upload_bytes)


HTTP_ERROR_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}


def _http_error(request, exc: HTTPException) -> JSONResponse:
    """Starlette's own errors (404 for an unknown path, 405, 400 for a malformed multipart body) in the
    service's error format."""
    if isinstance(exc, ServiceError):
        return exc.response()
    code = HTTP_ERROR_CODES.get(exc.status_code, "http_error")
    return JSONResponse({"error": {"code": code, "message": str(exc.detail)}}, status_code=exc.status_code,
                        headers=exc.headers)


def create_app(settings: Settings | None = None, engine: Any = None) -> FastAPI:
    """The service app. ``engine`` injects a ready engine (tests); otherwise the lifespan loads
    ``settings.model_dir`` (or the bundled model) with ONNX Runtime."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if engine is None:
            loaded = await anyio.to_thread.run_sync(load_engine, settings)
            app.state.engine = loaded
            app.state.store = make_store(loaded, settings)
        loaded = app.state.engine
        log.info("model loaded: %s", getattr(loaded.config, "name", "?"))
        try:
            yield
        finally:
            if engine is None:
                app.state.engine = None
                app.state.store = None

    app = FastAPI(title="EchoTrack", version="0.1.0", description=DESCRIPTION, lifespan=lifespan, docs_url=None,
                  redoc_url=None, openapi_url=None)  # the docs pages and the schema (with the API key): add_docs
    app.state.settings = settings
    app.state.metrics = ServiceMetrics()
    app.state.slots = StreamSlots(settings.max_streams)
    app.state.engine = None
    if engine is not None:  # injected: usable at once, even by a caller that runs no lifespan
        app.state.engine = engine
        app.state.store = make_store(engine, settings)

    app.add_exception_handler(HTTPException, _http_error)  # ServiceError is one

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in exc.errors())
        return JSONResponse({"error": {"code": "invalid_request", "message": problems}}, status_code=422)

    for router in (health.router, model.router, queries.router, track.router, stream.router, page.router):
        app.include_router(router)
    add_docs(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes)
    cors = cors_options(settings.origins())
    if cors is not None:
        app.add_middleware(CORSMiddleware, **cors)
    app.add_middleware(OriginCheck, allowed=settings.origins())
    app.add_middleware(_RequestMetrics, metrics=app.state.metrics)
    app.add_middleware(TransportAbort)  # outermost (added last): it needs the server's own send
    install_log_redaction()
    return app


def __getattr__(name: str) -> Any:
    """``service.app:app`` for ``uvicorn --workers N service.app:app``: built from the environment on
    first access, so importing this module stays cheap."""
    if name == "app":
        return create_app()
    raise AttributeError(name)


SECRET_FIELDS = ("api_key", "query_secret")


def ws_max_size(settings: Settings) -> int:
    """uvicorn's ``ws_max_size``: the largest WebSocket message it reads at all, just above the largest frame
    and text message the stream takes (a larger one closes the connection with 1009)."""
    return max(settings.max_frame_bytes, settings.max_text_message_bytes) + 65536


def _hand_over_secret(settings: Settings, name: str, secret_dir: Path) -> str | None:
    """Make secret ``name`` reach the workers without copying it into the environment: one the user put
    there (``ECHOTRACK_API_KEY``) or in a file (``ECHOTRACK_API_KEY_FILE``) is left so; any other is written
    to a file only this user can read, whose path is exported instead (the variable's name is returned)."""
    secret = getattr(settings, name)
    env = f"ECHOTRACK_{name.upper()}"
    if secret is None or os.environ.get(env) == secret.get_secret_value() or getattr(settings, f"{name}_file"):
        return None
    path = secret_dir / name
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secret.get_secret_value())
    os.environ[f"{env}_FILE"] = str(path)
    return f"{env}_FILE"


def serve(settings: Settings, workers: int = 1, log_level: str = "info") -> None:
    """Run the service on uvicorn (blocking). Every worker builds its app from the environment, so
    the settings are exported as ``ECHOTRACK_*`` first, but not the secrets (:func:`_hand_over_secret`:
    through a mode-0600 file, removed when the server stops); a missing model fails here, clearly."""
    import uvicorn

    resolve_model_dir(settings.model_dir)
    with tempfile.TemporaryDirectory(prefix="echotrack-") as secret_dir:  # mode 0700
        for name, value in settings.model_dump(exclude_none=True, exclude=set(SECRET_FIELDS)).items():
            os.environ[f"ECHOTRACK_{name.upper()}"] = str(value)
        handed = [_hand_over_secret(settings, name, Path(secret_dir)) for name in SECRET_FIELDS]
        install_log_redaction()
        bound_allocator()
        try:
            uvicorn.run("service.app:create_app", factory=True, host=settings.host, port=settings.port,
                        workers=workers, ws_max_size=ws_max_size(settings), log_level=log_level)
        finally:
            for variable in filter(None, handed):
                os.environ.pop(variable, None)
