"""The WebSocket stream on the fake engine: tracking through frames, controls, per-stream state,
the spoken (or, on a text-mode model, written) query as a message, and backpressure (drops reported,
newest frame processed); end to end on real exported tiny models."""

from __future__ import annotations

import base64
import json

import pytest

from service.testing import BLUE, GREEN, RED, frame_bytes, wav_bytes


def _receive_until(ws, kind: str) -> list[dict]:
    messages = []
    while True:
        messages.append(ws.receive_json())
        if messages[-1]["type"] == kind:
            return messages


def test_tracks_two_queries_with_stable_ids(client, post_query):
    red, green = post_query(client, 1.0), post_query(client, 1.1)
    with client.websocket_connect(f"/v1/stream?query_id={red}&query_id={green}") as ws:
        assert [m["type"] for m in _receive_until(ws, "ready")] == ["query_added", "query_added", "ready"]
        seen = []
        for t in range(4):  # red moves; green present in frames 0-1, gone in 2, back in 3
            boxes = {RED: (5 + 3 * t, 10, 25 + 3 * t, 30)}
            if t != 2:
                boxes[GREEN] = (60, 40, 80, 60)
            ws.send_bytes(frame_bytes(boxes, ext=".png"))
            msg = ws.receive_json()
            assert msg["type"] == "tracks" and msg["frame"] == t and msg["dropped"] == []
            assert msg["results"][red][0]["box_xyxy"] == [5 + 3 * t, 10, 25 + 3 * t, 30]
            assert set(msg["timings_ms"]) == {"preprocess", "backbone", "fusion", "decoder", "lifecycle"}
            assert msg["latency_ms"] >= 0
            seen.append({q: [tr["track_id"] for tr in msg["results"][q]] for q in (red, green)})
        assert [s[red] for s in seen] == [[1]] * 4  # one red object, one ID throughout
        assert [s[green] for s in seen] == [[2], [2], [], [3]]  # gone and back: a new ID from the same counter
        ws.send_text(json.dumps({"type": "end"}))
        end = ws.receive_json()
        assert end == {"type": "end", "frames": 4, "processed": 4, "dropped": 0}


def test_controls_and_query_in_band(client, post_query):
    with client.websocket_connect("/v1/stream") as ws:
        assert ws.receive_json()["query_ids"] == []
        ws.send_text(json.dumps({"type": "query", "audio_b64": base64.b64encode(wav_bytes(1.2)).decode()}))
        added = ws.receive_json()
        assert added["type"] == "query_added" and abs(added["duration_s"] - 1.2) < 1e-3
        blue = added["query_id"]
        ws.send_bytes(frame_bytes({BLUE: (0, 0, 4, 4)}, ext=".jpg"))
        assert ws.receive_json()["results"][blue][0]["track_id"] == 1
        ws.send_text(json.dumps({"type": "reset"}))
        assert ws.receive_json() == {"type": "reset"}
        ws.send_bytes(frame_bytes({BLUE: (0, 0, 4, 4)}))
        assert ws.receive_json()["results"][blue][0]["track_id"] == 1  # counter restarted
        red = post_query(client, 1.0)
        ws.send_text(json.dumps({"type": "add_query", "query_id": red}))
        assert ws.receive_json()["query_id"] == red
        ws.send_text(json.dumps({"type": "remove_query", "query_id": blue}))
        assert ws.receive_json() == {"type": "query_removed", "query_id": blue}
        ws.send_bytes(frame_bytes({RED: (1, 1, 5, 5), BLUE: (10, 10, 20, 20)}))
        assert set(ws.receive_json()["results"]) == {red}


