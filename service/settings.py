"""Service settings: limits, model location, security. From ``ECHOTRACK_*`` environment variables
(pydantic-settings) and the command line (``echotrack serve`` overrides fields).

Memory budget. At the default limits one request (an upload, a stream's message or frame, a video) grows a
worker's peak resident memory by less than ``MEMORY_BUDGET_MB`` (200 MB), whatever its bytes claim to be:
audio is decoded in blocks and refused as soon as it passes ``max_audio_s`` (its header's duration is
checked first); a frame is JPEG, PNG or WebP with at most ``max_frame_pixels`` pixels by its header, checked
before decoding; a video's frame size, frame count and duration are read from its header and its decoder
refuses larger frames; a text message is at most ``max_text_message_bytes`` and flat (one at the limit
takes about 50 MB while it is received). Raising a limit raises the budget with it. ``echotrack serve``
keeps glibc to two malloc arenas (``service.limits.bound_allocator``), so that freed request buffers are
reused rather than kept per thread. tests/service/test_hardening_bombs.py measures single requests,
scripts/soak.py the whole service under attack.

Exposure. The service refuses to start bound to a non-loopback address without an API key unless
``ECHOTRACK_ALLOW_NO_KEY=1`` says so deliberately. Browsers are held to ``allowed_origins``.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LOOPBACK_NAMES = ("localhost", "localhost.localdomain", "ip6-localhost")
MEMORY_BUDGET_MB = 200  # peak resident memory one request may add to a worker at the default limits


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1); False for ``0.0.0.0``, ``::``
    and every other address or name."""
    if host.strip("[]").lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Every limit of the service. ``ECHOTRACK_MAX_STREAMS=4`` sets ``max_streams``, and so on."""

    model_config = SettingsConfigDict(env_prefix="ECHOTRACK_", protected_namespaces=())

    model_dir: Path | None = None  # exported model (manifest.json + graphs); None = the bundled default
    host: str = "127.0.0.1"  # loopback by default: expose deliberately (0.0.0.0 in the Docker image)
    port: int = Field(8000, ge=0, le=65535)
    threads: int = Field(2, ge=1)  # ONNX Runtime intra-op threads per session
    # ORT threads spin between a run's operators (ECHOTRACK_SPIN=1): faster for a lone stream, but
    # concurrent streams' spinning threads fight over the cores (DEVELOPERS.md)
    spin: bool = False

    # ---- security ----
    # When set, every endpoint but /healthz (and the page at /) needs it: header X-API-Key, or on the
    # WebSocket the header or the subprotocol entry key.<key>. Several keys, comma-separated: each is a
    # caller of its own, whose queries the others cannot resolve or delete.
    api_key: SecretStr | None = None
    api_key_file: Path | None = None  # a file holding api_key (how `serve` hands it to its workers)
    allow_no_key: bool = False  # ECHOTRACK_ALLOW_NO_KEY=1: serve on a non-loopback address without a key
    # Origins a browser may call from (WebSocket Origin check and CORS), comma-separated, e.g.
    # "https://app.example,http://localhost:3000"; "*" for any. Empty: only the service's own origin (the
    # Host header's). A request without Origin (curl, the Python client) is not a browser's and is allowed.
    allowed_origins: str = ""
    query_secret: SecretStr | None = None  # HMAC key of query ids; unset: from the store dir, or per process
    query_secret_file: Path | None = None

    # ---- limits ----
    max_upload_bytes: int = Field(50 * 1024 * 1024, ge=1)  # whole request body of POST endpoints
    min_audio_s: float = Field(0.2, gt=0)
    max_audio_s: float = Field(30.0, gt=0)
    max_frame_bytes: int = Field(8 * 1024 * 1024, ge=1)  # one encoded frame on the WebSocket
    max_frame_pixels: int = Field(3840 * 2160, ge=1)  # width * height of a frame or video frame (4K UHD)
    max_video_frames: int = Field(18000, ge=1)  # POST /v1/track: 30 min at 10 fps
    max_video_s: float = Field(1800.0, gt=0)  # POST /v1/track: duration by the video's header
    max_streams: int = Field(8, ge=1)  # concurrent WebSocket streams + /v1/track jobs; beyond -> 503
    retry_after_s: int = Field(2, ge=0)  # Retry-After of that 503
    max_queries_per_stream: int = Field(8, ge=1)
    idle_timeout_s: float = Field(60.0, gt=0)  # a stream with no message for this long is closed
    # A message the client does not read within this is its last: the stream is closed and its slot freed.
    send_timeout_s: float = Field(5.0, gt=0)
    max_pending_controls: int = Field(64, ge=1)  # control messages queued ahead of the processor
    # A text (JSON control) message: enough for a 30 s in-band query as base64 (a 48 kHz stereo float WAV).
    max_text_message_bytes: int = Field(24 * 1024 * 1024, ge=1024)
    max_json_depth: int = Field(8, ge=2)  # nesting of a control message (they are flat objects)

    query_cache_size: int = Field(64, ge=1)  # encoded queries kept in memory per worker (LRU)
    query_store_dir: Path | None = None  # shared directory: any worker / replica resolves any query_id

    @model_validator(mode="after")
    def _secrets_and_exposure(self) -> Settings:
        for name in ("api_key", "query_secret"):
            path = getattr(self, f"{name}_file")
            if getattr(self, name) is None and path is not None:
                setattr(self, name, SecretStr(Path(path).read_text().strip()))
        if not is_loopback(self.host) and self.api_key is None and not self.allow_no_key:
            raise ValueError(f"refusing to serve on {self.host} (not a loopback address) without an API key: set "
                             "ECHOTRACK_API_KEY (or ECHOTRACK_API_KEY_FILE), or ECHOTRACK_ALLOW_NO_KEY=1 to "
                             "serve without one deliberately")
        return self

    def api_keys(self) -> list[str]:
        """The configured keys (``api_key`` split at commas); empty when none is set."""
        if self.api_key is None:
            return []
        return [k.strip() for k in self.api_key.get_secret_value().split(",") if k.strip()]

    def origins(self) -> list[str]:
        """``allowed_origins`` as a list (empty: same origin only)."""
        return [o.strip().rstrip("/") for o in self.allowed_origins.split(",") if o.strip()]
