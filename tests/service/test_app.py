"""HTTP API of the service on the fake engine: queries (spoken, and written on a text-mode model),
health, metrics, model, /v1/track, API key, replicas sharing a query store, and the Prometheus text
format."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from echotrack.models import resolve_model_dir
from service.app import create_app
from service.settings import Settings
from service.testing import BLUE, GREEN, RED, FakeEngine, frame_bytes, wav_bytes

HEIGHT, WIDTH = 64, 96


def test_health_ready_model(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    info = client.get("/v1/model").json()
    assert info["config_name"] == "tiny" and info["query_kind"] == "hubert"
    assert info["tracker"]["det_threshold"] == pytest.approx(0.7)


def test_query_id_is_a_keyed_content_hash_and_delete(client):
    audio = wav_bytes(1.0, rate=44100)
    r = client.post("/v1/queries", files={"audio": ("q.wav", audio, "audio/wav")})
    assert r.status_code == 201
    assert r.json() == {"query_id": client.app.state.store.query_id("audio", audio),
                        "duration_s": pytest.approx(1.0, abs=1e-3)}
    assert r.json()["query_id"] != hashlib.sha256(b"audio\0" + audio).hexdigest()  # needs the server's secret
    again = client.post("/v1/queries", files={"audio": ("other-name.wav", audio, "audio/wav")})
    assert again.json()["query_id"] == r.json()["query_id"]
    assert client.delete(f"/v1/queries/{r.json()['query_id']}").status_code == 204
    assert client.delete(f"/v1/queries/{r.json()['query_id']}").status_code == 404


def test_text_queries_on_a_text_model(text_client, tmp_path):
    """POST a written query (form field, urlencoded or multipart): a keyed content hash with a kind prefix,
    no duration; a stream with it tracks what the sentence names; /v1/model says the query kind."""
    info = text_client.get("/v1/model").json()
    assert info["query_kind"] == "text" and info["max_text_tokens"] == 32
    sentence = "the red car on the left"
    r = text_client.post("/v1/queries", data={"text": sentence})
    assert r.status_code == 201, r.text
    qid = r.json()["query_id"]
    store = text_client.app.state.store
    assert r.json() == {"query_id": store.query_id("text", sentence.encode()), "duration_s": None}
    assert qid != store.query_id("audio", sentence.encode())  # the same bytes as audio differ
    multipart = text_client.post("/v1/queries", files={"text": (None, sentence)})  # a multipart form field
    assert multipart.status_code == 201 and multipart.json()["query_id"] == qid
    with text_client.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
        assert ws.receive_json() == {"type": "query_added", "query_id": qid, "duration_s": None}
        assert ws.receive_json()["query_ids"] == [qid]
        ws.send_bytes(frame_bytes({RED: (10, 10, 20, 30), GREEN: (40, 10, 50, 30)}))
        msg = ws.receive_json()
        assert msg["type"] == "tracks" and [t["box_xyxy"] for t in msg["results"][qid]] == [[10, 10, 20, 30]]
    rgb = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    rgb[20:40, 60:80] = GREEN
    _video(tmp_path / "v.avi", [rgb] * 2)
    r = text_client.post("/v1/track", files={"video": ("v.avi", (tmp_path / "v.avi").read_bytes(), "video/x-msvideo")},
                         data={"text": "green cars"})
    assert r.status_code == 200, r.text
    assert r.json()["duration_s"] is None and all(len(f["tracks"]) == 1 for f in r.json()["frames"])
    assert text_client.delete(f"/v1/queries/{qid}").status_code == 204


def test_flac_and_ogg_queries(client):
    for fmt in ("FLAC", "OGG"):
        r = client.post("/v1/queries", files={"audio": (f"q.{fmt.lower()}", wav_bytes(1.1, 16000, fmt), "audio/x")})
        assert r.status_code == 201, (fmt, r.text)
        assert r.json()["duration_s"] == pytest.approx(1.1, abs=0.01)


def _video(path, frames: list[np.ndarray], fps: float = 10.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (WIDTH, HEIGHT))
    for rgb in frames:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()


def test_track_video_json_and_mot(client, tmp_path, post_query):
    frames = []
    for t in range(5):  # a red box moving right by 4 px a frame
        rgb = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
        rgb[20:40, 10 + 4 * t : 30 + 4 * t] = RED
        frames.append(rgb)
    _video(tmp_path / "v.avi", frames)
    files = {"video": ("v.avi", (tmp_path / "v.avi").read_bytes(), "video/x-msvideo"),
             "audio": ("q.wav", wav_bytes(1.0), "audio/wav")}
    r = client.post("/v1/track", files=files)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["num_frames"] == 5 and (body["width"], body["height"]) == (WIDTH, HEIGHT)
    ids = {f["tracks"][0]["track_id"] for f in body["frames"]}
    assert ids == {1}  # one object, one stable ID
    for t, f in enumerate(body["frames"]):  # MJPG is lossy: boxes within a pixel or two
        np.testing.assert_allclose(f["tracks"][0]["box_xyxy"], [10 + 4 * t, 20, 30 + 4 * t, 40], atol=2)
    mot = client.post("/v1/track?format=mot", files=files)
    lines = mot.text.strip().splitlines()
    assert len(lines) == 5 and lines[0].startswith("1,1,") and lines[0].endswith(",1,1,1")
    # by query_id instead of audio
    qid = post_query(client, 1.1)  # green: nothing in this video
    r = client.post("/v1/track", files={"video": files["video"]}, data={"query_id": qid})
    assert r.status_code == 200 and all(f["tracks"] == [] for f in r.json()["frames"])


def test_track_video_clips_boxes_to_the_frame(make_client, tmp_path):
    """A box the (fake) model puts partly outside the frame comes back clipped to it, in JSON and MOT."""
    client = make_client(grow=0.5)  # boxes widened by half their size on every side
    rgb = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    rgb[0:20, 76:96] = RED  # top-right corner: grown to about [66, -10, 106, 30]
    _video(tmp_path / "v.avi", [rgb] * 2)
    files = {"video": ("v.avi", (tmp_path / "v.avi").read_bytes(), "video/x-msvideo"),
             "audio": ("q.wav", wav_bytes(1.0), "audio/wav")}
    body = client.post("/v1/track", files=files).json()
    for frame in body["frames"]:
        x0, y0, x1, y1 = frame["tracks"][0]["box_xyxy"]
        assert y0 == 0 and x1 == WIDTH and 60 <= x0 < x1 and 0 < y1 <= HEIGHT
    for line in client.post("/v1/track?format=mot", files=files).text.splitlines():
        _, _, x, y, w, h, *_ = map(float, line.split(","))
        assert y == 0 and x + w == WIDTH


def test_metrics_exposition(client, post_query):
    post_query(client)
    with client.websocket_connect("/v1/stream") as ws:
        ws.receive_json()  # ready
        ws.send_bytes(frame_bytes({GREEN: (0, 0, 8, 8)}))
        assert ws.receive_json()["type"] == "tracks"
    text = client.get("/metrics").text
    assert 'echotrack_http_requests_total{method="POST",route="/v1/queries",status="201"} 1' in text
    assert 'echotrack_frames_total{outcome="processed"} 1' in text
    assert 'echotrack_stage_latency_seconds_count{stage="backbone"} 1' in text
    assert "echotrack_active_sessions 0" in text
    # every sample line is "name{labels} value" with a float value
    for line in text.splitlines():
        if line and not line.startswith("#"):
            float(line.rsplit(" ", 1)[1].replace("+Inf", "inf"))


def test_api_key(make_client):
    client = make_client(api_key="s3cret")
    assert client.get("/healthz").status_code == 200
    assert client.get("/v1/model").status_code == 401
    assert client.get("/v1/model", headers={"X-API-Key": "wrong"}).status_code == 401
    assert client.get("/v1/model", headers={"X-API-Key": "s3cret"}).status_code == 200
    r = client.post("/v1/queries", files={"audio": ("q.wav", wav_bytes(1.0), "audio/wav")})
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    from starlette.testclient import WebSocketDenialResponse

    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect("/v1/stream"):
        pass
    assert denied.value.status_code == 401
    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect("/v1/stream?api_key=s3cret"):
        pass  # never in the URL: it would be in every access log
    assert denied.value.status_code == 401
    assert client.get("/v1/model?api_key=s3cret").status_code == 401
    with client.websocket_connect("/v1/stream", headers={"X-API-Key": "s3cret"}) as ws:
        assert ws.receive_json()["type"] == "ready"


def test_replicas_share_the_query_store(tmp_path, post_query):
    """Two app instances (two workers or replicas) with one store directory: an id made on one
    resolves on the other, which re-encodes it; a delete on one is seen by the other."""
    from fastapi.testclient import TestClient

    settings = Settings(query_store_dir=tmp_path / "store")
    a = TestClient(create_app(settings, engine=FakeEngine()))
    b = TestClient(create_app(settings, engine=FakeEngine()))
    with a, b:
        qid = post_query(a, 1.0)
        with b.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            assert ws.receive_json() == {"type": "query_added", "query_id": qid, "duration_s": pytest.approx(1.0)}
            assert ws.receive_json()["query_ids"] == [qid]
            ws.send_bytes(frame_bytes({RED: (10, 10, 20, 30)}))
            assert ws.receive_json()["results"][qid][0]["box_xyxy"] == [10, 10, 20, 30]
        assert b.app.state.store.misses == 1
        assert b.delete(f"/v1/queries/{qid}").status_code == 204
        with a.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            assert ws.receive_json()["code"] == "unknown_query"


def test_replicas_share_text_queries(tmp_path, post_text_query):
    from fastapi.testclient import TestClient

    settings = Settings(query_store_dir=tmp_path / "store")
    a = TestClient(create_app(settings, engine=FakeEngine(query_kind="text")))
    b = TestClient(create_app(settings, engine=FakeEngine(query_kind="text")))
    with a, b:
        qid = post_text_query(a, "blue vans")
        assert (tmp_path / "store" / f"{qid}.text").read_text() == "blue vans"
        with b.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            assert ws.receive_json() == {"type": "query_added", "query_id": qid, "duration_s": None}
            ws.receive_json()  # ready
            ws.send_bytes(frame_bytes({BLUE: (10, 10, 20, 30)}))
            assert ws.receive_json()["results"][qid][0]["box_xyxy"] == [10, 10, 20, 30]
        assert b.app.state.store.misses == 1  # re-encoded from the .text file
        assert b.delete(f"/v1/queries/{qid}").status_code == 204
        assert not (tmp_path / "store" / f"{qid}.text").exists()
        with a.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            assert ws.receive_json()["code"] == "unknown_query"


def test_missing_model_dir_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        resolve_model_dir(tmp_path)


def test_openapi_documents_the_api(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/queries", "/v1/queries/{query_id}", "/v1/track", "/healthz", "/readyz", "/metrics",
            "/v1/model"} <= set(paths)
    assert "201" in paths["/v1/queries"]["post"]["responses"]
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    body = paths["/v1/queries"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"]
    fields = schemas[body.rsplit("/", 1)[1]]["properties"]
    assert {"audio", "text"} <= set(fields) and "text mode" in fields["text"]["description"]
    assert "null for a written one" in schemas["QueryCreated"]["properties"]["duration_s"]["description"]



# ---- property-based: requests generated from the OpenAPI schema must never get a 5xx ----------------
try:
    import schemathesis
except ImportError:  # optional dev dependency
    schemathesis = None

if schemathesis is not None:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from schemathesis import GenerationMode
    from schemathesis.checks import not_a_server_error

    def _operations(app, path_regex: str | None = None) -> list:
        """Every operation of ``app``'s schema with valid requests, and those with a body or a query string
        with invalid ones too (a path-only string parameter has no invalid value): one pytest item each.
        (``schema.parametrize()`` reports its operations as subtests of one item, and under pytest-xdist,
        which runs this suite, that item ran only the first operation.)"""
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        if path_regex is not None:
            schema = schema.include(path_regex=path_regex)
        operations = [result.ok() for result in schema.get_all_operations()]
        return [pytest.param(op, mode, id=f"{op.label}-{mode.value}") for op in operations for mode in GenerationMode
                if mode is GenerationMode.POSITIVE or len(op.body) or len(op.query)]

    _OPERATIONS = _operations(create_app(Settings(), engine=FakeEngine()))
    _TEXT_OPERATIONS = _operations(create_app(Settings(), engine=FakeEngine(query_kind="text")),
                                   "^/v1/(queries|track)")

    def test_the_schema_tests_cover_every_operation():
        assert {p.values[0].label for p in _OPERATIONS} == {
            "GET /healthz", "GET /readyz", "GET /metrics", "GET /v1/model", "POST /v1/queries",
            "DELETE /v1/queries/{query_id}", "POST /v1/track"}
        negative = {p.values[0].label for p in _OPERATIONS + _TEXT_OPERATIONS if p.values[1] is GenerationMode.NEGATIVE}
        assert negative == {"POST /v1/queries", "POST /v1/track"}
        assert len(_OPERATIONS) == 7 + 2 and len(_TEXT_OPERATIONS) == 3 + 2

    @pytest.mark.parametrize(("operation", "mode"), _OPERATIONS)
    @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(data=st.data())
    def test_schemathesis_finds_no_server_error(operation, mode, data):
        data.draw(operation.as_strategy(mode)).call_and_validate(checks=[not_a_server_error])

    @pytest.mark.parametrize(("operation", "mode"), _TEXT_OPERATIONS)
    @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(data=st.data())
    def test_schemathesis_finds_no_server_error_on_a_text_model(operation, mode, data):
        data.draw(operation.as_strategy(mode)).call_and_validate(checks=[not_a_server_error])