def test_text_query_in_band_on_a_text_model(text_client, post_text_query):
    """A stream on a text-mode model carries its written query itself; it gets the POSTed query's id."""
    red = post_text_query(text_client, "the red cars")
    with text_client.websocket_connect("/v1/stream") as ws:
        assert ws.receive_json()["query_ids"] == []
        ws.send_text(json.dumps({"type": "query", "text": "the red cars"}))
        assert ws.receive_json() == {"type": "query_added", "query_id": red, "duration_s": None}
        ws.send_text(json.dumps({"type": "query", "text": "a green van"}))
        green = ws.receive_json()["query_id"]
        ws.send_bytes(frame_bytes({RED: (0, 0, 4, 4), GREEN: (10, 10, 20, 20)}))
        results = ws.receive_json()["results"]
        assert results[red][0]["box_xyxy"] == [0, 0, 4, 4] and results[green][0]["box_xyxy"] == [10, 10, 20, 20]
        assert results[red][0]["track_id"] != results[green][0]["track_id"]


def test_streams_are_independent(client, post_query):
    red = post_query(client, 1.0)
    with client.websocket_connect(f"/v1/stream?query_id={red}") as a, \
            client.websocket_connect(f"/v1/stream?query_id={red}") as b:
        _receive_until(a, "ready"), _receive_until(b, "ready")
        ids_a = []
        for boxes in ({RED: (0, 0, 5, 5)}, {}, {RED: (0, 0, 5, 5)}):  # lock-step: nothing dropped
            a.send_bytes(frame_bytes(boxes))
            ids_a.append(a.receive_json()["results"][red])
        assert [[t["track_id"] for t in r] for r in ids_a] == [[1], [], [2]]
        a.send_bytes(b"garbage")  # a's error does not reach b
        assert a.receive_json()["code"] == "frame_decode"
        b.send_bytes(frame_bytes({RED: (0, 0, 5, 5)}))
        msg = b.receive_json()
        assert msg["frame"] == 0 and msg["results"][red][0]["track_id"] == 1  # b's own counter


def test_backpressure_drops_old_frames_and_keeps_the_newest(make_client, post_query):
    client = make_client(delay_s=0.05)
    red = post_query(client, 1.0)
    n = 40
    with client.websocket_connect(f"/v1/stream?query_id={red}") as ws:
        _receive_until(ws, "ready")
        for t in range(n):  # far faster than 20 frames/s
            ws.send_bytes(frame_bytes({RED: (t, 0, t + 10, 10)}))
        ws.send_text(json.dumps({"type": "end"}))
        messages = _receive_until(ws, "end")
    tracks = [m for m in messages if m["type"] == "tracks"]
    processed = [m["frame"] for m in tracks]
    dropped = [i for m in tracks for i in m["dropped"]]
    assert len(processed) < n / 2  # most frames were skipped
    assert sorted(processed + dropped) == list(range(n))  # every frame is either processed or reported
    assert processed[-1] == n - 1  # the newest frame is processed
    assert processed == sorted(processed)
    for m in tracks:  # each result belongs to its own frame
        assert m["results"][red][0]["box_xyxy"][0] == m["frame"]
    assert messages[-1] == {"type": "end", "frames": n, "processed": len(processed), "dropped": len(dropped)}
    metrics = client.get("/metrics").text
    assert f"echotrack_dropped_frames_total {len(dropped)}" in metrics


def test_load_script_against_a_live_server():
    """scripts/load_test.py for a few seconds against uvicorn on a free loopback port."""
    import asyncio
    import os

    import load_test  # scripts/load_test.py
    from service.app import create_app
    from service.settings import Settings
    from service.testing import FakeEngine, serve_in_thread

    with serve_in_thread(create_app(Settings(max_streams=4), engine=FakeEngine(delay_s=0.005))) as url:
        report = asyncio.run(load_test.run_load(url, wav_bytes(1.0), streams=2, frames=15, timeout_s=10,
                                                size_hw=(64, 96), pid=os.getpid(), rss_every_s=0.05))
        pytest.raises(ValueError, asyncio.run, load_test.run_load("http://10.0.0.1:8000", b"", 1, 1))
    assert report["sent"] == report["processed"] == 30 and report["dropped"] == 0 and report["errors"] == 0
    assert 0 < report["client_latency_ms"]["p50"] <= report["client_latency_ms"]["p99"]
    assert report["rss_mb"]["samples"] and report["rss_mb"]["peak"] > 0


