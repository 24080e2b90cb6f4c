"""Achieved GFLOP/s per stage: the FLOPs of each stage, counted once on the eager modules with
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention; the bilinear sampling of
deformable attention and element-wise ops are not counted, so these are lower bounds), divided by the stage's
p50 time, and set against the GEMM peak of the same thread count (``bench.machine.gemm_peak``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.options import FRAME_STAGES
from echotrack.config import EchoTrackConfig
from echotrack.preprocess import preprocess_rgb
from model.network.echotrack import EchoTrack, TrackQueries

GFLOPS_STAGES = ("audio_encode", "backbone", "fusion", "decoder")  # the stages that do counted work


def count_flops(fn: Callable[[], Any]) -> int:
    """The FLOPs that ``FlopCounterMode`` counts in one call of ``fn``."""
    counter = FlopCounterMode(display=False)
    # Grad mode on: the counter's module tracker hooks autograd and fails under no_grad / inference_mode.
    with torch.enable_grad(), counter:
        fn()
    return int(counter.get_total_flops())


def stage_flops(model: EchoTrack, cfg: EchoTrackConfig, rgb: np.ndarray, query_16k: np.ndarray,
                num_tracks: int) -> dict[str, int]:
    """FLOPs of ``audio_encode`` (on ``query_16k``), ``backbone``, ``fusion`` and ``decoder`` (with
    ``num_tracks`` carried track queries) for one frame; ``preprocess`` and ``lifecycle`` are numpy: 0."""
    i, d = cfg.input, cfg.transformer.d_model
    image = torch.from_numpy(preprocess_rgb(rgb, (i.image_height, i.image_width), i.pixel_mean, i.pixel_std))[None]
    wave = torch.from_numpy(query_16k)[None]  # [1, S]
    with torch.no_grad():
        audio, audio_mask = model.encode_query(wave, None)  # [1, M, d], [1, M]
        features = model.encode_frame(image)
        visual, shapes = model.flatten_frame(features)  # [1, N, d]
        fused_visual, fused_audio = model.fuse(visual, audio, audio_mask)
    generator = torch.Generator().manual_seed(0)
    tracks = TrackQueries(*(torch.randn(1, num_tracks, d, generator=generator) for _ in range(3)),
                          0.1 + 0.8 * torch.rand(1, num_tracks, 4, generator=generator))
    return {
        "audio_encode": count_flops(lambda: model.encode_query(wave, None)),
        "preprocess": 0,
        "backbone": count_flops(lambda: model.flatten_frame(model.encode_frame(image))),
        "fusion": count_flops(lambda: model.fuse(visual, audio, audio_mask)),
        "decoder": count_flops(lambda: model.decode(fused_visual, fused_audio, audio_mask, tracks, shapes)),
        "lifecycle": 0,
    }


def add_achieved_gflops(runs: list[dict[str, Any]], flops: dict[str, int],
                        gemm_peak: dict[str, dict[str, Any]]) -> None:
    """Set each run's ``gflops``: per stage of ``GFLOPS_STAGES`` and for the whole frame, the achieved GFLOP/s
    at the p50 time and its share of the GEMM peak at the run's thread count."""
    frame_flops = sum(flops[s] for s in FRAME_STAGES)
    for run in runs:
        peak = gemm_peak[str(run["threads"])]["gflops"]
        run["gflops"] = {s: {"achieved": flops[s] / (1e6 * run["stages"][s]["p50"]),
                             "share_of_peak": flops[s] / (1e6 * run["stages"][s]["p50"]) / peak}
                         for s in GFLOPS_STAGES}
        run["gflops"]["frame"] = {"achieved": frame_flops / (1e6 * run["frame"]["p50"]),
                                  "share_of_peak": frame_flops / (1e6 * run["frame"]["p50"]) / peak}
