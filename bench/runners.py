"""The backends, each as a runner of frames that records the time per stage (``bench.options.FRAME_STAGES``):

- ``torch``: PyTorch eager under ``inference_mode``, ``torch.set_num_threads(threads)``, the stages of
  ``model.evaluation.inference.TorchTracker.step`` timed one by one (:class:`TorchStream`);
- ``onnx`` / ``onnx-int8``: ``echotrack.engine.Engine`` on an fp32 / int8 export (``StreamSession.step``
  reports the time per stage itself);
- ``onnx-pipelined`` / ``onnx-int8-pipelined``: the same exports streamed with ``StreamSession.run``: frame
  ``t + 1``'s preprocess, backbone and fusion on a worker thread while frame ``t``'s decoder and lifecycle run,
  each stage with ``threads // 2`` intra-op threads, so that the two stages together use ``threads`` cores (not
  run at 1 thread). Their whole-frame time is the interval between consecutive results (what bounds the frames
  per second); a frame's latency, from the frame's submission to its result, is kept beside it (``latency``),
  since every frame passes through both stages one after the other (:class:`PipelinedRunner`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.inputs import BenchModel
from bench.options import FRAME_STAGES, PIPELINED
from bench.stats import latency_stats
from bench.timing import run_interleaved, timed, torch_threads
from echotrack.config import EchoTrackConfig
from echotrack.engine import Engine
from echotrack.preprocess import preprocess_rgb
from echotrack.tracking import TrackLifecycle
from model.network.echotrack import EchoTrack, TrackQueries


class TorchStream:
    """``TorchTracker.step`` for one spoken query with a timer around each stage. The visual tokens
    are flattened once per frame, in ``backbone`` (as in the exported backbone graph)."""

    def __init__(self, model: EchoTrack, cfg: EchoTrackConfig, query_16k: np.ndarray) -> None:
        self.model = model.eval()
        self.cfg = cfg
        wave = torch.from_numpy(np.asarray(query_16k, dtype=np.float32))[None]  # [1, S]
        with torch.inference_mode():
            self.audio, self.audio_mask = model.encode_query(wave, torch.zeros_like(wave, dtype=torch.bool))
        self.lifecycle = TrackLifecycle.from_config(cfg.tracker)
        self.tracks = TrackQueries.empty(1, model.d_model)

    @property
    def num_tracks(self) -> int:
        return len(self.tracks)

    @torch.inference_mode()
    def step(self, rgb: np.ndarray) -> dict[str, float]:
        """One frame; returns the time per stage in ms."""
        i = self.cfg.input
        t0 = time.perf_counter()
        image = torch.from_numpy(preprocess_rgb(rgb, (i.image_height, i.image_width), i.pixel_mean,
                                                i.pixel_std)).unsqueeze(0)  # [1, 3, H, W]
        t1 = time.perf_counter()
        features = self.model.encode_frame(image)
        visual, shapes = self.model.flatten_frame(features)  # [1, N, d]
        t2 = time.perf_counter()
        fused_visual, fused_audio = self.model.fuse(visual, self.audio, self.audio_mask)
        t3 = time.perf_counter()
        out = self.model.decode(fused_visual, fused_audio, self.audio_mask, self.tracks, shapes)
        t4 = time.perf_counter()
        decision = self.lifecycle.step_logits(out.pred_logits[-1, 0].numpy(), out.refer_logits[-1, 0].numpy(),
                                              out.pred_boxes[-1, 0].numpy())
        self.tracks = out.carry(torch.from_numpy(decision.keep_query_idx))
        t5 = time.perf_counter()
        return dict(zip(FRAME_STAGES, (1e3 * (b - a) for a, b in zip((t0, t1, t2, t3, t4), (t1, t2, t3, t4, t5)))))


class FrameRunner:
    """One backend's frames, run in blocks: ``step(rgb) -> stage times`` over ``frames`` (cycled, each
    backend continuing its own sequence, so its tracks live on across blocks). ``context()`` wraps every
    block (the torch thread count). Warm-up frames are run and not recorded."""

    def __init__(self, step: Callable[[np.ndarray], dict[str, float]], num_tracks: Callable[[], int],
                 frames: list[np.ndarray], context: Callable[[], Any] | None = None) -> None:
        self.step, self.num_tracks, self.frames = step, num_tracks, frames
        self.context = context or nullcontext
        self.next_frame = 0
        self.per_stage: dict[str, list[float]] = {s: [] for s in FRAME_STAGES}
        self.whole: list[float] = []
        self.tracks: list[int] = []
        self.blocks: list[list[float]] = []  # whole-frame ms of each recorded block

    def run(self, count: int, record: bool = True) -> None:
        """The next ``count`` frames, one block; recorded unless ``record`` is false (warm-up)."""
        block = []
        with self.context():
            for _ in range(count):
                live = self.num_tracks()
                t0 = time.perf_counter()
                timings = self.step(self.frames[self.next_frame % len(self.frames)])
                elapsed = 1e3 * (time.perf_counter() - t0)
                self.next_frame += 1
                if not record:
                    continue
                for stage in FRAME_STAGES:
                    self.per_stage[stage].append(timings[stage])
                block.append(elapsed)
                self.tracks.append(live)
        if block:
            self.whole.extend(block)
            self.blocks.append(block)

    def result(self) -> dict[str, Any]:
        """Per-stage and whole-frame stats, FPS, live tracks, and the whole-frame ms of each block."""
        frame = latency_stats(self.whole)
        return {"stages": {s: latency_stats(v) for s, v in self.per_stage.items()}, "frame": frame,
                "fps": 1e3 / frame["p50"], "fps_mean": 1e3 / frame["mean"],
                "live_tracks": {"mean": float(np.mean(self.tracks)), "max": int(np.max(self.tracks)),
                                "median": float(np.median(self.tracks))},
                "blocks_ms": self.blocks}


class PipelinedRunner(FrameRunner):
    """A pipelined engine stream's frames in blocks (``StreamSession.run``): each block is one pipelined run over
    its frames, so the worker fills and drains once per block. A frame's recorded whole-frame time is the
    interval since the previous result (the first of a block: since the block started, which includes filling
    the pipeline); its latency, from being handed to the stream to its result, is kept apart."""

    def __init__(self, stream, frames: list[np.ndarray]) -> None:
        super().__init__(lambda rgb: stream.step(rgb).timings_ms, lambda: _stream_tracks(stream), frames)
        self.stream = stream
        self.latency: list[float] = []

    def run(self, count: int, record: bool = True) -> None:
        handed: list[float] = []

        def source():
            for _ in range(count):
                handed.append(time.perf_counter())
                yield self.frames[self.next_frame % len(self.frames)]
                self.next_frame += 1

        block, latency = [], []
        last = time.perf_counter()
        for index, result in enumerate(self.stream.run(source(), pipelined=True)):
            now = time.perf_counter()
            block.append(1e3 * (now - last))
            latency.append(1e3 * (now - handed[index]))
            last = now
            if record:
                for stage in FRAME_STAGES:
                    self.per_stage[stage].append(result.timings_ms[stage])
                self.tracks.append(self.num_tracks())
        if record and block:
            self.whole.extend(block)
            self.blocks.append(block)
            self.latency.extend(latency)

    def result(self) -> dict[str, Any]:
        return {**super().result(), "latency": latency_stats(self.latency)}


def torch_runner(model: EchoTrack, cfg: EchoTrackConfig, frames: list[np.ndarray], query_16k: np.ndarray,
                 threads: int) -> FrameRunner:
    """The ``torch`` backend's frames at ``threads`` (set around each block)."""
    with torch_threads(threads):
        stream = TorchStream(model, cfg, query_16k)
    return FrameRunner(stream.step, lambda: stream.num_tracks, frames, lambda: torch_threads(threads))


