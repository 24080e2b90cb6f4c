"""What the bench runs on: the model (trained weights, an untrained preset, or an export's source checkpoint)
and the clip (frames and spoken query) that every backend streams."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from echotrack.audio import load_audio
from echotrack.config import EchoTrackConfig, load_config
from echotrack.demo import default_clip_dir, find_clip
from echotrack.engine import read_manifest
from echotrack.models import resolve_weights
from echotrack.preprocess import read_image
from model.network.echotrack import EchoTrack, build_echotrack
from model.training.train import load_trained, weights_file

DEMO_DIR = default_clip_dir()


@dataclass
class BenchModel:
    """The eager model benchmarked, its config, and an existing export of it (``--model``) if any."""

    model: EchoTrack
    cfg: EchoTrackConfig
    source: str  # what the weights are: a checkpoint path, or "random init (<preset>)"
    model_dir: Path | None = None
    model_dir_int8: bool = False


def load_bench_model(weights: str | None = None, config: str | None = None,
                     model_dir: str | None = None) -> BenchModel:
    """The model to benchmark: trained ``weights`` (a run, ``model.pt`` or ``default``), an untrained
    ``config`` preset (latency does not depend on the weights), or an exported ``model_dir`` (its
    source checkpoint, when the manifest names one that exists, for the eager and re-exported backends)."""
    if config is not None:
        cfg = load_config(config)
        torch.manual_seed(cfg.train.seed)
        return BenchModel(build_echotrack(cfg).eval(), cfg, f"random init ({cfg.name})")
    if model_dir is not None:
        return _model_of_export(model_dir)
    path = resolve_weights(weights)
    model, cfg = load_trained(path)
    return BenchModel(model, cfg, str(weights_file(path)))


def _model_of_export(model_dir: str | Path) -> BenchModel:
    """The eager model behind an export: its source checkpoint if the manifest names one that exists, else
    an untrained model of the manifest's config (the exported graphs keep their own weights)."""
    manifest = read_manifest(model_dir)
    checkpoint = (manifest.get("source_checkpoint") or {}).get("path")
    int8 = bool(manifest.get("int8", False))
    if checkpoint is not None:
        path = Path(checkpoint) if Path(checkpoint).is_absolute() else Path(model_dir) / checkpoint
        if path.exists():
            model, cfg = load_trained(path)
            return BenchModel(model, cfg, str(path), Path(model_dir), int8)
    cfg = EchoTrackConfig.from_dict(manifest["config"])
    torch.manual_seed(cfg.train.seed)
    return BenchModel(build_echotrack(cfg).eval(), cfg,
                      f"{model_dir} (eager and re-exported backends: random init, no source checkpoint)",
                      Path(model_dir), int8)


def load_demo(clip_dir: str | Path = DEMO_DIR) -> tuple[list[np.ndarray], np.ndarray]:
    """A clip's RGB frames and its spoken query at 16 kHz: the bundled demo clip, or any directory that
    ``echotrack demo --clip`` takes (``echotrack.demo.find_clip``: ``frames/*.png|jpg`` and ``query.wav|flac|
    ogg|mp3``, or an Echo-KITTI root)."""
    clip = find_clip(clip_dir)
    return [read_image(p) for p in clip.frame_paths], load_audio(clip.audio_path)
