"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from service.deps import get_metrics, require_api_key
from service.schemas import Status

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Status, summary="the process is alive (no API key needed)")
def healthz() -> Status:
    return Status(status="ok")


@router.get("/readyz", response_model=Status, dependencies=[Depends(require_api_key)],
            responses={503: {"model": Status, "description": "the model is not loaded"}},
            summary="the model is loaded and streams are accepted")
def readyz(request: Request):
    if getattr(request.app.state, "engine", None) is None:
        return JSONResponse({"status": "loading"}, status_code=503)
    return Status(status="ready")


@router.get("/metrics", response_class=PlainTextResponse, dependencies=[Depends(require_api_key)],
            summary="Prometheus text exposition: requests, frames, stage latencies, sessions, drops")
def metrics(request: Request) -> PlainTextResponse:
    return PlainTextResponse(get_metrics(request).render(), media_type="text/plain; version=0.0.4")
