"""Queries: ``POST /v1/queries`` encodes once and returns an id (a keyed hash of the caller and the query:
``service.store``) that every worker sharing the query store resolves for that caller; ``DELETE
/v1/queries/{query_id}`` forgets it everywhere, and only for the caller it was made for.

A query is spoken (multipart file ``audio``) or, for a model trained in text mode, written (form field
``text``); exactly one of the two. The other kind gets a 422 ``wrong_query_kind`` naming the model's."""

from __future__ import annotations

from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, File, Form, Request, Response, UploadFile

from service.deps import (
    get_caller,
    get_engine,
    get_metrics,
    get_store,
    model_query_kind,
    query_service_error,
    require_api_key,
    text_bytes,
)
from service.limits import ServiceError
from service.metrics import ServiceMetrics
from service.schemas import ErrorResponse, QueryCreated
from service.store import QueryStore

router = APIRouter(tags=["queries"], dependencies=[Depends(require_api_key)])

ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 413, 415, 422, 503)}  # 400: a malformed form
CREATED_LINKS = {"links": {  # what a client (and a schema-driven tester) does with the id next
    "DeleteQuery": {"operationId": "delete_query", "parameters": {"query_id": "$response.body#/query_id"}}}}
AUDIO_DESCRIPTION = "the spoken query (wav / flac / ogg / mp3, any rate), for a model trained on speech"
TEXT_DESCRIPTION = "the written query (a sentence), for a model trained in text mode; instead of audio"


async def read_upload(upload: UploadFile | None, field: str) -> bytes:
    """The bytes of a multipart file field (size already bounded by the body limit)."""
    if upload is None or isinstance(upload, str):
        raise ServiceError(422, f"{field}_missing", f"multipart field '{field}' (a file) is required")
    return await upload.read()


async def form_text(request: Request, text: str | None) -> str | None:
    """The form field ``text`` as sent: FastAPI reads an empty form value as absent, but an empty sentence
    must get "empty", not "missing"."""
    if text is None and "text" in await request.form():
        return ""
    return text


def is_upload(value: object) -> bool:
    """A multipart file part was sent (a plain form string under a file field's name is not one)."""
    return value is not None and not isinstance(value, str)


async def create_query(store: QueryStore, data: bytes, metrics: ServiceMetrics, field: str = "audio",
                       kind: str = "audio", owner: str = "") -> QueryCreated:
    """Encode (in a worker thread) and store a query of ``kind`` for ``owner``; 4xx naming the problem for a
    bad one."""
    try:
        query_id, encoded, hit = await anyio.to_thread.run_sync(store.put, data, kind, owner)
    except ValueError as exc:  # AudioError, TextError, QueryKindError, EngineError
        raise query_service_error(exc, field) from None
    metrics.queries.inc(outcome="hit" if hit else "encoded")
    duration_s = None if encoded.duration_s is None else round(float(encoded.duration_s), 4)
    return QueryCreated(query_id=query_id, duration_s=duration_s)


async def create_query_from_form(store: QueryStore, metrics: ServiceMetrics, engine: Any, audio: UploadFile | None,
                                 text: str | None, alternative: str = "", owner: str = "") -> QueryCreated:
    """The query of a form with a file ``audio`` or a field ``text`` (exactly one; 422 otherwise, whose
    message for a missing query names the model's kind and ``alternative``, e.g. " or field 'query_id'")."""
    if is_upload(audio) and text is not None:
        raise ServiceError(422, "query_ambiguous", "give either the file 'audio' (a spoken query) or the field "
                                                   "'text' (a written query), not both")
    if text is not None:
        try:
            data = text_bytes(text)
        except ValueError as exc:
            raise query_service_error(exc, "text") from None
        return await create_query(store, data, metrics, field="text", kind="text", owner=owner)
    if is_upload(audio):
        return await create_query(store, await audio.read(), metrics, owner=owner)
    if model_query_kind(engine) == "text":
        raise ServiceError(422, "text_missing", f"form field 'text' (the written query){alternative} is required: "
                                                "this model was trained in text mode")
    raise ServiceError(422, "audio_missing", f"multipart field 'audio' (a file){alternative} is required")


@router.post("/v1/queries", status_code=201, response_model=QueryCreated, responses={**ERRORS, 201: CREATED_LINKS},
             operation_id="create_query",
             summary="create a query: a spoken one (file 'audio') or, for a text-mode model, a written one "
                     "(field 'text'); encoded once")
async def post_query(
    request: Request,
    store: Annotated[QueryStore, Depends(get_store)],
    metrics: Annotated[ServiceMetrics, Depends(get_metrics)],
    engine: Annotated[Any, Depends(get_engine)],
    owner: Annotated[str, Depends(get_caller)],
    audio: Annotated[UploadFile | None, File(description=AUDIO_DESCRIPTION)] = None,
    text: Annotated[str | None, Form(description=TEXT_DESCRIPTION)] = None,
) -> QueryCreated:
    return await create_query_from_form(store, metrics, engine, audio, await form_text(request, text), owner=owner)


@router.delete("/v1/queries/{query_id}", status_code=204, responses={404: {"model": ErrorResponse}},
               operation_id="delete_query",
               summary="forget a query in this worker and in the shared store (only the caller that made it)")
def delete_query(query_id: str, store: Annotated[QueryStore, Depends(get_store)],
                 owner: Annotated[str, Depends(get_caller)]) -> Response:
    if not store.delete(query_id, owner):
        raise ServiceError(404, "unknown_query", f"unknown query_id {query_id!r}")
    return Response(status_code=204)
