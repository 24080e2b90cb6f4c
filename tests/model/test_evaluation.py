"""TrackEval-based evaluation (model/evaluation/metrics.py) and MOT files (model/evaluation/mot.py)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from model.data.datasets import list_sequences
from model.evaluation.metrics import (
    breakdown,
    evaluate,
    evaluate_predictions_dir,
    format_table,
    ground_truth_rows,
    paired_bootstrap,
    sequence_metrics,
    summarise,
)
from model.evaluation.mot import read_mot, write_mot

W, H = 100, 50  # fixture image size in pixels


def label_rows(video: str, frame: int) -> list[list[float]]:
    """Label rows (class, id, x, y, w, h) of a fixture frame: every frame's boxes differ."""
    offset = 0.1 * frame + (0.05 if video == "0005" else 0.0)
    return [[0, 1, offset, 0.1, 0.2, 0.4], [0, 2, 0.6, 0.1 + 0.1 * frame, 0.3, 0.2]]


def write_dataset(root: Path) -> Path:
    """Two videos of 3 frames in the Echo-KITTI layout (no audio: evaluation does not need it)."""
    expressions = {
        ("0005", "first"): ({0: [1], 1: [1], 2: [1, 2]},
                            {"gender": "female", "speed": "fast", "tts": {"engine": "flite", "voice": "slt"}}),
        ("0011", "second"): ({1: [2], 2: [2]}, {"gender": "male", "voice": "en-US"}),
    }
    for video in ("0005", "0011"):
        image_dir = root / "KITTI/training/image_02" / video
        label_dir = root / "KITTI/labels_with_ids/image_02" / video
        image_dir.mkdir(parents=True)
        label_dir.mkdir(parents=True)
        for frame in range(3):
            cv2.imwrite(str(image_dir / f"{frame:06d}.png"), np.zeros((H, W, 3), np.uint8))
            text = "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in label_rows(video, frame))
            (label_dir / f"{frame:06d}.txt").write_text(text)
    for (video, name), (label, metadata) in expressions.items():
        (root / "expression" / video).mkdir(parents=True, exist_ok=True)
        data = {
            "label": {str(k): v for k, v in label.items()},
            "ignore": [],
            "video_name": video,
            "sentence": name,
            **metadata,
        }
        (root / "expression" / video / f"{name}.json").write_text(json.dumps(data))
    return root


def moving_tracks(num_frames: int = 10) -> np.ndarray:
    """GT rows of two objects moving 30 px a frame in opposite directions (boxes 40 x 40)."""
    rows = []
    for t in range(1, num_frames + 1):
        rows.append([t, 1, 30.0 * t, 10.0, 40.0, 40.0])
        rows.append([t, 2, 600.0 - 30.0 * t, 200.0, 40.0, 40.0])
    return np.asarray(rows)


def test_mot_roundtrip(tmp_path):
    rows = np.array([[1, 3, 10.5, 20.25, 30, 40], [2, 3, 11, 21, 30, 40]])
    path = tmp_path / "out" / "seq.txt"
    write_mot(path, rows)
    assert path.read_text().splitlines()[0] == "1,3,10.50,20.25,30.00,40.00,1,1,1"
    np.testing.assert_allclose(read_mot(path), rows)
    write_mot(path, [])
    assert read_mot(path).shape == (0, 6)
    path.write_text("1,3,10,20,30,40,1,1,1\n2,3,x,20\n")
    with pytest.raises(ValueError, match=r"seq.txt, line 2"):
        read_mot(path)
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_mot(tmp_path / "nope.txt")


def test_ground_truth_reads_label_file_k_for_key_k(tmp_path):
    root = write_dataset(tmp_path / "ds")
    seq = next(s for s in list_sequences(root, "test") if s.name == "first")
    rows = ground_truth_rows(seq, root, (W, H))
    expected = []
    for k, ids in seq.referred_ids.items():
        for _cls, obj, x, y, w, h in label_rows("0005", k):  # label file k, not k + 1
            if obj in ids:
                expected.append([k + 1, obj, x * W, y * H, w * W, h * H])
    np.testing.assert_allclose(rows, expected)
    # The boxes really differ frame to frame, so reading file k + 1 would be caught.
    assert rows[0, 2] == pytest.approx(0.05 * W) and rows[1, 2] == pytest.approx(0.15 * W)


