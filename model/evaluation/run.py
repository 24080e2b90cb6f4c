"""``echotrack eval``: track a split with the PyTorch model or the exported ONNX graphs, score it, report it."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import torch

from echotrack.engine import Engine, EngineTracker
from echotrack.models import DEFAULT_DIR, resolve_weights
from model.evaluation.inference import TorchTracker, predict_split
from model.evaluation.metrics import evaluate_predictions_dir, format_table
from model.training.train import load_trained

BACKENDS = ("torch", "onnx")


def _onnx_tracker(model_dir: Path, threads: int | None, pipelined: bool) -> EngineTracker:
    """The exported model on ``threads`` cores (default 2): with ``pipelined`` and 2 or more, two stages at once
    on half of them each."""
    cores = threads or 2
    overlap = pipelined and cores >= 2
    return EngineTracker(Engine(model_dir, threads=cores // 2 if overlap else cores), pipelined=overlap)


def _torch_tracker(weights: str | Path | None, threads: int | None) -> TorchTracker:
    if threads:
        torch.set_num_threads(threads)
    model, cfg = load_trained(resolve_weights(weights))
    return TorchTracker(model, cfg)


def run_eval(
    data: str | Path,
    split: str = "test",
    weights: str | Path | None = None,
    predictions: str | Path | None = None,
    out: str | Path | None = None,
    threads: int | None = None,
    progress: bool = True,
    backend: str = "torch",
    model_dir: str | Path | None = None,
    pipelined: bool = True,
) -> dict[str, Any]:
    """``echotrack eval``: track the split with a model (``weights``: a run directory, a ``model.pt``, or
    ``None`` / ``"default"`` for the bundled model) or score existing ``predictions``; print the table
    and write ``<out>/metrics.json`` (headline ``HOTA`` on a 0-100 scale) and the predictions.

    ``backend="onnx"`` tracks with the exported graphs of ``model_dir`` (an ``echotrack export`` directory;
    ``None``: the bundled model's) through ``echotrack.engine``, with the same lifecycle and metrics; its
    ``threads`` are the cores it uses (default 2). With ``pipelined`` and 2 cores or more the frames overlap
    (``StreamSession.run``: the two stages at once on ``threads // 2`` ONNX Runtime threads each); otherwise
    they run one at a time on ``threads``. The predictions are the same either way."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be 'torch' or 'onnx', got {backend!r}")
    out_dir = Path(out) if out is not None else None
    tracks = predictions is None
    if not tracks:
        pred_dir = Path(predictions)
    else:
        if backend == "onnx":
            model_dir = Path(model_dir) if model_dir is not None else DEFAULT_DIR
            tracker = _onnx_tracker(model_dir, threads, pipelined)
        else:
            tracker = _torch_tracker(weights, threads)
        pred_dir = out_dir / "predictions" if out_dir is not None else Path(tempfile.mkdtemp(prefix="echotrack-"))
        predict_split(tracker, data, split, pred_dir, progress=progress)
    results = evaluate_predictions_dir(data, split, pred_dir)
    report = {"HOTA": results["combined"]["HOTA"], "split": split, "data": str(data),
              "weights": None if not tracks or backend == "onnx" else str(weights or "default"),
              "backend": backend, "model": str(model_dir) if tracks and backend == "onnx" else None,
              "predictions": str(pred_dir), **results}
    print(format_table(results))
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")
        print(f"metrics written to {out_dir / 'metrics.json'}")
    return report
