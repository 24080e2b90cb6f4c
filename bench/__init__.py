"""``echotrack bench``: CPU latency of the PyTorch model and of its ONNX Runtime export (issue 4, "Benchmark").

Every backend runs the same frames (the bundled demo clip or ``--clip``, cycled) and the same spoken query, in one
process. At each thread count the backends take turns in rounds of ``block`` frames (``--block``, default
5; the order rotates each round), so a drift of the machine's speed, common on a shared CPU, hits them
alike and the ratios between them are paired. Each ratio comes with a 95 % bootstrap interval over the
rounds. The audio encode's repetitions take turns the same way. Every block and turn starts after ``SETTLE_S``
of untimed idle time, so that torch's spin-waiting threads do not slow the ONNX Runtime run after them. The backends:

- ``torch``: PyTorch eager under ``inference_mode``, ``torch.set_num_threads(threads)``, the stages of
  ``model.evaluation.inference.TorchTracker.step`` timed one by one (:class:`TorchStream`);
- ``onnx`` / ``onnx-int8``: ``echotrack.engine.Engine`` on an fp32 / int8 export (``StreamSession.step``
  reports the time per stage itself);
- ``onnx-pipelined`` / ``onnx-int8-pipelined``: the same exports streamed with ``StreamSession.run``: frame
  ``t + 1``'s preprocess, backbone and fusion on a worker thread while frame ``t``'s decoder and lifecycle run,
  each stage with ``threads // 2`` intra-op threads, so that the two stages together use ``threads`` cores (not
  run at 1 thread). Their whole-frame time is the interval between consecutive results (what bounds the frames
  per second); a frame's latency, from the frame's submission to its result, is reported beside it
  (``latency``), since every frame now passes through both stages one after the other.

The stages follow the model's split (paper Sec. 3, Fig. 2): ``audio_encode`` (HuBERT + projection,
Sec. 3.1; once per query, timed on 3 s of speech), ``preprocess``, ``backbone`` (ResNet, input projection,
flattening), ``fusion`` (Bi-FCFM, Eq. 1-10), ``decoder`` (deformable encoder, QIM, decoder, heads,
Eq. 12-13) and ``lifecycle`` (``echotrack.tracking.TrackLifecycle``). For each: p50 / p90 / p99 in ms
over the measured frames (warm-up frames excluded); end-to-end FPS is ``1000 / p50`` of the whole-frame
time (and ``1000 / mean``).

Achieved GFLOP/s: the FLOPs of each stage are counted once on the eager modules with
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention; the bilinear sampling of
deformable attention and element-wise ops are not counted, so these are lower bounds) and divided by the
stage's p50. The reference is a 1024 x 1024 fp32 GEMM timed in the same run with the same thread count,
before and after each thread count's runs. Those peaks also check the machine (:func:`machine_warnings`: the
report's ``warnings`` and the markdown's "Machine check" lines): whether other work shared the cores, and
whether the machine's speed changed while the runs went on.

Scaling curves (``onnx``, the largest thread count, a few frames per point): input resolution (the same
weights exported at several sizes), live tracks ``T`` (the decoder graph fed directly), audio length,
and the number of concurrent queries on one stream (one backbone run per frame, fusion + decoder per
query).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echotrack.audio import load_audio
from echotrack.config import EchoTrackConfig
from echotrack.models import DEFAULT_DIR
from echotrack.preprocess import preprocess_rgb, read_image
from echotrack.tracking import TrackLifecycle
from model.network.echotrack import EchoTrack, TrackQueries

BACKENDS = ("torch", "onnx", "onnx-int8", "onnx-pipelined", "onnx-int8-pipelined")
PIPELINED = "-pipelined"  # suffix of a backend streamed with StreamSession.run (two stages at once)
STAGES = ("audio_encode", "preprocess", "backbone", "fusion", "decoder", "lifecycle")
FRAME_STAGES = STAGES[1:]
DEMO_DIR = DEFAULT_DIR / "demo"
QUERY_SECONDS = 3.0  # the audio-encode stage is timed on this much speech
GEMM_SIZE = 1024
# Idle time before each timed call or block that follows another library's: torch's OpenMP workers spin-wait
# for some milliseconds after each parallel region, and ONNX Runtime's threads, run then, share the cores with
# them: on session 33's machine its 1024^3 GEMM at 2 threads took 24.5 ms right after a torch call, 19.4 ms
# 3 ms later and 15.6 ms from 10 ms on (so the GEMM peak read ONNX Runtime at about 90 GFLOP/s instead of 142,
# and the first frame of each block after torch's was slowed). Not timed; the same for every backend.
SETTLE_S = 0.03
# The instruction sets the kernels choose between: int8 products gain most with a dot-product (VNNI) unit, so
# int8 / fp32 differs between machines that read alike in fp32.
KERNEL_ISA = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_int8", "asimddp", "i8mm")
# Machine checks on the GEMM peaks (``machine_warnings``). Quiet 2-core runs of sessions 28-34 read the 2-thread
# peak at 0.74-1.02 of twice the 1-thread one (0.74: session 29's Zen 5); runs on a shared machine (another
# job on the other core: PyTorch at 2 threads slower than at 1) at 0.47-0.69. The peak is timed before and
# after each thread count's runs: quiet runs kept the two within 0.78-1.0 of each other, runs whose machine
# slowed down or sped up meanwhile read 0.61-0.71.
MIN_THREAD_EFFICIENCY = 0.7
MIN_PEAK_STABILITY = 0.75


@dataclass
class BenchOptions:
    """What to measure. ``frames`` are measured frames; ``warmup`` more run first and are not counted
    (default ``min(5, max(1, frames // 4))``). Scaling points run ``scaling_frames`` frames each."""

    backends: tuple[str, ...] = BACKENDS
    threads: tuple[int, ...] = (1, 2)
    frames: int = 60
    warmup: int | None = None
    block: int = 5  # frames per backend per round: backends take turns (interleaved), see the module doc
    audio_reps: int = 10
    scaling: bool = True
    scaling_frames: int = 8
    resolutions_hw: tuple[tuple[int, int], ...] = ((160, 256), (192, 320), (256, 448))
    tracks: tuple[int, ...] = (0, 10, 30, 60)
    audio_seconds: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0)
    queries: tuple[int, ...] = (1, 2, 4)
    spin: bool = True  # ONNX Runtime threads spin within a run (echotrack.engine.session_options)

    def __post_init__(self) -> None:
        unknown = [b for b in self.backends if b not in BACKENDS]
        if unknown or not self.backends:
            raise ValueError(f"backends: unknown {unknown} (choose from {', '.join(BACKENDS)})")
        if not self.threads or any(not isinstance(t, int) or t < 1 for t in self.threads):
            raise ValueError(f"threads must be positive integers, got {self.threads}")
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.warmup is None:
            self.warmup = min(5, max(1, self.frames // 4))
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if self.block < 1:
            raise ValueError(f"block must be >= 1, got {self.block}")


@dataclass
class BenchModel:
    """The eager model benchmarked, its config, and an existing export of it (``--model``) if any."""

    model: EchoTrack
    cfg: EchoTrackConfig
    source: str  # what the weights are: a checkpoint path, or "random init (<preset>)"
    model_dir: Path | None = None
    model_dir_int8: bool = False


# ---- statistics ----------------------------------------------------------------------------------
def cpu_description(cpuinfo: str | Path = "/proc/cpuinfo") -> dict[str, Any]:
    """``{"model": ..., "isa": [...]}``: the CPU's model name (with x86's family and model numbers, which tell
    generations apart where a virtual machine names only "AMD EPYC": 25/17 is Zen 4, 26 Zen 5) and which of
    ``KERNEL_ISA`` it has, from Linux's ``/proc/cpuinfo``; elsewhere ``platform.processor()`` and no list."""
    fields: dict[str, str] = {}
    flags: set[str] = set()
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            key = key.strip().lower()
            if key in ("flags", "features"):
                flags = flags or set(value.split())
            elif key in ("model name", "cpu model", "hardware", "cpu family", "model"):
                fields.setdefault(key, value.strip())
    except OSError:
        pass
    name = fields.get("model name") or fields.get("cpu model") or fields.get("hardware")
    name = name or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    return {"model": name, "isa": [isa for isa in KERNEL_ISA if isa in flags]}


def latency_stats(values_ms: Sequence[float]) -> dict[str, float]:
    """p50 / p90 / p99 / mean of latencies in ms (numpy's linear-interpolation percentiles)."""
    values = np.asarray(values_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "mean": float(values.mean()),
            "n": int(values.size)}


def _timed(fn: Callable[[], Any], reps: int, warmup: int = 1) -> list[float]:
    return timed_interleaved({"fn": fn}, reps, warmup)["fn"]


def timed_interleaved(calls: dict[str, Callable[[], Any]], reps: int, warmup: int = 1,
                      settle_s: float = SETTLE_S) -> dict[str, list[float]]:
    """ms per call of each of ``calls``, taking turns (``warmup`` untimed calls each first), ``reps`` each;
    with several calls, ``settle_s`` of idle time before each timed one (``SETTLE_S``)."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(reps):
        for name, call in calls.items():
            if len(calls) > 1 and settle_s > 0:
                time.sleep(settle_s)
            t0 = time.perf_counter()
            call()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return times


@contextmanager
def torch_threads(threads: int):
    """``torch.set_num_threads(threads)`` inside the block, the previous value restored after it."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _ort_matmul(a: np.ndarray, b: np.ndarray, threads: int) -> Callable[[], Any]:
    """A call of ONNX Runtime's fp32 ``MatMul`` on ``a @ b`` (a one-node graph, both operands inputs), in a
    session with the engine's options on ``threads`` threads."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from echotrack.engine import session_options

    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, list(x.shape)) for name, x in (("a", a), ("b", b))]
    output = helper.make_tensor_value_info("c", TensorProto.FLOAT, [a.shape[0], b.shape[1]])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm_peak", inputs, [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    session = ort.InferenceSession(model.SerializeToString(), session_options(threads, "gemm_peak"),
                                   providers=["CPUExecutionProvider"])
    feed = {"a": a, "b": b}
    return lambda: session.run(None, feed)


def gemm_peak(threads: int, size: int = GEMM_SIZE, reps: int = 10) -> dict[str, Any]:
    """GFLOP/s of a ``size x size`` fp32 matmul (``2 size^3`` FLOPs) on ``threads`` threads, with each library
    the bench runs: ``torch.mm`` and ONNX Runtime's ``MatMul``, taking turns, ``reps`` runs each.

    Their kernels differ by machine: on session 29's AVX-512 machine ONNX Runtime's ran 2.1x torch's at 1
    thread, so a peak from torch alone was beaten by ONNX Runtime's backbone (154 %). The peak is the
    better library's best run (``gflops``, ``library``); ``by_library`` has each one's best and median.
    """
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=generator)
    b = torch.randn(size, size, generator=generator)
    out = torch.empty(size, size)
    with torch_threads(threads):
        times = timed_interleaved({"torch": lambda: torch.mm(a, b, out=out),
                                   "onnxruntime": _ort_matmul(a.numpy(), b.numpy(), threads)}, reps, warmup=3)
    flops = 2.0 * size**3
    by_library = {name: {"gflops": flops / (1e6 * min(t)), "gflops_median": flops / (1e6 * float(np.median(t)))}
                  for name, t in times.items()}
    library = max(by_library, key=lambda name: by_library[name]["gflops"])
    return {"size": size, "threads": threads, "library": library, **by_library[library], "by_library": by_library}


# ---- FLOP counting on the eager modules ------------------------------------------------------------
def _count_flops(fn: Callable[[], Any]) -> int:
    from torch.utils.flop_counter import FlopCounterMode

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
        fine = model.fine_map(features)  # [1, d, H/4, W/4] or None
        fused_visual, fused_audio = model.fuse(visual, audio, audio_mask)
    generator = torch.Generator().manual_seed(0)
    tracks = TrackQueries(*(torch.randn(1, num_tracks, d, generator=generator) for _ in range(3)),
                          0.1 + 0.8 * torch.rand(1, num_tracks, 4, generator=generator))
    return {
        "audio_encode": _count_flops(lambda: model.encode_query(wave, None)),
        "preprocess": 0,
        "backbone": _count_flops(lambda: model.flatten_frame(model.encode_frame(image))),
        "fusion": _count_flops(lambda: model.fuse(visual, audio, audio_mask)),
        "decoder": _count_flops(lambda: model.decode(fused_visual, fused_audio, audio_mask, tracks, shapes, image,
                                                     fine)),
        "lifecycle": 0,
    }


# ---- the PyTorch eager path, timed ----------------------------------------------------------------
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
        fine = self.model.fine_map(features)
        t2 = time.perf_counter()
        fused_visual, fused_audio = self.model.fuse(visual, self.audio, self.audio_mask)
        t3 = time.perf_counter()
        out = self.model.decode(fused_visual, fused_audio, self.audio_mask, self.tracks, shapes, image, fine)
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


def run_interleaved(runners: dict[str, FrameRunner], measured: int, warmup: int, block: int,
                    settle_s: float = SETTLE_S) -> None:
    """Warm each runner up, then ``measured`` frames each in rounds of ``block`` frames per runner; the
    order rotates every round (round r starts with runner r mod n), so no runner always follows another.
    With several runners each block starts after ``settle_s`` of idle time (``SETTLE_S``)."""
    for runner in runners.values():
        runner.run(warmup, record=False)
    names = list(runners)
    done = 0
    for r in range(-(-measured // block)):
        count = min(block, measured - done)
        for name in names[r % len(names):] + names[: r % len(names)]:
            if len(runners) > 1 and settle_s > 0:
                time.sleep(settle_s)
            runners[name].run(count)
        done += count


def paired_ratio(num_blocks: list[list[float]], den_blocks: list[list[float]], resamples: int = 2000,
                 seed: int = 0) -> dict[str, float]:
    """FPS ratio ``num / den`` = p50 frame time of ``den`` over that of ``num``, with a 95 % bootstrap interval
    that resamples the rounds (block ``i`` of both ran in the same round, so each draw keeps them paired)."""
    if len(num_blocks) != len(den_blocks) or not num_blocks:
        raise ValueError(f"need the same number of rounds for both, got {len(num_blocks)} and {len(den_blocks)}")

    def ratio(rounds: Sequence[int]) -> float:
        num = np.concatenate([num_blocks[i] for i in rounds])
        den = np.concatenate([den_blocks[i] for i in rounds])
        return float(np.median(den) / np.median(num))

    rng = np.random.default_rng(seed)
    n = len(num_blocks)
    draws = [ratio(rng.integers(0, n, size=n)) for _ in range(resamples)]
    low, high = np.percentile(draws, [2.5, 97.5])
    return {"ratio": ratio(range(n)), "low": float(low), "high": float(high), "rounds": n}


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


def bench_engine(engine, frames: list[np.ndarray], query_16k: np.ndarray, query_3s: np.ndarray,
                 measured: int, warmup: int, audio_reps: int, num_queries: int = 1) -> dict[str, Any]:
    """``echotrack.engine.Engine`` (an ``onnx`` / ``onnx-int8`` backend): ``num_queries`` copies of the
    query on one stream; stage times are summed over the queries (``FrameResult.timings_ms``)."""
    runner, stream = engine_runner(engine, frames, query_16k, num_queries)
    run_interleaved({"only": runner}, measured, warmup, max(measured, 1))
    result = runner.result()
    result["backbone_runs_per_frame"] = stream.backbone_runs / (measured + warmup)
    audio = _timed(lambda: engine.encode_query(query_3s), audio_reps) if audio_reps else []
    if audio:
        result["stages"] = {"audio_encode": latency_stats(audio), **result["stages"]}
    return result


# ---- scaling curves (onnx) -------------------------------------------------------------------------
def scale_resolution(bm: BenchModel, onnx_dir: Path, frames, query_16k, threads: int, options: BenchOptions,
                     workdir: Path) -> list[dict[str, Any]]:
    """FPS of the same weights exported at each of ``options.resolutions_hw``."""
    from echotrack.engine import Engine
    from export.onnx_export import export_model

    points = []
    for height, width in options.resolutions_hw:
        t0 = time.perf_counter()
        if (height, width) == (bm.cfg.input.image_height, bm.cfg.input.image_width):
            model_dir, export_s = onnx_dir, 0.0
        else:
            cfg = bm.cfg.replace(**{"input.image_height": height, "input.image_width": width})
            model_dir = workdir / f"onnx-{height}x{width}"
            export_model(bm.model, cfg, model_dir)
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
    visual, frame_feeds = engine.run_backbone(image)
    fused_visual, fused_audio = engine.run("fusion", {"visual_tokens": visual, **audio})
    stream_inputs = {"fused_visual": fused_visual, "fused_audio": fused_audio,
                     "audio_padding_mask": query.padding_mask, **frame_feeds}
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
        times = _timed(lambda feeds=feeds: engine.run("decoder", feeds), options.scaling_frames, warmup=2)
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


# ---- the whole benchmark ---------------------------------------------------------------------------
def load_demo(clip_dir: str | Path = DEMO_DIR) -> tuple[list[np.ndarray], np.ndarray]:
    """A clip's RGB frames and its spoken query at 16 kHz: the bundled demo clip, or any directory that
    ``echotrack demo --clip`` takes (``echotrack.demo.find_clip``: ``frames/*.png|jpg`` and ``query.wav|flac|
    ogg|mp3``, or an Echo-KITTI root)."""
    from echotrack.demo import find_clip

    clip = find_clip(clip_dir)
    return [read_image(p) for p in clip.frame_paths], load_audio(clip.audio_path)


def run_bench(bm: BenchModel, out_dir: str | Path, options: BenchOptions | None = None,
              clip_dir: str | Path = DEMO_DIR, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the benchmark, write ``bench.json``, ``bench.md`` and ``bench.png`` into ``out_dir``; returns
    the report (``report["fps"][backend]``: FPS at the largest thread count)."""
    import onnxruntime as ort

    from echotrack.engine import Engine
    from export.onnx_export import export_model

    options = options or BenchOptions()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames, query = load_demo(clip_dir)
    i = bm.cfg.input
    query_3s = np.resize(query, int(QUERY_SECONDS * i.sample_rate_hz)).astype(np.float32)  # tiled: [S]
    report: dict[str, Any] = {
        "config": bm.cfg.name, "weights": bm.source, "image_hw": [i.image_height, i.image_width],
        "clip": str(clip_dir), "frames": options.frames, "warmup": options.warmup,
        "query_s": len(query) / i.sample_rate_hz,
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    **{f"cpu_{key}": value for key, value in cpu_description().items()},
                    "torch": torch.__version__, "onnxruntime": ort.__version__},
        "ort_spin": options.spin, "block": options.block, "gemm_peak": {}, "runs": [], "export_s": {},
    }
    with tempfile.TemporaryDirectory(prefix="echotrack-bench-") as tmp:
        exports: dict[str, Path] = {}
        for backend in dict.fromkeys(b.removesuffix(PIPELINED) for b in options.backends):
            if backend == "torch":
                continue
            int8 = backend == "onnx-int8"
            if bm.model_dir is not None and bm.model_dir_int8 == int8:
                exports[backend] = bm.model_dir
                continue
            log(f"exporting {backend} ...")
            t0 = time.perf_counter()
            export_model(bm.model, bm.cfg, Path(tmp) / backend, int8=int8)
            report["export_s"][backend] = time.perf_counter() - t0
            exports[backend] = Path(tmp) / backend
        for threads in options.threads:
            backends = [b for b in options.backends if threads >= 2 or not b.endswith(PIPELINED)]
            if len(backends) < len(options.backends):
                log(f"pipelined backends skipped at {threads} thread: their two stages run at once, on "
                    f"threads // 2 intra-op threads each")
            before = gemm_peak(threads)
            log(f"{', '.join(backends)}, {threads} thread(s), taking turns in blocks of "
                f"{options.block}: {options.warmup} + {options.frames} frames each ...")
            runners, engines = {}, {}
            for backend in backends:
                if backend == "torch":
                    runners[backend] = torch_runner(bm.model, bm.cfg, frames, query, threads)
                else:
                    pipelined = backend.endswith(PIPELINED)
                    engines[backend] = Engine(exports[backend.removesuffix(PIPELINED)],
                                              threads=threads // 2 if pipelined else threads, spin=options.spin)
                    runners[backend], _ = engine_runner(engines[backend], frames, query, pipelined=pipelined)
            run_interleaved(runners, options.frames, options.warmup, options.block)
            encoders = {backend: torch_audio_encoder(bm.model, query_3s, threads) if backend == "torch"
                        else partial(engines[backend].encode_query, query_3s) for backend in backends}
            audio = timed_interleaved(encoders, options.audio_reps)
            for backend, runner in runners.items():
                r = runner.result()
                r["stages"] = {"audio_encode": latency_stats(audio[backend]), **r["stages"]}
                report["runs"].append({"backend": backend, "threads": threads, **r})
            # measured before and after the runs: on a shared machine the better of the two is the peak
            after = gemm_peak(threads)
            report["gemm_peak"][str(threads)] = {**max(before, after, key=lambda g: g["gflops"]),
                                                 "gflops_before": before["gflops"], "gflops_after": after["gflops"]}
        flops_tracks = int(np.median([r["live_tracks"]["median"] for r in report["runs"]]))
        flops = stage_flops(bm.model, bm.cfg, frames[0], query_3s, flops_tracks)
        report["flops"] = {"per_stage": flops, "decoder_tracks": flops_tracks, "audio_s": QUERY_SECONDS}
        for run in report["runs"]:
            peak = report["gemm_peak"][str(run["threads"])]["gflops"]
            run["gflops"] = {s: {"achieved": flops[s] / (1e6 * run["stages"][s]["p50"]),
                                 "share_of_peak": flops[s] / (1e6 * run["stages"][s]["p50"]) / peak}
                             for s in ("audio_encode", "backbone", "fusion", "decoder")}
            frame_flops = sum(flops[s] for s in FRAME_STAGES)
            run["gflops"]["frame"] = {"achieved": frame_flops / (1e6 * run["frame"]["p50"]),
                                      "share_of_peak": frame_flops / (1e6 * run["frame"]["p50"]) / peak}
        top = max(options.threads)
        report["fps"] = {r["backend"]: r["fps"] for r in report["runs"] if r["threads"] == top}
        report["ratios_paired"] = _paired(report["runs"])
        report["ratios"] = {name: {t: v["ratio"] for t, v in by_threads.items()}  # FPS ratios, for reading
                            for name, by_threads in report["ratios_paired"].items()}
        if bm.cfg.name == "edge":
            report["targets"] = _edge_targets(report)
        report["warnings"] = machine_warnings(report["gemm_peak"])
        for warning in report["warnings"]:
            log(f"warning: {warning}")
        if options.scaling:
            scaling_backend = "onnx" if "onnx" in exports else next(iter(exports), None)  # sequential
            if scaling_backend is None:
                log("scaling curves skipped: they run on ONNX Runtime (add the onnx backend)")
            else:
                log(f"scaling curves ({scaling_backend}, {top} thread(s)) ...")
                engine = Engine(exports[scaling_backend], threads=top, spin=options.spin)
                report["scaling"] = {
                    "backend": scaling_backend, "threads": top, "frames_per_point": options.scaling_frames,
                    "resolution": scale_resolution(bm, exports[scaling_backend], frames, query, top, options,
                                                   Path(tmp)),
                    "tracks": scale_tracks(engine, frames[0], query, options),
                    "audio_length": scale_audio(engine, frames, query, options),
                    "queries": scale_queries(engine, frames, query, options),
                }
    (out_dir / "bench.json").write_text(json.dumps(report, indent=2))
    (out_dir / "bench.md").write_text(format_markdown(report))
    if "scaling" in report:
        plot_scaling(report, out_dir / "bench.png")
    return report


def machine_warnings(gemm_peak: dict[str, dict[str, Any]]) -> list[str]:
    """What the run's GEMM peaks say about the machine while it ran: the cores were not all ours (the peak at
    ``t`` threads under ``MIN_THREAD_EFFICIENCY`` of ``t`` times the 1-thread one), or its speed changed during
    a thread count's runs (the peaks before and after them further apart than ``MIN_PEAK_STABILITY``). Both make
    that thread count's latencies slower and its ratios less certain than their intervals say."""
    warnings = []
    one = gemm_peak.get("1", {}).get("gflops")
    for threads, peak in sorted(gemm_peak.items(), key=lambda kv: int(kv[0])):
        t = int(threads)
        if one and t > 1 and peak["gflops"] < MIN_THREAD_EFFICIENCY * t * one:
            warnings.append(f"the {t}-thread GEMM peak ({peak['gflops']:.1f} GFLOP/s) is only "
                            f"{peak['gflops'] / one:.2f}x the 1-thread one ({one:.1f}; a quiet machine gives close "
                            f"to {t}x): other work shared the cores, so the {t}-thread figures are slowed and "
                            "their ratios less certain")
        before, after = peak.get("gflops_before"), peak.get("gflops_after")
        if before and after and min(before, after) < MIN_PEAK_STABILITY * max(before, after):
            warnings.append(f"at {t} thread(s) the GEMM peak moved from {before:.1f} GFLOP/s before the runs to "
                            f"{after:.1f} after them: the machine's speed changed while they ran")
    return warnings


def _paired(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`paired_ratio` of onnx/torch, onnx-int8/onnx, onnx-int8/torch and the pipelined ones (int8 over
    fp32, each over its sequential run) at each thread count."""
    by_key = {(r["backend"], r["threads"]): r for r in runs}
    out: dict[str, dict[str, dict[str, float]]] = {}
    for num, den in (("onnx", "torch"), ("onnx-int8", "onnx"), ("onnx-int8", "torch"),
                     ("onnx-int8-pipelined", "onnx-pipelined"), ("onnx-pipelined", "onnx"),
                     ("onnx-int8-pipelined", "onnx-int8")):
        for (backend, threads), run in by_key.items():
            if backend == num and (den, threads) in by_key:
                out.setdefault(f"{num}/{den}", {})[str(threads)] = paired_ratio(
                    run["blocks_ms"], by_key[(den, threads)]["blocks_ms"])
    return out


def _edge_targets(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Issue 4's targets for ``edge`` on 2 threads, where measured (``met``: the measured value reaches it)."""
    runs = {(r["backend"], r["threads"]): r for r in report["runs"]}
    targets = {}
    if ("onnx", 2) in runs:
        fps = runs[("onnx", 2)]["fps"]
        targets["onnx_fp32_fps_2_threads"] = {"target": ">= 20", "value": fps, "met": fps >= 20}
        audio = runs[("onnx", 2)]["stages"]["audio_encode"]["p50"]
        targets["audio_encode_3s_ms"] = {"target": "<= 30", "value": audio, "met": audio <= 30}
    if ("onnx-pipelined", 2) in runs:
        fps = runs[("onnx-pipelined", 2)]["fps"]
        targets["onnx_fp32_fps_2_threads_pipelined"] = {"target": ">= 20", "value": fps, "met": fps >= 20}
    for key, name, bound in (("onnx/torch", "onnx_over_torch", 1.5), ("onnx-int8/onnx", "int8_over_fp32", 1.3),
                             ("onnx-int8-pipelined/onnx-pipelined", "int8_over_fp32_pipelined", 1.3)):
        value = report["ratios"].get(key, {}).get("2")
        if value is not None:
            targets[name] = {"target": f">= {bound}", "value": value, "met": value >= bound}
            paired = report.get("ratios_paired", {}).get(key, {}).get("2")
            if paired is not None:
                targets[name]["interval_95"] = [paired["low"], paired["high"]]
    return targets


# ---- output ----------------------------------------------------------------------------------------
def format_markdown(report: dict[str, Any]) -> str:
    """The report as markdown tables: latency per stage, FPS, GFLOP/s, ratios, scaling curves."""
    h, w = report["image_hw"]
    lines = [f"## echotrack bench: `{report['config']}` ({h}x{w}), {report['weights']}", "",
             f"{report['frames']} measured frames (+{report['warmup']} warm-up) of {_clip_name(report)}; audio encode "
             f"on {QUERY_SECONDS:g} s of speech; {_machine_name(report['machine'])}, torch "
             f"{report['machine']['torch']}, onnxruntime {report['machine']['onnxruntime']} (threads "
             f"{'spinning within runs' if report.get('ort_spin', True) else 'not spinning'}).", "",
             f"The backends took turns in rounds of {report.get('block', '?')} frames each, the order rotating "
             "(interleaved, so drift of the machine's speed hits them alike).", "",
             "Latency in ms, p50 / p90 / p99; FPS = 1000 / p50 of the whole frame (mean in brackets).", "",
             "| backend | threads | " + " | ".join(STAGES) + " | frame | FPS |",
             "|---|---:|" + "---:|" * (len(STAGES) + 2)]
    for r in report["runs"]:
        cells = [" / ".join(f"{r['stages'][s][p]:.1f}" for p in ("p50", "p90", "p99")) if s in r["stages"] else "-"
                 for s in STAGES]
        frame = " / ".join(f"{r['frame'][p]:.1f}" for p in ("p50", "p90", "p99"))
        lines.append(f"| {r['backend']} | {r['threads']} | " + " | ".join(cells)
                     + f" | {frame} | **{_fps(r['fps'])}** ({_fps(r['fps_mean'])}) |")
    pipelined = [r for r in report["runs"] if r["backend"].endswith(PIPELINED)]
    if pipelined:
        sequential = {(r["backend"], r["threads"]): r for r in report["runs"]}
        lines += ["", "Pipelined (`StreamSession.run`): frame t + 1's preprocess, backbone and fusion on one worker "
                  "while frame t's decoder and lifecycle run, each stage with threads / 2 intra-op threads; the "
                  "frame column above is the interval between results, and a frame's latency (handed to the "
                  "stream -> its result) is:", "",
                  "| backend | threads | FPS | latency p50 / p90 / p99 | sequential frame p50 | FPS / sequential |",
                  "|---|---:|---:|---:|---:|---:|"]
        for r in pipelined:
            base = sequential.get((r["backend"].removesuffix(PIPELINED), r["threads"]))
            latency = " / ".join(f"{r['latency'][p]:.1f}" for p in ("p50", "p90", "p99"))
            lines.append(f"| {r['backend']} | {r['threads']} | {_fps(r['fps'])} | {latency} | "
                         + (f"{base['frame']['p50']:.1f} | {r['fps'] / base['fps']:.2f}x |" if base else "- | - |"))
    flops = report["flops"]["per_stage"]
    lines += ["", "Achieved GFLOP/s per stage (FLOPs counted on the eager model: "
              + ", ".join(f"{s} {flops[s] / 1e9:.2f}" for s in ("audio_encode", "backbone", "fusion", "decoder"))
              + f" GFLOP; decoder with {report['flops']['decoder_tracks']} tracks) and share of the "
              f"{GEMM_SIZE}x{GEMM_SIZE} fp32 GEMM peak, the better of torch's and ONNX Runtime's: "
              + ", ".join(f"{v['gflops']:.1f} GFLOP/s at {t} thread(s) ({_peak_libraries(v)})"
                          for t, v in report["gemm_peak"].items())
              + ".", ""]
    for warning in report.get("warnings", []):
        lines += [f"**Machine check:** {warning}.", ""]
    lines += ["| backend | threads | audio_encode | backbone | fusion | decoder | frame |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in report["runs"]:
        cells = [f"{r['gflops'][s]['achieved']:.1f} ({100 * r['gflops'][s]['share_of_peak']:.0f}%)"
                 if s in r["stages"] or s == "frame" else "-"
                 for s in ("audio_encode", "backbone", "fusion", "decoder", "frame")]
        lines.append(f"| {r['backend']} | {r['threads']} | " + " | ".join(cells) + " |")
    if report["ratios"]:
        lines += ["", "| FPS ratio | " + " | ".join(f"{t} thread(s)" for t in sorted(
            {t for v in report["ratios"].values() for t in v})) + " |"]
        columns = sorted({t for v in report["ratios"].values() for t in v})
        lines.append("|---|" + "---:|" * len(columns))
        paired = report.get("ratios_paired", {})
        for name, values in report["ratios"].items():
            lines.append(f"| {name} | " + " | ".join(_ratio_cell(values[t], paired.get(name, {}).get(t))
                                                      if t in values else "-" for t in columns) + " |")
        if paired:
            lines += ["", "In brackets: 95 % bootstrap interval over the rounds (each draw keeps a round's blocks "
                      "of both backends together)."]
    if report.get("targets"):
        lines += ["", "| target (issue 4, edge, 2 threads) | required | measured | met |", "|---|---|---:|---|"]
        for name, t in report["targets"].items():
            interval = " ({:.2f}-{:.2f})".format(*t["interval_95"]) if "interval_95" in t else ""
            lines.append(f"| {name} | {t['target']} | {t['value']:.2f}{interval} | {'yes' if t['met'] else 'no'} |")
    if "scaling" in report:
        lines += _scaling_markdown(report["scaling"])
    return "\n".join(lines) + "\n"


def _machine_name(machine: dict[str, Any]) -> str:
    """``2 CPUs, AMD EPYC (family 25, model 17) with avx2, avx512f, avx512_vnni``; reports from before session 33
    recorded no CPU model."""
    name = f"{machine['cpu_count']} CPUs"
    if machine.get("cpu_model"):
        name += f", {machine['cpu_model']}"
    if machine.get("cpu_isa"):
        name += " with " + ", ".join(machine["cpu_isa"])
    return name


def _clip_name(report: dict[str, Any]) -> str:
    clip = report.get("clip")
    return "the demo clip" if clip is None or Path(clip).resolve() == DEMO_DIR.resolve() else f"the clip `{clip}`"


def _ratio_cell(value: float, paired: dict[str, float] | None) -> str:
    return f"{value:.2f}x" if paired is None else f"{value:.2f}x ({paired['low']:.2f}-{paired['high']:.2f})"


def _peak_libraries(peak: dict[str, Any]) -> str:
    """``"onnxruntime 208.2, torch 98.0"``: each library's best GFLOP/s in the measurement kept as the peak."""
    by_library = peak.get("by_library", {})
    ranked = sorted(by_library.items(), key=lambda kv: -kv[1]["gflops"])
    return ", ".join(f"{name} {v['gflops']:.1f}" for name, v in ranked)


def _fps(fps: float) -> str:
    return f"{fps:.1f}" if fps >= 10 else f"{fps:.3g}"


def _scaling_markdown(s: dict[str, Any]) -> list[str]:
    lines = ["", f"### Scaling ({s['backend']}, {s['threads']} thread(s), {s['frames_per_point']} frames per point)",
             "", "| input HxW | frame p50 ms | FPS |", "|---|---:|---:|"]
    lines += [f"| {p['image_hw'][0]}x{p['image_hw'][1]} | {p['frame_p50_ms']:.1f} | {_fps(p['fps'])} |"
              for p in s["resolution"]]
    lines += ["", "| live tracks T | decoder p50 ms | decoder p90 ms |", "|---:|---:|---:|"]
    lines += [f"| {p['tracks']} | {p['decoder_p50_ms']:.2f} | {p['decoder_p90_ms']:.2f} |" for p in s["tracks"]]
    lines += ["", "| audio s | audio tokens | audio encode p50 ms | frame p50 ms | FPS |", "|---:|---:|---:|---:|---:|"]
    lines += [f"| {p['seconds']:g} | {p['audio_tokens']} | {p['audio_encode_p50_ms']:.1f} | {p['frame_p50_ms']:.1f} "
              f"| {p['fps']:.1f} |" for p in s["audio_length"]]
    lines += ["", "| queries | frame p50 ms | FPS | backbone runs / frame |", "|---:|---:|---:|---:|"]
    lines += [f"| {p['queries']} | {p['frame_p50_ms']:.1f} | {p['fps']:.1f} | {p['backbone_runs_per_frame']:g} |"
              for p in s["queries"]]
    return lines


def plot_scaling(report: dict[str, Any], path: str | Path) -> Path:
    """The four scaling curves, one panel each, as a PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = report["scaling"]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), constrained_layout=True)
    res = s["resolution"]
    axes[0].plot([p["image_hw"][0] * p["image_hw"][1] / 1e3 for p in res], [p["fps"] for p in res], "o-")
    for p in res:
        axes[0].annotate(f"{p['image_hw'][0]}x{p['image_hw'][1]}",
                         (p["image_hw"][0] * p["image_hw"][1] / 1e3, p["fps"]), fontsize=8)
    axes[0].set(xlabel="input pixels (thousands)", ylabel="FPS", title="input resolution")
    axes[1].plot([p["tracks"] for p in s["tracks"]], [p["decoder_p50_ms"] for p in s["tracks"]], "o-")
    axes[1].set(xlabel="live tracks T", ylabel="decoder p50 (ms)", title="live tracks")
    audio = s["audio_length"]
    axes[2].plot([p["seconds"] for p in audio], [p["audio_encode_p50_ms"] for p in audio], "o-", label="audio encode")
    axes[2].plot([p["seconds"] for p in audio], [p["frame_p50_ms"] for p in audio], "s--", label="per frame")
    axes[2].set(xlabel="audio length (s)", ylabel="p50 (ms)", title="audio length")
    axes[2].legend(fontsize=8)
    axes[3].plot([p["queries"] for p in s["queries"]], [p["fps"] for p in s["queries"]], "o-")
    axes[3].set(xlabel="concurrent queries", ylabel="FPS", title="queries on one stream")
    for ax in axes:
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"echotrack bench: {report['config']}, {s['backend']}, {s['threads']} thread(s)")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- CLI -------------------------------------------------------------------------------------------
def load_bench_model(weights: str | None = None, config: str | None = None,
                     model_dir: str | None = None) -> BenchModel:
    """The model to benchmark: trained ``weights`` (a run, ``model.pt`` or ``default``), an untrained
    ``config`` preset (latency does not depend on the weights), or an exported ``model_dir`` (its
    source checkpoint, when the manifest names one that exists, for the eager and re-exported backends)."""
    from model.network.echotrack import build_echotrack
    from model.training.train import load_trained, weights_file

    if config is not None:
        from echotrack.config import load_config

        cfg = load_config(config)
        torch.manual_seed(cfg.train.seed)
        return BenchModel(build_echotrack(cfg).eval(), cfg, f"random init ({cfg.name})")
    if model_dir is not None:
        from echotrack.engine import read_manifest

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
    from echotrack.models import resolve_weights

    path = resolve_weights(weights)
    model, cfg = load_trained(path)
    return BenchModel(model, cfg, str(weights_file(path)))


def _int_list(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"{name} must be comma-separated integers, got {text!r}") from None


def bench_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """``echotrack bench``: build the options, run, print the markdown and where the files are."""
    options = BenchOptions(
        backends=tuple(b.strip() for b in args.backends.split(",") if b.strip()),
        threads=_int_list(args.threads, "--threads"), frames=args.frames, warmup=args.warmup, block=args.block,
        scaling=args.scaling, spin=args.spin,
    )
    bm = load_bench_model(args.weights, args.config, args.model)
    report = run_bench(bm, args.out, options, clip_dir=args.clip if args.clip is not None else DEMO_DIR)
    out = Path(args.out)
    print(format_markdown(report))
    print(f"JSON: {out / 'bench.json'}")
    print(f"markdown: {out / 'bench.md'}")
    if "scaling" in report:
        print(f"plot: {out / 'bench.png'}")
    return report
