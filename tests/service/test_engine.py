"""The torch-free engine (service/engine.py) against the PyTorch tracker (model/inference.py).

ARCHITECTURE.md invariants: 1. ``service.engine`` imports no torch (checked in a fresh interpreter);
2. for the same weights and frames the engine gives the same tracks as ``TorchTracker``. The untrained
tiny model scores every query near its prior, so the thresholds are set from its own scores on the
first frame (births, misses and ends all happen) and the comparison is not vacuous.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from echotrack.audio import load_audio
from echotrack.cli import build_parser
from echotrack.config import load_config
from echotrack.preprocess import read_image
from echotrack.tracking import sigmoid
from export.onnx_export import export_model
from model.data.datasets import detect_layout, list_sequences
from model.data.synth import generate
from model.echotrack import TrackQueries, build_echotrack
from model.evaluation import run_eval
from model.inference import TorchTracker
from service.engine import Engine, EngineError

NUM_FRAMES = 4


def _thresholds(model, cfg, rgb, wave) -> dict[str, float]:
    """Tracker thresholds at quantiles of the model's own first-frame scores."""
    tracker = TorchTracker(model, cfg)
    with torch.inference_mode():
        audio, mask = model.encode_query(torch.from_numpy(wave)[None], None)
        out = model(model.encode_frame(tracker.preprocess(rgb)), audio, mask, TrackQueries.empty(1, 32))
    scores = sigmoid(out.pred_logits[-1, 0].numpy()).max(-1)  # [Q]
    refer = sigmoid(out.refer_logits[-1, 0].numpy())  # [Q]
    return {"tracker.det_threshold": float(np.quantile(scores, 0.5)),
            "tracker.keep_threshold": float(np.quantile(scores, 0.3)),
            "tracker.refer_threshold": float(np.quantile(refer, 0.4)),
            "tracker.miss_tolerance_frames": 2}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("engine")
    data = root / "synth"
    generate(data, num_videos=1, num_frames=NUM_FRAMES, seed=3, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    sequences = list_sequences(data, "test")
    layout = detect_layout(data)
    frames = [read_image(layout.image_path(sequences[0].video, f)) for f in range(NUM_FRAMES)]
    waves = [load_audio(s.audio_path) for s in sequences[:3]]
    torch.manual_seed(0)
    base = load_config("tiny")
    model = build_echotrack(base).eval()
    cfg = base.replace(**_thresholds(model, base, frames[0], waves[0]))
    checkpoint = root / "model.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, checkpoint)
    export_model(model, cfg, root / "onnx", source_checkpoint=checkpoint)
    return SimpleNamespace(model=model, cfg=cfg, dir=root / "onnx", engine=Engine(root / "onnx", threads=2),
                           data=data, frames=frames, waves=waves, checkpoint=checkpoint)


def test_engine_tracks_equal_the_pytorch_tracker(setup):
    torch_tracker = TorchTracker(setup.model, setup.cfg)
    stream = setup.engine.new_stream()
    keys = ["a", "b"]
    for key, wave in zip(keys, setup.waves):
        torch_tracker.add_query(key, wave)
        stream.add_query(key, setup.engine.encode_query(wave))
    height, width = setup.frames[0].shape[:2]
    seen: dict[int, int] = {}
    for index, rgb in enumerate(setup.frames):
        want = torch_tracker.step(rgb)
        got = stream.step(rgb)
        assert got.frame_index == index and set(got.timings_ms) == {"preprocess", "backbone", "fusion", "decoder",
                                                                    "lifecycle"}
        assert list(got.results) == keys
        for key in keys:
            assert [r.track_id for r in got.results[key]] == [r.track_id for r in want[key]]
            for g, w in zip(got.results[key], want[key]):
                np.testing.assert_allclose(g.box_cxcywh * [width, height, width, height],
                                           w.box_cxcywh * [width, height, width, height], atol=0.5)
                assert abs(g.score - w.score) < 1e-4 and abs(g.refer_score - w.refer_score) < 1e-4
            for r in got.results[key]:
                seen[r.track_id] = seen.get(r.track_id, 0) + 1
            state = stream._queries[key]
            assert state.tracks["track_hs"].shape[1] == len(torch_tracker.queries[key].tracks)
    assert len(seen) >= 3 and max(seen.values()) >= 2  # tracks exist and some keep their ID over frames


def test_queries_share_the_backbone_and_change_between_frames(setup):
    engine = setup.engine
    stream = engine.new_stream()
    calls: list[str] = []
    original = engine.run

    def counting(name, feeds):
        calls.append(name)
        return original(name, feeds)

    engine.run = counting
    try:
        queries = [engine.encode_query(w) for w in setup.waves]
        calls.clear()
        stream.add_query("a", queries[0])
        stream.add_query("b", queries[1])
        assert set(stream.step(setup.frames[0]).results) == {"a", "b"}
        assert calls == ["backbone", "fusion", "decoder", "fusion", "decoder"]
        stream.add_query("c", queries[2])
        stream.remove_query("a")
        stream.remove_query("never-added")  # ignored
        assert stream.query_keys == ["b", "c"]
        calls.clear()
        assert set(stream.step(setup.frames[1]).results) == {"b", "c"}
        assert calls.count("backbone") == 1 and calls.count("decoder") == 2
        assert stream.backbone_runs == 2
    finally:
        del engine.run


def _track_ids(result):
    return {key: [(r.track_id, r.box_cxcywh.round(5).tolist()) for r in tracks]
            for key, tracks in result.results.items()}


def test_reset_restarts_the_stream_and_streams_run_on_threads(setup):
    engine = setup.engine
    query = engine.encode_query(setup.waves[0])

    def run_stream(out: list) -> None:
        stream = engine.new_stream()
        stream.add_query("q", query)
        out.extend(_track_ids(stream.step(rgb)) for rgb in setup.frames)
        stream.reset()
        out.append(_track_ids(stream.step(setup.frames[0])))

    sequential: list = []
    run_stream(sequential)
    assert sequential[-1] == sequential[0]  # after reset: frame 0 again, IDs from 1 again
    outputs = [[], []]
    threads = [threading.Thread(target=run_stream, args=(out,)) for out in outputs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outputs[0] == outputs[1] == sequential


def test_a_tampered_graph_is_refused_naming_the_file(setup, tmp_path):
    model_dir = tmp_path / "model"
    shutil.copytree(setup.dir, model_dir)
    with open(model_dir / "fusion.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(EngineError, match="fusion.onnx"):
        Engine(model_dir)
    (model_dir / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        Engine(model_dir)


def test_encode_query_checks_the_audio(setup):
    engine = setup.engine
    with pytest.raises(EngineError, match="shorter"):
        engine.encode_query(np.zeros(1600, np.float32))  # 0.1 s < min_audio_s
    with pytest.raises(EngineError, match="longer"):
        engine.encode_query(np.zeros(16000 * 31, np.float32))
    with pytest.raises(EngineError, match="mono"):
        engine.encode_query(np.zeros((2, 16000), np.float32))
    with pytest.raises(EngineError, match="non-finite"):
        engine.encode_query(np.full(16000, np.nan, np.float32))
    query = engine.encode_query(setup.waves[0])
    assert query.features.shape[0] == 1 and query.features.shape[2] == 32
    assert query.padding_mask.shape == query.features.shape[:2] and not query.padding_mask.any()
    assert query.duration_s == pytest.approx(len(setup.waves[0]) / 16000)


def test_the_engine_runs_without_importing_torch(setup):
    code = (
        "import sys, numpy as np\n"
        "from service.engine import Engine\n"
        f"engine = Engine({str(setup.dir)!r}, threads=1)\n"
        "stream = engine.new_stream()\n"
        "stream.add_query('q', engine.encode_query(np.zeros(8000, np.float32)))\n"
        "stream.step(np.zeros((64, 96, 3), np.uint8))\n"
        "assert 'torch' not in sys.modules, 'service.engine imported torch'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_eval_with_the_onnx_backend_scores_like_the_torch_backend(setup, tmp_path):
    onnx_report = run_eval(setup.data, "test", backend="onnx", model_dir=setup.dir, out=tmp_path / "onnx",
                           progress=False)
    torch_report = run_eval(setup.data, "test", weights=setup.checkpoint, out=tmp_path / "torch", progress=False)
    assert onnx_report["backend"] == "onnx" and onnx_report["model"] == str(setup.dir)
    assert (tmp_path / "onnx" / "metrics.json").is_file()
    for metric in ("HOTA", "MOTA", "IDF1"):
        assert onnx_report["combined"][metric] == pytest.approx(torch_report["combined"][metric], abs=1e-6)
    args = build_parser().parse_args(["eval", "--data", "d", "--backend", "onnx", "--model", "m"])
    assert (args.backend, args.model) == ("onnx", "m")
