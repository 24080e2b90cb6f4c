"""One test per class of bad input (issue 5): each gets a 4xx or a WebSocket error naming the
problem, and the server (or the same stream) keeps serving afterwards."""

from __future__ import annotations

import base64
import json
import struct
import zlib

import pytest
from starlette.testclient import WebSocketDenialResponse

from service.testing import RED, frame_bytes, wav_bytes


def _post_audio(client, data: bytes, name: str = "q.wav"):
    return client.post("/v1/queries", files={"audio": (name, data, "application/octet-stream")})


def _still_serves(client, post_query) -> None:
    assert client.get("/healthz").status_code == 200
    post_query(client)


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk declaring ``width x height`` (no pixel data)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))


def _ready(ws) -> dict:
    message = ws.receive_json()
    assert message["type"] == "ready", message
    return message


def _assert_stream_goes_on(ws) -> None:
    ws.send_bytes(frame_bytes({RED: (0, 0, 10, 10)}))
    assert ws.receive_json()["type"] == "tracks"


# ---- audio ---------------------------------------------------------------------------------------
def test_corrupt_audio(client, post_query):
    r = _post_audio(client, b"RIFF\x10\x00\x00\x00WAVEthis is not audio" * 10)
    assert r.status_code == 415
    assert r.json()["error"]["code"] == "audio_decode" and "audio" in r.json()["error"]["message"]
    _still_serves(client, post_query)


def test_empty_audio(client, post_query):
    r = _post_audio(client, b"")
    assert r.status_code == 422 and r.json()["error"]["code"] == "audio_empty"
    assert "empty" in r.json()["error"]["message"]
    _still_serves(client, post_query)


def test_unsupported_codec(client, post_query):
    """A well-formed WAV container whose codec (format tag 0x1234) libsndfile does not know."""
    fmt = struct.pack("<HHIIHH", 0x1234, 1, 16000, 32000, 2, 16)
    data = b"\x00\x01" * 8000
    wav = (b"RIFF" + struct.pack("<I", 4 + 8 + len(fmt) + 8 + len(data)) + b"WAVE"
           + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(data)) + data)
    r = _post_audio(client, wav)
    assert r.status_code == 415 and "supported: wav, flac, ogg or mp3" in r.json()["error"]["message"]
    _still_serves(client, post_query)


@pytest.mark.parametrize("duration_s, word", [(0.1, "shorter"), (3.0, "longer")])
def test_audio_duration_limits(make_client, post_query, duration_s, word):
    client = make_client(max_audio_s=2.0)
    r = _post_audio(client, wav_bytes(duration_s, rate=8000))
    assert r.status_code == 422 and r.json()["error"]["code"] == "audio_duration"
    assert word in r.json()["error"]["message"]
    _still_serves(client, post_query)


def test_missing_field_and_too_large_upload(make_client, post_query):
    client = make_client(max_upload_bytes=200_000)
    r = client.post("/v1/queries", files={"other": ("q.wav", b"x", "audio/wav")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "audio_missing"
    r = _post_audio(client, wav_bytes(10.0))  # ~440 kB
    assert r.status_code == 413 and r.json()["error"]["code"] == "upload_too_large"
    _still_serves(client, post_query)


def test_bad_base64_query_on_the_stream(client):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "query", "audio_b64": "%%%not base64"}))
        assert ws.receive_json()["code"] == "bad_message"
        ws.send_text(json.dumps({"type": "query", "audio_b64": base64.b64encode(b"garbage").decode()}))
        assert ws.receive_json()["code"] == "audio_decode"
        _assert_stream_goes_on(ws)


# ---- written queries, and the query kind the model was not trained on ----------------------------------
def test_text_to_an_audio_model(client, post_query):
    r = client.post("/v1/queries", data={"text": "the red car"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "wrong_query_kind"
    assert "trained on spoken (audio) queries" in r.json()["error"]["message"]
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "query", "text": "the red car"}))
        assert ws.receive_json()["code"] == "wrong_query_kind"
        _assert_stream_goes_on(ws)
    _still_serves(client, post_query)