def torch_audio_encoder(model: EchoTrack, query_3s: np.ndarray, threads: int) -> Callable[[], Any]:
    """Audio encode of ``query_3s`` in eager PyTorch at ``threads``, as a call."""
    wave = torch.from_numpy(query_3s)[None]  # [1, S]
    mask = torch.zeros_like(wave, dtype=torch.bool)

    def encode():
        with torch_threads(threads), torch.inference_mode():
            return model.encode_query(wave, mask)

    return encode


def _stream_tracks(stream) -> int:
    # StreamSession keeps the carried track queries private (EngineTracker reads them the same way).
    return max((q.tracks["track_hs"].shape[1] for q in stream._queries.values()), default=0)


def engine_runner(engine, frames: list[np.ndarray], query_16k: np.ndarray, num_queries: int = 1,
                  pipelined: bool = False):
    """A stream of ``engine`` with ``num_queries`` copies of the query, and its :class:`FrameRunner` (a
    :class:`PipelinedRunner` for ``pipelined``)."""
    stream = engine.new_stream()
    encoded = engine.encode_query(query_16k)
    for q in range(num_queries):
        stream.add_query(f"q{q}", encoded)
    if pipelined:
        return PipelinedRunner(stream, frames), stream
    return FrameRunner(lambda rgb: stream.step(rgb).timings_ms, lambda: _stream_tracks(stream), frames), stream


def backend_runner(backend: str, bm: BenchModel, exports: dict[str, Path], frames: list[np.ndarray],
                   query_16k: np.ndarray, query_3s: np.ndarray, threads: int,
                   spin: bool) -> tuple[FrameRunner, Callable[[], Any]]:
    """One of ``bench.options.BACKENDS`` at ``threads``: its frame runner and its audio encode of ``query_3s``
    as a call. An ONNX backend runs the export in ``exports`` of its name without the pipelined suffix; a
    pipelined one gives each of its two stages ``threads // 2`` intra-op threads."""
    if backend == "torch":
        return (torch_runner(bm.model, bm.cfg, frames, query_16k, threads),
                torch_audio_encoder(bm.model, query_3s, threads))
    pipelined = backend.endswith(PIPELINED)
    engine = Engine(exports[backend.removesuffix(PIPELINED)], threads=threads // 2 if pipelined else threads,
                    spin=spin)
    runner, _ = engine_runner(engine, frames, query_16k, pipelined=pipelined)
    return runner, partial(engine.encode_query, query_3s)


def bench_engine(engine, frames: list[np.ndarray], query_16k: np.ndarray, query_3s: np.ndarray,
                 measured: int, warmup: int, audio_reps: int, num_queries: int = 1) -> dict[str, Any]:
    """``echotrack.engine.Engine`` alone (an ``onnx`` / ``onnx-int8`` backend): ``num_queries`` copies of the
    query on one stream; stage times are summed over the queries (``FrameResult.timings_ms``)."""
    runner, stream = engine_runner(engine, frames, query_16k, num_queries)
    run_interleaved({"only": runner}, measured, warmup, max(measured, 1))
    result = runner.result()
    result["backbone_runs_per_frame"] = stream.backbone_runs / (measured + warmup)
    audio = timed(lambda: engine.encode_query(query_3s), audio_reps) if audio_reps else []
    if audio:
        result["stages"] = {"audio_encode": latency_stats(audio), **result["stages"]}
    return result
