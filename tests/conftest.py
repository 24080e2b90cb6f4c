"""Fixtures shared by the test packages: a tiny text-mode model exported to ONNX once per session (the
export, engine and service tests all use it; the dynamo exporter is the slow part)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

NUM_TEXT_FRAMES = 4


@pytest.fixture(scope="session")
def own_score_thresholds():
    """``thresholds(model, cfg, rgb, query_inputs) -> {"tracker.*": value}``: tracker thresholds at
    quantiles of the untrained model's own first-frame scores for the query ``query_inputs`` (the
    arguments of ``model.encode_query``), so that births, misses and ends all happen and a comparison of
    two trackers is not vacuous. The refer threshold is kept below the best refer score among the
    detected queries, so the first frame has at least one track."""
    import torch

    from echotrack.tracking import sigmoid
    from model.echotrack import TrackQueries
    from model.inference import TorchTracker

    def thresholds(model, cfg, rgb: np.ndarray, query_inputs: tuple) -> dict[str, float]:
        with torch.inference_mode():
            audio, mask = model.encode_query(*query_inputs)
            image = TorchTracker(model, cfg).preprocess(rgb)
            out = model(model.encode_frame(image), audio, mask, TrackQueries.empty(1, model.d_model))
        scores = sigmoid(out.pred_logits[-1, 0].numpy()).max(-1)  # [Q]
        refer = sigmoid(out.refer_logits[-1, 0].numpy())  # [Q]
        det = float(np.quantile(scores, 0.5))
        refer_threshold = min(float(np.quantile(refer, 0.4)), float(refer[scores > det].max()) - 1e-6)
        return {"tracker.det_threshold": det, "tracker.keep_threshold": float(np.quantile(scores, 0.3)),
                "tracker.refer_threshold": refer_threshold, "tracker.miss_tolerance_frames": 2}

    return thresholds


@pytest.fixture(scope="session")
def tiny_text_export(tmp_path_factory, own_score_thresholds):
    """A tiny untrained text-mode model (``query_encoder.kind "text"``: from-scratch BERT on the
    ByteTokenizer) with its own-score thresholds, saved as ``model.pt`` and exported to ONNX, and a
    4-frame Echo-Synth split whose expressions carry the sentences."""
    torch = pytest.importorskip("torch")
    from echotrack.config import load_config
    from echotrack.preprocess import read_image
    from export.onnx_export import export_model
    from model.data.datasets import detect_layout, list_sequences
    from model.data.synth import generate
    from model.echotrack import build_echotrack

    root = tmp_path_factory.mktemp("text-model")
    data = root / "synth"
    generate(data, num_videos=1, num_frames=NUM_TEXT_FRAMES, seed=3, voices=["en-US"], speeds=[1.0],
             snr_db=[None], size_hw=(64, 96), progress=False)
    sequences = list_sequences(data, "test")
    layout = detect_layout(data)
    frames = [read_image(layout.image_path(sequences[0].video, f)) for f in range(NUM_TEXT_FRAMES)]
    sentences = [s.sentence for s in sequences]
    torch.manual_seed(0)
    base = load_config("tiny").replace(**{"query_encoder.kind": "text"})
    model = build_echotrack(base).eval()
    cfg = base.replace(**own_score_thresholds(model, base, frames[0],
                                              tuple(model.query_encoder.tokenize(sentences[:1]))))
    checkpoint = root / "model.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, checkpoint)
    export_model(model, cfg, root / "onnx", source_checkpoint=checkpoint)
    return SimpleNamespace(model=model, cfg=cfg, dir=root / "onnx", checkpoint=checkpoint, data=data,
                           frames=frames, sentences=sentences)
