"""The exported-model format shared by its writer (``export/``) and its reader (``service/engine.py``).
Torch-free: the service imports it."""

from __future__ import annotations

import hashlib
from pathlib import Path

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()
