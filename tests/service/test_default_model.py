"""End to end on the bundled default model: the demo clip's spoken query streamed over the WebSocket must
come back as tracks of the objects the sentence refers to.

The demo clip (``echotrack/models/default/demo``, built by ``scripts/make_demo_clip.py`` from a seed and a
voice the model never saw) ships its ground truth: which object ids the sentence refers to on each frame
and every object's box. A returned track counts as a hit on a frame when it overlaps a referred object's
box with IoU >= 0.5 (each object matched at most once, greedily by IoU). The thresholds below are set under
what the bundled model measures (its numbers are printed on failure and in the README's e2e line), far
above what an untrained or a query-blind model reaches: a model that tracks every vehicle ignores the
sentence and fails the precision bound; one that tracks nothing fails recall.
"""

from __future__ import annotations

import json
from collections import Counter

import pytest

from echotrack.models import DEFAULT_DIR

DEMO = DEFAULT_DIR / "demo"
MIN_RECALL = 0.5  # share of (frame, referred object) pairs covered by a returned track
MIN_PRECISION = 0.5  # share of returned (frame, track) pairs that cover a referred object
MIN_ID_PURITY = 0.8  # share of hits whose track id is the one that object has most often


def _iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def score_tracks(per_frame_tracks: list[list[dict]], expression: dict) -> dict[str, float]:
    """Recall, precision and id purity of per-frame tracks against the demo clip's ground truth."""
    referred_total = predicted_total = hits = 0
    ids_of_object: dict[str, list[int]] = {}
    for frame, tracks in enumerate(per_frame_tracks):
        boxes = expression["boxes_xyxy_px"][str(frame)]
        referred = [str(i) for i in expression["label"].get(str(frame), []) if str(i) in boxes]
        referred_total += len(referred)
        predicted_total += len(tracks)
        pairs = sorted(((_iou(t["box_xyxy"], boxes[o]), ti, o) for ti, t in enumerate(tracks) for o in referred),
                       reverse=True)
        used_t, used_o = set(), set()
        for iou, ti, o in pairs:
            if iou < 0.5:
                break
            if ti in used_t or o in used_o:
                continue
            used_t.add(ti)
            used_o.add(o)
            hits += 1
            ids_of_object.setdefault(o, []).append(tracks[ti]["track_id"])
    majority = sum(Counter(ids).most_common(1)[0][1] for ids in ids_of_object.values())
    return {
        "recall": hits / max(referred_total, 1),
        "precision": hits / max(predicted_total, 1),
        "id_purity": majority / max(hits, 1),
        "hits": float(hits), "referred": float(referred_total), "predicted": float(predicted_total),
    }


def test_score_tracks_counts_hits_misses_and_false_tracks():
    expression = {"label": {"0": [1], "1": [1]},
                  "boxes_xyxy_px": {"0": {"1": [0, 0, 10, 10], "2": [20, 20, 30, 30]},
                                    "1": {"1": [1, 0, 11, 10], "2": [20, 20, 30, 30]}}}
    perfect = [[{"track_id": 7, "box_xyxy": [0, 0, 10, 10]}], [{"track_id": 7, "box_xyxy": [1, 0, 11, 10]}]]
    assert score_tracks(perfect, expression) == {"recall": 1.0, "precision": 1.0, "id_purity": 1.0,
                                                 "hits": 2.0, "referred": 2.0, "predicted": 2.0}
    everything = [[{"track_id": 1, "box_xyxy": [0, 0, 10, 10]}, {"track_id": 2, "box_xyxy": [20, 20, 30, 30]}],
                  [{"track_id": 3, "box_xyxy": [1, 0, 11, 10]}, {"track_id": 2, "box_xyxy": [20, 20, 30, 30]}]]
    s = score_tracks(everything, expression)
    assert (s["recall"], s["precision"], s["id_purity"]) == (1.0, 0.5, 0.5)  # the distractor, an id switch
    assert score_tracks([[], []], expression)["recall"] == 0.0


@pytest.mark.slow
def test_the_default_model_tracks_the_referred_objects_of_the_demo_clip():
    from fastapi.testclient import TestClient

    from echotrack.demo import find_clip
    from service.app import create_app
    from service.settings import Settings

    expression = json.loads((DEMO / "expression.json").read_text())
    clip = find_clip(DEMO)
    with TestClient(create_app(Settings(threads=2))) as client:  # the bundled model, the real engine
        r = client.post("/v1/queries", files={"audio": ("q.wav", clip.audio_path.read_bytes(), "audio/wav")})
        assert r.status_code == 201, r.text
        qid = r.json()["query_id"]
        per_frame = []
        with client.websocket_connect(f"/v1/stream?query_id={qid}") as ws:
            while (msg := ws.receive_json())["type"] != "ready":
                assert msg["type"] == "query_added", msg
            for t, path in enumerate(clip.frame_paths):
                ws.send_bytes(path.read_bytes())
                msg = ws.receive_json()
                assert msg["type"] == "tracks" and msg["frame"] == t, msg
                per_frame.append(msg["results"][qid])
            ws.send_text(json.dumps({"type": "end"}))
    scores = score_tracks(per_frame, expression)
    print(f"demo clip, {expression['sentence']!r}: {scores}")
    assert scores["recall"] >= MIN_RECALL, scores
    assert scores["precision"] >= MIN_PRECISION, scores
    assert scores["id_purity"] >= MIN_ID_PURITY, scores
