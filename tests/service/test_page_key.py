"""The stream takes the API key as a ``key.<key>`` subprotocol entry, as a browser sends it (it cannot set
headers on a WebSocket), and accepts with the subprotocol ``echotrack`` when the client offered it; the
``X-API-Key`` header works as before and comes first."""

from __future__ import annotations

import base64

import pytest
from starlette.testclient import WebSocketDenialResponse

from service.testing import RED, frame_bytes, wav_bytes

KEY = "s3cret"


def test_the_key_as_a_subprotocol_opens_a_stream_that_tracks(make_client):
    client = make_client(api_key=KEY)
    with client.websocket_connect("/v1/stream", subprotocols=["echotrack", f"key.{KEY}"]) as ws:
        assert ws.accepted_subprotocol == "echotrack"  # never the key entry
        assert ws.receive_json()["type"] == "ready"
        ws.send_json({"type": "query", "audio_b64": base64.b64encode(wav_bytes(1.0)).decode()})  # 1.0 s: red
        query_id = ws.receive_json()["query_id"]
        ws.send_bytes(frame_bytes({RED: (10, 10, 30, 40)}))
        tracks = ws.receive_json()
        assert tracks["type"] == "tracks" and tracks["results"][query_id][0]["box_xyxy"] == [10, 10, 30, 40]


@pytest.mark.parametrize("offered", [["echotrack", "key.wrong"], ["echotrack"], ["echotrack", "key."],
                                     ["echotrack", f"KEY.{KEY}"], [f"key.{KEY}x"]])
def test_a_wrong_or_missing_key_subprotocol_is_refused(make_client, offered):
    client = make_client(api_key=KEY)
    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect("/v1/stream",
                                                                                   subprotocols=offered):
        pass
    assert denied.value.status_code == 401 and denied.value.json()["error"]["code"] == "unauthorized"


def test_the_key_entry_alone_opens_the_stream_without_a_subprotocol(make_client):
    client = make_client(api_key=KEY)
    with client.websocket_connect("/v1/stream", subprotocols=[f"key.{KEY}"]) as ws:
        assert ws.accepted_subprotocol is None and ws.receive_json()["type"] == "ready"


def test_the_header_still_works_and_comes_first(make_client):
    client = make_client(api_key=KEY)
    with client.websocket_connect("/v1/stream", headers={"X-API-Key": KEY}, subprotocols=["echotrack", "key.x"]) as ws:
        assert ws.accepted_subprotocol == "echotrack" and ws.receive_json()["type"] == "ready"
    with client.websocket_connect("/v1/stream", headers={"X-API-Key": KEY}) as ws:
        assert ws.accepted_subprotocol is None and ws.receive_json()["type"] == "ready"
    with pytest.raises(WebSocketDenialResponse), client.websocket_connect(
            "/v1/stream", headers={"X-API-Key": "wrong"}, subprotocols=["echotrack", f"key.{KEY}"]):
        pass


def test_a_server_without_a_key_accepts_the_page_subprotocol(client):
    with client.websocket_connect("/v1/stream", subprotocols=["echotrack"]) as ws:
        assert ws.accepted_subprotocol == "echotrack" and ws.receive_json()["type"] == "ready"
