"""``echotrack demo``: the core finds and tracks the clip (echotrack/demo.py), the CLI layer draws and writes
it (echotrack/cli/demo.py); its tracks.json is the one ``echotrack-client --json`` writes, key for key and,
on the bundled clip with the bundled model, frame for frame."""

from __future__ import annotations

import json

import av
import cv2
import numpy as np
import pytest

from clients import cli as client_cli
from echotrack.cli import main
from echotrack.cli.demo import run_demo
from echotrack.demo import ClipTracking, default_clip_dir, find_clip
from echotrack.wire import TracksFile, query_id_of
from service.app import create_app
from service.settings import Settings
from service.testing import RED, FakeEngine, serve_in_thread, wav_bytes


def _fake_clip(root, frames: int = 3):
    """A demo-layout clip: PNG frames with a red box in the top-left corner, a 1.0 s query (the fake engine's
    red), a sentence."""
    (root / "frames").mkdir(parents=True)
    for t in range(frames):
        rgb = np.full((64, 96, 3), 128, np.uint8)
        rgb[0:20, 2 * t : 2 * t + 20] = RED
        cv2.imwrite(str(root / "frames" / f"{t:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (root / "query.wav").write_bytes(wav_bytes(1.0))
    (root / "query.txt").write_text("the red box\n")
    return root


def test_demo_writes_h264_and_the_wire_tracks_file(tmp_path):
    clip = _fake_clip(tmp_path / "clip")
    result = run_demo(clip_dir=clip, out_dir=tmp_path / "out", engine=FakeEngine(grow=0.5))
    assert result.num_frames == 3 and result.sentence == "the red box"
    body = TracksFile.model_validate_json(result.tracks_path.read_text())
    (query,) = body.queries
    assert query.query_id == query_id_of("audio", (clip / "query.wav").read_bytes())  # the service's id
    assert (query.kind, query.sentence, query.duration_s) == ("audio", "the red box", 1.0)
    assert [f.file for f in body.frames] == ["000000.png", "000001.png", "000002.png"]
    boxes = [f.results[query.query_id][0].box_xyxy for f in body.frames]
    assert boxes == [[0, 0, 30, 30], [0, 0, 32, 30], [0, 0, 34, 30]]  # grown to x0 = -10 + 2t, y0 = -10: clipped
    with av.open(str(result.video_path)) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 3 and frames[0].shape == (64, 96, 3)
    assert frames[0][-4:, :].mean() < 60  # the caption's dark band along the bottom


def test_a_text_mode_model_gets_the_clips_sentence(tmp_path):
    result = run_demo(clip_dir=_fake_clip(tmp_path / "clip"), out_dir=tmp_path / "out",
                      engine=FakeEngine(query_kind="text"))
    (query,) = TracksFile.model_validate_json(result.tracks_path.read_text()).queries
    assert query.query_id == query_id_of("text", b"the red box")
    assert (query.kind, query.audio, query.duration_s) == ("text", None, None)


def test_the_core_tracks_without_writing_anything(tmp_path):
    clip = find_clip(_fake_clip(tmp_path / "clip"))
    tracking = ClipTracking(clip, FakeEngine())
    frames = list(tracking)
    assert [f.index for f in frames] == [0, 1, 2] and frames[0].rgb.shape == (64, 96, 3)
    assert frames[2].tracks[0].box_xyxy == [4, 0, 24, 20]
    assert tracking.tracks_file().frames[2].results[tracking.query.query_id] == frames[2].tracks
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip"]


def test_demo_command_reports_its_outputs(tmp_path, capsys, monkeypatch):
    import echotrack.cli.demo as demo_cli

    monkeypatch.setattr(demo_cli, "load_engine", lambda model_dir, threads: FakeEngine())
    assert main(["demo", "--clip", str(_fake_clip(tmp_path / "clip")), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert 'query: "the red box"' in out and str(tmp_path / "out" / "demo.mp4") in out
    assert main(["demo", "--clip", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")]) == 2


@pytest.mark.slow
def test_demo_and_client_write_the_same_tracks_on_the_bundled_clip(tmp_path):
    """The bundled model, once in-process (the demo) and once behind the service (the client, sending the
    PNG files' own bytes): the same track IDs and boxes on every frame."""
    from echotrack.engine import Engine
    from echotrack.models import DEFAULT_DIR

    engine = Engine(DEFAULT_DIR, threads=2)
    clip_dir = default_clip_dir()
    clip = find_clip(clip_dir)
    demo = run_demo(clip_dir=clip_dir, out_dir=tmp_path / "demo", engine=engine)
    with serve_in_thread(create_app(Settings(), engine=engine)) as url:
        assert client_cli.main(["--server", url, "--audio", str(clip.audio_path), "--frames",
                                str(clip_dir / "frames"), "--json", str(tmp_path / "client.json"), "--quiet"]) == 0
    demo_json = json.loads(demo.tracks_path.read_text())
    client_json = json.loads((tmp_path / "client.json").read_text())
    assert demo_json.keys() == client_json.keys()
    assert [q.keys() for q in demo_json["queries"]] == [q.keys() for q in client_json["queries"]]
    # a server scopes query ids to its callers (a keyed hash), so the two files name the one query differently
    assert len(demo_json["queries"]) == len(client_json["queries"]) == 1
    demo_id, client_id = demo_json["queries"][0]["query_id"], client_json["queries"][0]["query_id"]
    assert len(demo_json["frames"]) == len(clip.frame_paths)
    renamed = json.loads(json.dumps(client_json["frames"]).replace(client_id, demo_id))
    assert demo_json["frames"] == renamed
    assert sum(len(ts) for f in demo_json["frames"] for ts in f["results"].values()) > 0  # tracks were found

