"""research/oracle_refer.py: each reporting rule scored on hand-made recorded tracks of a tiny Echo-Synth set."""

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np

import oracle_refer as oracle
from echotrack.tracking import TrackObservation
from model.data.datasets import detect_layout, labels_to_boxes_cxcywh, list_sequences, read_labels

SCRIPT = Path(__file__).resolve().parents[2] / "research" / "oracle_refer.py"


def test_iou_and_one_to_one_matching():
    a = np.array([[0.5, 0.5, 0.2, 0.2], [0.52, 0.5, 0.2, 0.2], [0.1, 0.1, 0.05, 0.05]])
    b = np.array([[0.5, 0.5, 0.2, 0.2]])
    iou = oracle.iou_matrix(a, b)
    assert iou[0, 0] == 1.0 and 0.8 < iou[1, 0] < 1.0 and iou[2, 0] == 0.0
    obs = [TrackObservation(t, box, 0.9, 0.5, born=False) for t, box in zip((7, 8, 9), a)]
    assert oracle.matched(obs, b) == {7}  # one track per object: the best overlap
    assert oracle.matched(obs[1:], b) == {8}
    assert oracle.matched(obs[2:], b) == set()  # no overlap >= 0.5
    assert oracle.matched([], b) == set() and oracle.matched(obs, np.zeros((0, 4))) == set()


def _recorded(root):
    """Every labelled object as a live track with its exact box (track id = object id): the referred ones with
    refer score 0.9 except the first referred object (0.1 throughout), the others 0.1; and a ghost track
    (no object under it) with class and refer score 0.9."""
    layout = detect_layout(root)
    recorded = {}
    for seq in list_sequences(root, "test"):
        first = next(i for k in seq.frame_indices for i in seq.referred_ids[k])
        frames = []
        for k in range(seq.num_frames):
            labels = read_labels(layout.label_path(seq.video, k))
            boxes, keep = labels_to_boxes_cxcywh(labels)
            obs = []
            for oid, box in zip(labels[keep, 1].astype(int), boxes):
                referred = oid in seq.referred_ids.get(k, []) and oid != first
                obs.append(TrackObservation(int(oid), box, 0.9, 0.9 if referred else 0.1, born=k == 0))
            obs.append(TrackObservation(999, np.array([0.02, 0.02, 0.02, 0.02]), 0.9, 0.9, born=k == 0))
            frames.append(obs)
        recorded[seq.seq_name] = {"image_wh": (96, 64), "frames": frames}
    return recorded


def test_rules_on_recorded_tracks(synth_data, tmp_path):
    out = tmp_path / "oracle"
    out.mkdir()
    recorded = _recorded(synth_data)
    (out / "recorded.pkl").write_bytes(pickle.dumps({"run": "hand-made", "data": str(synth_data), "split": "test",
                                                      "recorded": recorded, "filter": (0.7, 0.5, 0.0)}))
    printed = subprocess.run([sys.executable, str(SCRIPT), "--data", str(synth_data), "--out", str(out), "--rescore"],
                             capture_output=True, text=True, timeout=300, cwd=SCRIPT.parents[1])
    assert printed.returncode == 0, printed.stderr
    result = json.loads((out / "oracle.json").read_text())
    hota = {rule: m["HOTA"] for rule, m in result["rules"].items()}
    assert set(hota) == set(oracle.RULES)
    # the exact boxes of exactly the referred objects, one id each: perfect (boxes clipped to the frame, as
    # the tracker's are, hence not exactly 100 where an object leaves the frame)
    assert hota["oracle refer"] > 95 and hota["oracle refer, no gate"] == hota["oracle refer"]
    # the rule misses one referred object and reports the ghost; without the ghost it scores higher
    assert hota["rule"] < hota["oracle detection"] < hota["oracle refer"]
    assert hota["no refer"] < hota["oracle refer"]  # the sentence ignored: every object and the ghost
    coverage = result["coverage"]
    assert coverage["missed"] == 0.0 and coverage["gated"] == 1.0
    by_area = coverage["gated_by_area"].values()
    assert sum(b["pairs"] for b in by_area) == coverage["referred_pairs"]
    assert all(b["gated"] == 1.0 for b in by_area if b["pairs"])
    assert "| oracle refer |" in printed.stdout
    by_motion = result["by_motion"]
    assert sum(m["referred_pairs"] for m in by_motion.values()) == coverage["referred_pairs"]
    for m in by_motion.values():  # referred objects score 0.9 but the first (0.1), like every other object
        assert m["tracked"] == 1.0 and abs(m["refer_mean_other"] - 0.1) < 1e-9 and m["above_threshold_other"] == 0.0
        assert 0.1 <= m["refer_mean_referred"] <= 0.9 and m["auc"] >= 0.5  # 0.5: only the first one referred
    assert max(m["auc"] for m in by_motion.values()) > 0.5


def test_rescore_needs_a_recording(synth_data, tmp_path):
    printed = subprocess.run([sys.executable, str(SCRIPT), "--data", str(synth_data), "--out", str(tmp_path / "x"),
                              "--rescore"], capture_output=True, text=True, timeout=120, cwd=SCRIPT.parents[1])
    assert printed.returncode != 0 and "recorded.pkl not found" in printed.stderr


def test_false_reports_name_the_attributes_the_wrongly_reported_objects_fail(synth_data):
    """Every object reported (refer score 0.9 for all) plus a ghost: each report on an unreferred object fails
    at least one attribute of its sentence, and the counts add up."""
    recorded = _recorded(synth_data)
    for rec in recorded.values():
        rec["frames"] = [[TrackObservation(o.track_id, o.box_cxcywh, o.score, 0.9, o.born) for o in obs]
                         for obs in rec["frames"]]
    f = oracle.false_reports(recorded, synth_data, "test", (0.7, 0.5, 0.0))
    frames = sum(len(rec["frames"]) for rec in recorded.values())
    objects = sum(len(obs) - 1 for rec in recorded.values() for obs in rec["frames"])
    referred = sum(len(ids) for seq in list_sequences(synth_data, "test") for ids in seq.referred_ids.values())
    assert f["reports"] == objects + frames and f["on_no_object"] == frames  # one ghost a frame
    assert f["on_referred"] == referred and f["on_other_object"] == objects - referred > 0
    assert "none (label mismatch)" not in f["combinations"]  # an unreferred object fails the sentence somewhere
    assert all(0.0 <= v <= 1.0 for v in f["fails"].values()) and sum(f["fails"].values()) >= 1.0
    assert abs(sum(f["combinations"].values()) - 1.0) < 1e-9 or len(f["combinations"]) == 8
    for text, n in f["single_attribute_confusions"].items():
        name, said_is = text.split(": ", 1)
        said, is_ = said_is.removeprefix("said ").split(", is ")
        assert name in ("class", "colour", "position", "motion") and said != is_ and n > 0


def test_false_reports_need_attribute_files(synth_data, tmp_path):
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(synth_data, copy)
    shutil.rmtree(copy / "KITTI" / "attributes")
    assert oracle.false_reports(_recorded(copy), copy, "test", (0.7, 0.5, 0.0)) is None
