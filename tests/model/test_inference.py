import numpy as np
import torch

from echotrack.audio import load_audio
from echotrack.config import load_config
from echotrack.preprocess import read_image
from model.data.datasets import detect_layout, list_sequences
from model.data.synth import generate
from model.evaluation.inference import TorchTracker, predict_split, write_replayed
from model.evaluation.mot import read_mot
from model.evaluation.run import run_eval
from model.network.echotrack import build_echotrack


def _tracker(threshold=0.0):
    torch.manual_seed(0)
    cfg = load_config("tiny").replace(**{"tracker.det_threshold": threshold, "tracker.keep_threshold": threshold,
                                         "tracker.refer_threshold": threshold})
    return TorchTracker(build_echotrack(cfg), cfg)


def test_tracker_carries_ids_and_shares_the_backbone(tmp_path):
    generate(tmp_path, num_videos=1, num_frames=3, seed=5, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    seq = list_sequences(tmp_path, "test")[0]
    layout = detect_layout(tmp_path)
    tracker = _tracker()  # thresholds 0: every query becomes a track on frame 0
    wave = load_audio(seq.audio_path)
    tracker.add_query("a", wave)
    tracker.add_query("b", wave[: len(wave) // 2])
    calls = {"n": 0}
    original = tracker.model.encode_frame

    def counting(images):
        calls["n"] += 1
        return original(images)

    tracker.model.encode_frame = counting
    frames = [read_image(layout.image_path(seq.video, f)) for f in range(3)]
    first = tracker.step(frames[0])
    q = tracker.cfg.transformer.num_queries
    assert sorted(r.track_id for r in first["a"]) == list(range(1, q + 1))
    second = tracker.step(frames[1])
    # every track survives (score >= 0) and keeps its ID; the detect queries are born as new IDs
    assert {r.track_id for r in first["a"]} < {r.track_id for r in second["a"]}
    assert len(tracker.queries["a"].tracks) == 2 * q
    assert calls["n"] == 2  # one backbone pass per frame for two queries
    tracker.remove_query("b")
    assert set(tracker.step(frames[2])) == {"a"}


def test_predict_split_writes_mot_files_that_eval_scores(tmp_path):
    data = tmp_path / "data"
    generate(data, num_videos=1, num_frames=3, seed=6, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    tracker = _tracker(threshold=0.0)
    names = predict_split(tracker, data, "test", tmp_path / "pred", progress=False)
    sequences = list_sequences(data, "test")
    assert sorted(names) == sorted(s.seq_name for s in sequences)
    rows = read_mot(tmp_path / "pred" / f"{names[0]}.txt")
    assert set(np.unique(rows[:, 0]).astype(int)) == {1, 2, 3}  # 1-based frames
    report = run_eval(data, "test", predictions=tmp_path / "pred", out=tmp_path / "eval")
    assert 0.0 <= report["HOTA"] <= 100.0
    assert (tmp_path / "eval" / "metrics.json").exists()


def test_recorded_tracks_replayed_under_another_reporting_rule_equal_a_run_with_it(tmp_path):
    """What scripts/tune_thresholds.py relies on, end to end through the model and the MOT files."""
    data = tmp_path / "data"
    generate(data, num_videos=1, num_frames=4, seed=6, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    recorded: dict = {}
    predict_split(_tracker(threshold=0.0), data, "test", tmp_path / "a", progress=False, record=recorded)
    assert set(recorded) == {s.seq_name for s in list_sequences(data, "test")}
    raw = np.array([o.refer_raw for rec in recorded.values() for frame in rec["frames"] for o in frame])
    refer = float(np.median(raw))  # about half the live tracks reported
    write_replayed(recorded, tmp_path / "b", 0.0, refer, 0.5)
    tracker = _tracker(threshold=0.0)
    tracker.cfg = tracker.cfg.replace(**{"tracker.refer_threshold": refer, "tracker.refer_momentum": 0.5})
    predict_split(tracker, data, "test", tmp_path / "c", progress=False)
    for name in recorded:
        replayed, online = read_mot(tmp_path / "b" / f"{name}.txt"), read_mot(tmp_path / "c" / f"{name}.txt")
        assert 0 < len(replayed) < len(read_mot(tmp_path / "a" / f"{name}.txt"))
        np.testing.assert_array_equal(replayed, online)
