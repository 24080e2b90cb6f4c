"""The client library (sync and async) and the command-line client against a real uvicorn server on
loopback, serving the fake engine (service/testing.py)."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from clients import cli
from clients.client import AsyncEchoTrackClient, EchoTrackClient, ServiceError
from clients.render import draw_tracks, track_colour
from service.app import create_app
from service.settings import Settings
from service.testing import RED, FakeEngine, frame_bytes, serve_in_thread, wav_bytes


@pytest.fixture(scope="module")
def server():
    app = create_app(Settings(max_streams=2, retry_after_s=5, api_key="k"), engine=FakeEngine())
    with serve_in_thread(app) as url:
        yield url


def _red_frame(t: int) -> np.ndarray:
    rgb = np.full((64, 96, 3), 128, np.uint8)
    rgb[10:30, 4 * t : 4 * t + 20] = RED
    return rgb


def test_sync_client(server):
    with EchoTrackClient(server, api_key="k") as client:
        assert client.health() == {"status": "ok"} and client.ready()
        assert client.model()["config_name"] == "tiny"
        query = client.create_query(wav_bytes(1.0))
        assert query.duration_s == pytest.approx(1.0)
        with client.stream([query.query_id]) as stream:
            assert stream.query_ids == [query.query_id]
            for t in range(3):
                stream.send_frame(_red_frame(t))  # arrays are sent as JPEG
                msg = stream.receive()
                assert msg["frame"] == t and msg["results"][query.query_id][0]["track_id"] == 1
            assert list(stream.end())[-1]["type"] == "end"
        with pytest.raises(ServiceError) as err:
            client.create_query(b"not audio")
        assert err.value.status == 415 and err.value.code == "audio_decode"
        client.delete_query(query.query_id)
        assert "echotrack_frames_total" in client.metrics()
    with EchoTrackClient(server) as anonymous, pytest.raises(ServiceError) as err:
        anonymous.model()
    assert err.value.status == 401


def test_stream_refused_when_full(server):
    with EchoTrackClient(server, api_key="k") as client:
        with client.stream() as a, client.stream() as b:
            assert a.query_ids == b.query_ids == []
            with pytest.raises(ServiceError) as err:
                client.stream()
        assert err.value.status == 503 and err.value.retry_after_s == 5 and err.value.code == "too_many_streams"


def test_async_client_with_query_in_band(server):
    async def main() -> list[dict]:
        async with AsyncEchoTrackClient(server, api_key="k") as client:
            assert (await client.health())["status"] == "ok"
            stream = await client.stream(audio=wav_bytes(1.0))
            async with stream:
                (query_id,) = stream.query_ids
                tracks = []
                for t in range(2):  # lock-step: send, await the result (no backpressure drops)
                    await stream.send_frame(frame_bytes({RED: (t, 0, t + 8, 8)}))
                    tracks.append(await stream.receive())
                end = [m async for m in stream.end()]
                assert end == [{"type": "end", "frames": 2, "processed": 2, "dropped": 0}]
                return tracks, query_id

    tracks, query_id = asyncio.run(main())
    assert [m["results"][query_id][0]["box_xyxy"] for m in tracks] == [[0, 0, 8, 8], [1, 0, 9, 8]]


def test_cli_writes_json_mot_and_mp4(server, tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    for t in range(4):
        cv2.imwrite(str(tmp_path / "frames" / f"{t:06d}.png"), cv2.cvtColor(_red_frame(t), cv2.COLOR_RGB2BGR))
    (tmp_path / "q.wav").write_bytes(wav_bytes(1.0))
    rc = cli.main(["--server", server, "--api-key", "k", "--audio", str(tmp_path / "q.wav"),
                   "--frames", str(tmp_path / "frames"), "--json", str(tmp_path / "t.json"),
                   "--mot", str(tmp_path / "t.txt"), "--mp4", str(tmp_path / "t.mp4")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "frame 3:" in out and "annotated video" in out
    frames = json.loads((tmp_path / "t.json").read_text())["frames"]
    assert len(frames) == 4
    mot = (tmp_path / "t.txt").read_text().splitlines()
    assert mot[0] == "1,1,0.00,10.00,20.00,20.00,1,1,1"  # PNG frames: exact boxes
    capture = cv2.VideoCapture(str(tmp_path / "t.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    capture.release()
    assert cli.main(["--server", server, "--api-key", "k", "--frames", str(tmp_path / "frames")]) == 2


def test_draw_tracks_paints_the_box_in_the_track_colour():
    rgb = np.zeros((40, 60, 3), np.uint8)
    out = draw_tracks(rgb, {"q": [{"track_id": 7, "box_xyxy": [10, 10, 30, 30], "score": 0.9, "refer_score": 0.8}]})
    assert tuple(out[20, 10]) == track_colour(7) and tuple(out[20, 20]) == (0, 0, 0)
    assert rgb.sum() == 0  # the input is not modified
