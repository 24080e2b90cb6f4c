"""The query store: encoded queries by id, so any worker can resolve any ``query_id``, and only its caller.

A query is a spoken one (kind ``"audio"``: the uploaded audio file's bytes) or, for a model trained in
text mode, a written one (kind ``"text"``: the sentence's UTF-8 bytes). Its ``query_id`` is a keyed hash
(:meth:`QueryStore.query_id`: HMAC-SHA256 with the server's secret of the caller, the kind, a NUL byte and
those bytes): the same upload by the same caller always gets the same id, another caller's upload of the
same bytes another one, and nobody can compute an id without the secret. A caller is an API key (``owner``:
``service.deps.caller``); an id resolves, and deletes, only for the caller it was made for.

Each worker keeps the encoded queries in an in-process LRU. With a shared ``store_dir``
(``ECHOTRACK_QUERY_STORE_DIR``: a volume every worker or replica mounts) the raw bytes are also written there
as ``<query_id>.<kind>``, so a worker that never saw the upload re-encodes it on a miss, and a ``DELETE`` in
one worker is seen by all (the file is the source of truth; the LRU only caches it). The secret is then
shared through the directory too (``.query-secret``, created once, mode 0600) unless the settings give one.
A file read back must be a regular file (not a symlink), within the upload size limit, and its bytes must
hash to its id for the caller asking; the encoder applies the duration limits as for an upload. Without a
store directory an id lives in its worker's memory.

Identical uploads at the same time are encoded once (the others wait for that result). The lock guards
the LRU and the counters only: no file is touched while it is held.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import secrets
import stat
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from echotrack.wire import QUERY_KINDS

log = logging.getLogger("echotrack.service")
_ID_RE = re.compile(r"^[0-9a-f]{64}$")
KINDS = QUERY_KINDS  # what a query's bytes are; the suffix of its file in the store directory
SECRET_FILE = ".query-secret"


class UnknownQueryError(KeyError):
    """No query with that id for this caller, in this worker's cache or in the shared store."""

    def __init__(self, query_id: str) -> None:
        super().__init__(query_id)
        self.query_id = query_id

    def __str__(self) -> str:
        return f"unknown query_id {self.query_id!r} (create it with POST /v1/queries)"


def shared_secret(store_dir: Path) -> bytes:
    """The store directory's secret, created on first use (atomically: the first worker's wins)."""
    path = store_dir / SECRET_FILE
    if not os.path.lexists(path):
        fd, tmp = tempfile.mkstemp(dir=store_dir, prefix=".tmp-secret-")  # mode 0600
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(secrets.token_bytes(32))
            try:
                os.link(tmp, path)  # fails if another worker created it meanwhile: theirs is used
            except FileExistsError:
                pass
        finally:
            Path(tmp).unlink(missing_ok=True)
    secret = read_regular_file(path, 4096)
    if len(secret) < 16:
        raise ValueError(f"query store secret {path} is too short")
    return secret


