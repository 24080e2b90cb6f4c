"""The client library (sync and async) and the command-line client against a real uvicorn server on
loopback, serving the fake engine (service/testing.py), spoken and (text-mode model) written queries."""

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
from service.testing import GREEN, RED, FakeEngine, frame_bytes, serve_in_thread, wav_bytes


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


@pytest.fixture(scope="module")
def text_server():
    """A server on a fake text-mode model: written queries refer to the colour they name."""
    with serve_in_thread(create_app(Settings(), engine=FakeEngine(query_kind="text"))) as url:
        yield url


def test_text_queries_sync_async_and_cli(text_server, tmp_path, capsys):
    with EchoTrackClient(text_server) as client:
        assert client.model()["query_kind"] == "text"
        query = client.create_text_query("the red car")
        assert query.duration_s is None and len(query.query_id) == 64
        with client.stream([query.query_id]) as stream:
            stream.send_frame(frame_bytes({RED: (2, 3, 12, 13)}))
            assert stream.receive()["results"][query.query_id][0]["box_xyxy"] == [2, 3, 12, 13]
            list(stream.end())
        with client.stream(text="the red car") as stream:  # in-band: the same content-hash id
            assert stream.query_ids == [query.query_id]
        with pytest.raises(ServiceError) as err:
            client.create_text_query(" ")
        assert err.value.status == 422 and err.value.code == "text_empty"
        with pytest.raises(ServiceError) as err:
            client.create_query(wav_bytes(1.0))
        assert err.value.code == "wrong_query_kind"
        with pytest.raises(ServiceError) as err:  # the in-band query's error, raised while opening
            client.stream(audio=wav_bytes(1.0))
        assert err.value.code == "wrong_query_kind"

    async def main() -> tuple[str, dict]:
        async with AsyncEchoTrackClient(text_server) as client:
            created = await client.create_text_query("a green van")
            stream = await client.stream(text="a green van")
            async with stream:
                assert stream.query_ids == [created.query_id]
                await stream.send_frame(frame_bytes({GREEN: (0, 0, 8, 8)}))
                return created.query_id, await stream.receive()

    query_id, message = asyncio.run(main())
    assert message["results"][query_id][0]["box_xyxy"] == [0, 0, 8, 8]

    (tmp_path / "frames").mkdir()
    for t in range(2):
        cv2.imwrite(str(tmp_path / "frames" / f"{t:06d}.png"), cv2.cvtColor(_red_frame(t), cv2.COLOR_RGB2BGR))
    assert cli.main(["--server", text_server, "--text", "the red car", "--frames", str(tmp_path / "frames"),
                     "--mot", str(tmp_path / "t.txt")]) == 0
    assert (tmp_path / "t.txt").read_text().splitlines()[0] == "1,1,0.00,10.00,20.00,20.00,1,1,1"
    with pytest.raises(SystemExit):  # --audio and --text exclude each other
        cli.build_parser().parse_args(["--audio", "q.wav", "--text", "red", "--frames", "f"])
    capsys.readouterr()


def test_draw_tracks_paints_the_box_in_the_track_colour():
    rgb = np.zeros((40, 60, 3), np.uint8)
    out = draw_tracks(rgb, {"q": [{"track_id": 7, "box_xyxy": [10, 10, 30, 30], "score": 0.9, "refer_score": 0.8}]})
    assert tuple(out[20, 10]) == track_colour(7) and tuple(out[20, 20]) == (0, 0, 0)
    assert rgb.sum() == 0  # the input is not modified