def test_audio_to_a_text_model(text_client, post_text_query):
    for data in (wav_bytes(1.0), b"not audio at all"):  # the kind is refused before any decoding
        r = _post_audio(text_client, data)
        assert r.status_code == 422 and r.json()["error"]["code"] == "wrong_query_kind"
        assert "trained on written (text) queries" in r.json()["error"]["message"]
    with text_client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "query", "audio_b64": base64.b64encode(wav_bytes(1.0)).decode()}))
        assert ws.receive_json()["code"] == "wrong_query_kind"
    r = text_client.post("/v1/queries", files={"other": ("q.wav", b"x", "audio/wav")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "text_missing"
    assert "form field 'text'" in r.json()["error"]["message"]
    post_text_query(text_client, "the red car")  # still serves


@pytest.mark.parametrize("text", ["", "   ", "\n\t"])
def test_empty_text(text_client, post_text_query, text):
    r = text_client.post("/v1/queries", data={"text": text})
    assert r.status_code == 422 and r.json()["error"]["code"] == "text_empty"
    assert "text" in r.json()["error"]["message"] and "empty" in r.json()["error"]["message"]
    with text_client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(json.dumps({"type": "query", "text": text}))
        assert ws.receive_json()["code"] == "text_empty"
    post_text_query(text_client, "the red car")


def test_audio_and_text_together_or_malformed_text(text_client, post_text_query):
    r = text_client.post("/v1/queries", files={"audio": ("q.wav", wav_bytes(1.0), "audio/wav")},
                         data={"text": "the red car"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "query_ambiguous"
    with text_client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        for message in ({"type": "query", "text": "red", "audio_b64": ""}, {"type": "query"},
                        {"type": "query", "text": 3}):
            ws.send_text(json.dumps(message))
            assert ws.receive_json()["code"] == "bad_message"
        ws.send_text('{"type": "query", "text": "red \\ud800"}')  # a lone surrogate: not UTF-8 encodable
        reply = ws.receive_json()
        assert reply["code"] == "bad_message" and "Unicode" in reply["message"]
        ws.send_text(json.dumps({"type": "query", "text": "red cars"}))
        assert ws.receive_json()["type"] == "query_added"
        _assert_stream_goes_on(ws)
    post_text_query(text_client, "the red car")


# ---- frames --------------------------------------------------------------------------------------
def test_corrupt_image(client):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_bytes(b"\xff\xd8\xff\xe0 corrupt jpeg " * 20)
        err = ws.receive_json()
        assert err == {"type": "error", "frame": 0, "code": "frame_decode", "message": err["message"]}
        assert "could not decode image" in err["message"]
        ws.send_bytes(frame_bytes())
        assert ws.receive_json()["frame"] == 1


def test_huge_image(make_client):
    client = make_client(max_frame_pixels=10_000, max_frame_bytes=50_000)
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_bytes(_png_header(50_000, 50_000))  # a decompression bomb is refused from its header
        err = ws.receive_json()
        assert err["code"] == "frame_too_many_pixels" and "50000x50000" in err["message"]
        ws.send_bytes(b"\x89PNG" + b"\x00" * 60_000)
        assert ws.receive_json()["code"] == "frame_too_large"
        _assert_stream_goes_on(ws)


def test_zero_size_image(client):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_bytes(_png_header(0, 0))
        assert ws.receive_json()["code"] == "frame_zero_size"
        ws.send_bytes(b"")
        err = ws.receive_json()
        assert err["code"] == "frame_empty" and err["frame"] == 1
        _assert_stream_goes_on(ws)


# ---- messages ------------------------------------------------------------------------------------
def test_text_where_binary_expected(client):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text(base64.b64encode(frame_bytes()).decode())
        err = ws.receive_json()
        assert err["code"] == "text_not_binary" and "binary" in err["message"]
        _assert_stream_goes_on(ws)


def test_malformed_json(client):
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        ws.send_text('{"type": "add_query", ')
        assert ws.receive_json()["code"] == "malformed_json"
        ws.send_text(json.dumps({"type": "dance"}))
        err = ws.receive_json()
        assert err["code"] == "unknown_message_type" and "dance" in err["message"]
        ws.send_text(json.dumps({"type": "add_query"}))
        assert ws.receive_json()["code"] == "bad_message"
        _assert_stream_goes_on(ws)


def test_unknown_ids(client, post_query):
    assert client.delete("/v1/queries/" + "0" * 64).json()["error"]["code"] == "unknown_query"
    assert client.delete("/v1/queries/../../etc").status_code == 404
    r = client.post("/v1/track", files={"video": ("v.avi", b"x", "video/avi")}, data={"query_id": "nope"})
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_query"
    with client.websocket_connect("/v1/stream?query_id=" + "a" * 64) as ws:
        err = ws.receive_json()
        assert err["code"] == "unknown_query" and "a" * 64 in err["message"]
        assert _ready(ws)["query_ids"] == []
        ws.send_text(json.dumps({"type": "remove_query", "query_id": "b" * 64}))
        assert ws.receive_json()["code"] == "unknown_query"
        _assert_stream_goes_on(ws)
    _still_serves(client, post_query)


def test_too_many_streams(make_client, post_query):
    client = make_client(max_streams=1, retry_after_s=3)
    with client.websocket_connect("/v1/stream") as first:
        _ready(first)
        with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect("/v1/stream"):
            pass
        assert denied.value.status_code == 503 and denied.value.headers["retry-after"] == "3"
        assert "too_many_streams" in denied.value.text
        files = {"video": ("v.avi", b"x", "video/avi"), "audio": ("q.wav", wav_bytes(1.0), "audio/wav")}
        r = client.post("/v1/track", files=files)
        assert r.status_code == 503 and r.headers["retry-after"] == "3"
        _assert_stream_goes_on(first)  # the admitted stream is untouched
    with client.websocket_connect("/v1/stream") as again:  # the slot was released
        _ready(again)
    _still_serves(client, post_query)


def test_too_many_queries_per_stream(make_client, post_query):
    client = make_client(max_queries_per_stream=1)
    ids = [post_query(client, 1.0), post_query(client, 1.1)]
    with client.websocket_connect(f"/v1/stream?query_id={ids[0]}&query_id={ids[1]}") as ws:
        assert ws.receive_json()["type"] == "query_added"
        err = ws.receive_json()
        assert err["code"] == "too_many_queries" and "at most 1" in err["message"]
        assert _ready(ws)["query_ids"] == [ids[0]]


def test_idle_timeout(make_client, post_query):
    client = make_client(idle_timeout_s=0.3)
    with client.websocket_connect("/v1/stream") as ws:
        _ready(ws)
        err = ws.receive_json()  # nothing sent: the server gives up
        assert err["code"] == "idle_timeout"
    _still_serves(client, post_query)


def test_undecodable_video(client):
    files = {"video": ("v.mp4", b"not a video at all", "video/mp4"), "audio": ("q.wav", wav_bytes(1.0), "audio/wav")}
    r = client.post("/v1/track", files=files)
    assert r.status_code == 415 and r.json()["error"]["code"] == "video_decode"


# ---- the error codes come from the errors' types, not from their messages ---------------------------------
def test_query_error_codes_follow_the_error_types():
    from echotrack.audio import AudioDecodeError, AudioDurationError, AudioEmptyError, AudioError
    from echotrack.engine import QueryError
    from echotrack.text import TextEmptyError, TextError
    from service.deps import QueryKindError, query_service_error

    cases = [  # messages that would mislead a match on words
        (AudioDecodeError("could not decode audio from file empty-longer.wav"), 415, "audio_decode"),
        (AudioEmptyError("audio from bytes input is empty (0 bytes)"), 422, "audio_empty"),
        (AudioDurationError("audio is 0.100 s long, shorter than the minimum"), 422, "audio_duration"),
        (AudioError("audio from empty.wav has zero samples"), 422, "audio_invalid"),
        (TextEmptyError("the text query is empty"), 422, "text_empty"),
        (TextError("the text query is not valid Unicode (it was empty before)"), 422, "text_invalid"),
        (QueryKindError("could not decode"), 422, "wrong_query_kind"),
        (QueryError("waveform_16k: audio is shorter than the minimum"), 422, "query_invalid"),
        (ValueError("empty"), 422, "query_invalid"),
    ]
    for exc, status, code in cases:
        err = query_service_error(exc, "audio")
        assert (err.status, err.code) == (status, code), exc
        assert err.message.startswith("audio: ")
    assert "supported: wav, flac, ogg or mp3" in query_service_error(cases[0][0]).message
