"""The wire format (echotrack/wire.py): the committed JSON Schema is the models', messages parse and
serialise as docs/protocol.md says, boxes are clipped to the frame."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from echotrack import wire

SCHEMA_FILE = Path(__file__).resolve().parents[2] / "docs" / "protocol.schema.json"


def test_the_committed_schema_is_the_generated_one():
    committed = json.loads(SCHEMA_FILE.read_text())
    assert committed == wire.protocol_schema(), \
        "docs/protocol.schema.json is stale: python -m echotrack.wire > docs/protocol.schema.json"


def test_the_schema_names_every_message_and_the_tracks_file():
    defs = wire.protocol_schema()["$defs"]
    client_types = {defs[ref["$ref"].rsplit("/", 1)[1]]["properties"]["type"]["const"]
                    for ref in defs["ClientMessage"]["oneOf"]}
    assert client_types == set(wire.CLIENT_MESSAGE_TYPES)
    server_types = {defs[ref["$ref"].rsplit("/", 1)[1]]["properties"]["type"]["const"]
                    for ref in defs["ServerMessage"]["oneOf"]}
    assert server_types == {"ready", "query_added", "query_removed", "tracks", "error", "reset", "end"}
    assert all("type" in defs[name]["required"] for name in ("Ready", "TracksMessage", "AddQuery", "End"))
    assert defs["Track"]["properties"]["box_xyxy"]["minItems"] == 4 and "TracksFile" in defs


def test_module_main_prints_the_schema():
    out = subprocess.run([sys.executable, "-m", "echotrack.wire"], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    assert json.loads(out) == wire.protocol_schema()


def _referred(cxcywh, track_id=1, score=0.91234, refer_score=0.5):
    return SimpleNamespace(track_id=track_id, box_cxcywh=cxcywh, score=score, refer_score=refer_score)


def test_tracks_in_pixels_clips_boxes_to_the_frame_and_rounds():
    inside, left_top, right_bottom, outside = wire.tracks_in_pixels(
        [_referred([0.5, 0.5, 0.25, 0.5]), _referred([0.0, 0.1, 0.4, 0.4]), _referred([1.0, 0.95, 0.2, 0.3]),
         _referred([1.5, 0.5, 0.2, 0.2])], (200, 100))
    assert inside.box_xyxy == [75, 25, 125, 75] and inside.score == 0.9123
    assert left_top.box_xyxy == [0, 0, 40, 30]  # from [-40, -10, 40, 30]
    assert right_bottom.box_xyxy == [180, 80, 200, 100]  # from [180, 80, 220, 110]
    assert outside.box_xyxy == [200, 40, 200, 60]  # wholly outside: a zero-width box on the edge
    assert wire.track_in_pixels(_referred([0.123456, 0.5, 0.1, 0.1]), (100, 100)).box_xyxy[0] == 7.35


def test_client_messages_parse_into_their_models():
    assert wire.parse_client_message({"type": "add_query", "query_id": "q", "extra": 1}) == wire.AddQuery(query_id="q")
    assert isinstance(wire.parse_client_message({"type": "end"}), wire.End)
    assert wire.parse_client_message({"type": "query", "text": "red"}).text == "red"
    assert wire.parse_client_message({"type": "query", "audio_b64": None}).audio_b64 is None  # present: audio
    for bad, words in [({"type": "add_query"}, "add_query 'query_id': Field required"),
                       ({"type": "add_query", "query_id": 3}, "valid string"),
                       ({"type": "query"}, "exactly one of"), ({"type": "query", "text": "a", "audio_b64": ""},
                                                               "exactly one of"),
                       ({"type": "query", "text": None}, "must be a string"), ({"type": "dance"}, "dance")]:
        with pytest.raises(wire.MessageError, match=words):
            wire.parse_client_message(bad)


def test_server_messages_serialise_as_documented():
    track = wire.Track(track_id=1, box_xyxy=[0, 1, 2, 3], score=0.5, refer_score=0.25)
    tracks = wire.TracksMessage(frame=2, results={"q": [track]}, latency_ms=1.5, timings_ms={"backbone": 1.0},
                                dropped=[1])
    body = json.loads(wire.to_json(tracks))
    assert body == {"type": "tracks", "frame": 2, "latency_ms": 1.5, "timings_ms": {"backbone": 1.0}, "dropped": [1],
                    "results": {"q": [{"track_id": 1, "box_xyxy": [0, 1, 2, 3], "score": 0.5, "refer_score": 0.25}]}}
    assert wire.parse_server_message(body) == tracks and wire.parse_server_message(wire.to_json(tracks)) == tracks
    error = wire.ErrorMessage(frame=None, code="bad_message", message="é")
    assert wire.to_json(error) == '{"type": "error", "frame": null, "code": "bad_message", "message": "\\u00e9"}'
    dropped = json.loads(wire.to_json(wire.ErrorMessage(frame=3, code="frame_decode", message="m", dropped=[2])))
    assert dropped["dropped"] == [2]
    with pytest.raises(wire.MessageError, match="box_xyxy"):
        wire.parse_server_message({"type": "tracks", "frame": 0, "latency_ms": 0, "timings_ms": {}, "dropped": [],
                                   "results": {"q": [{"track_id": 1, "box_xyxy": [0, 1], "score": 0,
                                                      "refer_score": 0}]}})


def test_query_ids_are_content_hashes():
    assert wire.query_id_of("text", b"red") == wire.query_id_of("text", b"red") != wire.query_id_of("audio", b"red")
    assert len(wire.query_id_of("audio", b"")) == 64
    with pytest.raises(ValueError, match="query kind"):
        wire.query_id_of("video", b"")


def test_a_query_message_carries_only_the_field_given():
    assert json.loads(wire.to_json(wire.QueryMessage(text="red"))) == {"type": "query", "text": "red"}
    assert json.loads(wire.to_json(wire.QueryMessage(audio_b64="UklG"))) == {"type": "query", "audio_b64": "UklG"}
    assert wire.parse_client_message(json.loads(wire.to_json(wire.QueryMessage(text="red")))).text == "red"
