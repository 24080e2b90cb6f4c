"""The shared query store (issue 44, item 8): a file read back must hash to its id, be a regular file
within the upload limits; identical concurrent uploads are encoded once and counted right; the lock is
never held while the filesystem is touched."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import service.store as store_module
from echotrack.audio import AudioDurationError
from service.app import make_store
from service.settings import Settings
from service.store import QueryStore, UnknownQueryError
from service.testing import FakeEngine, wav_bytes


@pytest.fixture
def shared(tmp_path):
    """Two workers' stores on one directory (the second never saw the uploads)."""
    settings = Settings(query_store_dir=tmp_path / "store", max_upload_bytes=1_000_000)
    return make_store(FakeEngine(), settings), make_store(FakeEngine(), settings), tmp_path / "store"


def test_a_file_altered_in_the_store_no_longer_resolves(shared):
    one, other, directory = shared
    qid, _, _ = one.put(wav_bytes(1.0))
    (directory / f"{qid}.audio").write_bytes(wav_bytes(1.2))  # blue instead of red, under red's id
    with pytest.raises(UnknownQueryError):
        other.get(qid)


def test_symlinks_and_other_non_regular_files_are_refused(shared, tmp_path):
    one, other, directory = shared
    audio = wav_bytes(1.0)
    qid = one.query_id("audio", audio)
    target = tmp_path / "elsewhere.wav"
    target.write_bytes(audio)
    os.symlink(target, directory / f"{qid}.audio")  # the right bytes, but through a link
    with pytest.raises(UnknownQueryError):
        other.get(qid)
    os.unlink(directory / f"{qid}.audio")
    os.mkfifo(directory / f"{qid}.audio")  # a reader would block on it
    with pytest.raises(UnknownQueryError):
        other.get(qid)
    assert not other.delete(qid)


def test_the_upload_limits_apply_to_files_read_from_the_store(shared):
    one, other, directory = shared
    long_audio = wav_bytes(40.0, rate=8000)  # valid id, but over max_audio_s (30 s)
    qid = one.query_id("audio", long_audio)
    (directory / f"{qid}.audio").write_bytes(long_audio)
    with pytest.raises(AudioDurationError):
        other.get(qid)
    big = wav_bytes(30.0, rate=22050)  # over max_upload_bytes of this store
    assert len(big) > 1_000_000
    qid = one.query_id("audio", big)
    (directory / f"{qid}.audio").write_bytes(big)
    with pytest.raises(UnknownQueryError):
        other.get(qid)


def test_identical_concurrent_uploads_are_encoded_once_and_counted_right():
    calls = []

    def slow_encode(kind, data):
        calls.append(threading.current_thread())
        time.sleep(0.3)
        return FakeEngine().encode_query(np.zeros(16000, np.float32))

    store = QueryStore(slow_encode)
    audio = wav_bytes(1.0)
    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(lambda _: store.put(audio), range(8)))
    assert len(calls) == 1
    assert len({r[0] for r in results}) == 1
    assert sorted(r[2] for r in results) == [False] + [True] * 7  # one "encoded", seven "hit"
    assert store.hits == 7 and store.misses == 0


def test_a_failed_encoding_reaches_every_waiting_upload():
    def failing(kind, data):
        time.sleep(0.2)
        raise ValueError("bad query")

    store = QueryStore(failing)
    with ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(store.put, b"x") for _ in range(4)]
    for future in futures:
        with pytest.raises(ValueError, match="bad query"):
            future.result()
    assert len(store) == 0


def test_the_lock_is_not_held_while_the_filesystem_is_checked(shared, monkeypatch):
    one, other, _ = shared
    held = []
    real_lstat, real_open = os.lstat, os.open

    def lstat(path, *args, **kwargs):
        held.append(one._lock.locked() or other._lock.locked())
        return real_lstat(path, *args, **kwargs)

    def open_(path, *args, **kwargs):
        held.append(one._lock.locked() or other._lock.locked())
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(store_module.os, "lstat", lstat)
    monkeypatch.setattr(store_module.os, "open", open_)
    qid, _, _ = one.put(wav_bytes(1.0))
    one.put(wav_bytes(1.0))
    one.get(qid)
    other.get(qid)
    assert other.misses == 1 and one.hits == 2
    assert other.delete(qid)
    assert held and not any(held)
