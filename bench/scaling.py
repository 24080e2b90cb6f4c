"""Scaling curves on ONNX Runtime (a sequential backend at the largest thread count, a few frames per point):
input resolution (the same weights exported at several sizes), live tracks ``T`` (the decoder graph fed
directly), audio length, and the number of concurrent queries on one stream (one backbone run per frame,
fusion + decoder per query)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.inputs import BenchModel
from bench.options import BenchOptions
from bench.runners import bench_engine
from bench.stats import latency_stats
from bench.timing import timed
from echotrack.engine import Engine
from export import onnx_export


def scale_resolution(bm: BenchModel, onnx_dir: Path, frames, query_16k, threads: int, options: BenchOptions,
                     workdir: Path) -> list[dict[str, Any]]:
    """FPS of the same weights exported at each of ``options.resolutions_hw`` (the model's own size reuses
    ``onnx_dir``)."""
    points = []
    for height, width in options.resolutions_hw:
        t0 = time.perf_counter()
        if (height, width) == (bm.cfg.input.image_height, bm.cfg.input.image_width):
            model_dir, export_s = onnx_dir, 0.0
        else:
            cfg = bm.cfg.replace(**{"input.image_height": height, "input.image_width": width})
            model_dir = workdir / f"onnx-{height}x{width}"
            onnx_export.export_model(bm.model, cfg, model_dir)
            export_s = time.perf_counter() - t0
        r = bench_engine(Engine(model_dir, threads=threads, spin=options.spin), frames, query_16k, query_16k,
                         options.scaling_frames, 2, audio_reps=0)
        points.append({"image_hw": [height, width], "fps": r["fps"], "frame_p50_ms": r["frame"]["p50"],
                       "stages_p50_ms": {s: v["p50"] for s, v in r["stages"].items()}, "export_s": export_s})
    return points


def scale_tracks(engine, rgb: np.ndarray, query_16k: np.ndarray, options: BenchOptions) -> list[dict[str, Any]]:
    """Decoder latency with ``T`` carried track queries: the decoder graph fed directly, the track rows
    taken (cyclically) from a real first-frame decoder output."""
    query = engine.encode_query(query_16k)
    audio = {"audio_features": query.features, "audio_padding_mask": query.padding_mask}
    image = engine.preprocess(rgb)
    visual = engine.run_backbone(image)
    fused_visual, fused_audio = engine.run("fusion", {"visual_tokens": visual, **audio})
    stream_inputs = {"fused_visual": fused_visual, "fused_audio": fused_audio,
                     "audio_padding_mask": query.padding_mask}
    d = engine.config.transformer.d_model
    empty = {name: np.zeros((1, 0, 4 if name == "track_boxes_cxcywh" else d), dtype=np.float32)
             for name in ("track_hs", "track_query_pos", "track_tgt", "track_boxes_cxcywh")}  # T = 0
    _, boxes, _, hs, query_pos, tgt = engine.run("decoder", {**stream_inputs, **empty})
    points = []
    for num_tracks in options.tracks:
        rows = np.arange(num_tracks) % hs.shape[1]  # [T]
        tracks = {"track_hs": hs[:, rows], "track_query_pos": query_pos[:, rows], "track_tgt": tgt[:, rows],
                  "track_boxes_cxcywh": boxes[:, rows]}
        feeds = {**stream_inputs, **tracks}
        times = timed(lambda feeds=feeds: engine.run("decoder", feeds), options.scaling_frames, warmup=2)
        stats = latency_stats(times)
        points.append({"tracks": num_tracks, "decoder_p50_ms": stats["p50"], "decoder_p90_ms": stats["p90"]})
    return points


def scale_audio(engine, frames, query_16k: np.ndarray, options: BenchOptions) -> list[dict[str, Any]]:
    """Audio-encode latency and per-frame FPS (fusion and decoder see ``M`` audio tokens) per length."""
    i = engine.config.input
    points = []
    for seconds in options.audio_seconds:
        seconds = min(max(seconds, i.min_audio_s), i.max_audio_s)
        wave = np.resize(query_16k, int(round(seconds * i.sample_rate_hz)))  # tiled: [S]
        r = bench_engine(engine, frames, wave, wave, options.scaling_frames, 2, audio_reps=3)
        points.append({"seconds": seconds, "audio_tokens": int(engine.encode_query(wave).features.shape[1]),
                       "audio_encode_p50_ms": r["stages"]["audio_encode"]["p50"], "fps": r["fps"],
                       "frame_p50_ms": r["frame"]["p50"]})
    return points


def scale_queries(engine, frames, query_16k: np.ndarray, options: BenchOptions) -> list[dict[str, Any]]:
    """FPS with ``n`` concurrent queries on one stream (the backbone runs once per frame)."""
    points = []
    for n in options.queries:
        r = bench_engine(engine, frames, query_16k, query_16k, options.scaling_frames, 2, audio_reps=0,
                         num_queries=n)
        points.append({"queries": n, "fps": r["fps"], "frame_p50_ms": r["frame"]["p50"],
                       "backbone_runs_per_frame": r["backbone_runs_per_frame"],
                       "stages_p50_ms": {s: v["p50"] for s, v in r["stages"].items()}})
    return points


def scaling_curves(bm: BenchModel, exports: dict[str, Path], frames: list[np.ndarray], query_16k: np.ndarray,
                   threads: int, options: BenchOptions, workdir: Path,
                   log: Callable[[str], None]) -> dict[str, Any] | None:
    """The report's ``scaling``: the four curves on the ``onnx`` export (else the first export there is) at
    ``threads``; None, said in ``log``, when only ``torch`` ran."""
    backend = "onnx" if "onnx" in exports else next(iter(exports), None)
    if backend is None:
        log("scaling curves skipped: they run on ONNX Runtime (add the onnx backend)")
        return None
    log(f"scaling curves ({backend}, {threads} thread(s)) ...")
    engine = Engine(exports[backend], threads=threads, spin=options.spin)
    return {
        "backend": backend, "threads": threads, "frames_per_point": options.scaling_frames,
        "resolution": scale_resolution(bm, exports[backend], frames, query_16k, threads, options, workdir),
        "tracks": scale_tracks(engine, frames[0], query_16k, options),
        "audio_length": scale_audio(engine, frames, query_16k, options),
        "queries": scale_queries(engine, frames, query_16k, options),
    }
