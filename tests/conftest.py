"""Fixtures shared by the test packages: the tiny spoken-query model and a tiny text-mode model, each
exported to ONNX once per session (the export, engine, service and bench tests use them; the dynamo
exporter is the slow part); ``export_under_config`` serves the same graphs under other tracker thresholds
without exporting again. Under pytest-xdist (``pyproject.toml``
runs the suite on two or more workers) the exported models are built by the first worker that needs
them and shared with the others (:func:`_shared_root`)."""

from __future__ import annotations

import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

NUM_TEXT_FRAMES = 4

if os.environ.get("PYTEST_XDIST_WORKER_COUNT") and "OMP_NUM_THREADS" not in os.environ:
    # pytest-xdist workers share the cores: one torch thread each (torch reads this when it is first imported).
    os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))


def _save_and_export(model, cfg, root: Path) -> Path:
    """Save ``root/model.pt`` (``{"config", "model"}``, what ``load_trained`` reads) and export it into
    ``root/onnx`` with ``export_model``. Returns ``root/onnx``."""
    import torch

    from export import onnx_export

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    checkpoint = root / "model.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, checkpoint)
    onnx_export.export_model(model, cfg, root / "onnx", source_checkpoint=checkpoint)
    return root / "onnx"


@contextmanager
def _shared_root(tmp_path_factory, name: str):
    """``(root, built)`` for a session fixture's files. Alone, a fresh ``root`` (``built`` False). Under
    pytest-xdist the workers share one ``root`` per test session, locked while a worker is inside the block:
    the first builds the files (``built`` False) and the others find them (``built`` True) and rebuild only
    their in-memory objects, which :func:`_check_same_export` compares with the saved ones."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        yield tmp_path_factory.mktemp(name), False
        return
    from filelock import FileLock

    root = tmp_path_factory.getbasetemp().parent / f"shared-{name}"  # the session's folder, above each worker's
    with FileLock(str(root) + ".lock"):
        done = root / ".built"
        yield root, done.exists()
        done.touch()


def _check_same_export(model, cfg, root: Path) -> None:
    """Raise unless ``root/model.pt`` (written by another worker) holds ``model``'s weights and ``cfg``."""
    import torch

    saved = torch.load(root / "model.pt", map_location="cpu", weights_only=True)
    state = model.state_dict()
    same = saved["config"] == cfg.to_dict() and saved["model"].keys() == state.keys() and all(
        torch.equal(saved["model"][k], v) for k, v in state.items())
    if not same:
        raise RuntimeError(f"{root}: another test worker exported a different model; the fixture must be "
                           "deterministic (seeded) to be shared between workers")


def _export_once(model, cfg, root: Path, built: bool) -> Path:
    """:func:`_save_and_export` unless another worker has (``built``): then check that it exported this model."""
    if built:
        _check_same_export(model, cfg, root)
        return root / "onnx"
    return _save_and_export(model, cfg, root)


@pytest.fixture(scope="session")
def own_score_thresholds():
    """``thresholds(model, cfg, rgb, query_inputs) -> {"tracker.*": value}``: tracker thresholds at
    quantiles of the untrained model's own first-frame scores for the query ``query_inputs`` (the
    arguments of ``model.encode_query``), so that births, misses and ends all happen and a comparison of
    two trackers is not vacuous. The refer threshold is kept below the best refer score among the
    detected queries, so the first frame has at least one track."""
    import torch

    from echotrack.tracking import sigmoid
    from model.evaluation.inference import TorchTracker
    from model.network.echotrack import TrackQueries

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
    from model.data.datasets import detect_layout, list_sequences
    from model.data.synth import generate
    from model.network.echotrack import build_echotrack

    with _shared_root(tmp_path_factory, "text-model") as (root, built):
        data = root / "synth"
        if not built:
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
        onnx_dir = _export_once(model, cfg, root, built)
    return SimpleNamespace(model=model, cfg=cfg, dir=onnx_dir, checkpoint=root / "model.pt", data=data,
                           frames=frames, sentences=sentences)


@pytest.fixture(scope="session")
def tiny_audio_export(tmp_path_factory):
    """The tiny preset's untrained spoken-query model (``torch.manual_seed(0)``, the preset's config) saved as
    ``model.pt`` and exported to ONNX. Shared by the session: a test must not change its model or files."""
    torch = pytest.importorskip("torch")
    from echotrack.config import load_config
    from model.network.echotrack import build_echotrack

    torch.manual_seed(0)
    cfg = load_config("tiny")
    model = build_echotrack(cfg).eval()
    with _shared_root(tmp_path_factory, "audio-model") as (root, built):
        onnx_dir = _export_once(model, cfg, root, built)
    return SimpleNamespace(model=model, cfg=cfg, dir=onnx_dir, checkpoint=root / "model.pt",
                           manifest=json.loads((onnx_dir / "manifest.json").read_text()))


@pytest.fixture(scope="session")
def export_under_config():
    """``export_under_config(export, cfg, dest) -> SimpleNamespace(model, cfg, dir, checkpoint, manifest)``:
    ``export`` (a fixture's exported model) under ``cfg``, a config that changes nothing in the graphs (the
    tracker's thresholds): ``dest/model.pt`` saved with the same weights and ``cfg``, and the ONNX files copied
    to ``dest/onnx`` with the manifest's config, thresholds and source checkpoint rewritten, as
    ``export_model(model, cfg, dest / "onnx", source_checkpoint=dest / "model.pt")`` would write them."""

    def under(export, cfg, dest: Path) -> SimpleNamespace:
        import torch

        from export.manifest import file_sha256, write_manifest

        graphs_of = lambda c: {k: v for k, v in c.to_dict().items() if k != "tracker"}  # noqa: E731
        if graphs_of(cfg) != graphs_of(export.cfg):
            raise ValueError("export_under_config changes only the tracker's settings; export the model instead")
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        checkpoint = dest / "model.pt"
        torch.save({"config": cfg.to_dict(), "model": export.model.state_dict()}, checkpoint)
        onnx_dir = dest / "onnx"
        shutil.copytree(export.dir, onnx_dir)
        manifest = {**export.manifest, "config": cfg.to_dict(), "thresholds": cfg.to_dict()["tracker"],
                    "source_checkpoint": {"path": os.path.relpath(checkpoint, onnx_dir),
                                          "sha256": file_sha256(checkpoint)}}
        write_manifest(manifest, onnx_dir)
        return SimpleNamespace(model=export.model, cfg=cfg, dir=onnx_dir, checkpoint=checkpoint, manifest=manifest)

    return under


@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    """A tiny Echo-Synth dataset (2 videos x 4 frames, 96x64) for the model and research tests."""
    from model.data.synth import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root, num_videos=2, num_frames=4, seed=3, voices=["en-US"], speeds=[1.0], snr_db=[None],
             size_hw=(64, 96), progress=False)
    return root
