"""The query store: encoded spoken queries by content hash, so any worker can resolve any ``query_id``.

``query_id`` is the sha256 of the uploaded audio bytes. Each worker keeps the encoded queries in an
in-process LRU. With a shared ``store_dir`` (``ECHOTRACK_QUERY_STORE_DIR``: a volume every worker or
replica mounts) the raw audio bytes are also written there under their hash, so a worker that never
saw the upload re-encodes it on a miss, and a ``DELETE`` in one worker is seen by all (the file is the
source of truth; the LRU only caches it). Without a store directory an id lives in its worker's memory.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

_ID_RE = re.compile(r"^[0-9a-f]{64}$")


class UnknownQueryError(KeyError):
    """No query with that id in this worker's cache or in the shared store."""

    def __init__(self, query_id: str) -> None:
        super().__init__(query_id)
        self.query_id = query_id

    def __str__(self) -> str:
        return f"unknown query_id {self.query_id!r} (create it with POST /v1/queries)"


def content_id(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class QueryStore:
    """LRU of encoded queries in front of an optional shared directory of raw audio bytes.

    Args:
        encode: raw audio bytes -> encoded query (decoding, limits and the engine's audio graph).
            Called outside the lock; may raise (the error reaches the caller, nothing is stored).
        capacity: encoded queries kept in memory.
        store_dir: shared directory of ``<sha256>.audio`` files, or None.
    """

    def __init__(self, encode: Callable[[bytes], Any], capacity: int = 64, store_dir: str | Path | None = None):
        if capacity < 1:
            raise ValueError(f"query store capacity must be >= 1, got {capacity}")
        self._encode = encode
        self.capacity = capacity
        self.store_dir = Path(store_dir) if store_dir is not None else None
        if self.store_dir is not None:
            self.store_dir.mkdir(parents=True, exist_ok=True)
        self._cache: OrderedDict[str, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._cache)

    def put(self, data: bytes) -> tuple[str, Any]:
        """Encode (once: a known hash is a cache hit) and store; returns ``(query_id, encoded)``."""
        query_id = content_id(data)
        with self._lock:
            if query_id in self._cache and self._on_disk_or_local(query_id):
                self._cache.move_to_end(query_id)
                self.hits += 1
                return query_id, self._cache[query_id]
        encoded = self._encode(data)  # raises on bad audio: nothing stored
        if self.store_dir is not None:
            _atomic_write(self._path(query_id), data)
        self._remember(query_id, encoded)
        return query_id, encoded

    def get(self, query_id: str) -> Any:
        """The encoded query; re-encoded from the shared directory on a local miss."""
        if not isinstance(query_id, str) or not _ID_RE.match(query_id):
            raise UnknownQueryError(str(query_id))
        with self._lock:
            if not self._on_disk_or_local(query_id):  # deleted by another worker
                self._cache.pop(query_id, None)
                raise UnknownQueryError(query_id)
            if query_id in self._cache:
                self._cache.move_to_end(query_id)
                self.hits += 1
                return self._cache[query_id]
        if self.store_dir is None:
            raise UnknownQueryError(query_id)
        try:
            data = self._path(query_id).read_bytes()
        except FileNotFoundError:
            raise UnknownQueryError(query_id) from None
        self.misses += 1
        encoded = self._encode(data)
        self._remember(query_id, encoded)
        return encoded

    def delete(self, query_id: str) -> bool:
        """Forget the query here and in the shared directory; False if it was unknown."""
        if not isinstance(query_id, str) or not _ID_RE.match(query_id):
            return False
        with self._lock:
            found = self._cache.pop(query_id, None) is not None
        if self.store_dir is not None:
            try:
                self._path(query_id).unlink()
                found = True
            except FileNotFoundError:
                pass
        return found

    # ---- internals ------------------------------------------------------------------------------
    def _path(self, query_id: str) -> Path:
        assert self.store_dir is not None
        return self.store_dir / f"{query_id}.audio"

    def _on_disk_or_local(self, query_id: str) -> bool:
        if self.store_dir is None:
            return True
        return self._path(query_id).exists()

    def _remember(self, query_id: str, encoded: Any) -> None:
        with self._lock:
            self._cache[query_id] = encoded
            self._cache.move_to_end(query_id)
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write via a temporary file and ``os.replace``: readers never see a partial file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".audio")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