def test_load_script_keeps_every_run_of_a_repeated_stream_count(tmp_path):
    """``--streams 1,1`` (the memory check runs 8,8): both runs' reports are in ``--out``, none overwritten."""
    import json

    import load_test  # scripts/load_test.py

    out = tmp_path / "load.json"
    assert load_test.main(["--fake", "--streams", "1,1,2", "--frames", "3", "--size", "32x48",
                           "--fake-delay-s", "0", "--out", str(out)]) == 0
    reports = json.loads(out.read_text())
    assert [k for k in reports if k.startswith("streams_")] == ["streams_1", "streams_1_run2", "streams_2"]
    assert [reports[k]["processed"] for k in ("streams_1", "streams_1_run2", "streams_2")] == [3, 3, 6]


# ---- end to end on a real exported (untrained, tiny) model --------------------------------------------
@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory, tiny_audio_export, export_under_config):
    """The session's tiny exported model (tests/conftest.py) with thresholds at 0, so that the untrained
    model's queries all become tracks (the tracks are not meaningful; the protocol and the ID bookkeeping
    are), and a 4-frame Echo-Synth clip with its spoken expression."""
    from model.data.synth import generate

    root = tmp_path_factory.mktemp("e2e")
    cfg = tiny_audio_export.cfg.replace(**{"tracker.det_threshold": 0.0, "tracker.keep_threshold": 0.0,
                                           "tracker.refer_threshold": 0.0, "tracker.max_tracks": 4})
    export = export_under_config(tiny_audio_export, cfg, root / "model")
    generate(root / "synth", num_videos=1, num_frames=4, seed=1, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    return export.dir, root / "synth"


@pytest.mark.slow
def test_end_to_end_stream_of_an_echo_synth_clip(tiny_export):
    from fastapi.testclient import TestClient

    from echotrack.demo import find_clip
    from service.app import create_app
    from service.settings import Settings

    model_dir, synth = tiny_export
    clip = find_clip(synth)
    with TestClient(create_app(Settings(model_dir=model_dir, threads=1))) as client:  # the real Engine
        assert client.get("/v1/model").json()["config_name"] == "tiny"
        r = client.post("/v1/queries", files={"audio": ("q.wav", clip.audio_path.read_bytes(), "audio/wav")})
        assert r.status_code == 201, r.text
        qid = r.json()["query_id"]
        with client.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            _receive_until(ws, "ready")
            ids_per_frame = []
            for t, path in enumerate(clip.frame_paths):
                ws.send_bytes(path.read_bytes())
                msg = ws.receive_json()
                assert msg["type"] == "tracks" and msg["frame"] == t, msg
                assert set(msg["timings_ms"]) == {"preprocess", "backbone", "fusion", "decoder", "lifecycle"}
                tracks = msg["results"][qid]
                assert 1 <= len(tracks) <= 4
                for tr in tracks:
                    x0, y0, x1, y1 = tr["box_xyxy"]
                    assert -1 <= x0 <= x1 <= 97 and -1 <= y0 <= y1 <= 65  # pixels of the 96x64 frame
                ids_per_frame.append([tr["track_id"] for tr in tracks])
            assert ids_per_frame[0] == [1, 2, 3, 4]  # born with fresh IDs, in score order
            assert all(ids == ids_per_frame[0] for ids in ids_per_frame)  # keep threshold 0: kept with their IDs
            ws.send_bytes(b"not an image")
            assert ws.receive_json()["code"] == "frame_decode"
            ws.send_text(json.dumps({"type": "end"}))
            assert _receive_until(ws, "end")[-1]["processed"] == len(clip.frame_paths)


@pytest.mark.slow
def test_demo_writes_mp4_and_json(tiny_export, tmp_path):
    import av

    from echotrack.cli.demo import run_demo
    from echotrack.wire import TracksFile

    model_dir, synth = tiny_export
    result = run_demo(model_dir, synth, tmp_path / "out", threads=1)
    assert result.num_frames == 4 and result.sentence
    body = TracksFile.model_validate_json(result.tracks_path.read_text())
    (query,) = body.queries
    assert query.kind == "audio" and query.sentence == result.sentence
    assert len(body.frames) == 4 and body.frames[0].results[query.query_id]
    with av.open(str(result.video_path)) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        assert sum(1 for _ in container.decode(video=0)) == 4


@pytest.mark.slow
def test_end_to_end_text_query_on_an_exported_text_model(tiny_text_export):
    """The real Engine on the tiny text-mode export (tests/conftest.py): POST a sentence, stream the
    Echo-Synth frames with it, get the tracks the engine computes for it; audio is refused."""
    import cv2
    from fastapi.testclient import TestClient

    from echotrack.engine import Engine
    from service.app import create_app
    from service.settings import Settings

    sentence = tiny_text_export.sentences[0]
    reference = Engine(tiny_text_export.dir, threads=1).new_stream()
    with TestClient(create_app(Settings(model_dir=tiny_text_export.dir, threads=1))) as client:
        info = client.get("/v1/model").json()
        assert info["query_kind"] == "text" and info["manifest"]["query"]["tokenizer"]["kind"] == "byte"
        r = client.post("/v1/queries", data={"text": sentence})
        assert r.status_code == 201 and r.json()["duration_s"] is None, r.text
        qid = r.json()["query_id"]
        reference.add_query(qid, client.app.state.engine.encode_text(sentence))
        r = client.post("/v1/queries", files={"audio": ("q.wav", wav_bytes(1.0), "audio/wav")})
        assert r.status_code == 422 and r.json()["error"]["code"] == "wrong_query_kind"
        with client.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            _receive_until(ws, "ready")
            num_tracks = 0
            for t, rgb in enumerate(tiny_text_export.frames):
                ws.send_bytes(cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes())  # lossless
                msg = ws.receive_json()
                assert msg["type"] == "tracks" and msg["frame"] == t, msg
                want = reference.step(rgb).results[qid]
                assert [tr["track_id"] for tr in msg["results"][qid]] == [r.track_id for r in want]
                num_tracks += len(want)
            assert num_tracks >= 1  # the stream returned tracks
            ws.send_text(json.dumps({"type": "end"}))
            assert _receive_until(ws, "end")[-1]["processed"] == len(tiny_text_export.frames)


def test_boxes_reaching_beyond_the_frame_are_clipped_to_it(make_client, post_query):
    """The fake model widens each box by half its size on every side: a box at the corner reaches beyond
    the frame, and the stream reports it clipped to the 96x64 frame."""
    client = make_client(grow=0.5)
    red = post_query(client, 1.0)
    with client.websocket_connect(f"/v1/stream?query_id={red}") as ws:
        _receive_until(ws, "ready")
        ws.send_bytes(frame_bytes({RED: (0, 0, 20, 20)}))  # grown: [-10, -10, 30, 30]
        assert ws.receive_json()["results"][red][0]["box_xyxy"] == [0, 0, 30, 30]
        ws.send_bytes(frame_bytes({RED: (76, 44, 96, 64)}))  # grown: [66, 34, 106, 74]
        assert ws.receive_json()["results"][red][0]["box_xyxy"] == [66, 34, 96, 64]
        ws.send_bytes(frame_bytes({RED: (30, 20, 50, 40)}))  # inside: unchanged
        assert ws.receive_json()["results"][red][0]["box_xyxy"] == [20, 10, 60, 50]
