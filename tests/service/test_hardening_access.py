"""Who may call the service, and what it leaves behind (issue 44, items 5, 6, 7, 9): the API key only in a
header or the WebSocket subprotocol, never logged nor exported to the environment; no exposed bind without
a key; browser origins checked; /docs behind the key; query ids scoped to their caller; metric labels from
bounded sets."""

from __future__ import annotations

import json
import logging
import os
import stat

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.testclient import WebSocketDenialResponse
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import service.app as service_app
from service.app import create_app
from service.security import RedactQueryStrings, redact
from service.settings import Settings, is_loopback
from service.testing import FakeEngine, serve_in_thread, wav_bytes

AUDIO = {"audio": ("q.wav", wav_bytes(1.0), "audio/wav")}


# ---- item 5: the API key ------------------------------------------------------------------------------------
class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_query_strings_never_reach_the_access_log():
    """uvicorn logs each request's path with its query string (HTTP access lines, WebSocket accept lines):
    the values are redacted, whatever the parameter."""
    app = create_app(Settings(api_key="s3cret"), engine=FakeEngine())
    with serve_in_thread(app, log_level="info") as url:
        lines = _Lines()
        for name in ("uvicorn.access", "uvicorn.error"):
            logging.getLogger(name).addHandler(lines)
        try:
            import httpx

            httpx.get(url + "/v1/model?api_key=s3cret&token=t0ken", headers={"X-API-Key": "s3cret"})
            with connect(url.replace("http", "ws") + "/v1/stream?api_key=s3cret&query_id=abc",
                         additional_headers={"X-API-Key": "s3cret"}) as ws:
                assert json.loads(ws.recv(timeout=10))["code"] == "unknown_query"
                assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        finally:
            for name in ("uvicorn.access", "uvicorn.error"):
                logging.getLogger(name).removeHandler(lines)
    logged = "\n".join(lines.lines)
    assert "/v1/model?api_key=<redacted>&token=<redacted>" in logged, logged
    assert "/v1/stream?api_key=<redacted>&query_id=<redacted>" in logged, logged
    assert "s3cret" not in logged and "t0ken" not in logged


def test_redaction_of_a_log_record():
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5", "GET", "/x?a=1&api_key=k#f", "1.1", 200), None)
    assert RedactQueryStrings().filter(record)
    assert record.getMessage() == '127.0.0.1:5 - "GET /x?a=<redacted>&api_key=<redacted>#f HTTP/1.1" 200'
    assert redact("no query here: a=b") == "no query here: a=b"


def test_the_key_on_a_websocket_as_header_or_subprotocol_never_in_the_url():
    app = create_app(Settings(api_key="s3cret"), engine=FakeEngine())
    with serve_in_thread(app) as url:
        ws_url = url.replace("http", "ws") + "/v1/stream"
        with connect(ws_url, subprotocols=["echotrack", "key.s3cret"]) as ws:
            assert ws.subprotocol == "echotrack"  # the key is never echoed back
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        with connect(ws_url, additional_headers={"X-API-Key": "s3cret"}) as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        with pytest.raises(InvalidStatus) as refused, connect(ws_url + "?api_key=s3cret"):
            pass
        assert refused.value.response.status_code == 401


@pytest.fixture
def restored_environ():
    before = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(before)


def test_serve_hands_the_key_to_its_workers_in_a_private_file(monkeypatch, restored_environ):
    seen = {}

    def fake_run(*args, **kwargs):
        seen["environ"] = dict(os.environ)
        path = os.environ["ECHOTRACK_API_KEY_FILE"]
        seen["mode"] = stat.S_IMODE(os.stat(path).st_mode)
        seen["worker_settings"] = Settings()  # what a worker builds from the environment
        seen["kwargs"] = kwargs

    import uvicorn

    monkeypatch.setattr(uvicorn, "run", fake_run)
    monkeypatch.delenv("ECHOTRACK_API_KEY", raising=False)
    service_app.serve(Settings(api_key="s3cret", query_secret="q" * 32, port=8123))
    assert "s3cret" not in "".join(seen["environ"].values())
    assert ("q" * 32) not in "".join(seen["environ"].values())
    assert seen["mode"] == 0o600 and seen["environ"]["ECHOTRACK_PORT"] == "8123"
    assert seen["worker_settings"].api_key.get_secret_value() == "s3cret"
    assert seen["worker_settings"].query_secret.get_secret_value() == "q" * 32
    assert not os.path.exists(seen["environ"]["ECHOTRACK_API_KEY_FILE"])  # removed when the server stops
    assert seen["kwargs"]["ws_max_size"] > Settings().max_text_message_bytes


