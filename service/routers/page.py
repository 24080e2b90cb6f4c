"""``GET /`` and ``GET /app``: the browser page (``service/static/app``: plain HTML, CSS and JavaScript, no
framework, nothing from a CDN). It picks a camera or a video file, records the spoken query with the
microphone (encoded in the page as 16 kHz mono 16-bit WAV), takes an audio file or a typed sentence, and
streams JPEG frames over ``WS /v1/stream``, one frame in flight, drawing the referred boxes over the video.

The page and its assets (served by the ``/static`` mount) need no API key: the page asks for one when the
API answers 401, and sends it as ``X-API-Key`` and, on the WebSocket, as the subprotocol ``key.<key>``.
A Content-Security-Policy keeps it to its own origin."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

PAGE_DIR = Path(__file__).resolve().parents[1] / "static" / "app"
CSP = ("default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob: mediastream:; "
       "connect-src 'self'; object-src 'none'; base-uri 'self'; frame-ancestors 'none'")

router = APIRouter(tags=["page"])


@router.get("/", include_in_schema=False)
@router.get("/app", include_in_schema=False)
def page() -> HTMLResponse:
    """The page's HTML (read on each request: a small file, and an edited one shows at once)."""
    html = (PAGE_DIR / "index.html").read_text(encoding="utf-8")
    return HTMLResponse(html, headers={"Content-Security-Policy": CSP, "Cache-Control": "no-cache"})
