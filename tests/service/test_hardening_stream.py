"""Hostile WebSocket clients (issue 44, items 1, 3, 4): one that stops reading loses its slot at the send
deadline; deeply nested, oversize or value-stuffed control messages get an error and the stream goes on;
a big in-band query is parsed and base64-decoded in a worker thread while other streams are served."""

from __future__ import annotations

import base64
import io
import json
import threading
import time

import numpy as np
import pytest
import soundfile as sf
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from service import stream_text
from service.app import create_app
from service.settings import Settings
from service.testing import RED, FakeEngine, RawWebSocket, frame_bytes, serve_in_thread


def _ready(ws) -> dict:
    message = ws.receive_json()
    assert message["type"] == "ready", message
    return message


def _goes_on(ws) -> None:
    ws.send_bytes(frame_bytes({RED: (0, 0, 10, 10)}))
    assert ws.receive_json()["type"] == "tracks"


def _ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


# ---- item 1: a client that stops reading ---------------------------------------------------------------
def test_a_client_that_never_reads_loses_its_slot_at_the_send_deadline():
    """The only slot's client sends bad messages and never reads the error replies: the server's sends
    block, and at ``send_timeout_s`` the stream is dropped (its reader too, which was the one answering)
    and the slot serves a new stream. Without a deadline the slot stays taken for good."""
    app = create_app(Settings(max_streams=1, send_timeout_s=0.5, idle_timeout_s=600), engine=FakeEngine())
    with serve_in_thread(app) as url:
        hostile = RawWebSocket(url, rcvbuf=4096)
        assert hostile.status == 101
        sent = hostile.flood(json.dumps({"type": "dance"}))  # each one answered by an unread error
        assert sent > 0
        accepted = None
        deadline = time.monotonic() + 60  # the server first answers what it already took in
        while accepted is None and time.monotonic() < deadline:
            try:
                with connect(_ws_url(url), open_timeout=10) as ws:
                    accepted = json.loads(ws.recv(timeout=10))
            except InvalidStatus as exc:
                assert exc.response.status_code == 503  # the slot is still the hostile client's
                time.sleep(0.2)
        assert accepted is not None and accepted["type"] == "ready"
        assert hostile.closed_by_server()  # dropped, not left open
        hostile.close()
        assert app.state.metrics.streams.value(outcome="send_timeout") == 1
        released = time.monotonic() + 10  # the good stream's slot is freed once the server saw its close
        while app.state.slots.active and time.monotonic() < released:
            time.sleep(0.05)
        assert app.state.slots.active == 0


# ---- item 3: nested, oversize and value-stuffed messages -----------------------------------------------
@pytest.mark.parametrize("text, code", [
    ("[" * 100_000, "bad_message"),  # would be a RecursionError in json.loads
    ('{"type": "query", "text": ' + "[" * 50 + "]" * 50 + "}", "bad_message"),
    ("[" + "0," * 10_000 + "0]", "bad_message"),  # millions of values would be gigabytes of objects
    ("{" + ",".join(f'"k{i}": {{}}' for i in range(5000)) + "}", "bad_message"),
])
def test_deep_or_value_stuffed_json_gets_an_error_and_the_stream_goes_on(client, text, code):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(text)
        reply = ws.receive_json()
        assert reply["type"] == "error" and reply["code"] == code and reply["frame"] is None
        _goes_on(ws)


def test_oversize_text_message_is_refused_and_the_stream_goes_on(make_client):
    client = make_client(max_text_message_bytes=100_000)
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "query", "audio_b64": "A" * 200_000}))
        reply = ws.receive_json()
        assert reply["code"] == "message_too_large" and "100000" in reply["message"]
        ws.send_text(json.dumps({"type": "dance" * 10_000}))  # the echoed value is cut short
        reply = ws.receive_json()
        assert reply["code"] == "unknown_message_type" and len(reply["message"]) < 300
        _goes_on(ws)


def test_a_message_past_the_servers_frame_limit_closes_with_a_close_frame():
    """Beyond what the server takes in at all (uvicorn's ws_max_size, which ``serve`` sets just above the
    message limits), the connection ends with a close frame (1009), not a reset."""
    app = create_app(Settings(), engine=FakeEngine())
    with serve_in_thread(app, ws_max_size=1 << 20) as url, connect(_ws_url(url), max_size=None) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        ws.send(json.dumps({"type": "query", "audio_b64": "A" * (2 << 20)}))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009


# ---- item 4: big messages are decoded off the event loop -------------------------------------------------
def _big_wav(seconds: float = 2.5, rate: int = 192_000, channels: int = 8) -> bytes:
    """A float WAV of about 15 MB (its base64 makes a 20 MB message)."""
    t = np.arange(int(seconds * rate)) / rate
    wave = np.repeat((0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)[:, None], channels, axis=1)
    buf = io.BytesIO()
    sf.write(buf, wave, rate, format="WAV", subtype="FLOAT")
    return buf.getvalue()


def test_a_big_in_band_query_is_decoded_in_a_worker_thread(client, monkeypatch):
    threads: dict[str, threading.Thread] = {}
    decode, payload = stream_text.decode_control, stream_text.query_payload

    def recording(name, function):
        def wrapper(*args):
            threads[name] = threading.current_thread()
            return function(*args)
        return wrapper

    monkeypatch.setattr(stream_text, "decode_control", recording("json", decode))
    monkeypatch.setattr(stream_text, "query_payload", recording("base64", payload))
    message = json.dumps({"type": "query", "audio_b64": base64.b64encode(_big_wav()).decode()})
    assert len(message) > 20_000_000
    with client.websocket_connect("/v1/stream") as big, client.websocket_connect("/v1/stream") as other:
        _ready(big), _ready(other)
        big.send_text(message)
        for _ in range(3):  # the other stream is served meanwhile
            _goes_on(other)
        added = big.receive_json()
        assert added["type"] == "query_added" and added["duration_s"] == pytest.approx(2.5)
        _goes_on(big)
    loop_threads = {t for t in threading.enumerate() if not t.name.startswith("AnyIO worker thread")}
    assert set(threads) == {"json", "base64"}
    for name, thread in threads.items():
        assert thread.name.startswith("AnyIO worker thread") and thread not in loop_threads, name


def test_small_messages_are_parsed_inline(client, monkeypatch):
    threads = []
    decode = stream_text.decode_control
    monkeypatch.setattr(stream_text, "decode_control",
                        lambda *a: (threads.append(threading.current_thread()), decode(*a))[1])
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "reset"}))
        assert ws.receive_json()["type"] == "reset"
    assert len(threads) == 1 and not threads[0].name.startswith("AnyIO worker thread")