def read_regular_file(path: Path, max_bytes: int) -> bytes:
    """The bytes of a regular file, not followed through a symlink; ``ValueError`` for a symlink, a
    FIFO or device or directory, or a file over ``max_bytes``; ``FileNotFoundError`` if it is gone."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path.name}: not a readable regular file ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise ValueError(f"{path.name}: not a regular file")
        if info.st_size > max_bytes:
            raise ValueError(f"{path.name}: {info.st_size} bytes, over the limit of {max_bytes}")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{path.name}: over the limit of {max_bytes} bytes")
    return data


class QueryStore:
    """LRU of encoded queries in front of an optional shared directory of their raw bytes.

    Args:
        encode: ``(kind, raw bytes) -> encoded query`` (for audio: decoding, limits and the engine's audio
            graph; for text: the engine's text graph). Called outside the lock; may raise (the error
            reaches the caller, nothing is stored).
        capacity: encoded queries kept in memory.
        store_dir: shared directory of ``<query_id>.audio`` / ``<query_id>.text`` files, or None.
        secret: the HMAC key of the ids; None: the store directory's (:func:`shared_secret`), or a random
            one of this process without a directory.
        max_bytes: the largest file read back from the directory (the upload limit).
    """

    def __init__(self, encode: Callable[[str, bytes], Any], capacity: int = 64,
                 store_dir: str | Path | None = None, secret: bytes | None = None,
                 max_bytes: int = 50 * 1024 * 1024):
        if capacity < 1:
            raise ValueError(f"query store capacity must be >= 1, got {capacity}")
        self._encode = encode
        self.capacity, self.max_bytes = capacity, max_bytes
        self.store_dir = Path(store_dir) if store_dir is not None else None
        if self.store_dir is not None:
            self.store_dir.mkdir(parents=True, exist_ok=True)
        if secret is None:
            secret = shared_secret(self.store_dir) if self.store_dir is not None else secrets.token_bytes(32)
        self._secret = secret
        self._cache: OrderedDict[str, tuple[str, Any]] = OrderedDict()  # id -> (owner, encoded)
        self._inflight: dict[str, Future] = {}  # id -> the encoding under way
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._cache)

    def query_id(self, kind: str, data: bytes, owner: str = "") -> str:
        """Hex HMAC-SHA256 of ``owner``, ``kind`` and ``data`` under the store's secret."""
        if kind not in KINDS:
            raise ValueError(f"query kind must be one of {list(KINDS)}, got {kind!r}")
        mac = hmac.new(self._secret, owner.encode() + b"\0" + kind.encode() + b"\0", hashlib.sha256)
        mac.update(data)
        return mac.hexdigest()

    def put(self, data: bytes, kind: str = "audio", owner: str = "") -> tuple[str, Any, bool]:
        """Encode (once: a known id is a cache hit, and identical concurrent uploads share one encoding) and
        store a query of ``kind`` for ``owner``; returns ``(query_id, encoded, hit)``."""
        query_id = self.query_id(kind, data, owner)
        with self._lock:
            cached = self._cache.get(query_id)
            flight = None if cached is not None else self._inflight.get(query_id)
            leader = cached is None and flight is None
            if leader:
                flight = self._inflight[query_id] = Future()
        if cached is not None:
            if self.store_dir is not None and self._stored(query_id) is None:  # deleted by another worker
                _atomic_write(self._path(query_id, kind), data)
            self._count(hit=True, query_id=query_id)
            return query_id, cached[1], True
        if not leader:
            encoded = flight.result()  # the leader's error, if it failed
            self._count(hit=True)
            return query_id, encoded, True
        try:
            encoded = self._encode(kind, data)  # raises on a bad query: nothing stored
            if self.store_dir is not None:
                _atomic_write(self._path(query_id, kind), data)
        except BaseException as exc:
            flight.set_exception(exc)
            raise
        else:
            flight.set_result(encoded)
        finally:
            with self._lock:
                self._inflight.pop(query_id, None)
        self._remember(query_id, owner, encoded)
        return query_id, encoded, False

    def get(self, query_id: str, owner: str = "") -> Any:
        """The encoded query; re-encoded from the shared directory on a local miss. ``UnknownQueryError``
        for an id not made for ``owner``, deleted, or whose file fails the checks."""
        if not isinstance(query_id, str) or not _ID_RE.match(query_id):
            raise UnknownQueryError(str(query_id))
        path = self._stored(query_id) if self.store_dir is not None else None
        with self._lock:
            if self.store_dir is not None and path is None:  # deleted by another worker
                self._cache.pop(query_id, None)
                raise UnknownQueryError(query_id)
            cached = self._cache.get(query_id)
            if cached is not None and cached[0] == owner:
                self._cache.move_to_end(query_id)
                self.hits += 1
                return cached[1]
        if path is None:
            raise UnknownQueryError(query_id)
        data = self._read_verified(path, query_id, owner)
        encoded = self._encode(path.suffix[1:], data)
        self._count(hit=False)
        self._remember(query_id, owner, encoded)
        return encoded

    def delete(self, query_id: str, owner: str = "") -> bool:
        """Forget the query here and in the shared directory; False if it is unknown to ``owner``."""
        if not isinstance(query_id, str) or not _ID_RE.match(query_id):
            return False
        with self._lock:
            cached = self._cache.get(query_id)
            found = cached is not None and cached[0] == owner
            if found:
                del self._cache[query_id]
        if self.store_dir is None:
            return found
        path = self._stored(query_id)  # the source of truth: a cached query deleted elsewhere is gone
        if path is None:
            return False
        try:
            self._read_verified(path, query_id, owner)
        except UnknownQueryError:
            return False
        path.unlink(missing_ok=True)
        return True

    # ---- internals ------------------------------------------------------------------------------
    def _count(self, hit: bool, query_id: str | None = None) -> None:
        with self._lock:
            if hit:
                self.hits += 1
            else:
                self.misses += 1
            if query_id in self._cache:
                self._cache.move_to_end(query_id)

    def _path(self, query_id: str, kind: str) -> Path:
        assert self.store_dir is not None
        return self.store_dir / f"{query_id}.{kind}"

    def _stored(self, query_id: str) -> Path | None:
        """The query's file in the shared directory (a symlink does not count), or None."""
        for kind in KINDS:
            path = self._path(query_id, kind)
            try:
                if stat.S_ISREG(os.lstat(path).st_mode):
                    return path
            except FileNotFoundError:
                continue
        return None

    def _read_verified(self, path: Path, query_id: str, owner: str) -> bytes:
        """The file's bytes if they are a regular file within the size limit and hash to ``query_id`` for
        ``owner``; :class:`UnknownQueryError` otherwise."""
        try:
            data = read_regular_file(path, self.max_bytes)
        except FileNotFoundError:
            raise UnknownQueryError(query_id) from None
        except ValueError as exc:
            log.warning("query store: refusing %s", exc)
            raise UnknownQueryError(query_id) from None
        if not hmac.compare_digest(self.query_id(path.suffix[1:], data, owner), query_id):
            raise UnknownQueryError(query_id)  # another caller's query, or a file altered in the store
        return data

    def _remember(self, query_id: str, owner: str, encoded: Any) -> None:
        with self._lock:
            self._cache[query_id] = (owner, encoded)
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
