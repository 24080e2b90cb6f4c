"""The query store: encoded queries by content hash, so any worker can resolve any ``query_id``.

A query is a spoken one (kind ``"audio"``: the uploaded audio file's bytes) or, for a model trained in
text mode, a written one (kind ``"text"``: the sentence's UTF-8 bytes). ``query_id`` is the sha256 of
the kind, a NUL byte and those bytes (:func:`content_id`): the same upload always gets the same id, and
a sentence and an audio file never share one. Each worker keeps the encoded queries in an in-process
LRU. With a shared ``store_dir`` (``ECHOTRACK_QUERY_STORE_DIR``: a volume every worker or replica
mounts) the raw bytes are also written there as ``<query_id>.<kind>``, so a worker that never saw the
upload re-encodes it on a miss, and a ``DELETE`` in one worker is seen by all (the file is the source of
truth; the LRU only caches it). Without a store directory an id lives in its worker's memory.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from echotrack.wire import QUERY_KINDS, query_id_of

_ID_RE = re.compile(r"^[0-9a-f]{64}$")
KINDS = QUERY_KINDS  # what a query's bytes are; the suffix of its file in the store directory


class UnknownQueryError(KeyError):
    """No query with that id in this worker's cache or in the shared store."""

    def __init__(self, query_id: str) -> None:
        super().__init__(query_id)
        self.query_id = query_id

    def __str__(self) -> str:
        return f"unknown query_id {self.query_id!r} (create it with POST /v1/queries)"


def content_id(kind: str, data: bytes) -> str:
    """The id of a query of ``kind`` (``"audio"`` or ``"text"``): hex sha256 of the kind, a NUL byte, ``data``
    (the wire format's :func:`echotrack.wire.query_id_of`)."""
    return query_id_of(kind, data)


class QueryStore:
    """LRU of encoded queries in front of an optional shared directory of their raw bytes.

    Args:
        encode: ``(kind, raw bytes) -> encoded query`` (for audio: decoding, limits and the engine's audio
            graph; for text: the engine's text graph). Called outside the lock; may raise (the error
            reaches the caller, nothing is stored).
        capacity: encoded queries kept in memory.
        store_dir: shared directory of ``<query_id>.audio`` / ``<query_id>.text`` files, or None.
    """

    def __init__(self, encode: Callable[[str, bytes], Any], capacity: int = 64,
                 store_dir: str | Path | None = None):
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

    def put(self, data: bytes, kind: str = "audio") -> tuple[str, Any]:
        """Encode (once: a known hash is a cache hit) and store a query of ``kind``; returns
        ``(query_id, encoded)``."""
        query_id = content_id(kind, data)
        with self._lock:
            if query_id in self._cache and self._on_disk_or_local(query_id):
                self._cache.move_to_end(query_id)
                self.hits += 1
                return query_id, self._cache[query_id]
        encoded = self._encode(kind, data)  # raises on a bad query: nothing stored
        if self.store_dir is not None:
            _atomic_write(self._path(query_id, kind), data)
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
        path = self._stored(query_id)
        if path is None:
            raise UnknownQueryError(query_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise UnknownQueryError(query_id) from None
        self.misses += 1
        encoded = self._encode(path.suffix[1:], data)
        self._remember(query_id, encoded)
        return encoded

    def delete(self, query_id: str) -> bool:
        """Forget the query here and in the shared directory; False if it was unknown."""
        if not isinstance(query_id, str) or not _ID_RE.match(query_id):
            return False
        with self._lock:
            found = self._cache.pop(query_id, None) is not None
        if self.store_dir is not None:
            for kind in KINDS:
                try:
                    self._path(query_id, kind).unlink()
                    found = True
                except FileNotFoundError:
                    pass
        return found

    # ---- internals ------------------------------------------------------------------------------
    def _path(self, query_id: str, kind: str) -> Path:
        assert self.store_dir is not None
        return self.store_dir / f"{query_id}.{kind}"

    def _stored(self, query_id: str) -> Path | None:
        """The query's file in the shared directory, or None (no directory, or not there)."""
        if self.store_dir is None:
            return None
        return next((path for kind in KINDS if (path := self._path(query_id, kind)).exists()), None)

    def _on_disk_or_local(self, query_id: str) -> bool:
        return self.store_dir is None or self._stored(query_id) is not None

    def _remember(self, query_id: str, encoded: Any) -> None:
        with self._lock:
            self._cache[query_id] = encoded
            self._cache.move_to_end(query_id)
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write via a temporary file and ``os.replace``: readers never see a partial file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
