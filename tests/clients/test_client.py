"""The client library (sync and async) and the command-line client against a real uvicorn server on
loopback, serving the fake engine (service/testing.py), spoken and (text-mode model) written queries; what
the command-line client writes and prints (help, an unreachable server); the drawing and the MP4 writer."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import av
import cv2
import numpy as np
import pytest

from clients import cli
from clients.client import AsyncEchoTrackClient, EchoTrackClient, ServiceError, Stream, UnreachableError
from clients.render import VideoWriter, draw_tracks, track_colour
from echotrack.wire import TracksFile
from service.app import create_app
from service.settings import Settings
from service.testing import GREEN, RED, FakeEngine, frame_bytes, free_port, serve_in_thread, wav_bytes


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
    tracks = TracksFile.model_validate_json((tmp_path / "t.json").read_text())
    (query,) = tracks.queries
    assert query.kind == "audio" and query.audio == str(tmp_path / "q.wav") and query.duration_s == pytest.approx(1.0)
    assert [f.file for f in tracks.frames] == [f"{t:06d}.png" for t in range(4)]
    assert tracks.frames[1].results[query.query_id][0].box_xyxy == [4, 10, 24, 30]
    mot = (tmp_path / "t.txt").read_text().splitlines()
    assert mot[0] == "1,1,0.00,10.00,20.00,20.00,1,1,1"  # PNG frames: exact boxes
    with av.open(str(tmp_path / "t.mp4")) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        assert sum(1 for _ in container.decode(video=0)) == 4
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


# ---- the command-line client as a new user meets it ------------------------------------------------------
def _png_folder(root, frames: int = 2):
    root.mkdir()
    for t in range(frames):
        cv2.imwrite(str(root / f"{t:06d}.png"), cv2.cvtColor(_red_frame(t), cv2.COLOR_RGB2BGR))
    return root


def test_cli_without_a_server_says_so_in_one_line(tmp_path, capsys):
    frames = _png_folder(tmp_path / "frames")
    (tmp_path / "q.wav").write_bytes(wav_bytes(1.0))
    url = f"http://127.0.0.1:{free_port()}"  # nobody listens there
    for query in (["--audio", str(tmp_path / "q.wav")], ["--query-id", "0" * 64]):  # HTTP first / WebSocket first
        assert cli.main(["--server", url, *query, "--frames", str(frames)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"echotrack-client: cannot reach {url}: ") and err.count("\n") == 1, err
    proc = subprocess.run([sys.executable, "-m", "clients.cli", "--server", url, "--query-id", "x", "--frames",
                           str(frames)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.splitlines() == [proc.stderr.strip()] and "cannot reach" in proc.stderr
    with pytest.raises(UnreachableError, match="cannot reach"):
        EchoTrackClient(url).health()


def test_cli_help_is_whole():
    text = cli.build_parser().format_help()
    flat = " ".join(text.split())
    assert ("Nothing is written unless --json, --mot or --mp4 names a file." in flat
            and "Each frame's result is awaited before the next is sent, so no frame of a file is dropped." in flat)
    description, _, rest = text.partition("\n\n")[2].partition("\n\n")
    assert description.rstrip().endswith(".") and text.rstrip().endswith(".")


def test_cli_writes_nothing_unless_asked(server, tmp_path, monkeypatch):
    frames = _png_folder(tmp_path / "frames")
    (tmp_path / "q.wav").write_bytes(wav_bytes(1.0))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    assert cli.main(["--server", server, "--api-key", "k", "--audio", str(tmp_path / "q.wav"),
                     "--frames", str(frames), "--quiet"]) == 0
    assert list(cwd.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "frames", "q.wav"]


def test_cli_sends_the_files_own_bytes(server, tmp_path, monkeypatch):
    """A JPEG file goes as its own bytes (not decoded and encoded again); an image the server does not read
    (BMP) as PNG, losslessly."""
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.jpg"), cv2.cvtColor(_red_frame(0), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 70])
    cv2.imwrite(str(folder / "1.bmp"), cv2.cvtColor(_red_frame(1), cv2.COLOR_RGB2BGR))
    sent = []
    real = Stream.send_frame
    monkeypatch.setattr(Stream, "send_frame", lambda self, frame: (sent.append(frame), real(self, frame))[1])
    (tmp_path / "q.wav").write_bytes(wav_bytes(1.0))
    assert cli.main(["--server", server, "--api-key", "k", "--audio", str(tmp_path / "q.wav"),
                     "--frames", str(folder), "--quiet"]) == 0
    assert sent[0] == (folder / "0.jpg").read_bytes()
    assert sent[1][:8] == b"\x89PNG\r\n\x1a\n"
    assert np.array_equal(cv2.imdecode(np.frombuffer(sent[1], np.uint8), cv2.IMREAD_COLOR),
                          cv2.imread(str(folder / "1.bmp")))


def test_cli_reports_boxes_clipped_to_the_frame(tmp_path):
    """The fake model widens boxes beyond the frame; the client's files hold them clipped."""
    folder = tmp_path / "frames"
    folder.mkdir()
    rgb = np.full((64, 96, 3), 128, np.uint8)
    rgb[44:64, 0:20] = RED  # bottom-left corner: grown to [-10, 34, 30, 74]
    cv2.imwrite(str(folder / "0.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (tmp_path / "q.wav").write_bytes(wav_bytes(1.0))
    with serve_in_thread(create_app(Settings(), engine=FakeEngine(grow=0.5))) as url:
        assert cli.main(["--server", url, "--audio", str(tmp_path / "q.wav"), "--frames", str(folder), "--quiet",
                         "--json", str(tmp_path / "t.json"), "--mot", str(tmp_path / "t.txt")]) == 0
    (frame,) = TracksFile.model_validate_json((tmp_path / "t.json").read_text()).frames
    (track,) = next(iter(frame.results.values()))
    assert track.box_xyxy == [0, 34, 30, 64]
    assert (tmp_path / "t.txt").read_text() == "1,1,0.00,34.00,30.00,30.00,1,1,1\n"


# ---- drawing and the MP4 ---------------------------------------------------------------------------------
def test_mp4_is_h264_in_yuv420p_with_even_sizes(tmp_path):
    with VideoWriter(tmp_path / "v.mp4", fps=10) as writer:
        for t in range(3):
            writer.write(np.full((65, 97, 3), 40 * t, np.uint8))  # odd sizes: padded
        writer.write(np.zeros((20, 30, 3), np.uint8))  # another size: resized to the first
    with av.open(str(tmp_path / "v.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        assert (stream.width, stream.height) == (98, 66)
        assert sum(1 for _ in container.decode(video=0)) == 4


def test_caption_is_readable_on_a_pale_frame():
    white = np.full((120, 200, 3), 255, np.uint8)
    out = draw_tracks(white, {}, caption="the vehicles that are on the left side of the road")
    band = out[80:]  # the caption sits along the bottom edge, wrapped to the width
    assert (band.max(axis=2) < 60).mean() > 0.5  # mostly dark pixels behind the text
    assert (band.min(axis=2) > 200).any()  # and white text on them
    assert (out[:40] == 255).all()  # the rest of the frame untouched
    plain = draw_tracks(white, {"q": [{"track_id": 2, "box_xyxy": [60, 40, 120, 90], "score": 0.9,
                                       "refer_score": 0.8}]})
    assert (plain[25:40, 60:120].max(axis=2) < 60).any()  # the track's label is outlined in black
