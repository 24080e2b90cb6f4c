"""``POST /v1/track``: a whole video and a query in (spoken, or written for a text-mode model, or the id of
either), per-frame referred tracks out (JSON, or
MOT text ``frame,id,x,y,w,h,1,1,1`` with 1-based frames). The upload is spooled to a temporary file,
checked against the limits from its header and decoded frame by frame (``service.video``): the video is never
held in memory whole."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import anyio
from fastapi import APIRouter, Depends, File, Form, Query, Request, UploadFile
from fastapi.responses import PlainTextResponse

from echotrack.wire import tracks_in_pixels
from service.deps import get_caller, get_engine, get_metrics, get_settings, get_store, require_api_key
from service.limits import ServiceError
from service.routers.queries import (
    AUDIO_DESCRIPTION,
    ERRORS,
    TEXT_DESCRIPTION,
    create_query_from_form,
    form_text,
    is_upload,
)
from service.schemas import VideoTracks
from service.store import UnknownQueryError
from service.video import Video

router = APIRouter(tags=["track"], dependencies=[Depends(require_api_key)])


def track_video_file(path: Path, engine: Any, query_id: str, query: Any, settings: Any,
                     metrics=None) -> dict[str, Any]:
    """Run one stream session over every frame of the video at ``path`` (blocking; call in a thread). The
    video is checked against ``settings``' limits from its header first (:class:`service.video.Video`)."""
    with Video(path, settings.max_frame_pixels, settings.max_video_frames, settings.max_video_s) as video:
        session = engine.new_stream()
        session.add_query(query_id, query)
        frames: list[dict[str, Any]] = []
        width = height = 0
        for rgb in video:
            if len(frames) >= settings.max_video_frames:
                raise ServiceError(413, "video_too_long",
                                   f"video: more than the limit of {settings.max_video_frames} frames")
            height, width = rgb.shape[:2]
            result = session.step(rgb)
            if metrics is not None:
                metrics.frames.inc(outcome="processed")
                for stage, ms in result.timings_ms.items():
                    metrics.stage_latency.observe(ms / 1000, stage=stage)
            frames.append({"frame": len(frames), "tracks": tracks_in_pixels(result.results.get(query_id, []),
                                                                              (width, height))})
        fps = video.fps
    return {"width": width, "height": height, "fps": fps, "num_frames": len(frames), "frames": frames}


def to_mot(frames: list[dict[str, Any]]) -> str:
    """MOT challenge text: ``frame,id,x,y,w,h,1,1,1`` (1-based frames, pixels, top-left corner)."""
    lines = []
    for frame in frames:
        for t in frame["tracks"]:
            x0, y0, x1, y1 = t.box_xyxy
            lines.append(f"{frame['frame'] + 1},{t.track_id},{x0:.2f},{y0:.2f},{x1 - x0:.2f},{y1 - y0:.2f},1,1,1")
    return "\n".join(lines) + ("\n" if lines else "")


@router.post("/v1/track", response_model=VideoTracks,
             responses={**ERRORS, 404: {"model": ERRORS[401]["model"]},
                        200: {"content": {"text/plain": {}}, "description": "JSON, or MOT text with ?format=mot"}},
             summary="track the referred objects through a whole video")
async def post_track(
    request: Request,
    engine: Annotated[Any, Depends(get_engine)],
    owner: Annotated[str, Depends(get_caller)],
    video: Annotated[UploadFile | None, File(description="the video (MP4, AVI, MKV: what FFmpeg reads)")] = None,
    audio: Annotated[UploadFile | None, File(description=AUDIO_DESCRIPTION + "; or give text or query_id")] = None,
    text: Annotated[str | None, Form(description=TEXT_DESCRIPTION + "; or give query_id")] = None,
    query_id: Annotated[str | None, Form(description="an id from POST /v1/queries, instead of audio or text")] = None,
    format: Annotated[Literal["json", "mot"], Query(description="json (default) or mot")] = "json",
):
    settings, metrics, store = get_settings(request), get_metrics(request), get_store(request)
    text = await form_text(request, text)
    if is_upload(audio) or text is not None:
        if query_id:
            raise ServiceError(422, "query_ambiguous", "give the query as 'audio', 'text' or 'query_id', not several")
        created = await create_query_from_form(store, metrics, engine, audio, text, owner=owner)
        query_id = created.query_id
        query = await anyio.to_thread.run_sync(store.get, query_id, owner)
    elif query_id:
        try:
            query = await anyio.to_thread.run_sync(store.get, query_id, owner)
        except UnknownQueryError as exc:
            raise ServiceError(404, "unknown_query", str(exc)) from None
    else:  # raises the model's "<audio|text>_missing"
        await create_query_from_form(store, metrics, engine, None, None, alternative=" or field 'query_id'")
    duration_s = None if query.duration_s is None else round(float(query.duration_s), 4)
    if video is None or isinstance(video, str):
        raise ServiceError(422, "video_missing", "multipart field 'video' (a file) is required")
    if not request.app.state.slots.try_acquire():
        metrics.streams.inc(outcome="refused")
        raise ServiceError(503, "too_many_streams", f"all {settings.max_streams} stream slots are busy",
                           headers={"Retry-After": str(settings.retry_after_s)})
    metrics.active_streams.inc()
    try:
        with tempfile.TemporaryDirectory(prefix="echotrack-video-") as tmp:
            path = Path(tmp) / ("upload" + Path(video.filename or "video.mp4").suffix[:8])
            with path.open("wb") as out:
                await anyio.to_thread.run_sync(shutil.copyfileobj, video.file, out, 1 << 20)
            start = time.perf_counter()
            try:
                out_json = await anyio.to_thread.run_sync(
                    track_video_file, path, engine, query_id, query, settings, metrics)
            except ValueError as exc:  # engine errors on a frame
                raise ServiceError(422, "video_invalid", f"video: {exc}") from None
            out_json["elapsed_s"] = round(time.perf_counter() - start, 3)
    finally:
        metrics.active_streams.dec()
        request.app.state.slots.release()
    if format == "mot":
        return PlainTextResponse(to_mot(out_json["frames"]))
    return {"query_id": query_id, "duration_s": duration_s, **out_json}
