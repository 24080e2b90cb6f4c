"""The FastAPI application: ``create_app`` wires settings, the engine (loaded in the lifespan onto
``app.state``), the query store, limits, metrics and the routers. ``service.app:app`` is the app that
``uvicorn --workers N`` imports (settings from ``ECHOTRACK_*``)."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from echotrack.models import resolve_model_dir
from service.deps import make_encoder
from service.docs import add_docs
from service.limits import BodySizeLimit, ServiceError, StreamSlots
from service.metrics import ServiceMetrics
from service.routers import health, model, queries, stream, track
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
    """Counts HTTP requests by method, route template and status."""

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
            self.metrics.requests.inc(method=scope["method"], route=route, status=str(status["code"]))


def create_app(settings: Settings | None = None, engine: Any = None) -> FastAPI:
    """The service app. ``engine`` injects a ready engine (tests); otherwise the lifespan loads
    ``settings.model_dir`` (or the bundled model) with ONNX Runtime."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if engine is None:
            loaded = await anyio.to_thread.run_sync(load_engine, settings)
            app.state.engine = loaded
            app.state.store = QueryStore(make_encoder(loaded, settings), settings.query_cache_size,
                                         settings.query_store_dir)
        loaded = app.state.engine
        log.info("model loaded: %s", getattr(loaded.config, "name", "?"))
        try:
            yield
        finally:
            if engine is None:
                app.state.engine = None
                app.state.store = None

    app = FastAPI(title="EchoTrack", version="0.1.0", description=DESCRIPTION, lifespan=lifespan, docs_url=None,
                  redoc_url=None)  # the docs pages load their assets from the service: add_docs
    app.state.settings = settings
    app.state.metrics = ServiceMetrics()
    app.state.slots = StreamSlots(settings.max_streams)
    app.state.engine = None
    if engine is not None:  # injected: usable at once, even by a caller that runs no lifespan
        app.state.engine = engine
        app.state.store = QueryStore(make_encoder(engine, settings), settings.query_cache_size,
                                     settings.query_store_dir)

    @app.exception_handler(ServiceError)
    async def _service_error(request, exc: ServiceError) -> JSONResponse:
        return exc.response()

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in exc.errors())
        return JSONResponse({"error": {"code": "invalid_request", "message": problems}}, status_code=422)

    for router in (health.router, model.router, queries.router, track.router, stream.router):
        app.include_router(router)
    add_docs(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes)
    app.add_middleware(_RequestMetrics, metrics=app.state.metrics)
    return app


def __getattr__(name: str) -> Any:
    """``service.app:app`` for ``uvicorn --workers N service.app:app``: built from the environment on
    first access, so importing this module stays cheap."""
    if name == "app":
        return create_app()
    raise AttributeError(name)


def serve(settings: Settings, workers: int = 1, log_level: str = "info") -> None:
    """Run the service on uvicorn (blocking). Every worker builds its app from the environment, so
    the settings are exported as ``ECHOTRACK_*`` first; a missing model fails here, clearly."""
    import os

    import uvicorn

    resolve_model_dir(settings.model_dir)
    for name, value in settings.model_dump(exclude_none=True).items():
        if name == "api_key":
            value = settings.api_key.get_secret_value()
        os.environ[f"ECHOTRACK_{name.upper()}"] = str(value)
    ws_max_size = max(settings.max_frame_bytes, settings.max_upload_bytes * 4 // 3) + 65536  # base64 queries
    uvicorn.run("service.app:create_app", factory=True, host=settings.host, port=settings.port, workers=workers,
                ws_max_size=ws_max_size, log_level=log_level)