def test_ground_truth_as_predictions_scores_100():
    gt = {"a": moving_tracks(), "b": moving_tracks(5)}
    results = evaluate(gt, {k: v.copy() for k, v in gt.items()})
    for scores in [results["combined"], *results["per_sequence"].values()]:
        for name in ("HOTA", "DetA", "AssA", "MOTA", "IDF1", "DetRe", "DetPr", "AssRe", "AssPr", "LocA"):
            assert scores[name] == pytest.approx(100.0), name


def test_shift_by_one_frame_scores_lower():
    gt = moving_tracks()
    shifted = gt.copy()
    shifted[:, 0] += 1
    shifted = shifted[shifted[:, 0] <= 10]
    scores = evaluate({"s": gt}, {"s": shifted}, num_frames={"s": 10})["combined"]
    assert scores["HOTA"] < 60 and scores["DetA"] < 60
    assert scores["MOTA"] < 100


def test_id_swap_lowers_association_not_detection():
    gt = moving_tracks()
    pred = gt.copy()
    late = pred[:, 0] > 5
    pred[late, 1] = 3 - pred[late, 1]  # ids 1 <-> 2 from frame 6 on
    scores = evaluate({"s": gt}, {"s": pred})["combined"]
    assert scores["DetA"] == pytest.approx(100.0)
    assert scores["AssA"] < 60 and scores["IDF1"] < 60
    assert scores["HOTA"] < 100
    assert scores["MOTA"] == pytest.approx(100.0 * (20 - 2) / 20)  # two identity switches


def test_empty_predictions_score_zero():
    scores = evaluate({"s": moving_tracks()}, {})["combined"]
    assert scores["HOTA"] == 0.0 and scores["DetA"] == 0.0 and scores["MOTA"] == 0.0 and scores["IDF1"] == 0.0


def test_closed_form_half_detected_track():
    # One object over 4 frames; the tracker finds it exactly in frames 1 and 2 only.
    gt = np.array([[t, 1, 0, 0, 10, 10] for t in (1, 2, 3, 4)], dtype=float)
    scores = summarise(sequence_metrics(gt, gt[:2], num_timesteps=4))
    assert scores["DetA"] == pytest.approx(50.0)  # TP 2 / (TP 2 + FN 2 + FP 0)
    assert scores["AssA"] == pytest.approx(50.0)  # TPA 2 / (TPA 2 + FNA 2 + FPA 0)
    assert scores["HOTA"] == pytest.approx(50.0)
    assert scores["MOTA"] == pytest.approx(50.0)
    assert scores["IDF1"] == pytest.approx(100.0 * 4 / 6)  # 2 IDTP / (2 IDTP + IDFN + IDFP)
    assert scores["LocA"] == pytest.approx(100.0)


def test_combined_pools_detections_and_breakdown_groups():
    gt = {"good": moving_tracks(5), "missed": moving_tracks(5)}
    results = evaluate(gt, {"good": gt["good"]})
    combined = results["combined"]
    assert combined["DetA"] == pytest.approx(50.0)  # 10 TP of 20 GT detections
    assert combined["AssA"] == pytest.approx(100.0)  # weighted by TP: only "good" has TPs
    assert combined["HOTA"] == pytest.approx(100.0 * np.sqrt(0.5))  # not the mean of 100 and 0
    groups = breakdown(results["raw"], {"good": {"gender": "female"}, "missed": {"gender": "male"}})
    assert set(groups) == {"gender"}
    assert groups["gender"]["female"]["HOTA"] == pytest.approx(100.0)
    assert groups["gender"]["male"]["HOTA"] == 0.0
    assert groups["gender"]["male"]["num_sequences"] == 1


def test_invalid_rows_are_rejected():
    gt = moving_tracks(3)
    with pytest.raises(ValueError, match="frames must be integers in 1..3"):
        evaluate({"s": gt}, {"s": gt + np.array([1, 0, 0, 0, 0, 0])}, num_frames={"s": 3})
    duplicated = np.concatenate([gt, gt[:1]])
    with pytest.raises(ValueError, match="repeat an id in frame 1"):
        evaluate({"s": gt}, {"s": duplicated})
    with pytest.raises(ValueError, match="without ground truth"):
        evaluate({"s": gt}, {"other": gt})