def test_serve_leaves_a_key_the_user_exported_where_it_is(monkeypatch, restored_environ):
    import uvicorn

    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: None)
    monkeypatch.setenv("ECHOTRACK_API_KEY", "mine")
    monkeypatch.delenv("ECHOTRACK_API_KEY_FILE", raising=False)
    service_app.serve(Settings())
    assert os.environ["ECHOTRACK_API_KEY"] == "mine" and "ECHOTRACK_API_KEY_FILE" not in os.environ


# ---- item 6: safe defaults ------------------------------------------------------------------------------------
def test_an_exposed_bind_needs_a_key_or_the_explicit_opt_out(monkeypatch):
    for name in ("ECHOTRACK_API_KEY", "ECHOTRACK_API_KEY_FILE", "ECHOTRACK_ALLOW_NO_KEY"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ValidationError, match="without an API key"):
        Settings(host="0.0.0.0")
    monkeypatch.setenv("ECHOTRACK_HOST", "0.0.0.0")  # the Docker image's bind
    with pytest.raises(ValidationError, match="ECHOTRACK_ALLOW_NO_KEY"):
        Settings()
    assert Settings(api_key="k").host == "0.0.0.0"
    monkeypatch.setenv("ECHOTRACK_ALLOW_NO_KEY", "1")
    assert Settings().api_key is None
    assert all(map(is_loopback, ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"]))
    assert not any(map(is_loopback, ["0.0.0.0", "::", "10.0.0.1", "example.com"]))


def test_the_cli_refuses_an_exposed_bind_without_a_key(monkeypatch, capsys):
    from echotrack.cli import main

    def serve(*args, **kwargs):
        raise AssertionError("the server was started")

    monkeypatch.setattr(service_app, "serve", serve)
    for name in ("ECHOTRACK_API_KEY", "ECHOTRACK_API_KEY_FILE", "ECHOTRACK_ALLOW_NO_KEY"):
        monkeypatch.delenv(name, raising=False)
    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "without an API key" in capsys.readouterr().err


def test_a_websocket_from_another_origin_is_refused(client):
    with pytest.raises(WebSocketDenialResponse) as denied, \
            client.websocket_connect("/v1/stream", headers={"Origin": "http://evil.example"}):
        pass
    assert denied.value.status_code == 403 and "origin_not_allowed" in denied.value.text
    with client.websocket_connect("/v1/stream", headers={"Origin": "http://testserver"}) as ws:  # its own
        assert ws.receive_json()["type"] == "ready"
    with client.websocket_connect("/v1/stream") as ws:  # no Origin: not a browser
        assert ws.receive_json()["type"] == "ready"
    r = client.post("/v1/queries", files=AUDIO, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and r.json()["error"]["code"] == "origin_not_allowed"


def test_a_websocket_from_another_origin_is_refused_by_a_real_server():
    with serve_in_thread(create_app(Settings(), engine=FakeEngine())) as url:
        with pytest.raises(InvalidStatus) as refused, \
                connect(url.replace("http", "ws") + "/v1/stream", origin="http://evil.example"):
            pass
        assert refused.value.response.status_code == 403


def test_allowed_origins_apply_to_websockets_and_cors_alike(make_client):
    client = make_client(allowed_origins="http://app.example, http://localhost:3000")
    with client.websocket_connect("/v1/stream", headers={"Origin": "http://app.example"}) as ws:
        assert ws.receive_json()["type"] == "ready"
    preflight = client.options("/v1/queries", headers={"Origin": "http://localhost:3000",
                                                       "Access-Control-Request-Method": "POST",
                                                       "Access-Control-Request-Headers": "x-api-key"})
    assert preflight.status_code == 200
    assert preflight.headers["access-control-allow-origin"] == "http://localhost:3000"
    assert client.get("/healthz", headers={"Origin": "http://evil.example"}).status_code == 403
    same = make_client()  # same origin only: no CORS headers at all
    assert "access-control-allow-origin" not in same.get("/healthz", headers={"Origin": "http://testserver"}).headers


def test_docs_and_schema_need_the_key_and_the_page_does_not(make_client):
    client = make_client(api_key="k")
    for path in ("/docs", "/redoc", "/openapi.json"):
        assert client.get(path).status_code == 401, path
        assert client.get(path, headers={"X-API-Key": "k"}).status_code == 200, path
    assert client.get("/").status_code == 200  # the page asks for the key itself


# ---- item 7: query ownership ------------------------------------------------------------------------------------
def test_two_callers_cannot_resolve_or_delete_each_others_queries(tmp_path):
    settings = Settings(api_key="key-a,key-b", query_store_dir=tmp_path / "store")
    with TestClient(create_app(settings, engine=FakeEngine())) as one, \
            TestClient(create_app(settings, engine=FakeEngine())) as other_worker:
        a, b = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
        qid_a = one.post("/v1/queries", files=AUDIO, headers=a).json()["query_id"]
        qid_b = one.post("/v1/queries", files=AUDIO, headers=b).json()["query_id"]
        assert qid_a != qid_b  # the same bytes, two callers, two ids
        assert one.delete(f"/v1/queries/{qid_a}", headers=b).status_code == 404
        assert other_worker.delete(f"/v1/queries/{qid_a}", headers=b).status_code == 404
        with other_worker.websocket_connect(f"/v1/stream?query_id={qid_a}", headers=b) as ws:
            assert ws.receive_json()["code"] == "unknown_query"
        with other_worker.websocket_connect(f"/v1/stream?query_id={qid_a}", headers=a) as ws:
            assert ws.receive_json()["type"] == "query_added"  # any worker resolves it for its caller
        assert other_worker.delete(f"/v1/queries/{qid_a}", headers=a).status_code == 204
        assert one.delete(f"/v1/queries/{qid_b}", headers=b).status_code == 204
        assert one.delete(f"/v1/queries/{qid_a}", headers=a).status_code == 404
        assert one.get("/v1/model", headers={"X-API-Key": "key-c"}).status_code == 401


def test_the_store_secret_is_shared_through_the_store_dir_and_private(tmp_path):
    settings = Settings(query_store_dir=tmp_path / "store")
    first, second = create_app(settings, engine=FakeEngine()), create_app(settings, engine=FakeEngine())
    assert first.state.store.query_id("audio", b"x") == second.state.store.query_id("audio", b"x")
    assert stat.S_IMODE(os.stat(tmp_path / "store" / ".query-secret").st_mode) == 0o600
    alone = create_app(Settings(), engine=FakeEngine())  # no store: a secret of this process
    assert alone.state.store.query_id("audio", b"x") != first.state.store.query_id("audio", b"x")


# ---- item 9: bounded metric labels --------------------------------------------------------------------------------
def test_invented_methods_and_paths_add_no_metric_series(client):
    for i in range(20):
        client.request(f"BREW{i}", "/v1/model")
        client.get(f"/no/such/path/{i}")
    text = client.get("/metrics").text
    series = [line for line in text.splitlines() if line.startswith("echotrack_http_requests_total{")]
    assert not any("BREW" in line or "/no/such" in line for line in series), series
    assert 'method="other",route="/v1/model",status="405"} 20' in text
    assert 'method="GET",route="unmatched",status="404"} 20' in text
    assert len(series) <= 3
