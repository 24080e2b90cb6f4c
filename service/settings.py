"""Service settings: limits, model location, security. From ``ECHOTRACK_*`` environment variables
(pydantic-settings) and the command line (``echotrack serve`` overrides fields)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Every limit of the service. ``ECHOTRACK_MAX_STREAMS=4`` sets ``max_streams``, and so on."""

    model_config = SettingsConfigDict(env_prefix="ECHOTRACK_", protected_namespaces=())

    model_dir: Path | None = None  # exported model (manifest.json + graphs); None = the bundled default
    host: str = "127.0.0.1"  # loopback by default: expose deliberately (0.0.0.0 in the Docker image)
    port: int = Field(8000, ge=0, le=65535)
    threads: int = Field(2, ge=1)  # ONNX Runtime intra-op threads per session
    # ORT threads spin between a run's operators (ECHOTRACK_SPIN=1): a few % faster for a lone stream,
    # but concurrent streams' spinning threads fight over the cores (4 streams: -30 %; DEVELOPERS.md)
    spin: bool = False
    api_key: SecretStr | None = None  # when set, every endpoint but /healthz needs X-API-Key (or ?api_key=)

    max_upload_bytes: int = Field(50 * 1024 * 1024, ge=1)  # whole request body of POST endpoints
    min_audio_s: float = Field(0.2, gt=0)
    max_audio_s: float = Field(30.0, gt=0)
    max_frame_bytes: int = Field(8 * 1024 * 1024, ge=1)  # one encoded frame on the WebSocket
    max_frame_pixels: int = Field(3840 * 2160, ge=1)  # width * height of a decoded frame (4K UHD)
    max_video_frames: int = Field(18000, ge=1)  # POST /v1/track: 30 min at 10 fps
    max_streams: int = Field(8, ge=1)  # concurrent WebSocket streams + /v1/track jobs; beyond -> 503
    retry_after_s: int = Field(2, ge=0)  # Retry-After of that 503
    max_queries_per_stream: int = Field(8, ge=1)
    idle_timeout_s: float = Field(60.0, gt=0)  # a stream with no message for this long is closed
    max_pending_controls: int = Field(64, ge=1)  # control messages queued ahead of the processor

    query_cache_size: int = Field(64, ge=1)  # encoded queries kept in memory per worker (LRU)
    query_store_dir: Path | None = None  # shared directory: any worker / replica resolves any query_id