def test_evaluate_predictions_dir(tmp_path):
    root = write_dataset(tmp_path / "ds")
    pred_dir = tmp_path / "pred"
    pred_dir.mkdir()
    (first,) = [s for s in list_sequences(root, "test") if s.name == "first"]
    write_mot(pred_dir / "0005+first.txt", ground_truth_rows(first, root, (W, H)))
    with pytest.warns(UserWarning, match=r"0011\+second.txt"):
        results = evaluate_predictions_dir(root, "test", pred_dir)
    assert results["num_sequences"] == 2
    assert results["per_sequence"]["0005+first"]["HOTA"] == pytest.approx(100.0)
    assert results["per_sequence"]["0011+second"]["HOTA"] == 0.0
    assert 0 < results["combined"]["HOTA"] < 100
    assert results["breakdown"]["gender"]["female"]["HOTA"] == pytest.approx(100.0)
    assert results["breakdown"]["speed"] == {"fast": results["breakdown"]["speed"]["fast"]}
    # the movement the sentence names (model.data.synth.sentence_motion): these two name none
    assert results["breakdown"]["motion"] == {"none": {**results["combined"], "num_sequences": 2}}
    # the speech engine and voice of an Echo-Synth expression's "tts" entry (or its own "voice")
    assert results["breakdown"]["engine"] == {"flite": {**results["per_sequence"]["0005+first"], "num_sequences": 1}}
    assert results["breakdown"]["voice"]["slt"]["HOTA"] == pytest.approx(100.0)
    assert results["breakdown"]["voice"]["en-US"]["HOTA"] == 0.0
    table = format_table(results, per_sequence=True)
    lines = table.splitlines()
    assert lines[0].startswith("| rows | n | HOTA | DetA | AssA | MOTA | IDF1")
    assert lines[2].startswith("| COMBINED | 2 |")
    assert any(line.startswith("| gender=female | 1 | 100.00") for line in lines)
    assert any(line.startswith("| engine=flite | 1 | 100.00") for line in lines)
    assert any(line.startswith("| voice=en-US | 1 | 0.00") for line in lines)
    assert any(line.startswith("| 0011+second | 1 | 0.00") for line in lines)


def test_a_folder_with_no_prediction_file_is_an_error_that_names_the_predictions_subfolder(tmp_path):
    root = write_dataset(tmp_path / "ds")
    (tmp_path / "eval" / "predictions").mkdir(parents=True)  # what echotrack eval --out eval writes
    with pytest.raises(FileNotFoundError, match=r"none of the 2 prediction files.*eval/predictions holds them"):
        evaluate_predictions_dir(root, "test", tmp_path / "eval")


def test_matches_trackeval_mot_challenge_pipeline(tmp_path):
    """Independent reference: TrackEval's own file-based MotChallenge2DBox evaluation."""
    import trackeval

    rng = np.random.default_rng(0)
    num_frames = 12
    gt, pred = [], []
    for t in range(1, num_frames + 1):
        for i in range(3):
            box = np.array([20 + 30 * i + 3 * t, 40 + 5 * i, 30, 50], dtype=float)
            gt.append([t, i + 1, *box])
            if rng.random() < 0.8:  # misses, jitter and an id permutation from frame 7 on
                pred.append([t, i + 1 if t < 7 else (i + 2) % 3 + 1, *(box + rng.normal(0, 4, 4))])
    gt, pred = np.asarray(gt), np.round(np.asarray(pred), 2)  # write_mot keeps 2 decimals
    write_mot(tmp_path / "gt/seqA/gt/gt.txt", gt)
    (tmp_path / "gt/seqA/seqinfo.ini").write_text(f"[Sequence]\nname=seqA\nseqLength={num_frames}\n")
    (tmp_path / "seqmap.txt").write_text("name\nseqA\n")
    write_mot(tmp_path / "trk/mine/data/seqA.txt", pred)
    quiet = {"PRINT_CONFIG": False}
    evaluator = trackeval.Evaluator(
        {
            "USE_PARALLEL": False,
            "PRINT_RESULTS": False,
            "PRINT_CONFIG": False,
            "OUTPUT_SUMMARY": False,
            "OUTPUT_DETAILED": False,
            "PLOT_CURVES": False,
            "TIME_PROGRESS": False,
        }
    )
    dataset = trackeval.datasets.MotChallenge2DBox(
        {
            "GT_FOLDER": str(tmp_path / "gt"),
            "TRACKERS_FOLDER": str(tmp_path / "trk"),
            "SEQMAP_FILE": str(tmp_path / "seqmap.txt"),
            "SKIP_SPLIT_FOL": True,
            "TRACKERS_TO_EVAL": ["mine"],
            "GT_LOC_FORMAT": "{gt_folder}/{seq}/gt/gt.txt",
            "TRACKER_SUB_FOLDER": "data",
            **quiet,
        }
    )
    metrics = [
        trackeval.metrics.HOTA(),
        trackeval.metrics.CLEAR(dict(quiet)),
        trackeval.metrics.Identity(dict(quiet)),
    ]
    raw, _ = evaluator.evaluate([dataset], metrics)
    reference = raw["MotChallenge2DBox"]["mine"]["COMBINED_SEQ"]["pedestrian"]
    ours = evaluate({"seqA": gt}, {"seqA": pred}, {"seqA": num_frames})["combined"]
    for name in ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA"):
        assert ours[name] == pytest.approx(100 * reference["HOTA"][name].mean(), abs=1e-9), name
    assert ours["MOTA"] == pytest.approx(100 * reference["CLEAR"]["MOTA"], abs=1e-9)
    assert ours["IDF1"] == pytest.approx(100 * reference["Identity"]["IDF1"], abs=1e-9)
    assert 0 < ours["HOTA"] < 90  # a non-trivial case


