"""Spoken queries: ``POST /v1/queries`` encodes once and returns a content-hash id that every worker
sharing the query store resolves; ``DELETE /v1/queries/{query_id}`` forgets it everywhere."""

from __future__ import annotations

from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, File, Response, UploadFile

from service.deps import audio_service_error, get_metrics, get_store, require_api_key
from service.limits import ServiceError
from service.metrics import ServiceMetrics
from service.schemas import ErrorResponse, QueryCreated
from service.store import QueryStore

router = APIRouter(tags=["queries"], dependencies=[Depends(require_api_key)])

ERRORS = {code: {"model": ErrorResponse} for code in (401, 413, 415, 422, 503)}


async def read_upload(upload: UploadFile | None, field: str) -> bytes:
    """The bytes of a multipart file field (size already bounded by the body limit)."""
    if upload is None or isinstance(upload, str):
        raise ServiceError(422, f"{field}_missing", f"multipart field '{field}' (a file) is required")
    return await upload.read()


async def create_query(store: QueryStore, data: bytes, metrics: ServiceMetrics, field: str = "audio") -> QueryCreated:
    """Encode (in a worker thread) and store; 4xx naming the problem for bad audio."""
    hits = store.hits
    try:
        query_id, encoded = await anyio.to_thread.run_sync(store.put, data)
    except ValueError as exc:  # AudioError, EngineError
        raise audio_service_error(exc, field) from None
    metrics.queries.inc(outcome="hit" if store.hits > hits else "encoded")
    return QueryCreated(query_id=query_id, duration_s=round(float(encoded.duration_s), 4))


@router.post("/v1/queries", status_code=201, response_model=QueryCreated, responses=ERRORS,
             summary="upload a spoken query (wav / flac / ogg / mp3, any rate); encoded once")
async def post_query(
    store: Annotated[QueryStore, Depends(get_store)],
    metrics: Annotated[ServiceMetrics, Depends(get_metrics)],
    audio: Annotated[UploadFile | None, File(description="the spoken query")] = None,
) -> QueryCreated:
    return await create_query(store, await read_upload(audio, "audio"), metrics)


@router.delete("/v1/queries/{query_id}", status_code=204, responses={404: {"model": ErrorResponse}},
               summary="forget a query in this worker and in the shared store")
def delete_query(query_id: str, store: Annotated[QueryStore, Depends(get_store)]) -> Response:
    if not store.delete(query_id):
        raise ServiceError(404, "unknown_query", f"unknown query_id {query_id!r}")
    return Response(status_code=204)