def test_paired_bootstrap_of_two_trackers_on_the_same_sequences():
    gt = {f"s{i}": moving_tracks() for i in range(6)}
    perfect = evaluate(gt, gt)["raw"]
    # B misses half the sequences entirely: worse on every resample that draws one of them
    half = evaluate(gt, {k: v for i, (k, v) in enumerate(gt.items()) if i % 2 == 0})["raw"]
    same = paired_bootstrap(perfect, perfect, resamples=50)
    assert (same["a"], same["diff"], same["ci_low"], same["ci_high"], same["p_b_better"]) == (100.0, 0.0, 0.0, 0.0, 0.0)
    worse = paired_bootstrap(perfect, half, resamples=200, seed=1)
    assert worse["a"] == 100.0 and worse["b"] == pytest.approx(evaluate(gt, {k: v for i, (k, v) in enumerate(
        gt.items()) if i % 2 == 0})["combined"]["HOTA"])
    assert worse["ci_low"] < worse["diff"] < 0 and worse["ci_high"] <= 0 and worse["p_b_better"] == 0.0
    assert paired_bootstrap(half, perfect, resamples=200, seed=1)["p_b_better"] > 0.9
    with pytest.raises(ValueError, match="same"):
        paired_bootstrap(perfect, {k: v for k, v in perfect.items() if k != "s0"})


def test_compare_evals_script_prints_the_interval(tmp_path):
    import subprocess
    import sys

    root = write_dataset(tmp_path / "data")
    seqs = list_sequences(root, "test")
    a, b = tmp_path / "a", tmp_path / "b"
    for seq in seqs:  # A: ground truth (HOTA 100); B: nothing
        write_mot(a / f"{seq.seq_name}.txt", ground_truth_rows(seq, root, (W, H)))
        write_mot(b / f"{seq.seq_name}.txt", [])
    script = Path(__file__).resolve().parents[2] / "research" / "compare_evals.py"
    out = subprocess.run([sys.executable, str(script), "--data", str(root), "--a", str(a), "--b", str(b),
                          "--resamples", "20", "--json", str(tmp_path / "r.json")],
                         capture_output=True, text=True, timeout=120, cwd=script.parents[1])
    assert out.returncode == 0, out.stderr
    assert "HOTA A 100.00" in out.stdout and "B higher in 0.0 %" in out.stdout
    assert json.loads((tmp_path / "r.json").read_text())["diff"] == -100.0
    # two sets pooled (here the same one twice, under different prefixes): twice the sequences; B is the
    # ground truth on the second, so it scores between 0 and 100 over the pool
    pooled = subprocess.run([sys.executable, str(script), "--data", str(root), "--a", str(a), "--b", str(b),
                             "--data", str(root), "--a", str(a), "--b", str(a), "--resamples", "20",
                             "--json", str(tmp_path / "p.json")],
                            capture_output=True, text=True, timeout=120, cwd=script.parents[1])
    assert pooled.returncode == 0, pooled.stderr
    result = json.loads((tmp_path / "p.json").read_text())
    assert result["num_sequences"] == 2 * len(seqs) and result["a"] == 100.0 and 0 < result["b"] < 100
    unpaired = subprocess.run([sys.executable, str(script), "--data", str(root), "--a", str(a), "--b", str(b),
                               "--data", str(root), "--a", str(a)], capture_output=True, text=True, timeout=120,
                              cwd=script.parents[1])
    assert unpaired.returncode != 0 and "one --a and one --b per --data" in unpaired.stderr
